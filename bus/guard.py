"""The gate every received message passes before a process sees it: it must be no larger
than its key's largest legitimate message, carry a valid tag for this process from the
sender it names (bus/integrity.py), decode, fit its kind's schema, belong to this run, come
from the process that publishes on its key, belong to the current recovery epoch, be the
next message of that sender on that key, and pass the receiving process's own checks
(shapes of its task). A message that fails is refused with the reason; the guard counts
refusals by reason and logs them with the key and the sender the message claims. Pure: no
Zenoh here, so it is tested alone."""

from __future__ import annotations

import logging
from collections import Counter
from collections.abc import Callable

from bus.codec import CodecError, decode
from bus.integrity import IntegrityError, Keyring
from bus.keys import KeySpace, legitimate_sender
from bus.schema import Header, unwrap

log = logging.getLogger("safehop.bus")
LOG_FIRST = 20  # refusals logged in full per reason; after that one in LOG_EVERY
LOG_EVERY = 1000
# the largest message on a key without a limit of its own (Guard.limits): control messages
DEFAULT_LIMIT = 4096

Check = Callable[[dict, Header], "str | None"]


class Refused(ValueError):
    def __init__(self, reason: str, detail: str):
        super().__init__(f"{reason}: {detail}")
        self.reason, self.detail = reason, detail


class Guard:
    def __init__(
        self,
        keys: KeySpace,
        epoch: int = 0,
        keyring: Keyring | None = None,
        limits: dict[str, int] | None = None,
    ):
        """``keyring``: this process's keys; until it has one every message is refused.
        ``limits``: the largest legitimate message per key, in bytes (bus/schema.py)."""
        self.keys, self.epoch, self.keyring = keys, epoch, keyring
        self.limits = dict(limits or {})
        self.refused: Counter[str] = Counter()
        self._last: dict[tuple[str, str], tuple[int, int]] = {}  # (key, sender) -> (epoch, n)
        self._checks: dict[str, Check] = {}

    def expect(self, key: str, check: Check) -> None:
        """``check(message, header)`` returns why a message on ``key`` is unfit for this
        process (None when it is fit): e.g. the shape of this task's actions."""
        self._checks[key] = check

    def admit(self, kind: str, peer: str, key: str, payload: bytes) -> dict | None:
        """The message, or None (refused, counted and logged)."""
        sender = "?"
        try:
            limit = self.limits.get(key, DEFAULT_LIMIT)
            if len(payload) > limit:
                raise Refused("size", f"{len(payload)} bytes, the largest on {key} is {limit}")
            if self.keyring is None:
                raise Refused("integrity", "this process has no key yet")
            try:
                payload, sender = self.keyring.open(key, payload)
            except IntegrityError as err:
                raise Refused("integrity", str(err)) from None
            try:
                value = decode(payload)
            except CodecError as err:
                raise Refused("malformed", str(err)) from None
            try:
                header, message = unwrap(kind, value)
            except CodecError as err:
                raise Refused("schema", str(err)) from None
            if header.sender != sender:
                raise Refused("integrity", f"signed by {sender}, claims {header.sender}")
            self._vet(kind, peer, key, header, message)
        except Refused as err:
            self._refuse(err, key, sender)
            return None
        self._last[(key, sender)] = (header.epoch, header.n)
        return message

    def _vet(self, kind: str, peer: str, key: str, header, message: dict) -> None:
        if header.run != self.keys.tag:
            raise Refused("run", f"run tag {header.run} is not run {self.keys.run}'s")
        if not legitimate_sender(kind, peer, header.sender):
            raise Refused("sender", f"{header.sender} does not publish on {kind} keys")
        # a coordinator's rewind announces the next epoch; nothing else may run ahead
        if header.epoch < self.epoch or (header.epoch > self.epoch and kind != "ctl"):
            raise Refused("epoch", f"epoch {header.epoch}, the cluster is in {self.epoch}")
        last = self._last.get((key, header.sender))
        if last is not None and (header.epoch, header.n) <= last:
            raise Refused(
                "replay",
                f"message {header.n} of epoch {header.epoch} after {last[1]} of {last[0]}",
            )
        # delivery per key is reliable and in order, and the guard sees every message of
        # the epoch: the next one admissible is the one after the last, nothing further
        if last is not None and header.epoch == last[0] and header.n != last[1] + 1:
            raise Refused("sequence", f"message {header.n} does not follow {last[1]}")
        check = self._checks.get(key)
        problem = check(message, header) if check is not None else None
        if problem is not None:
            raise Refused("shape", problem)

    def _refuse(self, err: Refused, key: str, sender: str) -> None:
        self.refused[err.reason] += 1
        count = self.refused[err.reason]
        if count <= LOG_FIRST or count % LOG_EVERY == 0:
            log.warning(
                "refused a message on %s from %s (%s refusal %d): %s",
                key,
                sender,
                err.reason,
                count,
                err.detail,
            )

    @property
    def total_refused(self) -> int:
        return sum(self.refused.values())

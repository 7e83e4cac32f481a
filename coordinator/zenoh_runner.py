"""The coordinator of a Zenoh cluster: embeds the router, hands out the config, starts the
run when every process is alive, draws the agent order, starts the update token, and
gathers metrics and traffic. Same base loop as the in-process runner."""

from __future__ import annotations

import sys
import threading
import time

from bus.checks import NODE_REPORT_FIELDS, SIM_REPORT_FIELDS, report_check, token_check
from bus.control import START, Position
from bus.integrity import Keyring, new_secret
from bus.keys import COORDINATOR, SIMULATOR, KeySpace, ProcessId, run_id_from
from bus.session import Bus, endpoint_of
from bus.traffic import cpu_seconds, peak_rss_mb, zenoh_cpu_seconds
from coordinator.cluster import LocalCluster
from coordinator.config import RunConfig
from coordinator.ledger import COLUMNS as TRAFFIC_COLUMNS
from coordinator.ledger import TrafficLedger
from coordinator.resources import ResourceTally
from coordinator.rundir import RESOURCES_FILE, SUBSCRIPTIONS_FILE, RunDir
from coordinator.trainer import BaseRunner, cost_geography, episode_stats, train_stats
from deploy import netns, security
from simulator.diagnostics import X_BINS, CostAlongX

TOKEN_GONE_S = 15.0  # a killed child's liveliness token is gone well within this


class ProcessLost(RuntimeError):
    pass


class WaitTimedOut(ProcessLost):
    """A wait of the coordinator's ran out: the cluster is silent, though no process is
    known to be lost."""


class ZenohRunner(BaseRunner):
    def __init__(
        self,
        cfg: RunConfig,
        run_dir: RunDir,
        run_id: str | None = None,
        zenoh_config: str | None = None,
        keyring: Keyring | None = None,
    ):
        """``zenoh_config``: the router's whole Zenoh config file (its listen endpoint,
        TLS and access control), e.g. from ``safehop deploy generate``; ``keyring``: the
        coordinator's pairwise message keys that came with it. Without either, a secure run
        makes every process's keys, and a plain one a run key it serves to every process."""
        super().__init__(cfg, run_dir)
        self.keys = KeySpace(run_id or run_id_from(run_dir.path.name))
        self.endpoint = endpoint_of(zenoh_config, "router") if zenoh_config else cfg.endpoint
        extra = self._secure_router() if cfg.secure != "off" else None
        if keyring is None and cfg.secure != "off":
            keyring = security.write_keyrings(
                self.secure_dir, self.keys, self.neighbourhoods, self.links
            )
        self.run_key = new_secret() if keyring is None else None
        self.bus = Bus(
            self.keys,
            "router",
            self.endpoint,
            admin=True,
            sender=COORDINATOR,
            extra=extra,
            config_file=zenoh_config,
            keyring=keyring or Keyring.plain(COORDINATOR, self.run_key),
        )
        self._closed = False
        self.resources = ResourceTally()
        self.bus.guard.limits = cfg.message_limits(self.keys, self.topology)
        self.bus.serve(self.keys.ctl("config"), lambda: cfg.to_toml().encode())
        if self.run_key is not None:  # plain: whoever reaches the router may ask (docs)
            self.bus.serve(self.keys.ctl("key"), lambda: self.run_key)
        self.position = START  # recovery epoch and the iteration every process starts after
        self.restarts = 0
        self.bus.serve(self.keys.ctl("position"), lambda: self.position.to_bytes())
        self.alive: set[ProcessId] = set()
        self.lost: list[ProcessId] = []
        self._alive_lock = threading.Lock()
        self.bus.watch_alive(self._on_alive)
        n = self.task.n_agents
        self.bus.guard.expect(self.keys.report(SIMULATOR), report_check(SIM_REPORT_FIELDS, X_BINS))
        for i in range(n):
            self.bus.guard.expect(self.keys.report(i), report_check(NODE_REPORT_FIELDS))
        self.bus.guard.expect(
            self.keys.token(COORDINATOR), token_check(COORDINATOR, n, cfg.steps_per_iteration)
        )
        for key in [self.keys.report(SIMULATOR), self.keys.token(COORDINATOR)] + [
            self.keys.report(i) for i in range(n)
        ]:
            self.bus.subscribe(key)
        self.cluster: LocalCluster | None = None
        self.hosts: dict[ProcessId, str] = {}  # the local-cluster child that runs each agent
        self.started = False
        self.node_zids: dict[int, str] = {}
        self._stash: list[tuple[str, str, dict]] = []
        self.ledger = TrafficLedger()

    # -------------------------------------------------------------- processes

    @property
    def secure_dir(self):
        return self.run_dir.secure_dir

    def _secure_router(self) -> dict:
        """Credentials for every process and the router's access control, from the graph
        and κ of this run; over TLS (mtls) the endpoint changes scheme."""
        fragment, self.endpoint = security.secure_router(
            self.secure_dir,
            self.cfg.secure,
            self.keys,
            self.neighbourhoods,
            self.endpoint,
            self.links,
        )
        return fragment

    def _wrap(self, child: str) -> list[str]:
        return netns.exec_prefix(self.cfg.netns, child) if self.cfg.netns else []

    def credentials_args(self, name: str) -> list[str]:
        return security.credentials_args(self.secure_dir, name) if self.cfg.secure != "off" else []

    def host_of(self, process: ProcessId) -> str:
        """The local-cluster child that runs ``process`` (several agents may share one)."""
        return self.hosts.get(process, process.name)

    @property
    def expected(self) -> list[ProcessId]:
        return ProcessId.everyone(self.task.n_agents)

    def _on_alive(self, role: str, ident: str, alive: bool) -> None:
        process = ProcessId.from_token(role, ident)
        if process is None:
            return  # a token of nobody in this run
        with self._alive_lock:
            if alive:
                self.alive.add(process)
            else:
                self.alive.discard(process)
                if self.started:
                    self.lost.append(process)

    def wait_for_processes(self) -> None:
        deadline = time.monotonic() + self.cfg.startup_timeout_s
        while True:
            self._check()
            with self._alive_lock:
                missing = [e for e in self.expected if e not in self.alive]
            if not missing:
                break
            if time.monotonic() > deadline:
                names = ", ".join(
                    f"{m} (liveliness key {self.keys.alive(m.role, m.index)})" for m in missing
                )
                raise TimeoutError(
                    f"coordinator: {names} never appeared within {self.cfg.startup_timeout_s:.0f} s"
                )
            time.sleep(0.05)
        time.sleep(0.2)  # let the subscriptions that preceded the tokens settle in the router
        self.started = True
        self.bus.put(self.keys.ctl("start"), {"run": self.keys.run})

    @property
    def can_recover(self) -> bool:
        return self.restarts < self.cfg.max_restarts

    def _check(self) -> None:
        if self.cluster is not None:
            self.cluster.check(killed_ok=self.can_recover)
        with self._alive_lock:
            lost = bool(self.lost)
        if lost and self.cluster is not None:
            # a child that failed closes its session (and so loses its token) just before
            # it exits: give it a moment, so that its own error is what gets reported
            self.cluster.wait(timeout=2.0, any_exit=True)
            self.cluster.check(killed_ok=self.can_recover)
        with self._alive_lock:
            if self.lost:
                raise ProcessLost(
                    f"coordinator: lost {', '.join(map(str, self.lost))} (its liveliness "
                    "token vanished: the process died or hung)"
                )

    # -------------------------------------------------------------- crash recovery

    def iterate(self) -> tuple[dict, float]:
        """One iteration; when a process is lost, rewind the cluster to the last complete
        checkpoint (this runner's ``iteration``) and do the iteration again."""
        order_rng = self.order_rng.bit_generator.state
        while True:
            try:
                return super().iterate()
            except ProcessLost as lost:
                pending: ProcessLost | None = lost
            while pending is not None:  # a loss during a recovery starts it over
                if not self.can_recover:
                    raise ProcessLost(
                        f"{pending} after {self.restarts} restart(s) (max_restarts "
                        f"{self.cfg.max_restarts})"
                    ) from None
                self.order_rng.bit_generator.state = order_rng
                try:
                    self._recover(pending)
                    pending = None
                except ProcessLost as again:
                    pending = again

    def _recover(self, lost: ProcessLost) -> None:
        self.restarts += 1
        with self._alive_lock:
            names, self.lost = list(self.lost), []
        self.position = Position(self.position.epoch + 1, self.iteration)
        self.bus.epoch = self.position.epoch
        self._stash.clear()
        print(
            f"{lost}; rewinding the cluster to iteration {self.iteration} (epoch "
            f"{self.position.epoch}, restart {self.restarts} of {self.cfg.max_restarts})",
            file=sys.stderr,
            flush=True,
        )
        self.bus.put(
            self.keys.ctl("rewind"),
            {"epoch": self.position.epoch, "iteration": self.position.iteration},
        )
        for process in names:
            self.ledger.restarted(process.name, self.iteration)
        if self.cluster is not None:
            for host in dict.fromkeys(self.host_of(p) for p in names):
                self.cluster.restart(host)
        waiting = set(self.expected)
        deadline = time.monotonic() + self.cfg.startup_timeout_s
        while waiting:
            left = deadline - time.monotonic()
            try:
                _, peer, _ = self._wait_for(
                    "report",
                    None,
                    f"ready from {', '.join(map(str, sorted(waiting)))} "
                    f"(epoch {self.position.epoch})",
                    max(left, 0.0),
                    ready=True,
                    epoch=self.position.epoch,
                )
            except WaitTimedOut:  # (a process lost meanwhile starts the recovery over)
                silent = sorted(map(str, waiting))  # who never got ready: lost, start over
                self._stalled(COORDINATOR, {"what": "no ready", "suspects": silent})
            waiting.discard(ProcessId.from_reporter(peer))
        self.bus.put(self.keys.ctl("start"), {"run": self.keys.run, "epoch": self.position.epoch})

    def _wait_for(
        self, kind: str, peer: str | None, what: str, timeout: float, **fields
    ) -> tuple[str, str, dict]:
        """The next message of ``kind`` from ``peer`` (None: anyone) whose ``fields`` have
        the given values; others are kept for later waits. ``what`` names it in the
        timeout's error."""

        def want(k: str, p: str, m: dict) -> bool:
            return (
                k == kind
                and (peer is None or p == peer)
                and all(m.get(f) == v for f, v in fields.items())
            )

        return self._wait(want, what, timeout)

    def _wait(self, want, what: str, timeout: float) -> tuple[str, str, dict]:
        """Next message satisfying ``want``; others are kept for later waits."""
        for k, item in enumerate(self._stash):
            if want(*item):
                return self._stash.pop(k)
        deadline = time.monotonic() + timeout
        while True:
            self._check()
            if time.monotonic() > deadline:
                message = f"coordinator: no {what} within {timeout:.0f} s"
                # once the run is under way a silent cluster is rewound, like a lost process
                raise WaitTimedOut(message) if self.started else TimeoutError(message)
            try:
                item = self.bus.recv(0.2)
            except TimeoutError:
                continue
            kind, peer, msg = item
            if kind == "report" and "stalled" in msg:
                self._stalled(str(ProcessId.from_reporter(peer)), msg["stalled"])
            if want(*item):
                return item
            self._stash.append(item)

    def _stalled(self, reporter: str, stalled: dict) -> None:
        """``reporter``'s wait timed out: end the processes it waited on (alive but silent,
        or they would have answered), so that recovery starts them again, and rewind."""
        suspects = [p for p in self.expected if str(p) in stalled["suspects"]]
        for process in suspects:
            if self.cluster is None:
                continue  # a process started by hand is restarted by hand
            self.cluster.kill(self.host_of(process))
            deadline = time.monotonic() + TOKEN_GONE_S
            while time.monotonic() < deadline:  # its liveliness token goes with it, and
                with self._alive_lock:  # _on_alive counts it as lost
                    if process not in self.alive:
                        break
                time.sleep(0.05)
            with self._alive_lock:
                if process not in self.lost:
                    self.lost.append(process)
        raise ProcessLost(f"{reporter} stalled: {stalled['what']}")

    # -------------------------------------------------------------- the loop

    def collect(self) -> dict:
        k = self.iteration + 1
        timeout = self.cfg.train_timeout_s + self.cfg.rollout_length * self.cfg.step_timeout_s
        _, _, report = self._wait_for(
            "report", SIMULATOR, f"rollout report {k} from the simulator", timeout, iteration=k
        )
        self.ledger.begin()
        self.ledger.record(SIMULATOR, report["traffic"])
        self.resources.begin(report)
        parts = [CostAlongX.from_message(m) for m in report.get("diagnostics", [])]
        return {
            **episode_stats(report["returns"], report["costs"]),
            **cost_geography(parts),
            **report.get("stats", {}),
            **report.get("timing", {}),
        }

    def train(self) -> dict:
        k, n = self.iteration + 1, self.task.n_agents
        order = self.draw_order()
        timeout = self.cfg.train_timeout_s
        token = {"iteration": k, "order": order, "position": 0, "factor": None}
        if self.cfg.preset_spec.sequential:  # agent by agent, the factor M along the token
            self.bus.put(self.keys.token(order[0]), token)
            what = f"the update token of iteration {k} back"
            self._wait_for("token", COORDINATOR, what, timeout, iteration=k)
        else:  # simultaneous: every agent updates at once, each token comes straight back
            for pos, agent in enumerate(order):
                self.bus.put(self.keys.token(agent), {**token, "position": pos, "parallel": True})
            for returned in range(n):
                what = f"update token {returned + 1} of {n} of iteration {k} back"
                self._wait_for("token", COORDINATOR, what, timeout, iteration=k)
        per_agent = {}
        for i in range(n):
            node = ProcessId.node(i)
            _, _, report = self._wait_for(
                "report", node.reporter, f"iteration {k} report of node {i}", timeout, iteration=k
            )
            per_agent[i] = report["stats"]
            self.node_zids[i] = report["zid"]
            self.ledger.record(node.name, report["traffic"])
            self.resources.record_node(node.name, self.host_of(node), report)
        self.ledger.record(COORDINATOR, self.bus.traffic.snapshot())
        own = {
            "peak_rss_mb": peak_rss_mb(),
            "cpu_s": cpu_seconds(),
            "cpu_zenoh_s": zenoh_cpu_seconds(),
        }
        self.resources.record_process(COORDINATOR, own, dict(self.bus.guard.refused))
        self.run_dir.append_traffic(TRAFFIC_COLUMNS, self.ledger.close_iteration(k))
        self.run_dir.write_json(RESOURCES_FILE, self.resources.close_iteration(k))
        if k == 1:
            self._write_subscriptions()
        return train_stats(order, per_agent)

    def _resume_traffic(self) -> None:
        """A resumed run: the ledger carries every process's counters at the checkpoint's
        iteration, and the rows of later iterations (work a crash did not save) go."""
        rows = self.run_dir.read_traffic()
        if rows:
            self.run_dir.rewrite_traffic(TRAFFIC_COLUMNS, self.ledger.resume(rows, self.iteration))

    def _write_subscriptions(self) -> None:
        """What the router itself says each node subscribed to (its admin space)."""
        by_zid = {z: i for i, z in self.node_zids.items()}
        subs: dict[str, list[str]] = {ProcessId.node(i).name: [] for i in self.node_zids}
        for key, clients in self.bus.admin_subscribers().items():
            for zid in clients:
                if zid in by_zid:
                    subs[ProcessId.node(by_zid[zid]).name].append(key)
        self.run_dir.write_json(SUBSCRIPTIONS_FILE, {k: sorted(v) for k, v in subs.items()})

    def runner_state(self) -> dict:
        return {"node_zids": dict(self.node_zids)}  # learners checkpoint in their own process

    def load_runner_state(self, state: dict) -> None:
        """A restarted coordinator: its fresh processes load their state of the
        checkpoint's iteration."""
        self.node_zids = dict(state.get("node_zids", {}))
        self.position = Position(0, self.iteration)
        self._resume_traffic()

    def run(self, progress: bool = True) -> list[dict]:
        try:
            self.wait_for_processes()
            rows = super().run(progress)
            self.bus.put(self.keys.ctl("stop"), {"run": self.keys.run})
            if self.cluster is not None:
                self.cluster.wait(timeout=10.0)
            return rows
        finally:
            self.shutdown()

    def shutdown(self) -> None:
        """Stop the children and close the router session (idempotent). A runner that is
        built but never run must still be shut down: an open session with callback
        subscribers keeps the interpreter from exiting."""
        if self.cluster is not None:
            self.cluster.stop()
        if not self._closed:
            self._closed = True
            self.bus.close()

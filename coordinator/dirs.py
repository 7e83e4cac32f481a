"""The directories a process writes (run directory, saved states, logs): each process makes
its own, so that a placement works from an empty state directory, on a host, under systemd
or in a container, with no directory made by hand."""

from __future__ import annotations

import os
import pwd
from pathlib import Path

from coordinator.config import ConfigError


def _user() -> str:
    try:
        name = pwd.getpwuid(os.getuid()).pw_name
    except KeyError:  # a container's uid with no passwd entry
        name = "?"
    return f"user {name} (uid {os.getuid()}, gid {os.getgid()})"


def writable_dir(path: str | Path, what: str) -> Path:
    """``path`` as a directory this process can write, created with its parents where
    missing; otherwise a ConfigError naming the path, the user this runs as and the fix."""
    path = Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise ConfigError(
            f"{what} {path}: cannot create it as {_user()}: {err.strerror}; make its parent "
            f"writable by that user (e.g. chown {os.getuid()}:{os.getgid()} on it) or choose "
            "another path"
        ) from None
    if not os.access(path, os.W_OK | os.X_OK):
        raise ConfigError(
            f"{what} {path}: exists but is not writable by {_user()}; "
            f"chown {os.getuid()}:{os.getgid()} it or choose another path"
        )
    return path

"""One ``safehop train`` in a fresh interpreter, from this checkout or another (a ``git
worktree`` of an earlier commit, for a before/after in one bench run); its metrics."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from coordinator.rundir import RunDir


def train(run_dir: Path, args: list[str], code: Path | None = None) -> list[dict]:
    """``safehop train ARGS --run-dir RUN_DIR --no-progress``; metrics.csv's rows."""
    cmd = [
        sys.executable, "-m", "coordinator.cli", "train", *args,
        "--run-dir", str(run_dir), "--no-progress",
    ]  # fmt: skip
    env = {**os.environ, "PYTHONPATH": str(code)} if code else None
    done = subprocess.run(cmd, capture_output=True, text=True, cwd=code, env=env)
    if done.returncode:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{done.stderr[-2000:]}")
    return RunDir(run_dir).read_metrics()

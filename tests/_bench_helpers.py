"""Running a benchmark script as a user does: ``python -m benchmarks.<name> ARGS`` from the
repository root. ``benchmarks/`` is not installed and the tests import nothing from it: they
run its scripts and read the tables they write."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def run_benchmark(
    name: str, args: list[str], *, timeout: float = 1800.0
) -> subprocess.CompletedProcess:
    """``python -m benchmarks.NAME *ARGS`` in the repository root with this environment (the
    root first on ``PYTHONPATH``); stdout and stderr captured as text, never raises on a
    non-zero exit code."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO), env.get("PYTHONPATH")]))
    return subprocess.run(
        [sys.executable, "-m", f"benchmarks.{name}", *args],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
        check=False,
    )

"""Run a Python script in a subprocess with several host CPU devices (the device count is
fixed when JAX starts, so a test that needs two devices runs its code in a fresh process)."""

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def run_json(
    script: str, devices: int = 2, timeout: float = 600, args=(), env: dict | None = None
) -> dict:
    """Run ``script`` (``python -c``, with ``args``) from the repository root with ``devices``
    host CPU devices, in ``env`` (default: this process's environment); returns the JSON it
    printed on stdout (asserts a zero exit code)."""
    env = dict(os.environ if env is None else env)
    env["XLA_FLAGS"] = (
        env.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={devices}"
    ).strip()
    env["JAX_PLATFORMS"] = "cpu"
    proc = subprocess.run(
        [sys.executable, "-c", script, *map(str, args)],
        capture_output=True,
        text=True,
        env=env,
        cwd=ROOT,
        timeout=timeout,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout)

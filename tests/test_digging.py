"""The digging experiment CLI: outputs as one set, and its user errors (exit 2, one line)."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from experiments import digging

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_digging_cli_writes_the_comparison(tmp_path, capsys):
    out = tmp_path / "dig"
    args = ["--axis", "bucket", "--samples", "3", "--duration", "2.5", "--out", str(out)]
    assert digging.main([*args, "--no-progress"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary["controllers"]) == {"sliding_mode", "pid"}
    for s in summary["controllers"].values():
        assert s["samples"] == 3
        for name in ("rms_error_moving_m", "hydraulic_energy_J", "settling_time_s"):
            assert name in s
    report = (out / "report.md").read_text()
    assert "| CVaR90 RMS error [mm] |" in report
    assert (out / "trajectories.png").stat().st_size > 0
    # No staging directory is left behind.
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".dig.staging")]
    assert "sliding_mode: RMS position error CVaR90" in capsys.readouterr().out
    # A second run into the same directory must be told to overwrite.
    with pytest.raises(SystemExit) as err:
        digging.main([*args, "--no-progress"])
    assert err.value.code == 2


CLI_ERRORS = [
    (["--samples", "0"], "--samples"),
    (["--duration", "0.5"], "--duration"),
    (["--gains", "missing.json"], "not found"),
    (["--out", "README.md"], "not a directory"),
]


def test_digging_cli_user_errors_by_subprocess():
    # What a user sees: exit 2, the option named, no traceback.
    extra, message = CLI_ERRORS[0]
    proc = subprocess.run(
        [sys.executable, "-m", "experiments.digging", "--samples", "2", *extra],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2, proc.stderr
    assert message in proc.stderr
    assert "Traceback" not in proc.stderr


@pytest.mark.parametrize(("extra", "message"), CLI_ERRORS)
def test_digging_cli_user_errors(extra, message, capsys, monkeypatch):
    # The same code path in-process, without a JAX start per case.
    monkeypatch.chdir(ROOT)
    with pytest.raises(SystemExit) as err:
        digging.main(["--samples", "2", *extra])
    assert err.value.code == 2
    assert message in capsys.readouterr().err

"""``python -m experiments.identify`` exit codes: a fit that did not converge exits 1 with its
verdict and still writes its outputs; an impossible log exits 2 with one line naming the column
and the row; converted units are reported.

One tiny fit (0.6 s log, one free parameter, one iteration), so the file runs in seconds. The
converged path (exit 0) is checked by ``tests/test_estimation.py``
(``test_cli_writes_fitted_axis_uncertainty_and_report_for_the_tuner``).
"""

import json
import re

import equinox as eqx
import jax
import pytest

import jaxhydro as jh
from jaxhydro.estimation import excitation_signal, simulate_log
from jaxhydro.io._logs import write_log_csv

DT = 0.002


@pytest.fixture(scope="module")
def log_mm(tmp_path_factory):
    """A short synthetic log of a bucket with a 30 % stronger valve, its y column in mm."""
    nominal = jh.load_axis("bucket")
    truth = eqx.tree_at(lambda p: p.valve_flow_gain, nominal, nominal.valve_flow_gain * 1.3)
    u = excitation_signal("chirp+prbs", 0.6, DT, amplitude=2.0, f1=6.0)[1]
    log = simulate_log(truth, u, DT, key=jax.random.key(0))
    path = write_log_csv(tmp_path_factory.mktemp("log") / "run.csv", log)
    lines = path.read_text().splitlines()
    assert lines[0].split(",")[2] == "y [m]"
    out = [lines[0].replace("y [m]", "y [mm]")]
    for line in lines[1:]:
        cells = line.split(",")
        cells[2] = repr(float(cells[2]) * 1e3)
        out.append(",".join(cells))
    path.write_text("\n".join(out) + "\n")
    return path


def test_non_converged_fit_exits_1_with_its_verdict_and_writes_the_report(tmp_path, log_mm, capsys):
    from experiments.identify import EXIT_NOT_CONVERGED, main

    out = tmp_path / "run"
    args = ["--log", str(log_mm), "--out", str(out), "--free", "valve_flow_gain"]
    code = main([*args, "--segment", "0.3", "--max-steps", "1"])
    captured = capsys.readouterr()
    assert code == EXIT_NOT_CONVERGED == 1, captured.err
    assert "NOT converged" in captured.out
    assert "did not converge within --max-steps 1" in captured.err
    # the outputs are written, and say so
    estimate = json.loads((out / "estimate.json").read_text())
    assert estimate["converged"] is False and estimate["iterations"] == 1
    report = (out / "report.md").read_text()
    assert "WARNING: the fit did not converge within 1 iterations" in report
    assert (out / "fitted.toml").exists() and (out / "uncertainty.toml").exists()
    # the y column was read in mm and converted: the run says so
    assert "run.csv: y [mm] converted to m" in captured.out
    assert "Units converted to SI on reading: run.csv: y [mm] converted to m" in report


def test_max_steps_below_1_is_a_user_error(tmp_path, log_mm, capsys):
    from experiments.identify import main

    assert main(["--log", str(log_mm), "--out", str(tmp_path / "x"), "--max-steps", "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--max-steps" in err[0], err
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize(
    "column, header, value, match",
    [
        ("p1", "p1 [Pa]", "-5e6", r"column 'p1', row 13: pressure -5000000.0 Pa is impossible"),
        ("y", "y [in]", None, r"column 'y' has unit 'in'; expected one of m, mm \(SI: m\)"),
    ],
)
def test_impossible_log_exits_2_naming_the_column(
    tmp_path, log_mm, capsys, column, header, value, match
):
    from experiments.identify import main

    lines = log_mm.read_text().splitlines()
    names = [c.split(" ")[0] for c in lines[0].split(",")]
    j = names.index(column)
    cells = lines[0].split(",")
    cells[j] = header
    lines[0] = ",".join(cells)
    if value is not None:
        cells = lines[13].split(",")
        cells[j] = value
        lines[13] = ",".join(cells)
    bad = tmp_path / "bad.csv"
    bad.write_text("\n".join(lines) + "\n")
    assert main(["--log", str(bad), "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith("error: ") and str(bad) in err[0]
    assert re.search(match, err[0]), err[0]
    assert not (tmp_path / "x").exists()

"""Smoke tests of the benchmark scripts (not benchmarks): --quick runs and writes its table,
each script run as ``python -m benchmarks.NAME`` from the repository root.

Each script spawns fresh worker processes (XLA options are fixed when JAX starts), so these
tests take ~10-40 s on a loaded 2-core machine; the numbers they produce are not checked,
only that every configuration ran and the table has its rows.
"""

import re

import pytest
from _bench_helpers import run_benchmark

# benchmarks/bench_integrators.py: the methods and cases of its --quick run, and its reference
QUICK_METHODS = ("rk4 x 2", "rk4 x 8", "reference tsit5 1e-10")
QUICK_CASES = ("valve_steps", "extend_to_stop")
REFERENCE = "reference tsit5 1e-10"


def _table_rows(text: str) -> list[list[str]]:
    rows = []
    for line in text.splitlines():
        if line.startswith("| ") and not line.startswith("| engine") and "---" not in line:
            rows.append([c.strip() for c in line.strip("|").split("|")])
    return rows


@pytest.mark.slow
def test_bench_sweep_quick_writes_table(tmp_path):
    out = tmp_path / "sweep.md"
    # A stand-in for the yardstick's run.py (the real one lives outside the repository): the
    # same command line and JSON lines, a fixed throughput of 0.5 M sample-steps/s.
    fake = tmp_path / "yardstick"
    fake.mkdir()
    (fake / "run.py").write_text(
        "import json, sys\n"
        "for dt in ('float32', 'float64'):\n"
        "    print(json.dumps(dict(kernel='yardstick', dtype=dt, N=int(sys.argv[1]),\n"
        "                          steps=int(sys.argv[2]), msteps_per_s=0.5)))\n"
    )
    proc = run_benchmark("bench_sweep", ["--quick", "--out", str(out), "--yardstick", str(fake)])
    assert proc.returncode == 0, proc.stderr
    text = out.read_text()
    assert "Against the yardstick" in text
    yard = [r for r in _table_rows(text) if r[0] == "float32" and len(r) == 5]
    assert len(yard) == 1 and float(yard[0][2]) == 0.5
    # ratio = run_sweep's throughput over the yardstick's, and the scipy factor beside it
    assert float(yard[0][3]) == pytest.approx(float(yard[0][1]) / 0.5, rel=0.02, abs=1e-3)
    assert float(yard[0][4]) > 0
    assert text in proc.stdout  # printed as well
    assert "Errors:" not in text
    rows = [r for r in _table_rows(text) if r[0] in ("run_sweep", "hand-written RK4")]
    assert {r[0] for r in rows} == {"run_sweep", "hand-written RK4"}
    sweep = next(r for r in rows if r[0] == "run_sweep")
    assert sweep[1] == "float32" and sweep[2] == "4"
    throughput, vs_rk4, cpu_rk4 = float(sweep[7]), float(sweep[9]), float(sweep[10])
    assert throughput > 0 and vs_rk4 > 0 and cpu_rk4 > 0 and float(sweep[11]) > 0
    assert re.search(r"scipy baseline: .* ms per control step", text)
    # the hand-written RK4 and run_sweep simulate the same closed loop
    assert float(sweep[13]) < 1e-3


@pytest.mark.slow
def test_bench_simulate_quick_writes_table(tmp_path):
    out = tmp_path / "simulate.md"
    proc = run_benchmark("bench_simulate", ["--quick", "--out", str(out)])
    assert proc.returncode == 0, proc.stderr
    text = out.read_text()
    assert "Errors:" not in text
    rows = [r for r in _table_rows(text) if r[0] == "simulate"]
    assert len(rows) == 1
    assert rows[0][1] == "float32" and float(rows[0][4]) > 0
    assert "xla_cpu_small_while_loop_byte_threshold" in text


@pytest.mark.slow
def test_bench_integrators_quick_writes_table(tmp_path):
    out = tmp_path / "integrators.md"
    proc = run_benchmark("bench_integrators", ["--quick", "--out", str(out)])
    assert proc.returncode == 0, proc.stderr
    open_loop, closed_loop = out.read_text().split("Closed loop:")
    rows = _table_rows(open_loop)
    cases = [r for r in rows if r[0] in QUICK_CASES]
    assert {r[1] for r in cases} == set(QUICK_METHODS)
    assert all(r[7] == "0" for r in cases)  # no solver failure
    worst = {r[0]: r for r in rows if r[0] in QUICK_METHODS}
    assert "## Choice" in closed_loop
    assert worst[REFERENCE][4] == "yes"  # the reference mode is within tolerance
    closed = {r[0]: r for r in _table_rows(closed_loop) if r[0] != "method"}
    assert set(closed) == {"rk4 x 2", "rk4 x 8"}
    assert all(float(r[3]) > 0 for r in closed.values())  # throughput measured
    assert closed["rk4 x 2"][4] == "1.00"


@pytest.mark.slow
def test_bench_closed_loop_accuracy_small_run(tmp_path):
    out = tmp_path / "cla.md"
    argv = ["--samples", "3", "--check", "2", "--duration", "0.3", "--out", str(out)]
    proc = run_benchmark("bench_closed_loop_accuracy", argv)
    assert proc.returncode == 0, proc.stderr
    text = out.read_text()
    rows = [r for r in _table_rows(text) if len(r) == 9 and r[0].isdigit()]
    assert len(rows) == 2
    for r in rows:
        default, reference, tight = (float(x) for x in r[1:4])
        # the printed differences are those of the printed RMS errors (5 digits)
        assert float(r[5]) == pytest.approx(abs(default / reference - 1), abs=2e-4)
        assert float(r[6]) == pytest.approx(abs(reference / tight - 1), abs=2e-4)
        assert r[8] in ("yes", "no")
    assert "plants > 0.5 %" in text

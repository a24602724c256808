"""Smoke tests of the throughput and GPU benchmark scripts (``--quick``): they run end to end
on a CPU and write their tables. Measurements themselves are not tests."""

import re

import pytest

from benchmarks import bench_gpu, bench_throughput


def _rows(text):
    return [
        [c.strip() for c in line.strip("|").split("|")]
        for line in text.splitlines()
        if line.startswith("|") and not line.startswith("|---")
    ][1:]


def test_bench_gpu_quick_runs_on_cpu(tmp_path):
    out = tmp_path / "gpu.md"
    assert bench_gpu.main(["--quick", "--dtypes", "float32", "--out", str(out)]) == 0
    rows = _rows(out.read_text())
    assert [r[3] for r in rows] == ["64", "256"]
    for r in rows:
        assert r[0] == "cpu" and r[2] == "float32"
        assert float(r[6]) > 0 and float(r[8]) == 1.0  # throughput; every nominal-box run ok


@pytest.mark.slow
def test_bench_throughput_quick_against_the_yardstick(tmp_path):
    out = tmp_path / "tp.md"
    code = bench_throughput.main(["--quick", "--dtypes", "float64", "--out", str(out)])
    assert code == 0
    text = out.read_text()
    rows = _rows(text)
    assert rows[0][0] == "run_sweep" and rows[0][3] == "1.000"
    if "yardstick: yes" in text:  # the yardstick lives outside the repository
        assert rows[-1][0] == "yardstick" and float(rows[-1][2]) > 0
    assert re.search(r"RK4 x default substeps", text)


def _fake_yardstick(folder):
    # Stand-ins for the yardstick's kernels.py and model.py (the real ones live outside the
    # repository): the interface --paired imports, a cheap jittable kernel.
    folder.mkdir()
    (folder / "run.py").write_text("raise SystemExit('--paired imports kernels.py')\n")
    (folder / "model.py").write_text("GAINS0 = {'kp': 1.0}\n")
    (folder / "kernels.py").write_text(
        "import numpy as np\n"
        "import jax.numpy as jnp\n"
        "def sample(n, extras=False):\n"
        "    return {'a': np.linspace(0, 1, n)}, {'b': np.ones(n)}\n"
        "def make_sim(extras=False, n=2, dtype=jnp.float64, nsteps=10):\n"
        "    def sim(P, Mo, G):\n"
        "        return dict(sse=P['a'] * Mo['b'] * G['kp'] * nsteps)\n"
        "    return sim\n"
    )
    return folder


@pytest.mark.slow
def test_bench_throughput_paired_times_both_kernels_in_one_process(tmp_path):
    out = tmp_path / "tp.md"
    yard = _fake_yardstick(tmp_path / "yard")
    args = ["--quick", "--paired", "--dtypes", "float32", "--yardstick", str(yard)]
    assert bench_throughput.main([*args, "--out", str(out)]) == 0
    text = out.read_text()
    rows = _rows(text)
    assert [r[0] for r in rows] == ["run_sweep", "yardstick"]
    assert float(rows[0][2]) > 0 and float(rows[1][2]) > 0 and float(rows[1][3]) > 0
    assert "Paired:" in text and "median over all 1 pairs" in text


def test_bench_throughput_paired_needs_the_yardstick(tmp_path, capsys):
    out = tmp_path / "tp.md"
    args = ["--paired", "--yardstick", str(tmp_path / "absent"), "--out", str(out)]
    assert bench_throughput.main(args) == 2
    assert "--paired: no run.py" in capsys.readouterr().err and not out.exists()


@pytest.mark.slow
def test_bench_train_step_quick_times_both_variants(tmp_path):
    from benchmarks import bench_train_step

    out = tmp_path / "step.md"
    args = ["--quick", "--axes", "bucket", "--steps", "1", "--rounds", "1", "--out", str(out)]
    assert bench_train_step.main(args) == 0  # 1: losses differ or a step compiled twice
    ((axis, devices, one, split, ratio, *_),) = _rows(out.read_text())
    assert axis == "bucket" and int(devices) >= 1
    assert float(one) > 0 and float(split) > 0
    assert abs(float(ratio) - float(one) / float(split)) < 0.03 * float(ratio) + 0.01


def test_bench_scripts_reject_bad_arguments(tmp_path):
    assert (
        bench_throughput.main(["--quick", "--dtypes", "float16", "--out", str(tmp_path / "a")]) == 2
    )
    try:
        bench_gpu.main(["--sizes", "a,b", "--out", str(tmp_path / "b")])
    except SystemExit as err:
        assert err.code == 2
    else:  # pragma: no cover
        raise AssertionError("bad --sizes accepted")


@pytest.mark.slow
def test_bench_chunks_quick(tmp_path):
    from benchmarks import bench_chunks

    out = tmp_path / "chunks.md"
    assert bench_chunks.main(["--quick", "--dtypes", "float64", "--out", str(out)]) == 0
    rows = _rows(out.read_text())
    assert [r[1] for r in rows] == ["4", "16"] and all(float(r[3]) > 0 for r in rows)
    assert "Best: float64 chunk" in out.read_text()
    assert "control steps of RK4 x 6" in out.read_text()  # jaxhydro's default substeps


def test_bench_chunks_rejects_bad_substeps(capsys):
    from benchmarks import bench_chunks

    with pytest.raises(SystemExit) as err:
        bench_chunks.main(["--substeps", "0"])
    assert err.value.code == 2 and "--substeps" in capsys.readouterr().err


@pytest.mark.slow
def test_bench_orifice_root_quick_reports_every_formulation(tmp_path):
    from benchmarks import bench_orifice_root

    out = tmp_path / "root.md"
    # float32: its plant field takes the root as a fraction, patched separately (the
    # previous root over 1), so this is the dtype where the patch could miss.
    assert bench_orifice_root.main(["--quick", "--dtypes", "float32", "--out", str(out)]) == 0
    text = out.read_text()
    rows = _rows(text)
    micro = [r for r in rows if r[0] in bench_orifice_root.FORMULATIONS]
    assert [r[0] for r in micro] == list(bench_orifice_root.FORMULATIONS)  # float32 only
    jaxhydro_row = micro[0]
    assert jaxhydro_row[3] == "1.00" and float(jaxhydro_row[4]) <= 6.0  # rounding bound
    ((dtype, new, old, _ratio, ok, rel),) = [r for r in rows if r[0] == "float32"]
    assert float(new) > 0 and float(old) > 0
    a, b = ok.split(" / ")
    assert a == b  # the same samples succeed with either root
    assert float(rel) > 0  # the previous root ran: other rounding, other trajectories
    assert [r[0] for r in rows if r[0] in ("jaxhydro's", "previous")] == ["jaxhydro's", "previous"]


@pytest.mark.slow
def test_bench_hlo_ops_counts_the_divisions_float32_folds(tmp_path):
    """Eqs. 1-3 as written divide 7 times per evaluation of the plant's field (1/m, v/v_s,
    v/v_eps, beta/V1, beta/V2, two roots); folded in float32, once: at RK4 x 1 (4 evaluations
    per step) float32's loop body holds 6 x 4 divisions fewer than float64's."""
    from benchmarks import bench_hlo_ops

    out = tmp_path / "ops.md"
    args = ["--substeps", "1", "--yardstick", str(tmp_path / "absent"), "--out", str(out)]
    assert bench_hlo_ops.main(args) == 0
    rows = {r[0]: r[1:] for r in _rows(out.read_text())}
    f32, f64 = (int(x) for x in rows["divide"])
    assert f64 - f32 == 6 * 4
    assert int(rows["fusions (kernels) in the body"][0]) > 0
    assert bench_hlo_ops.main(["--dtypes", "float16", "--out", str(out)]) == 2

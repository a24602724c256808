"""Smoke tests of the throughput, GPU and arm benchmark scripts (``--quick``): they run end to end
on a CPU and write their tables, each run as ``python -m benchmarks.NAME`` from the repository
root. Measurements themselves are not tests."""

import re

import pytest
from _bench_helpers import run_benchmark

# The benchmark scripts are developer tools: all their tests are in the slow tier.
pytestmark = pytest.mark.slow


def _rows(text):
    return [
        [c.strip() for c in line.strip("|").split("|")]
        for line in text.splitlines()
        if line.startswith("|") and not line.startswith("|---")
    ][1:]


@pytest.mark.slow
def test_bench_gpu_quick_runs_on_cpu(tmp_path):
    out = tmp_path / "gpu.md"
    proc = run_benchmark("bench_gpu", ["--quick", "--dtypes", "float32", "--out", str(out)])
    assert proc.returncode == 0, proc.stderr
    rows = _rows(out.read_text())
    assert [r[3] for r in rows] == ["64", "256"]
    for r in rows:
        assert r[0] == "cpu" and r[2] == "float32"
        assert float(r[6]) > 0 and float(r[8]) == 1.0  # throughput; every nominal-box run ok


@pytest.mark.slow
def test_bench_arm_quick_times_the_arm_and_one_axis(tmp_path):
    out = tmp_path / "arm.md"
    proc = run_benchmark("bench_arm", ["--quick", "--out", str(out)])
    assert proc.returncode == 0, proc.stderr
    steps, fields = out.read_text().split("One evaluation of the vector field")
    rows = _rows(steps)
    assert [r[0] for r in rows] == ["arm", "axis"]
    assert all(float(r[2]) > 0 and float(r[3]) > 0 for r in rows)
    assert re.search(r"Arm-step cost / single-axis step cost: \*\*[0-9.]+\*\*", steps)
    rows = _rows(fields)
    assert [r[0] for r in rows] == [
        "arm_vector_field",
        "of which joint_acceleration (mechanics)",
        "of which piston_states (kinematics)",
        "plant_vector_field, one axis",
        "plant_vector_field, three axes",
    ]
    assert all(float(r[1]) > 0 for r in rows) and float(rows[3][2]) == 1.0


@pytest.mark.slow
def test_bench_throughput_quick_against_the_yardstick(tmp_path):
    out = tmp_path / "tp.md"
    proc = run_benchmark("bench_throughput", ["--quick", "--dtypes", "float64", "--out", str(out)])
    assert proc.returncode == 0, proc.stderr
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
    proc = run_benchmark("bench_throughput", [*args, "--out", str(out)])
    assert proc.returncode == 0, proc.stderr
    text = out.read_text()
    rows = _rows(text)
    assert [r[0] for r in rows] == ["run_sweep", "yardstick"]
    assert float(rows[0][2]) > 0 and float(rows[1][2]) > 0 and float(rows[1][3]) > 0
    assert "Paired:" in text and "median over all 1 pairs" in text


def test_bench_throughput_paired_needs_the_yardstick(tmp_path):
    out = tmp_path / "tp.md"
    args = ["--paired", "--yardstick", str(tmp_path / "absent"), "--out", str(out)]
    proc = run_benchmark("bench_throughput", args)
    assert proc.returncode == 2, proc.stderr
    assert "--paired: no run.py" in proc.stderr and not out.exists()


@pytest.mark.slow
def test_bench_train_step_quick_times_both_variants(tmp_path):
    out = tmp_path / "step.md"
    args = ["--quick", "--axes", "bucket", "--steps", "1", "--rounds", "1", "--out", str(out)]
    proc = run_benchmark("bench_train_step", args)
    assert proc.returncode == 0, proc.stderr  # 1: losses differ or a step compiled twice
    ((axis, devices, one, split, ratio, *_),) = _rows(out.read_text())
    assert axis == "bucket" and int(devices) >= 1
    assert float(one) > 0 and float(split) > 0
    assert abs(float(ratio) - float(one) / float(split)) < 0.03 * float(ratio) + 0.01


def test_bench_scripts_reject_bad_arguments(tmp_path):
    args = ["--quick", "--dtypes", "float16", "--out", str(tmp_path / "a")]
    assert run_benchmark("bench_throughput", args).returncode == 2
    proc = run_benchmark("bench_gpu", ["--sizes", "a,b", "--out", str(tmp_path / "b")])
    assert proc.returncode == 2, "bad --sizes accepted"
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()

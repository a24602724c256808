"""Smoke test of python -m benchmarks.bench_tuning --quick (numbers not checked)."""

import json
import shutil
from pathlib import Path

import pytest

from benchmarks import bench_tuning
from tuning._config import TuningConfig


@pytest.mark.slow
def test_bench_tuning_quick_writes_its_table(tmp_path, monkeypatch):
    out = tmp_path / "tuning.md"
    args = ["--quick", "--axes", "bucket", "--dir", str(tmp_path / "runs"), "--out", str(out)]
    rc = bench_tuning.main(args)
    assert rc == 0
    text = out.read_text()
    assert text == (tmp_path / "runs" / "tuning.md").read_text()
    rows = [r for r in text.splitlines() if r.startswith("| bucket |")]
    (header,) = [r for r in text.splitlines() if r.startswith("| axis |")]
    assert "undone steps" in header and "CMA-ES final CVaR90" in header
    assert len(rows) == 1 and rows[0].count("|") == header.count("|") == 20
    (row,) = json.loads((tmp_path / "runs" / "tuning.json").read_text())
    assert row["adam_exit"] in (0, 3) and row["cmaes_exit"] in (0, 3)
    assert row["trajectories"] > 0 and row["cmaes_trajectories"] > 0
    assert (tmp_path / "runs" / "bucket-0" / "comparison.png").exists()
    # The benchmark's own compilation cache starts empty: the first run is a cold start.
    assert row["cache_entries_at_start"] == 0
    assert (tmp_path / "runs" / "xla-cache").is_dir()
    assert "cold cache (compiles everything): 1 run(s)" in text
    assert out.with_suffix(".png").stat().st_size > 0
    # --table-only rebuilds the same table from the run folders (wall times from row.json).
    again = tmp_path / "again.md"
    table_args = ["--table-only", "--axes", "bucket", "--seeds", "0"]
    assert (
        bench_tuning.main([*table_args, "--dir", str(tmp_path / "runs"), "--out", str(again)]) == 0
    )
    (rebuilt,) = [r for r in again.read_text().splitlines() if r.startswith("| bucket |")]
    assert rebuilt == rows[0]
    wall_adam, wall_cmaes = (c.strip() for c in rebuilt.split("|")[-4:-2])
    assert float(wall_adam) > 0 and float(wall_cmaes) > 0

    # --cmaes-from: a second benchmark reruns Adam and takes the CMA-ES run that has its
    # configuration (wall time and exit code along), and says so in its table.
    # Its Adam run is the first benchmark's, copied (the real run is tested above; a second
    # one would only compile everything again): the CMA-ES reuse is what is tested here. So
    # is its comparison: of the same two runs (the real one ran above), copied.
    second = tmp_path / "second"
    args2 = ["--quick", "--axes", "bucket", "--dir", str(second)]
    real_run, calls = bench_tuning._run, []
    first = tmp_path / "runs" / "bucket-0"

    def copy_adam(args, timeout):
        calls.append(args)
        if args[0] == "tuning.optimize" and "--method" not in args:
            out = Path(args[args.index("--out") + 1])
            shutil.copytree(first / "adam", out)
            return 0, 1.0, ""
        if args[0] == "tuning.compare":
            assert Path(args[args.index("--cmaes") + 1]).is_dir()  # the reused run is there
            out = Path(args[args.index("--out") + 1])
            for suffix in (".md", ".json", ".png"):
                shutil.copy(first / f"comparison{suffix}", out.with_suffix(suffix))
            return 0, 1.0, ""
        return real_run(args, timeout)

    monkeypatch.setattr(bench_tuning, "_run", copy_adam)
    assert bench_tuning.main([*args2, "--cmaes-from", str(tmp_path / "runs")]) == 0
    # Adam, then only the comparison: no CMA-ES run.
    assert [a[0] for a in calls] == ["tuning.optimize", "tuning.compare"]
    (row2,) = json.loads((second / "tuning.json").read_text())
    assert row2["cmaes_reused_from"] == str(tmp_path / "runs" / "bucket-0" / "cmaes")
    assert row2["cmaes_wall_s"] == row["cmaes_wall_s"]
    first_cma = (tmp_path / "runs" / "bucket-0" / "cmaes" / "gains.json").read_text()
    assert (second / "bucket-0" / "cmaes" / "gains.json").read_text() == first_cma
    assert "reused from" in (second / "tuning.md").read_text()
    assert (second / "bucket-0" / "comparison.json").exists()
    # A saved configuration that differs in one field is not reused, and the reason names it.
    config = second / "quick.toml"
    assert bench_tuning.reusable_cmaes("bucket", 0, config, tmp_path / "runs") is None
    saved = tmp_path / "runs" / "bucket-0" / "cmaes" / "config.json"
    fields = json.loads(saved.read_text())
    saved.write_text(json.dumps({**fields, "cmaes_popsize": fields["cmaes_popsize"] + 2}))
    why = bench_tuning.reusable_cmaes("bucket", 0, config, tmp_path / "runs")
    assert why is not None and "cmaes_popsize" in why
    # An Adam-only option at another value: CMA-ES never reads it, so the same run.
    saved.write_text(json.dumps({**fields, "adam_b1": 0.8, "barrier_step": 0.5}))
    assert bench_tuning.reusable_cmaes("bucket", 0, config, tmp_path / "runs") is None
    del fields["adam_b1"], fields["val_steps"]  # Adam-only options added since: same run
    del fields["barrier_light_modal_scale"]  # added since: reused when asked at its neutral value
    saved.write_text(json.dumps(fields))
    neutral = second / "neutral.toml"
    neutral.write_text(config.read_text().rstrip() + "\nbarrier_light_modal_scale = 0.0\n")
    assert bench_tuning.reusable_cmaes("bucket", 0, neutral, tmp_path / "runs") is None
    # ... but not at another value (the default, 0.25): CMA-ES's loss has the barrier.
    assert TuningConfig().barrier_light_modal_scale != 0.0
    why = bench_tuning.reusable_cmaes("bucket", 0, config, tmp_path / "runs")
    assert why is not None and "barrier_light_modal_scale" in why
    light = second / "light.toml"
    light.write_text(config.read_text().rstrip() + "\nbarrier_light_modal_scale = 0.25\n")
    why = bench_tuning.reusable_cmaes("bucket", 0, light, tmp_path / "runs")
    assert why is not None and "barrier_light_modal_scale" in why
    del fields["cmaes_batch"]  # one the CMA-ES run reads: not the same run
    saved.write_text(json.dumps(fields))
    why = bench_tuning.reusable_cmaes("bucket", 0, neutral, tmp_path / "runs")
    assert why is not None and "cmaes_batch" in why
    assert bench_tuning.reusable_cmaes("bucket", 1, config, tmp_path / "runs") is not None


def _row(axis, seed, **changes):
    row = {
        "axis": axis,
        "seed": seed,
        "cvar_before_mm": 6.0,
        "cvar_after_mm": 0.3,
        "cvar_ratio": 20.0,
        "max_before_mm": 13.0,
        "max_after_mm": 0.5,
        "worst_before_mm": 3.0,
        "worst_after_mm": 0.4,
        "limit_cycle": False,
        "undone_steps": 0,
        "monitor_rejected": 1,
        "steps": 120,
        "monitor_checks": 12,
        "trajectory_ratio": 6.0,
        "cmaes_cvar_mm": 0.5,
        "adam_wall_s": 290.0,
    }
    return {**row, **changes}


def test_targets_name_each_run_that_misses_and_count_an_unmeasured_value_as_missed():
    rows = [
        _row("bucket", 0),
        _row("boom", 0, trajectory_ratio=4.0, adam_wall_s=339.0),
        _row("stick", 1, trajectory_ratio=None, undone_steps=14),
    ]
    del rows[0]["worst_after_mm"]
    lines = dict(line[2:].split(": ", 1) for line in bench_tuning.targets(rows))
    assert lines["held-out CVaR90 >= 3.5x lower than the design gains'"] == "3 of 3 runs"
    assert lines["worst-case-search error not worse than the design gains'"] == (
        "2 of 3 runs; missed by bucket seed 0 (not measured)"
    )
    assert lines["Adam reaches CMA-ES's final validation loss with >= 5x fewer trajectories"] == (
        "1 of 3 runs; missed by boom seed 0 (4.0x), stick seed 1 (never)"
    )
    # 14 undone + 1 rejected of 132 checks is over 10 %; 1 of 132 is not.
    assert lines["pool-check rejections and undone steps <= 10 %"] == (
        "2 of 3 runs; missed by stick seed 1 (15 of 132)"
    )
    assert lines["default run (Adam, the whole command) < 5 min wall"] == (
        "2 of 3 runs; missed by boom seed 0 (339 s)"
    )
    for r in rows:
        r.update(curve_points=[80, 160, 240, 320, 400, 480, 640], cmaes_trajectories=1920)
    text = bench_tuning.table(rows, [0, 1], "cmd", "0.5, 0.5, 0.5")
    assert "Targets (each run" in text and "missed by boom seed 0 (4.0x)" in text
    assert (
        "points at 80, 160, 240, 320, 400, 480, 640 trajectories, so the ratios to CMA-ES's "
        "1920 can only be 24, 12, 8, 6, 4.8, 4, ..." in text
    )


def test_wall_times_are_split_by_the_compilation_cache_state():
    rows = [
        _row("boom", 0, adam_wall_s=310.0, cache_entries_at_start=0),
        _row("boom", 1, adam_wall_s=250.0, cache_entries_at_start=7),
        _row("boom", 2, adam_wall_s=305.0, cache_entries_at_start=7),
    ]
    text = bench_tuning.wall_by_cache(rows)
    assert "cold cache (compiles everything): 1 run(s), 310-310 s, 0 under 5 min" in text
    assert "warm cache: 2 run(s), 250-305 s, 1 under 5 min" in text
    assert bench_tuning.wall_by_cache([_row("boom", 0)]) is None  # no cache recorded
    lines = bench_tuning.targets(rows)
    (wall,) = [x for x in lines if "5 min" in x]
    assert "boom seed 0 (310 s, cold cache)" in wall
    assert "boom seed 2 (305 s, warm cache (7 entries))" in wall


def test_wall_parts_name_where_the_time_went():
    parts = {
        "optimiser": 95.4,
        "validation": 160.1,
        "worst_case_check": 35.0,
        "report_checks": 40.7,
    }
    assert bench_tuning._wall_parts(parts) == (
        "optimiser 95 s, validation sweeps 160 s, report checks incl. worst case 41 s"
    )

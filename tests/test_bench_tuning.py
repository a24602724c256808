"""The tuning benchmark, ``python -m benchmarks.bench_tuning``: a ``--quick`` run end to end
(numbers not checked), its table rebuilt by ``--table-only`` from run folders, and its reuse of
a saved CMA-ES run. The scripts run as ``python -m`` from the repository root."""

import json

import pytest
from _bench_helpers import run_benchmark

from tuning._config import TuningConfig, load_config

# The benchmark scripts are developer tools: all their tests are in the slow tier.
pytestmark = pytest.mark.slow


def _bench_tuning(args):
    proc = run_benchmark("bench_tuning", args)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc


@pytest.mark.slow
def test_bench_tuning_quick_writes_its_table(tmp_path):
    out = tmp_path / "tuning.md"
    _bench_tuning(
        ["--quick", "--axes", "bucket", "--seeds", "0"]
        + ["--dir", str(tmp_path / "runs"), "--out", str(out)]
    )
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
    _bench_tuning([*table_args, "--dir", str(tmp_path / "runs"), "--out", str(again)])
    (rebuilt,) = [r for r in again.read_text().splitlines() if r.startswith("| bucket |")]
    assert rebuilt == rows[0]
    wall_adam, wall_cmaes = (c.strip() for c in rebuilt.split("|")[-4:-2])
    assert float(wall_adam) > 0 and float(wall_cmaes) > 0

    # --cmaes-from: a second benchmark reruns Adam and takes the CMA-ES run that has its
    # configuration (wall time and exit code along) instead of running CMA-ES again, and says
    # so in its table.
    second = tmp_path / "second"
    reuse = ["--cmaes-from", str(tmp_path / "runs")]
    _bench_tuning(["--quick", "--axes", "bucket", "--seeds", "0", "--dir", str(second), *reuse])
    (row2,) = json.loads((second / "tuning.json").read_text())
    assert row2["cmaes_reused_from"] == str(tmp_path / "runs" / "bucket-0" / "cmaes")
    assert row2["cmaes_wall_s"] == row["cmaes_wall_s"]  # not a new run: the saved one's time
    first_cma = (tmp_path / "runs" / "bucket-0" / "cmaes" / "gains.json").read_text()
    assert (second / "bucket-0" / "cmaes" / "gains.json").read_text() == first_cma
    assert "reused from" in (second / "tuning.md").read_text()
    assert (second / "bucket-0" / "comparison.json").exists()


def test_a_saved_cmaes_run_is_reused_only_where_it_is_the_same_run(tmp_path):
    """A saved configuration that differs in a field the CMA-ES run reads is not reused, and
    the reason names the field; one that differs only in Adam's options is the same run. The
    saved config.json is nested by group (as runs write it) or flat (as runs wrote it before
    the groups)."""
    from tuning._reuse import reusable_cmaes

    config = tmp_path / "quick.toml"
    config.write_text("[tuning.cmaes]\ncmaes_popsize = 4\ncmaes_batch = 1\n")
    run = tmp_path / "runs" / "bucket-0" / "cmaes"
    run.mkdir(parents=True)
    (run / "validation.json").write_text("{}")
    saved = run / "config.json"
    wanted = load_config(config).replace(axis="bucket", seed=0, method="cmaes").to_dict()
    fields = json.loads(json.dumps(wanted))
    assert fields["cmaes"]["cmaes_popsize"] == 4 and "cmaes_popsize" not in fields
    saved.write_text(json.dumps(fields))
    assert reusable_cmaes("bucket", 0, config, tmp_path / "runs") is None
    # A run saved flat (before the groups) with the same values: the same run.
    flat = {k: v for k, v in fields.items() if k not in _GROUPS}
    for group in _GROUPS:
        flat.update(fields[group])
    saved.write_text(json.dumps(flat))
    assert reusable_cmaes("bucket", 0, config, tmp_path / "runs") is None
    saved.write_text(json.dumps({**flat, "cmaes_popsize": 6}))
    why = reusable_cmaes("bucket", 0, config, tmp_path / "runs")
    assert why is not None and "cmaes.cmaes_popsize = 6" in why
    cmaes = fields["cmaes"]
    saved.write_text(json.dumps({**fields, "cmaes": {**cmaes, "cmaes_popsize": 6}}))
    why = reusable_cmaes("bucket", 0, config, tmp_path / "runs")
    assert why is not None and "cmaes_popsize" in why
    # An Adam-only option at another value: CMA-ES never reads it, so the same run.
    optimiser, barrier = dict(fields["optimiser"]), dict(fields["barrier"])
    changed = {**fields, "optimiser": {**optimiser, "adam_b1": 0.8, "warmup_steps": 3}}
    saved.write_text(json.dumps(changed))
    assert reusable_cmaes("bucket", 0, config, tmp_path / "runs") is None
    # A removed option (tuning._config_groups.REMOVED_FIELDS) saved at its off value, and the
    # parameters of a removed group: the run was as this command's ...
    changed["barrier"] = {**barrier, "barrier_step": 0.0, "barrier_projection": False}
    changed["adversarial"] = {"adversarial_every": 10, "adversarial_keep": 4}  # Adam only
    changed["optimiser"] = {**changed["optimiser"], "monitor_every": 0, "reject_factor": 3.0}
    saved.write_text(json.dumps(changed))
    assert reusable_cmaes("bucket", 0, config, tmp_path / "runs") is None
    # ... but not with one on that the CMA-ES run used (its pool monitor).
    changed["optimiser"]["monitor_every"] = 5
    saved.write_text(json.dumps(changed))
    why = reusable_cmaes("bucket", 0, config, tmp_path / "runs")
    assert why is not None and "'monitor_every' is no longer a tuner option (at 5)" in why
    del fields["optimiser"]["adam_b1"], fields["validation"]["val_steps"]  # Adam-only, added since
    del fields["barrier"]["barrier_light_modal_scale"]  # added since: reused at its neutral value
    saved.write_text(json.dumps(fields))
    neutral = tmp_path / "neutral.toml"
    neutral.write_text(config.read_text() + "[tuning.barrier]\nbarrier_light_modal_scale = 0.0\n")
    assert reusable_cmaes("bucket", 0, neutral, tmp_path / "runs") is None
    # ... but not at another value (the default, 0.25): CMA-ES's loss has the barrier.
    assert TuningConfig().barrier.barrier_light_modal_scale != 0.0
    why = reusable_cmaes("bucket", 0, config, tmp_path / "runs")
    assert why is not None and "barrier.barrier_light_modal_scale" in why
    light = tmp_path / "light.toml"
    light.write_text(config.read_text() + "[tuning.barrier]\nbarrier_light_modal_scale = 0.25\n")
    why = reusable_cmaes("bucket", 0, light, tmp_path / "runs")
    assert why is not None and "barrier_light_modal_scale" in why
    del fields["cmaes"]["cmaes_batch"]  # one the CMA-ES run reads: not the same run
    saved.write_text(json.dumps(fields))
    why = reusable_cmaes("bucket", 0, neutral, tmp_path / "runs")
    assert why is not None and "cmaes_batch" in why
    assert reusable_cmaes("bucket", 1, config, tmp_path / "runs") is not None


_GROUPS = ("budget", "optimiser", "barrier", "validation", "cmaes", "report")


def _row(axis, seed, **changes):
    row = {
        "axis": axis,
        "seed": seed,
        "cvar_before_mm": 6.0,
        "cvar_after_mm": 0.3,
        "max_before_mm": 13.0,
        "max_after_mm": 0.5,
        "worst_before_mm": 3.0,
        "worst_after_mm": 0.4,
        "undone_steps": 0,
        "steps": 120,
        "trajectory_ratio": 6.0,
        "cmaes_cvar_mm": 0.5,
        "adam_wall_s": 290.0,
    }
    return {**row, **changes}


CURVE = [80, 160, 240, 320, 400, 480, 640]


def _write_run(root, r):
    """The files ``--table-only`` reads for the run ``r`` (``_row``'s values): the Adam run's
    validation.json and history.json, the comparison with CMA-ES, and row.json."""
    folder = root / f"{r['axis']}-{r['seed']}"
    (folder / "adam").mkdir(parents=True)
    rms = {
        "before": {"cvar90": r["cvar_before_mm"] / 1e3, "max": r["max_before_mm"] / 1e3},
        "after": {"cvar90": r["cvar_after_mm"] / 1e3, "max": r["max_after_mm"] / 1e3},
    }
    val = {
        "improved": True,
        "reasons": [],
        **{k: {"rms_position_error_m": v, "failed": {"count": 0}} for k, v in rms.items()},
    }
    if "worst_after_mm" in r:
        val["worst_case"] = {
            "searched": True,
            "before": {"worst_rms_position_error_m": r["worst_before_mm"] / 1e3},
            "after": {"worst_rms_position_error_m": r["worst_after_mm"] / 1e3},
        }
    if "wall_parts" in r:
        val["wall_s"] = r["wall_parts"]
    (folder / "adam" / "validation.json").write_text(json.dumps(val))
    undone = r["undone_steps"]
    train = [{"action": "undone"}] * undone + [{"action": "accepted"}] * (r["steps"] - undone)
    curve = [{"trajectories": t, "rms_position_cvar90_m": 1e-3} for t in [0, *CURVE]]
    history = {"train": train, "validation": curve}
    (folder / "adam" / "history.json").write_text(json.dumps(history))
    ratio = r["trajectory_ratio"]
    comparison = {
        "cmaes_final_cvar90_m": r["cmaes_cvar_mm"] / 1e3,
        "cmaes_trajectories": 1920,
        "adam_trajectories_to_reach_cmaes_final": None if ratio is None else 1920 / ratio,
        "trajectory_ratio": ratio,
        "adam_wall_s": 100.0,
        "cmaes_wall_s": 100.0,
    }
    (folder / "comparison.json").write_text(json.dumps(comparison))
    saved = {"adam_exit": 0, "adam_wall_s": r["adam_wall_s"]}
    if "cache_entries_at_start" in r:
        saved["cache_entries_at_start"] = r["cache_entries_at_start"]
    (folder / "row.json").write_text(json.dumps(saved))


def _table(tmp_path, name, rows) -> str:
    """The table ``--table-only`` builds from runs with ``rows``' values."""
    root = tmp_path / name
    for r in rows:
        _write_run(root, r)
    seeds = ",".join(sorted({str(r["seed"]) for r in rows}))
    _bench_tuning(
        ["--table-only", "--seeds", seeds, "--dir", str(root), "--out", str(root / "table.md")]
    )
    return (root / "table.md").read_text()


def _targets(text) -> dict:
    lines = text.split("Targets (each run, i.e. every axis and seed):")[1].split("\n\n")[1]
    return dict(line[2:].split(": ", 1) for line in lines.splitlines())


def test_table_names_each_run_that_misses_a_target_and_where_its_time_went(tmp_path):
    """An unmeasured value counts as missed; the per-run lines split the Adam run's wall time
    into its parts (validation.json's wall_s)."""
    parts = {
        "optimiser": 95.4,
        "validation": 160.1,
        "worst_case_check": 35.0,
        "report_checks": 40.7,
    }
    rows = [
        _row("bucket", 0, wall_parts=parts),
        _row("boom", 0, trajectory_ratio=4.0, adam_wall_s=339.0, undone_steps=12),
        _row("stick", 1, trajectory_ratio=None, undone_steps=13),
    ]
    del rows[0]["worst_after_mm"]
    text = _table(tmp_path, "targets", rows)
    lines = _targets(text)
    assert lines["held-out CVaR90 >= 3.5x lower than the design gains'"] == "3 of 3 runs"
    assert lines["worst-case-search error not worse than the design gains'"] == (
        "2 of 3 runs; missed by bucket seed 0 (not measured)"
    )
    assert lines["Adam reaches CMA-ES's final validation loss with >= 5x fewer trajectories"] == (
        "1 of 3 runs; missed by boom seed 0 (4.0x), stick seed 1 (never)"
    )
    # 13 undone of 120 steps is over 10 %; 12 of 120 (boom) is not.
    assert lines["steps undone by the paired acceptance test <= 10 %"] == (
        "2 of 3 runs; missed by stick seed 1 (13 of 120)"
    )
    assert lines["default run (Adam, the whole command) < 5 min wall"] == (
        "2 of 3 runs; missed by boom seed 0 (339 s)"
    )
    assert (
        "points at 80, 160, 240, 320, 400, 480, 640 trajectories, so the ratios to CMA-ES's "
        "1920 can only be 24, 12, 8, 6, 4.8, 4, ..." in text
    )
    (bucket,) = [x for x in text.splitlines() if x.startswith("- bucket seed 0:")]
    assert "(optimiser 95 s, validation sweeps 160 s, report checks incl. worst case 41 s)" in (
        bucket
    )
    assert "compilation cache" not in text  # no run recorded its cache


def test_wall_times_are_split_by_the_compilation_cache_state(tmp_path):
    rows = [
        _row("boom", 0, adam_wall_s=310.0, cache_entries_at_start=0),
        _row("boom", 1, adam_wall_s=250.0, cache_entries_at_start=7),
        _row("boom", 2, adam_wall_s=305.0, cache_entries_at_start=7),
    ]
    text = _table(tmp_path, "cache", rows)
    assert "cold cache (compiles everything): 1 run(s), 310-310 s, 0 under 5 min" in text
    assert "warm cache: 2 run(s), 250-305 s, 1 under 5 min" in text
    wall = _targets(text)["default run (Adam, the whole command) < 5 min wall"]
    assert "boom seed 0 (310 s, cold cache)" in wall
    assert "boom seed 2 (305 s, warm cache (7 entries))" in wall

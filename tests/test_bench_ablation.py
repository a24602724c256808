"""The knob ablation, ``python -m benchmarks.bench_ablation``: each knob's configuration (as the
tuner reads it) turns off exactly that knob; an unknown knob is refused; a ``--quick`` run
writes its table, a second run of the same command reruns nothing, and ``--table-only``
rebuilds the table. The scripts run as ``python -m`` from the repository root."""

import dataclasses
import json

import pytest
from _bench_helpers import run_benchmark

from tuning._config import TuningConfig, load_config
from tuning._config_groups import GROUPS

# The knobs' off settings, as the benchmark's docstring states them: slug -> the fields that
# differ from the defaults (group.field; "loss": the [tuning.loss] overrides).
OFF = {
    "early-phase": {"budget.early_batch": 0, "budget.early_steps": 0, "budget.steps": 120},
    "per-plant-outlier-clipping": {"optimiser.outlier_factor": 0.0},
    "paired-acceptance-test": {"optimiser.accept_factor": 0.0},
    "stability-barrier": {"barrier.barrier_weight": 0.0},
    "barrier-damping-edge": {"barrier.barrier_edge_damping": 0.0},
    "barrier-modal-margin": {"barrier.barrier_modal_scale": 0.0},
    "barrier-light-corner-margin": {"barrier.barrier_light_modal_scale": 0.0},
    "sliding-demand-penalty": {"barrier.sliding_weight": 0.0},
    "chattering-limit": {"loss": {"chattering_limit_V_per_s": 0.0}},
    "warm-up": {"optimiser.warmup_steps": 0},
}


def _changed(config: TuningConfig) -> dict:
    """The fields of ``config`` that differ from ``TuningConfig()`` (group.field: value)."""
    default, out = TuningConfig(), {}
    for f in dataclasses.fields(TuningConfig):
        mine, theirs = getattr(config, f.name), getattr(default, f.name)
        if f.name in GROUPS:
            for g in dataclasses.fields(GROUPS[f.name]):
                if getattr(mine, g.name) != getattr(theirs, g.name):
                    out[f"{f.name}.{g.name}"] = getattr(mine, g.name)
        elif mine != theirs:
            out[f.name] = dict(mine) if f.name == "loss" else mine
    return out


def test_each_knob_configuration_turns_off_that_knob_alone(tmp_path):
    """``--dry-run`` writes every run's configuration (no runs); each, read as the tuner reads
    a config file, is the default configuration but for the knob's fields."""
    proc = run_benchmark("bench_ablation", ["--dry-run", "--dir", str(tmp_path)], timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    configs = tmp_path / "configs"
    assert {p.stem for p in configs.glob("*.toml")} == {"default", *OFF}
    assert load_config(configs / "default.toml") == TuningConfig()
    for knob, off in OFF.items():
        config = load_config(configs / f"{knob}.toml")
        assert _changed(config) == off, knob
    early = load_config(configs / "early-phase.toml").budget
    assert early.train_trajectories == TuningConfig().budget.train_trajectories == 1920
    limit = load_config(configs / "chattering-limit.toml").loss_config()
    assert limit.chattering_limit_V_per_s == 0.0
    assert "would run" in proc.stderr and "[99/99]" in proc.stderr  # 3 axes x 3 seeds x 11
    assert [p.name for p in tmp_path.iterdir()] == ["configs"]  # no run folder


def test_an_unknown_knob_is_refused_before_any_run(tmp_path):
    args = ["--knobs", "warm-up,no-such-knob", "--dir", str(tmp_path / "runs")]
    proc = run_benchmark("bench_ablation", args, timeout=300)
    assert proc.returncode == 2
    (error,) = [line for line in proc.stderr.splitlines() if ": error: " in line]
    assert "--knobs" in error and "no-such-knob" in error
    assert not (tmp_path / "runs").exists()


def _table_lines(text: str) -> list[str]:
    """The table's rows and the verdict lines (not the command or the load averages)."""
    return [line for line in text.splitlines() if line.startswith(("|", "- "))]


@pytest.mark.slow
def test_quick_ablation_writes_its_table_resumes_and_rebuilds(tmp_path):
    runs = tmp_path / "runs"
    knobs = ["--knobs", "warm-up,per-plant-outlier-clipping"]
    args = ["--quick", "--axes", "bucket", *knobs, "--dir", str(runs)]
    proc = run_benchmark("bench_ablation", [*args, "--out", str(tmp_path / "abl.md")])
    assert proc.returncode == 0, proc.stderr[-3000:]
    text = (runs / "ablation.md").read_text()
    assert (tmp_path / "abl.md").read_text() == text
    rows = [line for line in text.splitlines() if line.startswith("| ")]
    assert [r.split(" | ")[0] for r in rows[1:]] == [
        "| all on (default)",
        "| warm-up off",
        "| per-plant outlier clipping off",
    ]
    assert all(r.count("|") == 7 for r in rows)  # knob + 5 columns of one axis
    saved = json.loads((runs / "ablation.json").read_text())
    assert [r["knob"] for r in saved] == ["default", "warm-up", "per-plant-outlier-clipping"]
    assert all(r["adam_exit"] in (0, 3) and r["seed"] == 20 for r in saved)
    assert "[3/3] per-plant-outlier-clipping bucket-20: running" in proc.stderr
    folders = [runs / r["knob"] / "bucket-20" for r in saved]
    mtimes = [(f / "row.json").stat().st_mtime_ns for f in folders]
    cache = {p.name for p in (runs / "xla-cache").rglob("*")}

    # The same command again: every run is done, none reruns; the cache is kept.
    again = run_benchmark("bench_ablation", args)
    assert again.returncode == 0, again.stderr[-3000:]
    assert again.stderr.count("skipped (done") == 3 and ": running" not in again.stderr
    assert [(f / "row.json").stat().st_mtime_ns for f in folders] == mtimes
    assert cache <= {p.name for p in (runs / "xla-cache").rglob("*")}
    assert _table_lines((runs / "ablation.md").read_text()) == _table_lines(text)

    # --table-only rebuilds the same table from the run folders.
    rebuilt = tmp_path / "rebuilt.md"
    only = run_benchmark(
        "bench_ablation",
        [
            "--table-only",
            "--axes",
            "bucket",
            "--seeds",
            "20",
            *knobs,
            "--dir",
            str(runs),
            "--out",
            str(rebuilt),
        ],
    )
    assert only.returncode == 0, only.stderr[-3000:]
    assert _table_lines(rebuilt.read_text()) == _table_lines(text)

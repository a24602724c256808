"""The tuner's knob ablation: ``python -m benchmarks.bench_ablation``.

    python -m benchmarks.bench_ablation [--axes boom,stick,bucket] [--seeds 20,21,22]
        [--knobs SLUG,...] [--dir runs/bench/ablation] [--out FILE.md] [--config FILE.toml]
        [--table-only] [--dry-run] [--quick] [--timeout S]

What it measures: what each knob of the default tuning (a safeguard of the optimiser, a
margin of the stability barrier, a term of the loss) does for the result. For each axis and
seed it runs the default tuning (``python -m tuning.optimize --axis A --seed S``, every knob
on) and, for each knob, the same run with that one knob off; Adam only (no CMA-ES), the paper
task unless ``--config`` says otherwise. The default seeds, 20-22, were used by no screening
of the defaults (seeds 0-9) and are not the published table's (10-14).
Each run goes through :func:`benchmarks.bench_tuning.run_one` (a subprocess, the CLI's XLA
options, sequential) and is read back by :func:`benchmarks.bench_tuning.collect`.

The knobs (:data:`KNOBS`; ``--knobs`` takes their slugs) and the ``[tuning]`` settings that
turn each off (the default run has them all on):

- ``early-phase``: early_batch = early_steps = 0, steps = 120: 120 steps of 16 plants, the
  same 1920 training trajectories as the default's 30 x 8 + 105 x 16 (under a ``--config``
  or ``--quick`` budget: the steps that keep that budget's trajectories);
- ``per-plant-outlier-clipping``: outlier_factor = 0;
- ``paired-acceptance-test``: accept_factor = 0;
- ``stability-barrier``: barrier_weight = 0 (the whole barrier, all its margins);
- ``barrier-damping-edge``: barrier_edge_damping = 0;
- ``barrier-modal-margin``: barrier_modal_scale = 0 (heavy, fast-valve, soft-oil corner);
- ``barrier-light-corner-margin``: barrier_light_modal_scale = 0;
- ``sliding-demand-penalty``: sliding_weight = 0;
- ``chattering-limit``: ``[tuning.loss]`` chattering_limit_V_per_s = 0 (no hinge; the
  default sets the limit from the design gains' chattering);
- ``warm-up``: warmup_steps = 0.

Output: ``DIR/ablation.md`` (default ``runs/bench/ablation/``; ``--out FILE`` writes it there
too) and ``DIR/ablation.json`` (every run's row: bench_tuning.collect's fields and the knob);
the runs in ``DIR/default/AXIS-SEED`` and ``DIR/KNOB/AXIS-SEED``, each with the configuration
it ran, ``DIR/configs/KNOB.toml`` (``--config FILE``'s [tuning] table, or ``--quick``'s, with
the knob's settings on top). Table: per knob and axis, the tuned validation CVaR90 and max of
the RMS position error (median and range across seeds), the knob-off CVaR90 over the
default's (paired by seed) and how many runs exited 3 (worse than the design gains or over a
limit of the verdict), with the verdict's reasons per run.

Resume: run the same command again. A run whose folder has ``row.json`` and
``adam/validation.json`` is done and is not rerun (stderr says so); every other one runs
(with ``--overwrite``: an interrupted run starts again). All runs share one persistent
compilation cache, ``DIR/xla-cache``, emptied only where ``DIR`` holds no finished run. A
knob whose configuration file in ``DIR`` differs from this command's while runs of it are
there is refused: choose another ``--dir``. ``--table-only`` rebuilds the table from the run
folders; ``--dry-run`` writes the configurations and lists the runs, running none.
``--quick``: bench_tuning's tiny configuration, one axis, one seed (a smoke run; its numbers
mean nothing).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
import tomllib
from pathlib import Path

from jaxhydro.io._files import read_toml
from tuning._config import field_defaults, flat_fields, load_config

from ._common import check_out_file
from .bench_tuning import QUICK, _stat, collect, machine_text, run_one, use_cache

# Knob -> the [tuning] settings that turn it off (a group's fields by name; "loss": the
# [tuning.loss] table).
KNOBS = {
    "early phase": {"early_batch": 0, "early_steps": 0, "steps": 120},
    "per-plant outlier clipping": {"outlier_factor": 0.0},
    "paired acceptance test": {"accept_factor": 0.0},
    "stability barrier": {"barrier_weight": 0.0},
    "barrier damping edge": {"barrier_edge_damping": 0.0},
    "barrier modal margin": {"barrier_modal_scale": 0.0},
    "barrier light-corner margin": {"barrier_light_modal_scale": 0.0},
    "sliding-demand penalty": {"sliding_weight": 0.0},
    "chattering limit": {"loss": {"chattering_limit_V_per_s": 0.0}},
    "warm-up": {"warmup_steps": 0},
}
DEFAULT = "default"  # the run with every knob on (its folder and configuration's name)
# The learning curve's point the table quotes: the first at or after this many training
# trajectories (a quarter of the default budget), where a knob that shapes the path (the
# early phase, the warm-up) shows what it does before the final result.
EARLY_TRAJECTORIES = 480
AXES = ("boom", "stick", "bucket")


def slug(name: str) -> str:
    """A knob's name as a folder and ``--knobs`` name: ``early phase`` -> ``early-phase``."""
    return re.sub(r"[^a-z0-9]+", "-", name.lower()).strip("-")


SLUGS = {slug(name): name for name in KNOBS}


def _steps_without_early_phase(base: dict) -> int:
    """Steps of ``batch`` plants with the trajectories of ``base``'s budget, early phase in."""
    b = {**field_defaults(), **base}
    total = b["early_steps"] * b["early_batch"] + (b["steps"] - b["early_steps"]) * b["batch"]
    if total % b["batch"]:
        raise ValueError(f"early phase: {total} trajectories are not whole steps of {b['batch']}")
    return total // b["batch"]


def knob_table(base: dict, knob: str) -> dict:
    """The [tuning] table of the run with ``knob`` (a slug, or ``default``) off: ``base``
    (flat: a group's fields by name) with the knob's settings on top."""
    table = dict(base)
    if knob == DEFAULT:
        return table
    off = dict(KNOBS[SLUGS[knob]])
    if "early_steps" in off:  # the same training trajectories as the base's budget
        off["steps"] = _steps_without_early_phase(base)
    for key, value in off.items():
        table[key] = {**table.get(key, {}), **value} if isinstance(value, dict) else value
    return table


def _key(k: str) -> str:
    return k if re.fullmatch(r"[A-Za-z0-9_-]+", k) else json.dumps(k)


def toml_text(table: dict) -> str:
    """``table`` as a config file's ``[tuning]`` table (its tables as sub-tables)."""

    def emit(tab: dict, header: str) -> list[str]:
        out = [f"[{header}]\n"]
        out += [f"{_key(k)} = {json.dumps(v)}\n" for k, v in tab.items() if not isinstance(v, dict)]
        for k, v in tab.items():
            if isinstance(v, dict):
                out += ["\n", *emit(v, f"{header}.{_key(k)}")]
        return out

    text = "".join(emit(table, "tuning"))
    if tomllib.loads(text) != {"tuning": table}:
        raise ValueError(f"a value of {table!r} has no TOML form here")
    return text


def base_table(config: Path | None, quick: bool) -> dict:
    """The flat [tuning] table every run starts from: ``--quick``'s, ``--config``'s, or none."""
    if quick:
        return dict(QUICK)
    if config is None:
        return {}
    load_config(config)  # ValueError naming the file and field, as the tuner reads it
    data = read_toml(config, "config file")
    if "tuning" not in data and "uncertainty" in data:  # a plain uncertainty file
        return {"uncertainty": data["uncertainty"]}
    return flat_fields(data.get("tuning", {}))


def done(folder: Path) -> bool:
    """Whether the run in ``folder`` finished (it is not run again)."""
    return (folder / "row.json").exists() and (folder / "adam" / "validation.json").exists()


def write_configs(p, run_dir: Path, base: dict, knobs: list[str]) -> dict[str, Path]:
    """``DIR/configs/KNOB.toml`` for the default and each knob, each checked as the tuner
    reads it; refuses (``p.error``) an invalid one, and one that differs from the file of
    finished runs already in ``DIR``."""
    paths = {}
    for knob in [DEFAULT, *knobs]:
        path = run_dir / "configs" / f"{knob}.toml"
        try:
            text = toml_text(knob_table(base, knob))
        except ValueError as err:
            p.error(f"--knobs: {knob}: {err}")
        ran = [f for f in (run_dir / knob).glob("*-*") if done(f)]
        if ran and path.exists() and path.read_text() != text:
            p.error(
                f"--dir: {run_dir} holds runs of {knob} under another configuration "
                f"({path} differs from this command's); choose another --dir"
            )
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
        try:
            load_config(path)
        except ValueError as err:
            p.error(f"--config: {err}")
        paths[knob] = path
    return paths


def curve_at(folder: Path, trajectories: int = EARLY_TRAJECTORIES) -> float | None:
    """The learning curve's CVaR90 [mm] (``history.json``, on the curve's validation plants)
    at its first point of at least ``trajectories`` training trajectories (``None``: none)."""
    path = folder / "adam" / "history.json"
    if not path.exists():
        return None
    curve = json.loads(path.read_text()).get("validation", [])
    late = [r for r in curve if r.get("trajectories", 0) >= trajectories]
    return late[0]["rms_position_cvar90_m"] * 1e3 if late else None


def _label(knob: str) -> str:
    return "all on (default)" if knob == DEFAULT else f"{SLUGS[knob]} off"


def _cells(rows: list[dict], knob: str, axis: str) -> list[str]:
    """One knob's five cells for one axis."""
    rs = [r for r in rows if r["knob"] == knob and r["axis"] == axis]
    if not rs:
        return ["n/a"] * 5
    on = {
        r["seed"]: r["cvar_after_mm"]
        for r in rows
        if r["knob"] == DEFAULT and r["axis"] == axis and "cvar_after_mm" in r
    }
    ratios = [
        {"ratio": r["cvar_after_mm"] / on[r["seed"]]}
        for r in rs
        if "cvar_after_mm" in r and r["seed"] in on
    ]
    exit3 = sum(r.get("adam_exit") == 3 for r in rs)
    failed = sum(r.get("adam_exit") not in (0, 3) for r in rs)
    return [
        _stat(rs, "cvar_after_mm"),
        _stat(rs, "max_after_mm"),
        _stat(rs, "curve_cvar_mm"),
        _stat(ratios, "ratio", "{:.2f}"),
        f"{exit3} of {len(rs)}" + (f" ({failed} failed)" if failed else ""),
    ]


def _verdicts(rows: list[dict], knob: str) -> str:
    """The line of one knob: which runs exited 3 and why, which failed."""
    rs = [r for r in rows if r["knob"] == knob]
    three = [
        f"{r['axis']} seed {r['seed']} ({'; '.join(r.get('reasons') or ['no reason saved'])})"
        for r in rs
        if r.get("adam_exit") == 3
    ]
    failed = [
        f"{r['axis']} seed {r['seed']} (exit {r.get('adam_exit')}: {r.get('adam_error') or '?'})"
        for r in rs
        if r.get("adam_exit") not in (0, 3)
    ]
    parts = [f"exit 3: {', '.join(three)}" if three else f"none of {len(rs)} run(s) exited 3"]
    if failed:
        parts.append(f"failed: {', '.join(failed)}")
    return f"- {_label(knob)}: " + "; ".join(parts)


def table(rows: list[dict], axes: list[str], knobs: list[str], command: str, load, base) -> str:
    """The markdown table (``load``: the load average at the start; ``None``: not known)."""
    seeds = sorted({r["seed"] for r in rows})
    cols = ["knob"]
    for axis in axes:
        cols += [f"{axis}: {c}" for c in ("CVaR90 tuned [mm]", "max tuned [mm]")]
        cols += [f"{axis}: curve CVaR90 at {EARLY_TRAJECTORIES} [mm]"]
        cols += [f"{axis}: CVaR90 / default's", f"{axis}: exit 3"]
    design = [f"{a} {_stat([r for r in rows if r['axis'] == a], 'cvar_before_mm')}" for a in axes]
    lines = [
        "# Tuner knob ablation: each knob of the default tuning off",
        "",
        f"Command: `{command}`. Seeds {', '.join(map(str, seeds))}; median (min-max) across "
        f"seeds. Machine: {machine_text(rows, load)}. Every run: Adam, "
        f"`tuning.optimize --axis A --seed S --config DIR/configs/KNOB.toml` ({base}, the "
        "knob's off setting on top). Validation: the held-out plants of the run's seed; "
        "CVaR90 / default's: the knob-off run's tuned CVaR90 over the default run's of the "
        "same seed; exit 3: the verdict found the tuned gains worse than the design gains' "
        f"or over a limit; curve CVaR90 at {EARLY_TRAJECTORIES}: the learning curve's first "
        f"point at or after {EARLY_TRAJECTORIES} training trajectories (a quarter of the "
        "budget; the curve's 512 held-out plants).",
        "",
        f"Design gains' CVaR90 [mm]: {'; '.join(design)}.",
        "",
        "| " + " | ".join(cols) + " |",
        "|" + "---|" * len(cols),
    ]
    for knob in [DEFAULT, *knobs]:
        cells = [_label(knob)] + [c for axis in axes for c in _cells(rows, knob, axis)]
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "Verdicts (exit 3 and the reasons; failed runs):", ""]
    lines += [_verdicts(rows, knob) for knob in [DEFAULT, *knobs]]
    return "\n".join(lines) + "\n"


def _parse(argv):
    p = argparse.ArgumentParser(prog="python -m benchmarks.bench_ablation", description=__doc__)
    p.formatter_class = argparse.RawDescriptionHelpFormatter
    p.add_argument("--axes", default=",".join(AXES))
    p.add_argument("--seeds", default="20,21,22")
    p.add_argument("--knobs", help=f"comma-separated, default all: {', '.join(SLUGS)}")
    p.add_argument("--dir", type=Path, default=Path("runs/bench/ablation"))
    p.add_argument("--out", type=Path, help="also write the table here")
    p.add_argument("--config", type=Path, help="base [tuning] TOML of every run")
    p.add_argument("--quick", action="store_true", help="tiny smoke configuration")
    p.add_argument("--timeout", type=float, default=3600.0, help="per run [s]")
    p.add_argument("--table-only", action="store_true", help="rebuild the table (no runs)")
    p.add_argument("--dry-run", action="store_true", help="write the configs, list the runs")
    args = p.parse_args(argv)
    args.axes = list(dict.fromkeys(a for a in args.axes.split(",") if a))
    bad = [a for a in args.axes if a not in AXES]
    if bad or not args.axes:
        p.error(f"--axes: unknown or empty {bad or args.axes!r}; choose from {', '.join(AXES)}")
    try:
        args.seeds = list(dict.fromkeys(int(s) for s in args.seeds.split(",") if s))
    except ValueError:
        p.error(f"--seeds: expected comma-separated integers, got {args.seeds!r}")
    if not args.seeds or min(args.seeds) < 0:
        p.error(f"--seeds: expected integers >= 0, got {args.seeds!r}")
    knobs = list(SLUGS) if args.knobs is None else [k for k in args.knobs.split(",") if k]
    bad = [k for k in knobs if k not in SLUGS]
    if bad or not knobs:
        p.error(f"--knobs: unknown or empty {bad or args.knobs!r}; choose from {', '.join(SLUGS)}")
    args.knobs = list(dict.fromkeys(knobs))
    if args.config is not None and not args.config.is_file():
        p.error(f"--config: {args.config}: not found")
    if args.config is not None and args.quick:
        p.error("--config and --quick: choose one (--quick is a base configuration)")
    if not args.timeout > 0:
        p.error(f"--timeout: must be > 0, got {args.timeout}")
    if args.out is not None:
        check_out_file(p, args.out)
    if args.quick:
        args.axes, args.seeds = args.axes[:1], args.seeds[:1]
    args.dir = args.dir.resolve()  # the runs' subprocesses start in the repository root
    return p, args


def _run_all(args, configs, cache_dir) -> list[dict]:
    """Every run of the command (seed, axis, knob: each seed's runs complete a pair first),
    those done skipped; the rows as collected."""
    runs = [(s, a, k) for s in args.seeds for a in args.axes for k in [DEFAULT, *args.knobs]]
    rows = []
    for i, (seed, axis, knob) in enumerate(runs, 1):
        folder = args.dir / knob / f"{axis}-{seed}"
        where = f"[{i}/{len(runs)}] {knob} {axis}-{seed}"
        if args.table_only:
            if not (folder / "row.json").exists():
                continue
            row = collect({"axis": axis, "seed": seed}, folder)
        elif done(folder):
            print(f"{where}: skipped (done: {folder} has row.json)", file=sys.stderr, flush=True)
            row = collect({"axis": axis, "seed": seed}, folder)
        elif args.dry_run:
            print(f"{where}: would run in {folder}", file=sys.stderr, flush=True)
            continue
        else:
            print(f"{where}: running in {folder}", file=sys.stderr, flush=True)
            config = configs[knob]
            row = run_one(axis, seed, folder, config, False, args.timeout, cache_dir=cache_dir)
            print(f"{where}: exit {row['adam_exit']}, {row['adam_wall_s']:.0f} s", file=sys.stderr)
        rows.append({"knob": knob, **row, "curve_cvar_mm": curve_at(folder)})
    return rows


def main(argv=None) -> int:
    p, args = _parse(argv)
    try:
        base = base_table(args.config, args.quick)
    except ValueError as err:
        p.error(f"--config: {err}")
    configs = {}
    cache_dir = None
    if not args.table_only:
        args.dir.mkdir(parents=True, exist_ok=True)
        configs = write_configs(p, args.dir, base, args.knobs)
        fresh = not any(done(f) for f in args.dir.glob("*/*-*"))
        cache_dir = use_cache(args.dir / "xla-cache", empty=fresh and not args.dry_run)
    load = None if args.table_only else ", ".join(f"{x:.1f}" for x in os.getloadavg())
    rows = _run_all(args, configs, cache_dir)
    if args.dry_run:
        return 0
    words = sys.argv[1:] if argv is None else argv
    command = " ".join(["python -m benchmarks.bench_ablation", *words])
    what = "the defaults"
    if args.quick:
        what = "bench_tuning's --quick configuration"
    elif args.config is not None:
        what = f"the base configuration {args.config}"
    text = table(rows, args.axes, args.knobs, command, load, what)
    (args.dir / "ablation.md").write_text(text)
    (args.dir / "ablation.json").write_text(json.dumps(rows, indent=2) + "\n")
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text)
    print(text)
    return 1 if any(r.get("adam_exit") not in (0, 3) for r in rows) else 0


if __name__ == "__main__":
    raise SystemExit(main())

"""The tuner's claims from one command: ``python -m benchmarks.bench_tuning``.

    python -m benchmarks.bench_tuning [--axes boom,stick,bucket] [--seeds 10,11,12,13,14]
        [--out FILE.md] [--dir DIR] [--config FILE.toml] [--no-cmaes] [--quick]

Runs the default tuning (``python -m tuning.optimize --axis A --seed S``, every other option
at its default) for each axis and seed, and the CMA-ES baseline at the same number of
simulated trajectories, every trajectory counted for both (training minibatches or
candidates); then ``tuning.compare`` per run pair. Writes a
table (median and range across seeds) of: the validation CVaR90 and max of the RMS position
error, design vs tuned, and their ratio; the worst-case search error; limit-cycle plants;
undone steps; trajectories Adam needed to reach CMA-ES's final validation loss and
the ratio to CMA-ES's; CVaR90 of CMA-ES; wall times; and the verdict (exit code 3 = worse than
design). Each run is a subprocess (fresh JAX, the CLI's XLA options), sequential.

Output: ``DIR/tuning.md`` and ``DIR/tuning.png`` (the learning curves of both methods
against trajectories and wall time, one row per axis; default ``runs/bench/tuning/``) plus
each run's folder under ``DIR``; ``--out FILE`` writes the table (and the figure, as ``FILE``
with ``.png``) there too (``benchmarks/results/tuning.md`` for the README); ``--table-only``
rebuilds the table from the run folders already in ``DIR`` (their exit codes and wall times
from each folder's ``row.json``), e.g. after runs of further seeds.
``--cmaes-from DIR``: take each CMA-ES run from an earlier benchmark folder where its saved
configuration is the one this command would run (after a change to the Adam side only);
the table says which were reused.
``--config FILE``: a [tuning] table passed to every run (both methods) as
``tuning.optimize --config FILE``, to benchmark a candidate default before it becomes one.
``--quick``: one axis, one seed, a tiny configuration (seconds, for CI smoke tests;
its numbers mean nothing).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

from tuning._reuse import reusable_cmaes

from ._common import REPO

QUICK = {
    "steps": 3,
    "early_batch": 0,
    "early_steps": 0,
    "batch": 4,
    "samples_train": 8,
    "samples_val": 8,
    "train_duration_s": 0.4,
    "train_metric_start_s": 0.1,
    "val_duration_s": 0.5,
    "val_metric_start_s": 0.1,
    "val_every": 2,
    "report_sliding_samples": 1,
    "cmaes_popsize": 4,
    "cmaes_batch": 1,
    # No worst-case search (its ascent compiles a gradient of its own: ~30 s of a smoke run);
    # tests/test_tuning.py runs it through the CLI.
    "check_worst_case_starts": 0,
}


# The runs' persistent compilation cache (jaxhydro.io._cache), set by main(): None = the CLI's
# default; else a dict of environment variables for every run.
_CACHE_ENV: dict | None = None


def use_cache(cache_dir: Path | None, *, empty: bool = True) -> Path | None:
    """Point every later run (:func:`_run`) at one persistent compilation cache, ``cache_dir``
    (resolved; emptied first where ``empty``), or (``None``) turn the runs' cache off.
    Returns the resolved directory (``None``: off)."""
    global _CACHE_ENV
    if cache_dir is None:
        _CACHE_ENV = {"JAXHYDRO_COMPILATION_CACHE": "0"}
        return None
    cache_dir = cache_dir.resolve()
    if empty:
        shutil.rmtree(cache_dir, ignore_errors=True)
    _CACHE_ENV = {"JAXHYDRO_CACHE_DIR": str(cache_dir), "JAXHYDRO_COMPILATION_CACHE": "1"}
    return cache_dir


def cache_entries(cache_dir: Path | None) -> int | None:
    """Entries in the runs' compilation cache (``None``: no cache)."""
    if cache_dir is None:
        return None
    return sum(1 for p in cache_dir.glob("*-cache")) if cache_dir.is_dir() else 0


def _run(args: list[str], timeout: float) -> tuple[int, float, str]:
    env = dict(os.environ)
    if _CACHE_ENV is not None:
        env.pop("JAX_COMPILATION_CACHE_DIR", None)
        env.update(_CACHE_ENV)
    t0 = time.perf_counter()
    try:
        proc = subprocess.run(
            [sys.executable, "-m", *args],
            cwd=REPO,
            capture_output=True,
            text=True,
            timeout=timeout,
            check=False,
            env=env,
        )
    except subprocess.TimeoutExpired:
        return 124, time.perf_counter() - t0, f"timed out after {timeout:.0f} s"
    tail = (proc.stderr or proc.stdout).strip().splitlines()[-1:] if proc.returncode else []
    return proc.returncode, time.perf_counter() - t0, " ".join(tail)


def run_one(
    axis: str,
    seed: int,
    folder: Path,
    config: Path | None,
    cmaes: bool,
    timeout: float,
    cmaes_from: Path | None = None,
    cache_dir: Path | None = None,
):
    """Adam (default) and optionally CMA-ES for one axis and seed; returns a result row.

    ``cmaes_from``: take the CMA-ES run from this earlier benchmark folder where it is
    reusable (:func:`reusable_cmaes`; its exit code and wall time come along), else run it.
    """
    extra = ["--config", str(config)] if config is not None else []
    base = ["tuning.optimize", "--axis", axis, "--seed", str(seed), "--no-progress", *extra]
    load = ", ".join(f"{x:.1f}" for x in os.getloadavg())
    row: dict = {"axis": axis, "seed": seed, "load_at_start": load}
    # Compiled programs the Adam run finds on disk (0: it compiles everything; None: no cache).
    row["cache_entries_at_start"] = cache_entries(cache_dir)
    rc, wall, err = _run([*base, "--out", str(folder / "adam"), "--overwrite"], timeout)
    row.update(adam_exit=rc, adam_wall_s=wall, adam_error=err)
    if rc not in (0, 3):
        folder.mkdir(parents=True, exist_ok=True)
        (folder / "row.json").write_text(json.dumps(row, indent=2) + "\n")
        return row
    if cmaes:
        why = None if cmaes_from is None else reusable_cmaes(axis, seed, config, cmaes_from)
        if cmaes_from is not None and why is None:
            source = cmaes_from / f"{axis}-{seed}"
            shutil.rmtree(folder / "cmaes", ignore_errors=True)
            shutil.copytree(source / "cmaes", folder / "cmaes")
            old = json.loads((source / "row.json").read_text())
            rc = old.get("cmaes_exit", 0)
            row.update(
                cmaes_exit=rc,
                cmaes_wall_s=old.get("cmaes_wall_s"),
                cmaes_error=old.get("cmaes_error", ""),
                cmaes_reused_from=str(source / "cmaes"),
            )
        else:
            if why is not None:
                print(f"running CMA-ES: {why}", file=sys.stderr, flush=True)
            cma = [*base, "--method", "cmaes", "--out", str(folder / "cmaes"), "--overwrite"]
            rc, wall, err = _run(cma, timeout)
            row.update(cmaes_exit=rc, cmaes_wall_s=wall, cmaes_error=err)
        if rc in (0, 3):
            _run(
                [
                    "tuning.compare",
                    "--adam",
                    str(folder / "adam"),
                    "--cmaes",
                    str(folder / "cmaes"),
                    "--out",
                    str(folder / "comparison.md"),
                ],
                timeout,
            )
    # What only the run knows (exit codes, wall times), for --table-only later.
    (folder / "row.json").write_text(json.dumps(row, indent=2) + "\n")
    return collect(row, folder)


def collect(row: dict, folder: Path) -> dict:
    """Read one axis/seed folder's outputs (Adam, and CMA-ES and the comparison if present;
    ``row.json``: the exit codes and wall times of the run that wrote them)."""
    if (folder / "row.json").exists():
        saved = json.loads((folder / "row.json").read_text())
        row = {**saved, **row}
    if not (folder / "adam" / "validation.json").exists():
        return row
    val = json.loads((folder / "adam" / "validation.json").read_text())
    row.setdefault("adam_exit", 0 if val["improved"] else 3)
    cma_val = folder / "cmaes" / "validation.json"
    if cma_val.exists():
        row.setdefault("cmaes_exit", 0 if json.loads(cma_val.read_text())["improved"] else 3)
    hist = json.loads((folder / "adam" / "history.json").read_text())
    curve = hist.get("validation", [])
    if len(curve) > 1:  # the learning curve's points (the reach resolution)
        row["curve_points"] = [r["trajectories"] for r in curve[1:]]
    b, a = val["before"]["rms_position_error_m"], val["after"]["rms_position_error_m"]
    undone = sum(1 for r in hist["train"] if r.get("action") not in (None, "accepted"))
    wc = val.get("worst_case", {})
    row.update(
        improved=val["improved"],
        reasons=val["reasons"],
        cvar_before_mm=b["cvar90"] * 1e3,
        cvar_after_mm=a["cvar90"] * 1e3,
        cvar_ratio=b["cvar90"] / a["cvar90"],
        max_before_mm=b["max"] * 1e3,
        max_after_mm=a["max"] * 1e3,
        limit_cycle=bool(a["max"] > 5 * a["cvar90"]),
        failed_before=val["before"]["failed"]["count"],
        failed_after=val["after"]["failed"]["count"],
        undone_steps=undone,
        steps=len(hist["train"]),
        trajectories=val["after"].get("trajectories", {}).get("total"),
    )
    if isinstance(val.get("wall_s"), dict):  # where the Adam run's time went [s]
        row["adam_wall_parts_s"] = {k: float(v) for k, v in val["wall_s"].items()}
    if wc.get("searched"):
        row.update(
            worst_before_mm=wc["before"]["worst_rms_position_error_m"] * 1e3,
            worst_after_mm=wc["after"]["worst_rms_position_error_m"] * 1e3,
        )
    if (folder / "comparison.json").exists():
        cmp = json.loads((folder / "comparison.json").read_text())
        row.update(
            cmaes_cvar_mm=cmp["cmaes_final_cvar90_m"] * 1e3,
            cmaes_trajectories=cmp["cmaes_trajectories"],
            adam_to_reach=cmp["adam_trajectories_to_reach_cmaes_final"],
            trajectory_ratio=cmp["trajectory_ratio"],
            adam_to_reach_cvar=cmp.get("adam_trajectories_to_reach_cmaes_final_cvar90"),
            trajectory_ratio_cvar=cmp.get("trajectory_ratio_cvar90"),
            adam_opt_wall_s=cmp["adam_wall_s"],
            cmaes_opt_wall_s=cmp["cmaes_wall_s"],
        )
    return row


def _stat(rows, key, fmt="{:.3g}"):
    vals = [r[key] for r in rows if r.get(key) is not None]
    if not vals:
        return "n/a"
    med = statistics.median(vals)
    if len(vals) == 1:
        return fmt.format(med)
    return f"{fmt.format(med)} ({fmt.format(min(vals))}-{fmt.format(max(vals))})"


# The targets of a default run (every axis, every seed): (label, test of a row, the value
# shown for a run that misses). A run without the value (e.g. no CMA-ES) counts as missed.
TARGETS = (
    (
        "held-out CVaR90 >= 3.5x lower than the design gains'",
        lambda r: r["cvar_ratio"] >= 3.5,
        lambda r: f"{r['cvar_ratio']:.2f}x",
    ),
    (
        "held-out max not worse than the design gains'",
        lambda r: r["max_after_mm"] <= r["max_before_mm"],
        lambda r: f"{r['max_before_mm']:.3g} -> {r['max_after_mm']:.3g} mm",
    ),
    (
        "worst-case-search error not worse than the design gains'",
        lambda r: r["worst_after_mm"] <= r["worst_before_mm"],
        lambda r: f"{r['worst_before_mm']:.3g} -> {r['worst_after_mm']:.3g} mm",
    ),
    (
        "no held-out plant in a limit cycle (max > 5x CVaR90)",
        lambda r: not r["limit_cycle"],
        lambda r: f"max {r['max_after_mm']:.3g} mm",
    ),
    (
        "steps undone by the paired acceptance test <= 10 %",
        lambda r: r["undone_steps"] <= 0.1 * r["steps"],
        lambda r: f"{r['undone_steps']} of {r['steps']}",
    ),
    (
        "Adam reaches CMA-ES's final validation loss with >= 5x fewer trajectories",
        lambda r: r["trajectory_ratio"] is not None and r["trajectory_ratio"] >= 5,
        lambda r: f"{r['trajectory_ratio']:.1f}x" if r.get("trajectory_ratio") else "never",
    ),
    (
        "Adam ends with CVaR90 <= CMA-ES's",
        lambda r: r["cvar_after_mm"] <= r["cmaes_cvar_mm"],
        lambda r: f"{r['cvar_after_mm']:.3g} vs {r['cmaes_cvar_mm']:.3g} mm",
    ),
    (
        "default run (Adam, the whole command) < 5 min wall",
        lambda r: r["adam_wall_s"] < 300,
        lambda r: f"{r['adam_wall_s']:.0f} s{_cache_note(r)}",
    ),
)


def _wall_parts(parts: dict) -> str:
    """The Adam run's ``validation.json`` ``wall_s``: optimiser, validation sweeps, checks."""
    names = (
        ("optimiser", "optimiser"),
        ("validation", "validation sweeps"),
        ("report_checks", "report checks incl. worst case"),
    )
    return ", ".join(f"{label} {parts[k]:.0f} s" for k, label in names if k in parts)


def _cache_note(row: dict) -> str:
    """How the run started: with an empty compilation cache (cold), or programs on disk."""
    n = row.get("cache_entries_at_start")
    if n is None:
        return ""
    return ", cold cache" if n == 0 else f", warm cache ({n} entries)"


def wall_by_cache(rows: list[dict]) -> str | None:
    """The Adam wall times of the runs that started with an empty and with a warm cache."""
    cold = [r["adam_wall_s"] for r in rows if r.get("cache_entries_at_start") == 0]
    warm = [r["adam_wall_s"] for r in rows if (r.get("cache_entries_at_start") or 0) > 0]
    if not cold and not warm:
        return None
    parts = []
    for name, walls in (("cold cache (compiles everything)", cold), ("warm cache", warm)):
        if walls:
            under = sum(1 for w in walls if w < 300)
            parts.append(
                f"{name}: {len(walls)} run(s), {min(walls):.0f}-{max(walls):.0f} s, "
                f"{under} under 5 min"
            )
    return (
        "Adam wall time by the state of the persistent compilation cache (jaxhydro.io._cache; "
        "one cache for every run of this command, emptied at its start): " + "; ".join(parts)
    )


def targets(rows: list[dict]) -> list[str]:
    """One line per target: how many runs meet it, and the value of each run that misses."""
    lines = []
    for label, ok, value in TARGETS:
        missed = []
        for r in rows:
            try:
                met = bool(ok(r))
            except (KeyError, TypeError):
                met, shown = False, "not measured"
            else:
                shown = "" if met else value(r)
            if not met:
                missed.append(f"{r['axis']} seed {r['seed']} ({shown})")
        lines.append(
            f"- {label}: {len(rows) - len(missed)} of {len(rows)} runs"
            + (f"; missed by {', '.join(missed)}" if missed else "")
        )
    return lines


def machine_text(rows: list[dict], load: str | None) -> str:
    """The machine: CPU cores, the load average when the command started (``load``; ``None``:
    not known, e.g. ``--table-only``) and those the runs' ``row.json`` recorded at their start."""
    loads = [r["load_at_start"] for r in rows if r.get("load_at_start")]
    parts = [] if load is None else [f"load average when this command started {load}"]
    if loads:
        parts.append(f"load average at each run's start {'; '.join(dict.fromkeys(loads))}")
    return "; ".join([f"{os.cpu_count()} CPU cores", *parts])


def table(rows: list[dict], seeds: list[int], command: str, load: str | None) -> str:
    """The markdown table; ``load``: the load average when the runs started (``None`` for
    ``--table-only``: then only the loads the runs' ``row.json`` recorded, if any)."""
    machine = machine_text(rows, load)
    lines = [
        "# Tuning benchmark: default tuning per axis and seed",
        "",
        f"Command: `{command}`. Seeds {', '.join(map(str, seeds))}; median (min-max) across "
        f"seeds. Machine: {machine}. "
        "Validation: 4096 held-out plants, 20 s task. Trajectories: every simulated "
        "training-horizon run (minibatches or candidates).",
        "",
        "| axis | CVaR90 design [mm] | CVaR90 tuned [mm] | ratio | max design [mm] | "
        "max tuned [mm] | worst-case design [mm] | worst-case tuned [mm] | limit cycles | "
        "undone steps | CMA-ES CVaR90 [mm] | Adam trajectories to CMA-ES final loss | "
        "CMA-ES trajectories | ratio | Adam trajectories to CMA-ES final CVaR90 | ratio | "
        "wall Adam [s] | wall CMA-ES [s] | not improved |",
        "|" + "---|" * 19,
    ]
    for axis in dict.fromkeys(r["axis"] for r in rows):
        rs = [r for r in rows if r["axis"] == axis]
        rej = sum(r.get("undone_steps", 0) for r in rs)
        chk = sum(r.get("steps", 0) for r in rs)
        lines.append(
            f"| {axis} | {_stat(rs, 'cvar_before_mm')} | {_stat(rs, 'cvar_after_mm')} | "
            f"{_stat(rs, 'cvar_ratio', '{:.2f}')} | {_stat(rs, 'max_before_mm')} | "
            f"{_stat(rs, 'max_after_mm')} | {_stat(rs, 'worst_before_mm')} | "
            f"{_stat(rs, 'worst_after_mm')} | "
            f"{sum(bool(r.get('limit_cycle')) for r in rs)} of {len(rs)} | "
            f"{rej} of {chk} | {_stat(rs, 'cmaes_cvar_mm')} | "
            f"{_stat(rs, 'adam_to_reach', '{:.0f}')} | "
            f"{_stat(rs, 'cmaes_trajectories', '{:.0f}')} | "
            f"{_stat(rs, 'trajectory_ratio', '{:.1f}')} | "
            f"{_stat(rs, 'adam_to_reach_cvar', '{:.0f}')} | "
            f"{_stat(rs, 'trajectory_ratio_cvar', '{:.1f}')} | "
            f"{_stat(rs, 'adam_wall_s', '{:.0f}')} | "
            f"{_stat(rs, 'cmaes_wall_s', '{:.0f}')} | "
            f"{sum(1 for r in rs if r.get('improved') is False)} of {len(rs)} |"
        )
    points = {tuple(r["curve_points"]) for r in rows if r.get("curve_points")}
    total = sorted({r["cmaes_trajectories"] for r in rows if r.get("cmaes_trajectories")})
    if len(points) == 1 and len(total) == 1:
        (pts,) = points
        ratios = [f"{total[0] / t:.3g}" for t in pts[:6]]
        third = ""
        if len(ratios) > 2:
            third = f": {ratios[2]} means reached at the third point, not at the second"
        lines += [
            "",
            "Trajectories to reach are read off Adam's learning curve, with points at "
            f"{', '.join(map(str, pts))} trajectories, so the ratios to CMA-ES's {total[0]} "
            f"can only be {', '.join(ratios)}, ...{third}.",
        ]
    reused = [r for r in rows if r.get("cmaes_reused_from")]
    if reused:
        where = sorted({str(Path(r["cmaes_reused_from"]).parent.parent) for r in reused})
        lines += [
            "",
            f"CMA-ES runs of {len(reused)} of {len(rows)} axis-seed pairs are reused from "
            f"{', '.join(where)} (`--cmaes-from`): each saved configuration is this "
            "command's in every field but options that the Adam run alone reads (which may "
            "differ or be missing), so they are the runs this command would make; their "
            "wall times are those of the earlier benchmark.",
        ]
    lines += ["", "Targets (each run, i.e. every axis and seed):", "", *targets(rows)]
    by_cache = wall_by_cache(rows)
    if by_cache is not None:
        lines += ["", by_cache + "."]
    lines += ["", "Per run:", ""]
    for r in rows:
        reached = r.get("adam_to_reach")
        lines.append(
            f"- {r['axis']} seed {r['seed']}: exit {r.get('adam_exit')}"
            + (f" ({r['adam_error']})" if r.get("adam_error") else "")
            + (
                f", Adam {r['adam_wall_s']:.0f} s{_cache_note(r)}"
                + (
                    f" ({_wall_parts(r['adam_wall_parts_s'])})"
                    if r.get("adam_wall_parts_s")
                    else ""
                )
                if r.get("adam_wall_s") is not None
                else ""
            )
            + (
                f", CVaR90 {r['cvar_before_mm']:.3g} -> {r['cvar_after_mm']:.3g} mm "
                f"({r['cvar_ratio']:.2f}x), max {r['max_before_mm']:.3g} -> "
                f"{r['max_after_mm']:.3g} mm"
                if "cvar_ratio" in r
                else ""
            )
            + (f", CMA-ES {r['cmaes_cvar_mm']:.3g} mm" if r.get("cmaes_cvar_mm") else "")
            + (f", Adam reached CMA-ES's final loss after {reached}" if reached else "")
            + (f"; reasons: {'; '.join(r['reasons'])}" if r.get("reasons") else "")
        )
    return "\n".join(lines) + "\n"


def figure(rows: list[dict], run_dir: Path, path: Path) -> Path | None:
    """Validation CVaR90 (learning curve) against simulated trajectories and against the
    optimiser's wall time, Adam and CMA-ES, one row of panels per axis (every seed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from jaxhydro.io._files import atomic_savefig

    axes_names = list(dict.fromkeys(r["axis"] for r in rows))
    if not axes_names:
        return None
    fig, panels = plt.subplots(len(axes_names), 2, figsize=(11, 3.2 * len(axes_names)))
    panels = [panels] if len(axes_names) == 1 else panels
    for row_panels, axis in zip(panels, axes_names, strict=True):
        for r in (r for r in rows if r["axis"] == axis):
            for method, style in (("adam", "o-"), ("cmaes", "s--")):
                hist_path = run_dir / f"{axis}-{r['seed']}" / method / "history.json"
                if not hist_path.exists():
                    continue
                curve = json.loads(hist_path.read_text())["validation"]
                cvar = [c["rms_position_cvar90_m"] * 1e3 for c in curve]
                label = f"{'Adam' if method == 'adam' else 'CMA-ES'} seed {r['seed']}"
                row_panels[0].semilogy([c["trajectories"] for c in curve], cvar, style, label=label)
                row_panels[1].semilogy([c.get("wall_s", 0.0) for c in curve], cvar, style)
        row_panels[0].set_ylabel(f"{axis}: CVaR90 [mm]")
        row_panels[0].legend(fontsize=7)
        for ax in row_panels:
            ax.grid(True, which="both", alpha=0.3)
    panels[-1][0].set_xlabel("simulated trajectories (all counted)")
    panels[-1][1].set_xlabel("optimiser wall time [s] (validations excluded)")
    fig.suptitle("Validation CVaR90 of the RMS position error (learning-curve plants)")
    fig.tight_layout()
    atomic_savefig(fig, path, dpi=90)
    plt.close(fig)
    return path


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.bench_tuning", description=__doc__)
    p.add_argument("--axes", default="boom,stick,bucket")
    p.add_argument("--seeds", default="10,11,12,13,14")
    p.add_argument("--dir", type=Path, default=Path("runs/bench/tuning"))
    p.add_argument("--out", type=Path, help="also write the table here")
    p.add_argument("--config", type=Path, help="[tuning] TOML passed to every run")
    p.add_argument("--no-cmaes", action="store_true", help="skip the CMA-ES baseline")
    p.add_argument(
        "--cmaes-from",
        type=Path,
        help="reuse the CMA-ES runs of this earlier --dir where their configuration is this "
        "command's (Adam-only changes); the others run",
    )
    p.add_argument("--quick", action="store_true", help="tiny smoke configuration")
    p.add_argument(
        "--compile-cache",
        choices=("shared", "off"),
        default="shared",
        help="shared (default): one persistent compilation cache, DIR/xla-cache, emptied at "
        "the start, for every run (the first run of each program compiles it, as on a fresh "
        "machine; the table says which runs started warm); off: every run compiles everything",
    )
    p.add_argument("--timeout", type=float, default=3600.0, help="per run [s]")
    p.add_argument(
        "--table-only",
        action="store_true",
        help="rebuild the table from the run folders already in --dir (no runs)",
    )
    args = p.parse_args(argv)
    axes = [a for a in args.axes.split(",") if a]
    try:
        seeds = [int(s) for s in args.seeds.split(",") if s]
    except ValueError:
        p.error(f"--seeds: expected comma-separated integers, got {args.seeds!r}")
    bad = [a for a in axes if a not in ("boom", "stick", "bucket")]
    if bad or not axes or not seeds:
        p.error(f"--axes: unknown or empty {bad or args.axes!r}")
    config = args.config
    if config is not None and not config.is_file():
        p.error(f"--config: {config}: not found")
    if args.cmaes_from is not None and (args.no_cmaes or not args.cmaes_from.is_dir()):
        p.error("--cmaes-from: needs an existing benchmark folder, and CMA-ES runs (no --no-cmaes)")
    if config is not None and args.quick:
        p.error("--config and --quick: choose one (--quick writes its own config)")
    if config is not None:
        config = config.resolve()
    args.dir.mkdir(parents=True, exist_ok=True)
    if args.quick:
        axes, seeds = axes[:1], seeds[:1]
        config = args.dir / "quick.toml"
        config.write_text(
            "[tuning]\n" + "".join(f"{k} = {json.dumps(v)}\n" for k, v in QUICK.items())
        )
    cache_dir = None
    if args.compile_cache == "off":
        use_cache(None)
    elif not args.table_only:
        cache_dir = use_cache(args.dir / "xla-cache")
    load = ", ".join(f"{x:.1f}" for x in os.getloadavg())
    rows = []
    for axis in axes:
        for seed in seeds:
            folder = args.dir / f"{axis}-{seed}"
            if args.table_only:
                if not (folder / "adam" / "validation.json").exists():
                    continue
                row = collect({"axis": axis, "seed": seed}, folder)
            else:
                row = run_one(
                    axis,
                    seed,
                    folder,
                    config,
                    not args.no_cmaes,
                    args.timeout,
                    cmaes_from=args.cmaes_from,
                    cache_dir=cache_dir,
                )
            rows.append(row)
            print(json.dumps(row), flush=True)
    command = "python -m benchmarks.bench_tuning" + (
        " " + " ".join(argv) if argv else (" " + " ".join(sys.argv[1:]) if argv is None else "")
    )
    seeds = sorted({row["seed"] for row in rows})  # --table-only: the runs found
    text = table(rows, seeds, command.strip(), None if args.table_only else load)
    (args.dir / "tuning.md").write_text(text)
    (args.dir / "tuning.json").write_text(json.dumps(rows, indent=2) + "\n")
    figure(rows, args.dir, args.dir / "tuning.png")
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text)
        figure(rows, args.dir, args.out.with_suffix(".png"))
    print(text)
    failed = [r for r in rows if r.get("adam_exit") not in (0, 3)]
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())

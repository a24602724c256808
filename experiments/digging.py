"""Controllers on an excavator task over sampled plants: ``python -m experiments.digging``.

    python -m experiments.digging --axis bucket [--task {digging,paper,point_to_point}]
        [--gains F] [--samples N] [--seed S] [--out DIR] [--overwrite]

Samples ``--samples`` true plants from the axis's default uncertainty box, each with its own
task from the shipped task distribution (``digging``: one digging cycle, approach - penetrate -
drag - lift - dump - return, against a soil contact load with sampled depth and soil
stiffness; ``paper``: the Section V sinusoid; ``point_to_point``: random rest-to-rest moves),
and simulates them with each controller, all with the controller's nominal model:

- ``sliding_mode``: the paper's controller (eq. 20-21) and observer, design-rule gains;
- ``pid``: the PID-with-feedforward baseline (:func:`jaxhydro.control.design_pid`), same valve
  saturation, the same observer for its velocity estimate;
- ``tuned``: the paper's controller with the gains of ``--gains`` (e.g. the tuner's
  ``gains.json``), if given.

Writes to ``--out`` (default ``runs/digging/<axis>/`` or ``runs/<task>/<axis>/``), as one set
(staged, then moved into place; an existing run directory needs ``--overwrite``):
``summary.json`` (per controller: :func:`jaxhydro.summarize` of the sweep, with the task
metrics: RMS error moving / at rest, settling time, peak pressures, time near cavitation,
hydraulic energy), ``report.md`` (table and plots), ``trajectories.png`` (position, hydraulic
force and task load, valve command of each controller on the nominal plant and the
distribution's first task) and ``error_distribution.png``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

import jaxhydro as jh  # noqa: E402
from jaxhydro.io._files import OutputDir, atomic_write_json, atomic_write_text  # noqa: E402

from . import _plotting as plotting  # noqa: E402

TASKS = ("digging", "paper", "point_to_point")
DURATIONS = {"digging": 12.0, "paper": 20.0, "point_to_point": 20.0}
METRICS = (
    jh.loop.MotionRestError(),
    jh.loop.SettlingTime(),
    jh.loop.PressureMetrics(),
    jh.loop.HydraulicEnergy(),
)
TABLE = (
    ("rms_position_error_m", "cvar90", 1e3, "CVaR90 RMS error [mm]"),
    ("rms_position_error_m", "p50", 1e3, "median RMS error [mm]"),
    ("max_position_error_m", "max", 1e3, "worst max error [mm]"),
    ("rms_error_moving_m", "cvar90", 1e3, "CVaR90 RMS error moving [mm]"),
    ("rms_error_resting_m", "cvar90", 1e3, "CVaR90 RMS error at rest [mm]"),
    ("control_total_variation_V", "p50", 1.0, "median TV(u) [V]"),
    ("peak_p_cap_Pa", "max", 1e-6, "peak p1 [MPa]"),
    ("time_near_cavitation_s", "p95", 1.0, "p95 time near cavitation [s]"),
    ("hydraulic_energy_J", "p50", 1e-3, "median energy [kJ]"),
)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m experiments.digging",
        description="Sliding-mode vs PID (and tuned) gains on an excavator task over sampled "
        "plants and tasks.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--axis", choices=jh.AXES, default="bucket")
    p.add_argument("--task", choices=TASKS, default="digging")
    p.add_argument("--gains", type=Path, default=None, help="tuned gains JSON (flat {name: v})")
    p.add_argument("--samples", type=int, default=256, help="sampled plants (each with a task)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--duration", type=float, default=None, help="horizon [s] (task default)")
    p.add_argument("--out", type=Path, default=None, help="default runs/<task>/<axis>")
    p.add_argument("--overwrite", action="store_true", help="replace an existing run's outputs")
    p.add_argument("--no-progress", action="store_true")
    return p


def controllers(plant: jh.PlantParams, gains_path: Path | None) -> dict[str, jh.ControlSystem]:
    """The compared control systems by name (module docstring)."""
    out = {
        "sliding_mode": jh.control.design_control_system(plant, "sliding_mode"),
        "pid": jh.control.design_control_system(plant, "pid"),
    }
    if gains_path is not None:
        out["tuned"] = jh.control.as_control_system(jh.load_gains(gains_path))
    return out


def run(args) -> dict:
    plant = jh.load_axis(args.axis)
    duration = DURATIONS[args.task] if args.duration is None else args.duration
    options = jh.SimulationOptions(duration=duration, metric_start=1.0)
    dist = jh.loop.default_task_distribution(
        args.task, axis=args.axis if args.task == "digging" else None
    )
    key = jax.random.key(args.seed)
    tasks = jh.sample_tasks(jax.random.fold_in(key, 1), plant, args.samples, dist, duration)
    scenarios = jh.sample_scenarios(key, plant, args.samples, task=tasks)
    model = jh.NominalModel.from_plant(plant)
    systems = controllers(plant, args.gains)
    summary = {
        "axis": args.axis,
        "task": args.task,
        "samples": args.samples,
        "seed": args.seed,
        "duration_s": duration,
        "controllers": {},
    }
    results = {}
    for name, system in systems.items():
        result = jh.run_sweep(
            scenarios,
            system,
            model,
            options=options,
            metrics=METRICS,
            progress=not args.no_progress,
        )
        results[name] = result
        summary["controllers"][name] = jh.summarize(result)
    one = jh.Task(*jax.tree.map(lambda x: x[0], (tasks.reference, tasks.load)))
    trajectories = {
        name: jax.jit(lambda s, one=one: jh.simulate(plant, s, model, options=options, task=one))(
            system
        ).trajectory
        for name, system in systems.items()
    }
    return summary, results, trajectories


def report(summary: dict) -> str:
    names = list(summary["controllers"])
    lines = [
        f"# {summary['task']} task, {summary['axis']} axis: controllers over sampled plants",
        "",
        f"{summary['samples']} plants from the default uncertainty box, each with a task from "
        f"the shipped `{summary['task']}` distribution, {summary['duration_s']:g} s, seed "
        f"{summary['seed']}. Statistics over the successful samples; failed samples (any "
        "status other than ok) are counted, never averaged in.",
        "",
        "| metric | " + " | ".join(names) + " |",
        "|---|" + "---|" * len(names),
    ]
    for metric, stat, scale, label in TABLE:
        cells = []
        for n in names:
            value = summary["controllers"][n].get(metric, {}).get(stat)
            cells.append("-" if value is None else f"{value * scale:.3g}")
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    failed = [f"{summary['controllers'][n]['failed']['count']}" for n in names]
    lines.append("| failed samples | " + " | ".join(failed) + " |")
    lines += ["", "![trajectories](trajectories.png)", "", "![errors](error_distribution.png)"]
    return "\n".join(lines) + "\n"


def figures(outdir: OutputDir, results, trajectories) -> None:
    names = list(trajectories)
    fig, axes = plotting.new_figure(3, height=2.4)
    first = trajectories[names[0]]
    t = np.asarray(first.t)
    axes[0].plot(t, np.asarray(first.reference) * 1e3, "k--", lw=1, label="y_d")
    for name in names:
        tr = trajectories[name]
        axes[0].plot(t, np.asarray(tr.position) * 1e3, lw=1, label=name)
        axes[1].plot(t, np.asarray(tr.force) * 1e-3, lw=1, label=f"F ({name})")
        axes[2].plot(t, np.asarray(tr.u), lw=0.8, label=name)
    axes[1].plot(t, np.asarray(first.load) * 1e-3, "k:", lw=1.2, label="task load")
    plotting.finish_axes(axes[0], ylabel="position [mm]")
    plotting.finish_axes(axes[1], ylabel="force [kN]")
    plotting.finish_axes(axes[2], ylabel="valve command [V]")
    plotting.save_figure(fig, outdir.file("trajectories.png"), title="nominal plant, first task")
    fig, axes = plotting.new_figure(1, height=3.2, sharex=False)
    for name, result in results.items():
        e = np.sort(np.asarray(result.metrics.rms_position_error_m)[result.ok]) * 1e3
        if e.size:
            axes[0].plot(e, np.arange(1, e.size + 1) / e.size, label=name)
    axes[0].set_xscale("log")
    plotting.finish_axes(axes[0], ylabel="CDF", xlabel="RMS position error [mm]")
    plotting.save_figure(fig, outdir.file("error_distribution.png"))


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not (isinstance(args.samples, int) and args.samples >= 1):
        parser.error(f"--samples: must be >= 1, got {args.samples}")
    if args.duration is not None and not args.duration > 1.0:
        parser.error(f"--duration: must exceed the 1 s metric start, got {args.duration}")
    out = args.out if args.out is not None else Path("runs") / args.task / args.axis
    command = "python -m experiments.digging " + " ".join(sys.argv[1:] if argv is None else argv)
    try:
        if args.gains is not None:
            jh.load_gains(args.gains)
        outdir = OutputDir(out, command, overwrite=args.overwrite)
    except ValueError as err:
        parser.error(str(err))
    with outdir:
        try:
            summary, results, trajectories = run(args)
        except ValueError as err:
            parser.error(str(err))
        atomic_write_json(outdir.file("summary.json"), summary)
        text = report(summary)
        atomic_write_text(outdir.file("report.md"), text)
        figures(outdir, results, trajectories)
        outdir.commit()
    for name, s in summary["controllers"].items():
        rms = s["rms_position_error_m"]
        print(
            f"{args.axis} {args.task} {name}: RMS position error CVaR90 "
            f"{rms['cvar90'] * 1e3:.3f} mm, median {rms['p50'] * 1e3:.3f} mm, failed "
            f"{s['failed']['count']} of {s['samples']}"
        )
    print(f"outputs in {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

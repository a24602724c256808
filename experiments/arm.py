"""The coupled arm in closed loop: ``python -m experiments.arm``.

    python -m experiments.arm [--task dig_cycle|move] [--soil NAME,...] [--surface M]
                              [--duration S] [--out DIR] [--overwrite]

The mini arm (``jaxhydro/data/arm_mini.toml`` on the shipped boom, stick and bucket axes) with
the paper's controller and observer on each axis and the design-rule gains at the start pose
(:func:`jaxhydro.arm.design_arm_control`), on one of two tasks:

- ``dig_cycle`` (default): the bucket tip through the digging cycle of
  :func:`jaxhydro.arm.dig_cycle_path` (approach, penetrate, drag, curl, lift, dump, return),
  the cylinder references from the tip path through inverse kinematics, on the shipped pump:
  once in the air and once in each soil of ``--soil`` (names of ``jaxhydro/data/soil.toml``),
  the soil acting at the cutting edge below the surface y = ``--surface`` (default 0, the
  ground the path is laid out for; :class:`jaxhydro.arm.TipSoilLoad`). The tip tracking
  error is the distance of the bucket tip from the path.
- ``move``: one simultaneous move of all three cylinders (boom out, stick in, bucket out,
  minimum-jerk moves that overlap in time), with the shipped pump (one fixed-displacement pump
  for all three valves) and with an unlimited one (the constant-supply limit), so that what the
  shared pump does to the tracking shows.

Writes to ``--out`` (default ``runs/arm/<task>``), as one set (an existing run directory needs
``--overwrite``): ``summary.json`` (per run and axis: RMS and maximum position error, status;
per run: lowest supply pressure, largest tip force, and on the dig cycle the tip tracking
error), ``report.md``, ``strobe.png`` (the links at evenly spaced instants and the bucket tip's
path), ``trajectories.png`` (piston positions against their references, position errors, valve
commands, chamber and supply pressures, joint angles, tip force) and, on the dig cycle,
``dig_cycle.gif`` (an animation of the arm along the cycle in the first soil).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

import jaxhydro as jh  # noqa: E402
from experiments._arm_figures import animation, figures, path_tips  # noqa: E402
from jaxhydro import arm  # noqa: E402
from jaxhydro.io._files import OutputDir, atomic_write_json, atomic_write_text  # noqa: E402

MOVES = (0.12, -0.10, 0.08)  # piston travel of boom, stick, bucket [m]
STARTS = (0.3, 0.6, 0.9)  # start of each move [s]
MOVE_TIME = 1.5  # duration of each move [s]
DIG_START = 0.3  # the dig cycle's first move starts here [s]
TAIL = 0.5  # default simulated time after the task's reference ends [s]
GROUND = 0.0  # ground surface height of the dig cycle [m]
DEFAULT_SOILS = ("loose_sand", "medium_clay")
TASKS = ("dig_cycle", "move")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m experiments.arm",
        description="The mini arm's three axes in closed loop: the bucket tip through a dig "
        "cycle in the air and in soils, or one simultaneous move of the three cylinders with "
        "the shared pump and with an unlimited one.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--task", choices=TASKS, default="dig_cycle")
    p.add_argument(
        "--soil",
        default=",".join(DEFAULT_SOILS),
        help="dig cycle: comma-separated soils of jaxhydro/data/soil.toml",
    )
    p.add_argument(
        "--surface",
        type=float,
        default=GROUND,
        help="dig cycle: height of the soil surface [m]; the path is laid out for a ground at "
        "0, so a lower surface is a shallower cut",
    )
    p.add_argument(
        "--duration", type=float, default=None, help="simulated time [s] (default: the task's)"
    )
    p.add_argument("--out", type=Path, default=None, help="default runs/arm/<task>")
    p.add_argument("--overwrite", action="store_true", help="replace an existing run's outputs")
    return p


def minimum_duration(task: str) -> float:
    """The shortest simulated time that holds the task's whole reference [s]."""
    if task == "move":
        return max(STARTS) + MOVE_TIME
    return DIG_START + float(np.sum(arm.DIG_CYCLE_DURATIONS))


def references(plant: arm.ArmPlant):
    """Minimum-jerk piston moves (module constants) from the middle of each stroke."""
    g = plant.arm.geometry
    mid = 0.5 * np.asarray(g.stroke) - 0.5 * np.asarray(MOVES)
    return [
        jh.loop.PointToPointReference([float(y), float(y + d)], [t], [MOVE_TIME])
        for y, d, t in zip(mid, MOVES, STARTS, strict=True)
    ]


def _simulate(plant, refs, options, tip_loads):
    """One design, and the runs ``{name: result}`` of each tip load (``jax.jit`` compiles once
    per kind of load: the air's ``None``, the soils' :class:`~jaxhydro.arm.TipSoilLoad`)."""
    control, model = arm.design_arm_control(plant, arm.initial_pose(plant, refs))
    program = jax.jit(
        lambda c, f: arm.simulate_arm(plant, c, model, refs, options=options, tip_force=f)
    )
    return {name: program(control, load) for name, load in tip_loads.items()}


def run_move(duration: float) -> dict:
    """Both supplies' results: ``{name: (plant, path or None, ArmSimulationResult)}``."""
    options = jh.SimulationOptions(duration=duration, metric_start=0.0)
    out = {}
    for name, constant in (("shared pump", False), ("unlimited pump", True)):
        plant = arm.load_arm_plant("mini", constant_supply=constant)
        result = _simulate(plant, references(plant), options, {name: None})[name]
        out[name] = (plant, None, result)
    return out


def run_dig(duration: float, soils, surface: float = GROUND) -> dict:
    """The dig cycle in the air and in each soil with its surface at height ``surface`` [m]:
    ``{name: (plant, path, result)}``."""
    plant = arm.load_arm_plant("mini")
    g = plant.arm.geometry
    path = arm.dig_cycle_path(g, ground=GROUND, start_time=DIG_START)
    refs = arm.tip_path_references(path, g)
    options = jh.SimulationOptions(duration=duration, metric_start=0.0)
    loads = {"air": None}
    loads.update({s: arm.TipSoilLoad(surface, arm.tip_soil(s)) for s in soils})
    results = _simulate(plant, refs, options, loads)
    return {name: (plant, path, r) for name, r in results.items()}


def tip_errors(path, result) -> np.ndarray:
    """Distance of the bucket tip from the path at every sample [m]."""
    tr = result.trajectory
    return np.linalg.norm(np.asarray(tr.tip) - path_tips(path, tr.t), axis=1)


def summary(results: dict) -> dict:
    rows = {}
    for name, (_, path, r) in results.items():
        tr = r.trajectory
        row = {
            axis: {
                "rms_position_error_m": float(r.metrics.rms_position_error_m[i]),
                "max_position_error_m": float(r.metrics.max_position_error_m[i]),
                "status": jh.RESULTS(int(r.axis_status[i])).message,
            }
            for i, axis in enumerate(arm.AXES)
        }
        row["supply_pressure_min_Pa"] = float(np.min(np.asarray(tr.p_supply)))
        row["tip_force_max_N"] = [float(x) for x in np.max(np.abs(np.asarray(tr.tip_force)), 0)]
        if path is not None:
            e = tip_errors(path, r)
            row["tip_error_rms_m"] = float(np.sqrt(np.mean(e**2)))
            row["tip_error_max_m"] = float(np.max(e))
        rows[name] = row
    return rows


def report(s: dict, command: str, task: str) -> str:
    title = "the dig cycle" if task == "dig_cycle" else "one simultaneous move"
    lines = [f"# The mini arm in closed loop: {title}", "", f"Command: `{command}`", ""]
    lines += [
        "| run | axis | RMS error [mm] | max error [mm] | status |",
        "|---|---|---|---|---|",
    ]
    for name, row in s.items():
        for axis in arm.AXES:
            a = row[axis]
            lines.append(
                f"| {name} | {axis} | {a['rms_position_error_m'] * 1e3:.3f} | "
                f"{a['max_position_error_m'] * 1e3:.3f} | {a['status']} |"
            )
    lines += [
        "",
        "| run | lowest supply [MPa] | largest tip force x, y [kN] | tip error RMS, max [mm] |",
        "|---|---|---|---|",
    ]
    for name, row in s.items():
        fx, fy = (f / 1e3 for f in row["tip_force_max_N"])
        tip = (
            f"{row['tip_error_rms_m'] * 1e3:.2f}, {row['tip_error_max_m'] * 1e3:.2f}"
            if "tip_error_rms_m" in row
            else "-"
        )
        lines.append(
            f"| {name} | {row['supply_pressure_min_Pa'] / 1e6:.2f} | {fx:.2f}, {fy:.2f} | {tip} |"
        )
    lines += ["", "![strobe](strobe.png)", "", "![trajectories](trajectories.png)", ""]
    if task == "dig_cycle":
        lines += ["![animation](dig_cycle.gif)", ""]
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    needed = minimum_duration(args.task)
    duration = needed + TAIL if args.duration is None else args.duration
    if not duration >= needed:
        parser.error(
            f"--duration: must be at least {needed:g} s (the {args.task} task's end), got "
            f"{args.duration}"
        )
    soils = tuple(s.strip() for s in args.soil.split(",") if s.strip())
    if args.task == "dig_cycle":
        if not soils:
            parser.error("--soil: name at least one soil")
        if not np.isfinite(args.surface):
            parser.error(f"--surface: must be a finite height [m], got {args.surface}")
        for name in soils:
            try:
                arm.tip_soil(name)
            except ValueError as err:
                parser.error(f"--soil: {err}")
    out = Path("runs") / "arm" / args.task if args.out is None else args.out
    command = "python -m experiments.arm " + " ".join(sys.argv[1:] if argv is None else argv)
    try:
        outdir = OutputDir(out, command, overwrite=args.overwrite)
    except ValueError as err:
        parser.error(str(err))
    with outdir:
        if args.task == "dig_cycle":
            results = run_dig(duration, soils, args.surface)
        else:
            results = run_move(duration)
        s = summary(results)
        atomic_write_json(outdir.file("summary.json"), s)
        atomic_write_text(outdir.file("report.md"), report(s, command.strip(), args.task))
        figures(outdir, results, args.task, args.surface)
        if args.task == "dig_cycle":
            animation(outdir, results, soils[0], args.surface)
        outdir.commit()
    for name, row in s.items():
        errs = ", ".join(f"{a} {row[a]['rms_position_error_m'] * 1e3:.3f}" for a in arm.AXES)
        tip = (
            f"; tip error RMS {row['tip_error_rms_m'] * 1e3:.2f} mm"
            if "tip_error_rms_m" in row
            else ""
        )
        print(
            f"{name}: RMS position error [mm] {errs}; lowest supply pressure "
            f"{row['supply_pressure_min_Pa'] / 1e6:.2f} MPa{tip}"
        )
    print(f"outputs in {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

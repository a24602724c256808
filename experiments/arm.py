"""The coupled arm in closed loop: ``python -m experiments.arm``.

    python -m experiments.arm [--duration S] [--out DIR] [--overwrite]

Runs the mini arm (``jaxhydro/data/arm_mini.toml`` on the shipped boom, stick and bucket axes)
through one simultaneous move of all three cylinders (boom out, stick in, bucket out, minimum-
jerk moves that overlap in time) with the paper's controller and observer on each axis and the
design-rule gains at the start pose (:func:`jaxhydro.arm.design_arm_control`), twice: with the
shipped pump (one fixed-displacement pump for all three valves) and with an unlimited one (the
constant-supply limit), so that what the shared pump does to the tracking shows.

Writes to ``--out`` (default ``runs/arm/``), as one set (an existing run directory needs
``--overwrite``): ``summary.json`` (per supply and axis: RMS and maximum position error, status),
``report.md``, ``strobe.png`` (the links at evenly spaced instants and the bucket tip's path) and
``trajectories.png`` (piston positions against their references, position errors, valve
commands, chamber and supply pressures).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

import jaxhydro as jh  # noqa: E402
from jaxhydro import arm  # noqa: E402
from jaxhydro.io._files import OutputDir, atomic_write_json, atomic_write_text  # noqa: E402

MOVES = (0.12, -0.10, 0.08)  # piston travel of boom, stick, bucket [m]
STARTS = (0.3, 0.6, 0.9)  # start of each move [s]
MOVE_TIME = 1.5  # duration of each move [s]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m experiments.arm",
        description="The mini arm's three axes in closed loop through one simultaneous move, "
        "with the shared pump and with an unlimited one.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--duration", type=float, default=3.5, help="simulated time [s]")
    p.add_argument("--out", type=Path, default=Path("runs") / "arm")
    p.add_argument("--overwrite", action="store_true", help="replace an existing run's outputs")
    return p


def references(plant: arm.ArmPlant):
    """Minimum-jerk piston moves (module constants) from the middle of each stroke."""
    g = plant.arm.geometry
    mid = 0.5 * np.asarray(g.stroke) - 0.5 * np.asarray(MOVES)
    return [
        jh.loop.PointToPointReference([float(y), float(y + d)], [t], [MOVE_TIME])
        for y, d, t in zip(mid, MOVES, STARTS, strict=True)
    ]


def run(duration: float) -> dict:
    """Both supplies' results: ``{name: (plant, ArmSimulationResult)}``."""
    options = jh.SimulationOptions(duration=duration, metric_start=0.0)
    out = {}
    for name, constant in (("shared pump", False), ("unlimited pump", True)):
        plant = arm.load_arm_plant("mini", constant_supply=constant)
        refs = references(plant)
        control, model = arm.design_arm_control(plant, arm.initial_pose(plant, refs))
        result = jax.jit(
            lambda c, p=plant, r=refs, m=model: arm.simulate_arm(p, c, m, r, options=options)
        )(control)
        out[name] = (plant, result)
    return out


def summary(results: dict) -> dict:
    rows = {}
    for name, (_, r) in results.items():
        rows[name] = {
            axis: {
                "rms_position_error_m": float(r.metrics.rms_position_error_m[i]),
                "max_position_error_m": float(r.metrics.max_position_error_m[i]),
                "status": jh.RESULTS(int(r.axis_status[i])).message,
            }
            for i, axis in enumerate(arm.AXES)
        }
        tr = r.trajectory
        rows[name]["supply_pressure_min_Pa"] = float(np.min(np.asarray(tr.p_supply)))
    return rows


def report(s: dict, command: str) -> str:
    lines = ["# The mini arm in closed loop", "", f"Command: `{command}`", ""]
    lines += [
        "| supply | axis | RMS error [mm] | max error [mm] | status |",
        "|---|---|---|---|---|",
    ]
    for name, row in s.items():
        for axis in arm.AXES:
            a = row[axis]
            lines.append(
                f"| {name} | {axis} | {a['rms_position_error_m'] * 1e3:.3f} | "
                f"{a['max_position_error_m'] * 1e3:.3f} | {a['status']} |"
            )
    for name, row in s.items():
        lines.append(
            f"\n{name}: lowest supply pressure {row['supply_pressure_min_Pa'] / 1e6:.2f} MPa."
        )
    lines += ["", "![strobe](strobe.png)", "", "![trajectories](trajectories.png)", ""]
    return "\n".join(lines)


def figures(outdir: OutputDir, results: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plant, r = results["shared pump"]
    tr = r.trajectory
    g = plant.arm.geometry
    points = np.asarray(jax.vmap(lambda q: arm.joint_positions(q, g))(tr.q))  # [n, 4, 2]
    fig, ax = plt.subplots(figsize=(7, 5))
    n = points.shape[0]
    for k, i in enumerate(np.linspace(0, n - 1, 12).astype(int)):
        ax.plot(points[i, :, 0], points[i, :, 1], "-o", color=plt.cm.viridis(k / 11), lw=2, ms=3)
    ax.plot(points[:, 3, 0], points[:, 3, 1], "k:", lw=1, label="bucket tip")
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title("mini arm, shared pump: links every 1/11 of the run (dark = start)")
    ax.legend()
    fig.savefig(outdir.file("strobe.png"), dpi=120, bbox_inches="tight")
    plt.close(fig)

    fig, axes = plt.subplots(4, 1, figsize=(9, 11), sharex=True)
    for name, style in (("shared pump", "-"), ("unlimited pump", "--")):
        _, res = results[name]
        t = np.asarray(res.trajectory.t)
        for i, axis in enumerate(arm.AXES):
            y = np.asarray(res.trajectory.position[:, i])
            e = y - np.asarray(res.trajectory.reference[:, i])
            c = f"C{i}"
            axes[0].plot(t, y * 1e3, style, color=c, label=f"{axis}, {name}")
            axes[1].plot(t, e * 1e3, style, color=c, label=f"{axis}, {name}")
            axes[2].plot(t, np.asarray(res.trajectory.u[:, i]), style, color=c)
        axes[3].plot(
            t, np.asarray(res.trajectory.p_supply) / 1e6, style, color="k", label=f"supply, {name}"
        )
    t = np.asarray(tr.t)
    for i in range(3):
        axes[0].plot(t, np.asarray(tr.reference[:, i]) * 1e3, ":", color="gray")
        axes[3].plot(t, np.asarray(tr.p_cap[:, i]) / 1e6, color=f"C{i}", lw=0.8)
        axes[3].plot(t, np.asarray(tr.p_rod[:, i]) / 1e6, color=f"C{i}", lw=0.8, alpha=0.5)
    axes[0].set_ylabel("piston [mm]")
    axes[1].set_ylabel("error [mm]")
    axes[2].set_ylabel("valve command [V]")
    axes[3].set_ylabel("pressure [MPa]")
    axes[3].set_xlabel("t [s]")
    axes[0].legend(fontsize=7, ncol=2)
    axes[3].legend(fontsize=7)
    fig.savefig(outdir.file("trajectories.png"), dpi=110, bbox_inches="tight")
    plt.close(fig)


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    needed = max(STARTS) + MOVE_TIME
    if not args.duration >= needed:
        parser.error(
            f"--duration: must be at least {needed:g} s (the moves' end), got {args.duration}"
        )
    command = "python -m experiments.arm " + " ".join(sys.argv[1:] if argv is None else argv)
    try:
        outdir = OutputDir(args.out, command, overwrite=args.overwrite)
    except ValueError as err:
        parser.error(str(err))
    with outdir:
        results = run(args.duration)
        s = summary(results)
        atomic_write_json(outdir.file("summary.json"), s)
        atomic_write_text(outdir.file("report.md"), report(s, command.strip()))
        figures(outdir, results)
        outdir.commit()
    for name, row in s.items():
        errs = ", ".join(f"{a} {row[a]['rms_position_error_m'] * 1e3:.3f}" for a in arm.AXES)
        print(
            f"{name}: RMS position error [mm] {errs}; lowest supply pressure "
            f"{row['supply_pressure_min_Pa'] / 1e6:.2f} MPa"
        )
    print(f"outputs in {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

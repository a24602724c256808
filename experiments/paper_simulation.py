"""Reproduce the paper's simulation study (Section V) for one axis.

The axis tracks ``y_d = L/2 + 0.4 L sin(0.1 pi t)`` (one 20 s period by default) with the
sliding-mode force controller (eq. 20), the position loop (eq. 21) and the friction observer
(eqs. 23-25), sampled at T = 2 ms. Runs:

- ``nominal``: controller model matched to the plant, null initial pressures.
- ``cgain_0.6``, ``cgain_1.4``: the TRUE plant's C_gain scaled 0.6x / 1.4x (through its valve
  flow gain) while the controller keeps the nominal model: the paper's +-40 % claim.
- ``no_friction_compensation``: eq. 21 without the observer's friction estimate (Fig. 8).
- ``p0_tank``, ``p0_supply``, ``p0_cap_high``, ``p0_rod_high``: different initial chamber
  pressures (paper conclusion: "no degradation in control performance").

Outputs, as one set owned by this run (staged, then moved into place; a directory holding
another run's outputs needs ``--overwrite``), under ``--out`` (default
``runs/paper_simulation/<axis>/``): PNG figures, ``metrics.json``, ``metrics.md`` and, with
``--save-trajectories``, ``trajectories.npz`` and ``trajectory_<run>.csv`` (one per run,
:meth:`jaxhydro.Trajectory.to_csv`: ``t [s],position [m],...``). The terminal summary gives
each run's RMS position error in micrometres beside its ratio to the nominal run's. Usage::

    python -m experiments.paper_simulation --axis bucket [--gains gains.json] [--out DIR]
        [--overwrite]
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import io
import json
import math
import sys
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)  # float64: the position errors are micrometres

import equinox as eqx  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jaxhydro as jh  # noqa: E402
from jaxhydro.io._cli import HelpFormatter, Progress, check_memory, sweep_memory_bytes  # noqa: E402
from jaxhydro.io._files import OutputDir, atomic_write_bytes  # noqa: E402

from . import _plotting as plotting  # noqa: E402

METRIC_START_S = 1.0  # metrics skip the initial transient (SimulationOptions.metric_start)
CGAIN_SCALES = (0.6, 1.4)
CGAIN_RATIO_TARGET = 1.5  # the issue: C_gain +-40 % may raise the RMS error at most 1.5x
NOMINAL_RMS_LIMIT_M = 1e-3  # the issue: nominal RMS position error <= 1 mm
# Initial chamber pressures as fractions of (p1, p2) between tank (0) and supply (1).
INITIAL_PRESSURE_CASES = {
    "p0_tank": (0.0, 0.0),
    "p0_supply": (1.0, 1.0),
    "p0_cap_high": (0.8, 0.2),
    "p0_rod_high": (0.2, 0.8),
}
FIGURES = (
    "force_tracking.png",
    "position_tracking.png",
    "control_voltage.png",
    "friction_compensation.png",
    "cgain_robustness.png",
    "initial_pressures.png",
)
RUN_KEYS = (
    *jh.loop.METRIC_NAMES,
    "max_position_error_first_second_m",
    "rms_ratio_vs_nominal",
    "status",
    "description",
)
TRAJECTORY_FIELDS = (
    "t",
    "position",
    "reference",
    "velocity",
    "p_cap",
    "p_rod",
    "force",
    "force_desired",
    "force_desired_rate",
    "u",
    "friction_hat",
)


@dataclasses.dataclass(frozen=True)
class Run:
    """One closed-loop run: the true plant, its initial pressures and the static options."""

    name: str
    description: str
    plant: jh.PlantParams
    initial_pressures: tuple
    options: jh.SimulationOptions


def _f64(tree):
    # Strong float64 leaves everywhere, so runs that differ only in values share one trace
    # (Python floats are weakly typed and would compile a second time).
    return jax.tree.map(lambda x: jnp.asarray(x, jnp.float64), tree)


def build_runs(plant: jh.PlantParams, duration: float) -> list[Run]:
    """The Section V runs for one axis (see the module docstring)."""
    opts = jh.SimulationOptions(duration=duration, metric_start=METRIC_START_S)
    opts_off = dataclasses.replace(opts, friction_compensation=False)
    null = jh.plant.null_pressures(plant)
    ps, pt = float(plant.supply_pressure), float(plant.tank_pressure)
    runs = [Run("nominal", "matched model, null initial pressures", plant, null, opts)]
    for scale in CGAIN_SCALES:
        true_plant = eqx.tree_at(lambda p: p.valve_flow_gain, plant, plant.valve_flow_gain * scale)
        runs.append(
            Run(
                f"cgain_{scale:g}",
                f"true C_gain = {scale:g} x the controller's nominal C_gain_hat",
                true_plant,
                null,
                opts,
            )
        )
    runs.append(
        Run(
            "no_friction_compensation",
            "eq. 21 without the observer's friction estimate (paper Fig. 8)",
            plant,
            null,
            opts_off,
        )
    )
    for name, (f1, f2) in INITIAL_PRESSURE_CASES.items():
        p1, p2 = pt + f1 * (ps - pt), pt + f2 * (ps - pt)
        desc = f"p1(0) = {p1 / 1e6:g} MPa, p2(0) = {p2 / 1e6:g} MPa (P_S = {ps / 1e6:g} MPa)"
        runs.append(Run(name, desc, plant, (p1, p2), opts))
    return runs


def simulate_runs(runs: list[Run], gains: jh.Gains, model: jh.NominalModel, *, progress=True):
    """Simulate every run; ``simulate`` is compiled once per distinct SimulationOptions.

    All compilations happen first (a "compiling" phase of the progress report), so that the
    progress rate and ETA count only the simulations.
    """
    compiled = {}
    results = {}
    gains, model = _f64(gains), _f64(model)
    bar = Progress(len(runs), "paper simulation", "run", enabled=progress)
    args = {run.name: (_f64(run.plant), _f64(tuple(run.initial_pressures))) for run in runs}
    for run in runs:
        if run.options not in compiled:
            plant, p0 = args[run.name]
            compiled[run.options] = (
                jax.jit(functools.partial(jh.simulate, options=run.options, save_trajectory=True))
                .lower(plant, gains, model, initial_pressures=p0)
                .compile()
            )
    bar.compiled()
    with bar:
        for run in runs:
            plant, p0 = args[run.name]
            result = compiled[run.options](plant, gains, model, initial_pressures=p0)
            results[run.name] = jax.block_until_ready(result)
            bar.update()
    return results, len(compiled)


def _finite_or_none(x: float):
    x = float(x)
    return x if math.isfinite(x) else None


def run_metrics(result: jh.SimulationResult, run: Run) -> dict:
    """Streaming metrics of one run, its status, and the transient before metric_start."""
    out = {k: _finite_or_none(v) for k, v in result.metrics.to_dict().items()}
    traj = result.trajectory
    t = np.asarray(traj.t)
    err = np.abs(np.asarray(traj.position) - np.asarray(traj.reference))
    out["max_position_error_first_second_m"] = _finite_or_none(
        np.max(err[t < run.options.metric_start])
    )
    out["status"] = jh.loop.status_message(int(result.status))
    out["status_code"] = int(result.status)
    out["description"] = run.description
    return out


def _ratio(num, den):
    if num is None or den is None or den <= 0:
        return None
    return num / den


def summarise(runs, results, gains, model, plant, design, gains_source, axis, duration) -> dict:
    """Everything that goes into metrics.json."""
    per_run = {run.name: run_metrics(results[run.name], run) for run in runs}
    nominal_rms = per_run["nominal"]["rms_position_error_m"]
    for entry in per_run.values():
        entry["rms_ratio_vs_nominal"] = _ratio(entry["rms_position_error_m"], nominal_rms)
    ratios = {
        f"cgain_{s:g}_rms_ratio_vs_nominal": per_run[f"cgain_{s:g}"]["rms_ratio_vs_nominal"]
        for s in CGAIN_SCALES
    }
    ratios["friction_off_on_rms_ratio"] = per_run["no_friction_compensation"][
        "rms_ratio_vs_nominal"
    ]
    worst_cgain = max((r for k, r in ratios.items() if k.startswith("cgain")), default=None)
    checks = {
        "nominal_rms_limit_m": NOMINAL_RMS_LIMIT_M,
        "nominal_rms_within_limit": bool(
            nominal_rms is not None and nominal_rms <= NOMINAL_RMS_LIMIT_M
        ),
        "cgain_rms_ratio_target": CGAIN_RATIO_TARGET,
        "cgain_within_target": bool(worst_cgain is not None and worst_cgain < CGAIN_RATIO_TARGET),
        # Without compensation, Coulomb friction F_c is resisted only by the position loop's
        # stiffness k_p (eq. 22), so the error while moving is about F_c / k_p.
        "friction_off_expected_error_m": float(plant.coulomb_friction) / float(gains.k_p),
        "all_runs_ok": all(e["status_code"] == jh.RESULTS.ok for e in per_run.values()),
    }
    nominal_traj = results["nominal"].trajectory
    sliding = jh.control.check_sliding_condition(gains, nominal_traj, model)
    stroke = float(plant.stroke)
    return {
        "axis": axis,
        "duration_s": duration,
        "control_period_s": runs[0].options.control_period,
        "metric_start_s": runs[0].options.metric_start,
        "reference": {
            "formula": "y_d = L/2 + 0.4 L sin(0.1 pi t)",
            "center_m": 0.5 * stroke,
            "amplitude_m": 0.4 * stroke,
            "period_s": 20.0,
        },
        "gains_source": gains_source,
        "gains": jh.control.gains_to_dict(gains),
        "design_report": design,
        "sliding_condition_eq19": sliding,
        "runs": per_run,
        "ratios": ratios,
        "checks": checks,
    }


def _fmt(x, scale=1.0, spec=".4g"):
    return "n/a" if x is None else format(x / scale, spec)


def ratio_lines(summary: dict) -> list[str]:
    """The ratios and checks, each with the absolute values it is computed from and what it
    means (shared by ``metrics.md`` and the terminal summary)."""
    runs, c = summary["runs"], summary["checks"]
    nominal = runs["nominal"]["rms_position_error_m"]
    um = 1e-6
    lines = [
        f"nominal run: RMS position error {_fmt(nominal, um)} um (after t = "
        f"{summary['metric_start_s']:g} s); within the {c['nominal_rms_limit_m'] * 1e3:g} mm "
        f"limit: {'yes' if c['nominal_rms_within_limit'] else 'no'}",
    ]
    for scale in CGAIN_SCALES:
        r = runs[f"cgain_{scale:g}"]
        lines.append(
            f"true C_gain = {scale:g} x the controller's C_gain_hat: RMS position error "
            f"{_fmt(r['rms_position_error_m'], um)} um = {_fmt(r['rms_ratio_vs_nominal'])} x "
            f"the nominal run's {_fmt(nominal, um)} um (ratio = this run's RMS error / the "
            "nominal run's)"
        )
    worst = max(
        (runs[f"cgain_{s:g}"]["rms_ratio_vs_nominal"] or math.inf for s in CGAIN_SCALES),
        default=math.inf,
    )
    lines.append(
        f"C_gain +-40 % target: both ratios < {c['cgain_rms_ratio_target']:g} (the paper's "
        f"robustness claim): {'met' if c['cgain_within_target'] else 'not met'} (largest "
        f"ratio {_fmt(worst if math.isfinite(worst) else None)})"
    )
    off = runs["no_friction_compensation"]
    lines.append(
        f"friction compensation off: RMS position error {_fmt(off['rms_position_error_m'], um)} "
        f"um = {_fmt(off['rms_ratio_vs_nominal'])} x the nominal run's; expected error while "
        f"moving F_c / k_p = {_fmt(c['friction_off_expected_error_m'], um)} um"
    )
    lines.append(f"all runs ok: {'yes' if c['all_runs_ok'] else 'no'}")
    return lines


def metrics_markdown(summary: dict) -> str:
    """The metrics as a markdown report (one table row per run)."""
    s = summary
    lines = [
        f"# Paper simulation (Section V): {s['axis']} axis",
        "",
        f"Reference {s['reference']['formula']} over {s['duration_s']:g} s, controller period "
        f"{s['control_period_s'] * 1e3:g} ms; metrics after t = {s['metric_start_s']:g} s. "
        f"Gains: {s['gains_source']}.",
        "",
        "| run | status | RMS e [mm] | max e [mm] | max e, t < 1 s [mm] | RMS F - F_d [N] "
        "| steady-state e [mm] | saturation | TV(u) [V] | RMS / nominal |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, r in s["runs"].items():
        lines.append(
            f"| {name} | {r['status']} | {_fmt(r['rms_position_error_m'], 1e-3)} "
            f"| {_fmt(r['max_position_error_m'], 1e-3)} "
            f"| {_fmt(r['max_position_error_first_second_m'], 1e-3)} "
            f"| {_fmt(r['rms_force_error_N'])} | {_fmt(r['steady_state_error_m'], 1e-3)} "
            f"| {_fmt(r['saturation_fraction'], spec='.3f')} "
            f"| {_fmt(r['control_total_variation_V'])} | {_fmt(r['rms_ratio_vs_nominal'])} |"
        )
    lines += ["", "## Ratios and checks", ""]
    lines += [f"- {line}" for line in ratio_lines(s)]
    sc = s["sliding_condition_eq19"]
    lines += [
        "",
        "## Sliding condition (eq. 19) on the nominal trajectory",
        "",
        f"K = {sc['K']:.4g} N/s, largest required K = {sc['K_required_max']:.4g} N/s, "
        f"satisfied at {100 * sc['satisfied_fraction']:.1f} % of samples "
        f"(satisfied everywhere: {sc['satisfied']}).",
        "",
        "## Gains",
        "",
        "| gain | value |",
        "|---|---|",
    ]
    lines += [f"| {k} | {v:.6g} |" for k, v in s["gains"].items()]
    runs_desc = ["", "## Runs", ""]
    runs_desc += [f"- `{name}`: {r['description']}" for name, r in s["runs"].items()]
    return "\n".join(lines + runs_desc) + "\n"


def write_trajectories(path: Path, results: dict) -> None:
    """``trajectories.npz`` with one array per ``{run}__{field}`` (SI units)."""
    arrays = {
        f"{name}__{field}": np.asarray(getattr(res.trajectory, field))
        for name, res in results.items()
        for field in TRAJECTORY_FIELDS
    }
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    atomic_write_bytes(path, buf.getvalue())


def make_figures(out: Path, results: dict, plant: jh.PlantParams, axis: str) -> list[Path]:
    """The Section V figures (file names in ``FIGURES``)."""
    traj = {name: res.trajectory for name, res in results.items()}
    nominal = traj["nominal"]
    duration = float(np.asarray(nominal.t)[-1])
    after_start = (METRIC_START_S, math.inf)
    paths = []

    # The start transient dwarfs the tracking error: a third panel zooms on t >= metric start.
    fig, ax = plotting.new_figure(3, sharex=False)
    plotting.plot_force(ax[0], nominal)
    plotting.plot_force_error(ax[1], {"nominal": nominal})
    plotting.plot_force_error(ax[2], {"nominal": nominal}, t_window=after_start)
    ax[2].set_title(f"t >= {METRIC_START_S:g} s (after the start transient)", fontsize="small")
    paths.append(
        plotting.save_figure(
            fig, out / FIGURES[0], title=f"{axis}: force tracking, nominal (paper Fig. 2)"
        )
    )

    fig, ax = plotting.new_figure(3, sharex=False)
    plotting.plot_position(ax[0], nominal)
    plotting.plot_position_error(ax[1], {"nominal": nominal})
    plotting.plot_position_error(ax[2], {"nominal": nominal}, t_window=after_start)
    ax[2].set_title(f"t >= {METRIC_START_S:g} s (after the start transient)", fontsize="small")
    paths.append(
        plotting.save_figure(
            fig, out / FIGURES[1], title=f"{axis}: position tracking and error (paper Fig. 3)"
        )
    )

    fig, ax = plotting.new_figure(1, height=3.0)
    plotting.plot_voltage(ax[0], {"nominal": nominal}, max_voltage=float(plant.max_voltage))
    paths.append(
        plotting.save_figure(fig, out / FIGURES[2], title=f"{axis}: control voltage, nominal")
    )

    fig, ax = plotting.new_figure(2)
    friction_runs = {
        "compensation on (nominal)": nominal,
        "compensation off": traj["no_friction_compensation"],
    }
    plotting.plot_position_error(ax[0], friction_runs)

    def true_friction(tr):
        # What the observer's Ff_hat estimates: friction except the modelled w v, plus load.
        return np.asarray(jh.plant.friction_force(jnp.asarray(tr.velocity), plant)) + float(
            plant.external_load
        )

    plotting.plot_series(
        ax[1],
        {"true Coulomb friction + load": nominal},
        true_friction,
        ylabel="friction + load [N]\n(excl. viscous $w v$)",
    )
    plotting.plot_series(
        ax[1],
        {"observer estimate $\\hat F_f$": nominal},
        lambda tr: tr.friction_hat,
        ylabel="friction + load [N]\n(excl. viscous $w v$)",
        style="--",
    )
    ax[1].set_title("nominal run: observer friction estimate (eqs. 23-25)", fontsize="small")
    paths.append(
        plotting.save_figure(
            fig, out / FIGURES[3], title=f"{axis}: friction compensation on vs off (cf. Fig. 8)"
        )
    )

    fig, ax = plotting.new_figure(3)
    cgain_runs = {"nominal (C_gain = C_gain_hat)": nominal}
    for s in CGAIN_SCALES:
        cgain_runs[f"true C_gain = {s:g} x C_gain_hat"] = traj[f"cgain_{s:g}"]
    plotting.plot_position_error(ax[0], cgain_runs, t_window=after_start)
    plotting.plot_force_error(ax[1], cgain_runs, t_window=after_start)
    plotting.plot_voltage(
        ax[2], cgain_runs, max_voltage=float(plant.max_voltage), t_window=after_start
    )
    ax[0].set_title(f"t >= {METRIC_START_S:g} s (after the start transient)", fontsize="small")
    paths.append(
        plotting.save_figure(
            fig, out / FIGURES[4], title=f"{axis}: robustness to the true valve gain C_gain"
        )
    )

    fig, ax = plotting.new_figure(3, sharex=False)
    p0_runs = {"nominal (null pressures)": nominal}
    p0_runs.update({name: traj[name] for name in INITIAL_PRESSURE_CASES})
    early = (0.0, min(0.6 * METRIC_START_S, duration))
    plotting.plot_position_error(ax[0], p0_runs, t_window=early)
    ax[0].set_title(f"start transient, t <= {early[1]:g} s", fontsize="small")
    plotting.plot_pressures(ax[1], p0_runs, t_window=early, label_runs=False)
    plotting.plot_position_error(ax[2], p0_runs, t_window=after_start)
    ax[2].set_title(f"after the transient, t >= {METRIC_START_S:g} s", fontsize="small")
    paths.append(
        plotting.save_figure(fig, out / FIGURES[5], title=f"{axis}: initial chamber pressures")
    )
    return paths


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m experiments.paper_simulation",
        description="Reproduce the paper's Section V simulation study for one axis: nominal "
        "run, true C_gain 0.6x and 1.4x, friction compensation off, four initial chamber "
        "pressures; figures and metrics in the output directory.",
        formatter_class=HelpFormatter,
    )
    p.add_argument("--axis", choices=jh.AXES, default="bucket", help="axis")
    p.add_argument(
        "--gains",
        type=Path,
        default=None,
        metavar="FILE",
        help="gains JSON, a flat {name: value} object; default: design-rule gains",
    )
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        metavar="DIR",
        help="output directory, owned by this run; default: runs/paper_simulation/<axis>",
    )
    p.add_argument(
        "--overwrite", action="store_true", help="replace the outputs of a previous run in --out"
    )
    p.add_argument(
        "--duration",
        type=float,
        default=20.0,
        help="simulated time [s], > 1 (20 s = one reference period)",
    )
    p.add_argument(
        "--save-trajectories",
        action="store_true",
        help="also write trajectories.npz and one trajectory_<run>.csv per run",
    )
    p.add_argument("--no-progress", action="store_true", help="hide the progress report")
    return p


def _load_gains(parser, path: Path) -> jh.Gains:
    try:
        return jh.load_gains(path)
    except ValueError as err:
        parser.error(f"--gains {err}")


def main(argv: list[str] | None = None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    # Fast XLA CPU options (whole scan as one kernel, a device per core) before JAX starts.
    jh.configure_cpu(devices="auto", warn_if_started=False)
    # Every user error is refused here, before any simulation (exit status 2, one line).
    if not (math.isfinite(args.duration) and args.duration > METRIC_START_S):
        parser.error(
            f"--duration: must be a finite number > {METRIC_START_S:g} s "
            f"(metrics skip the first {METRIC_START_S:g} s), got {args.duration!r}"
        )
    out = args.out if args.out is not None else Path("runs/paper_simulation") / args.axis
    plant = jh.load_axis(args.axis)
    model = jh.NominalModel.from_plant(plant)
    gains = None if args.gains is None else _load_gains(parser, args.gains)
    try:
        runs = build_runs(plant, args.duration)
    except ValueError as err:
        parser.error(f"--duration: {err}")
    num_steps = runs[0].options.num_steps
    try:
        check_memory(
            sweep_memory_bytes(len(runs), num_steps, trajectories=len(runs)),
            f"--duration {args.duration:g} s ({num_steps} control steps x {len(runs)} runs "
            "with trajectories)",
        )
    except ValueError as err:
        parser.error(str(err))
    command = "python -m experiments.paper_simulation " + " ".join(
        sys.argv[1:] if argv is None else argv
    )
    try:
        outdir = OutputDir(out, command, overwrite=args.overwrite)
    except ValueError as err:
        parser.error(str(err))

    with outdir:
        # Gains are designed for the full 20 s period whatever --duration is, so short runs
        # use the same controller as the full experiment.
        design = None
        if gains is None:
            report = jh.control.design_report(plant, model)
            gains = report.pop("gains")
            design = {k: float(v) for k, v in report.items()}
            gains_source = "design rules (jaxhydro.design_gains)"
        else:
            gains_source = f"file {args.gains}"
        gains = _f64(gains)

        results, n_compiled = simulate_runs(runs, gains, model, progress=not args.no_progress)
        summary = summarise(
            runs, results, gains, _f64(model), plant, design, gains_source, args.axis, args.duration
        )
        summary["distinct_compilations"] = n_compiled

        make_figures(outdir.staging, results, plant, args.axis)
        text = json.dumps(summary, indent=2, allow_nan=False) + "\n"
        atomic_write_bytes(outdir.file("metrics.json"), text.encode())
        atomic_write_bytes(outdir.file("metrics.md"), metrics_markdown(summary).encode())
        if args.save_trajectories:
            write_trajectories(outdir.file("trajectories.npz"), results)
            for name, res in results.items():  # and one CSV per run, header with units
                res.trajectory.to_csv(outdir.file(f"trajectory_{name}.csv"))
        outdir.commit()

    print(f"wrote {out} (metrics.md, metrics.json, {len(FIGURES)} figures)")
    print(
        f"{args.axis}: RMS position error [um] after t = {METRIC_START_S:g} s of each run, and "
        "its ratio to the nominal run's (1 = as good as nominal):"
    )
    for name, entry in summary["runs"].items():
        print(
            f"  {name:<26} {_fmt(entry['rms_position_error_m'], 1e-6):>10} um   "
            f"ratio {_fmt(entry['rms_ratio_vs_nominal'])}   {entry['status']}"
        )
    for line in ratio_lines(summary)[1:]:
        if not line.startswith("true C_gain"):
            print(line)
    failed = [n for n, e in summary["runs"].items() if e["status_code"] != jh.RESULTS.ok]
    if failed:
        print(f"runs with a non-ok status: {', '.join(failed)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())

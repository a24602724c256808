"""Robustness sweep of one axis over thousands of uncertain true plants.

Samples ``--samples`` true plants around the axis's nominal parameters from an uncertainty
model (default :func:`jaxhydro.default_uncertainty`, or ``--config`` TOML), simulates them all
with the same gains and the controller's nominal model in one chunked, vmapped, jit-compiled
sweep (:func:`jaxhydro.run_sweep`; sharded over all JAX devices when there are several), and
writes, as one set owned by this run (staged, then moved into place; a directory holding
another run's outputs needs ``--overwrite``), under ``--out`` (default
``runs/robustness/<axis>/``):

- ``report.md``: the statistics in absolute units (mean, median, p95, p99, max and CVaR90,
  the mean of the worst 10 %, of the RMS position error and the other metrics), the nominal
  plant's values, the worst samples, the uncertainty box and the plots;
- ``summary.json``: ``samples``, ``failed`` (count and reasons), and for each metric
  (rms_position_error_m, rms_force_error_N, saturation_fraction, ...) mean, p50, p95, p99,
  max and cvar90 over the successful samples; plus the configuration, the nominal run and
  the worst samples;
- ``samples.npz`` and ``samples.csv``: per-sample metrics, status and the sampled value of
  every uncertain quantity, in SI units (``mass [kg]``) beside the factor the plots show
  (``mass / nominal [1]``; initial pressures as a fraction of [P_T, P_S]);
- ``error_distribution.png`` (histogram and CDF), ``worst_trajectories.png`` (the worst
  samples re-simulated with their trajectories, against the nominal plant) and
  ``error_vs_parameters.png`` (error against each uncertain quantity).

User errors (a bad argument or file, an uncertainty box whose bounds give an invalid plant,
a run that would not fit in memory, an output directory that can not be written) are refused
before any simulation with a one-line message and exit status 2.

Usage::

    python -m experiments.robustness --axis bucket --samples 4096 [--config F] [--gains F]
        [--out DIR] [--overwrite] [--seed S] [--duration D] [--float32]

Both host CPU cores as two JAX devices (set before JAX starts)::

    XLA_FLAGS=--xla_force_host_platform_device_count=2 python -m experiments.robustness ...
"""

from __future__ import annotations

import argparse
import io
import json
import math
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)  # float64 unless --float32 casts the batch

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jaxhydro as jh  # noqa: E402
from jaxhydro.batch._uncertainty import check_uncertainty_bounds  # noqa: E402
from jaxhydro.io._cli import HelpFormatter, check_memory, count_arg, sweep_memory_bytes  # noqa: E402
from jaxhydro.io._files import OutputDir, atomic_write_bytes, atomic_write_text  # noqa: E402
from jaxhydro.plant._params import UNITS as PLANT_UNITS  # noqa: E402

from . import _plotting as plotting  # noqa: E402

SUMMARY_NAME = "summary.json"
REPORT_NAME = "report.md"
SAMPLES_NPZ = "samples.npz"
SAMPLES_CSV = "samples.csv"
FIGURES = ("error_distribution.png", "worst_trajectories.png", "error_vs_parameters.png")
METRIC_START_S = 1.0


def _json_safe(x):
    if isinstance(x, dict):
        return {k: _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    return x


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m experiments.robustness",
        description="Robustness sweep of one axis over sampled uncertain true plants: the same "
        "gains and nominal controller model on every plant; statistics, report and plots in "
        "the output directory.",
        formatter_class=HelpFormatter,
    )
    p.add_argument("--axis", choices=jh.AXES, default="bucket", help="axis")
    p.add_argument(
        "--samples", type=count_arg, default=4096, help="number of sampled plants (e.g. 4096, 1e4)"
    )
    p.add_argument(
        "--config",
        type=Path,
        default=None,
        metavar="FILE",
        help="uncertainty TOML ([uncertainty.<quantity>] tables); default: the axis's box",
    )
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
        help="output directory, owned by this run; default: runs/robustness/<axis>",
    )
    p.add_argument(
        "--overwrite", action="store_true", help="replace the outputs of a previous run in --out"
    )
    p.add_argument("--seed", type=int, default=0, help="PRNG seed of the samples")
    p.add_argument("--duration", type=float, default=20.0, help="simulated time [s], > 1")
    p.add_argument(
        "--float32",
        action="store_true",
        help="simulate in float32 (the same float64-sampled plants, cast)",
    )
    p.add_argument(
        "--chunk-size",
        type=count_arg,
        default=None,
        help="samples per compiled call; default: sized to the horizon",
    )
    p.add_argument(
        "--single-device",
        action="store_true",
        help="do not shard over several JAX devices even when there are",
    )
    p.add_argument("--worst", type=int, default=5, help="worst samples re-simulated and plotted")
    p.add_argument("--no-progress", action="store_true", help="hide the progress report")
    return p


def _load_gains(parser, path: Path) -> jh.Gains:
    try:
        return jh.load_gains(path)
    except ValueError as err:
        parser.error(f"--gains {err}")


def sampled_table(scenarios: jh.Scenarios, uncertainty: jh.UncertaintyModel) -> dict:
    """Sampled value of every uncertain quantity [N], SI units."""
    return {k: np.asarray(v, np.float64) for k, v in scenarios.values(uncertainty.names).items()}


def _factor_columns(table: dict, nominal_plant, scenarios) -> dict[str, np.ndarray]:
    """What the plots show beside each absolute value: plant quantities as factors on the
    nominal value, initial pressures as fractions of each sample's [P_T, P_S]."""
    out = {}
    pt = np.asarray(scenarios.plant.tank_pressure, np.float64)
    ps = np.asarray(scenarios.plant.supply_pressure, np.float64)
    for name, x in table.items():
        if name in ("initial_pressure_cap", "initial_pressure_rod"):
            out[f"{name} / (P_S - P_T) [1]"] = (x - pt) / (ps - pt)
        else:
            nominal = float(getattr(nominal_plant, name))
            factor = x / nominal if nominal != 0 else np.full_like(x, np.nan)
            out[f"{name} / nominal [1]"] = factor
    return out


def _unit(name: str) -> str:
    return "Pa" if name.startswith("initial_pressure") else PLANT_UNITS[name]


def write_samples(outdir: OutputDir, result: jh.SweepResult, table: dict, factors: dict) -> None:
    """``samples.npz`` (arrays, SI) and ``samples.csv``: per-sample status, metrics, and each
    uncertain quantity's absolute value [SI unit] beside its factor on the nominal value."""
    metrics = {k: np.asarray(getattr(result.metrics, k), np.float64) for k in jh.loop.METRIC_NAMES}
    reasons = np.asarray(result.failure_reasons())
    status = np.asarray(result.status)
    buf = io.BytesIO()
    np.savez(
        buf,
        index=np.arange(result.size),
        status=status,
        reason=reasons,
        **metrics,
        **{f"param_{k}": v for k, v in table.items()},
    )
    atomic_write_bytes(outdir.file(SAMPLES_NPZ), buf.getvalue())
    columns = {f"{k} [{_unit(k)}]": v for k, v in table.items()}
    factor_of = dict(zip(table, factors.values(), strict=True))
    cells = {}
    for (label, v), name in zip(columns.items(), table, strict=True):
        cells[label] = v
        factor_label = next(k for k in factors if k.startswith(f"{name} /"))
        cells[factor_label] = factor_of[name]
    header = ["index", "status", "reason", *metrics, *cells]
    lines = [",".join(header)]
    for i in range(result.size):
        row = [str(i), str(int(status[i])), reasons[i]]
        row += [repr(float(metrics[k][i])) for k in metrics]
        row += [repr(float(c[i])) for c in cells.values()]
        lines.append(",".join(row))
    atomic_write_bytes(outdir.file(SAMPLES_CSV), ("\n".join(lines) + "\n").encode())


def worst_indices(result: jh.SweepResult, k: int, metric="rms_position_error_m") -> np.ndarray:
    """The ``k`` successful samples with the largest ``metric``, worst first."""
    ok = np.flatnonzero(result.ok)
    values = np.asarray(getattr(result.metrics, metric))[ok]
    return ok[np.argsort(values)[::-1][:k]]


def resimulate(scenarios, indices, gains, model, options):
    """Nominal plant (first) and the given samples, with trajectories, in one vmapped call."""
    nominal = jh.batch.nominal_scenario(scenarios.nominal).astype(jh.batch.sweep_dtype(scenarios))
    batch = nominal.concatenate(scenarios.take(jnp.asarray(indices, int)))
    return jax.jit(
        lambda b, g: jh.batch.simulate_scenarios(b, g, model, options=options, save_trajectory=True)
    )(batch, gains)


def _trajectory(result, i):
    return jax.tree.map(lambda x: np.asarray(x[i]), result.trajectory)


_DISPLAY_UNITS = {  # absolute quantities: (scale, unit) for the scatter axes
    "initial_pressure_cap": (1e6, "MPa"),
    "initial_pressure_rod": (1e6, "MPa"),
    "supply_pressure": (1e6, "MPa"),
    "pressure_noise_std": (1e3, "kPa rms"),
    "spool_time_constant": (1e-3, "ms"),
    "bulk_modulus": (1e9, "GPa"),
}


def _display(name, x, spec, nominal_plant):
    if spec.mode == "relative":
        return x / float(getattr(nominal_plant, name)), f"{name} / nominal"
    scale, unit = _DISPLAY_UNITS.get(name, (1.0, "SI"))
    return x / scale, f"{name} [{unit}]"


def make_figures(out, result, table, nominal_plant, uncertainty, worst, trajectories, axis):
    plt = plotting.plt
    ok = result.ok
    rms = np.asarray(result.metrics.rms_position_error_m)
    force = np.asarray(result.metrics.rms_force_error_N)
    nominal_rms = float(np.asarray(trajectories.metrics.rms_position_error_m)[0])
    paths = []

    # 1. Error distribution: histogram (log bins) and empirical CDF, successful samples.
    fig, axes = plt.subplots(2, 2, figsize=(10, 6.5), squeeze=False)
    for col, (values, name, scale, unit, nom) in enumerate(
        (
            (rms[ok], "RMS position error", 1e-3, "mm", nominal_rms),
            (
                force[ok],
                "RMS force error",
                1.0,
                "N",
                float(np.asarray(trajectories.metrics.rms_force_error_N)[0]),
            ),
        )
    ):
        v = values / scale
        hist, cdf = axes[0, col], axes[1, col]
        if v.size:
            lo, hi = max(np.min(v), 1e-12), max(np.max(v), 1e-12)
            bins = np.geomspace(lo, hi * 1.0001, 40) if hi > lo else 20
            hist.hist(v, bins=bins, color="C0", alpha=0.8)
            hist.set_xscale("log")
            s = np.sort(v)
            cdf.plot(s, np.arange(1, s.size + 1) / s.size, lw=1.2)
            cdf.set_xscale("log")
        for a in (hist, cdf):
            a.axvline(nom / scale, color="k", ls="--", lw=1.0, label="nominal plant")
            a.grid(True, alpha=0.3)
        hist.set_ylabel("samples")
        cdf.set_ylabel("fraction of samples")
        hist.set_xlabel(f"{name} [{unit}]")
        cdf.set_xlabel(f"{name} [{unit}]")
        hist.legend(fontsize="small")
    fig.suptitle(
        f"{axis}: {int(ok.sum())} successful of {result.size} samples ({int((~ok).sum())} failed)"
    )
    fig.tight_layout()
    paths.append(plotting.save_figure(fig, out / FIGURES[0]))

    # 2. Worst trajectories against the nominal one.
    trajs = {"nominal": _trajectory(trajectories, 0)}
    for j, i in enumerate(worst):
        trajs[f"#{i} ({rms[i] * 1e3:.3g} mm)"] = _trajectory(trajectories, j + 1)
    fig, axes = plotting.new_figure(3, height=2.6, width=9.0)
    plotting.plot_position_error(axes[0], trajs)
    plotting.plot_force_error(axes[1], trajs)
    plotting.plot_voltage(axes[2], trajs, max_voltage=float(nominal_plant.max_voltage))
    paths.append(
        plotting.save_figure(
            fig, out / FIGURES[1], title=f"{axis}: worst samples by RMS position error"
        )
    )

    # 3. Error against each uncertain quantity (relative ones as ratio to nominal).
    names = list(table)
    cols = min(4, max(1, len(names)))
    rows = max(1, -(-len(names) // cols))
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 2.6 * rows), squeeze=False)
    for a in axes.flat[len(names) :]:
        a.set_visible(False)
    for a, name in zip(axes.flat, names, strict=False):
        x = table[name]
        spec = uncertainty[name]
        x, label = _display(name, x, spec, nominal_plant)
        size = 12 if result.size <= 200 else 3
        a.scatter(x[ok], rms[ok] / 1e-3, s=size, alpha=0.5, lw=0)
        if (~ok).any():
            ymin = np.min(rms[ok]) / 1e-3 if ok.any() else 1.0
            a.scatter(x[~ok], np.full((~ok).sum(), ymin), s=12, c="r", marker="x", label="failed")
            a.legend(fontsize="x-small")
        if ok.any() and np.min(rms[ok]) > 0:
            a.set_yscale("log")
        a.set_xlabel(label, fontsize="small")
        a.set_ylabel("RMS error [mm]", fontsize="small")
        a.grid(True, alpha=0.3)
    fig.suptitle(f"{axis}: RMS position error against each uncertain quantity")
    fig.tight_layout()
    paths.append(plotting.save_figure(fig, out / FIGURES[2]))
    return paths


# Metrics of the report and the terminal summary: (metric, display scale, unit, label).
REPORTED = (
    ("rms_position_error_m", 1e-3, "mm", "RMS position error"),
    ("max_position_error_m", 1e-3, "mm", "max position error"),
    ("rms_force_error_N", 1.0, "N", "RMS force error F - F_d"),
    ("saturation_fraction", 0.01, "%", "valve saturation (fraction of time)"),
)
STATS = ("mean", "p50", "p95", "p99", "max", "cvar90")


def _fmt(x, scale=1.0) -> str:
    return "-" if x is None else f"{x / scale:.4g}"


def report_markdown(summary: dict) -> str:
    """``report.md``: absolute statistics (with the CVaR90) of the sweep, configuration, plots."""
    c = summary["config"]
    nominal = summary["nominal"]
    lines = [
        f"# Robustness sweep: {c['axis']} axis",
        "",
        f"{summary['samples']} true plants sampled from the uncertainty box "
        f"({c['uncertainty_source']}), seed {c['seed']}, {c['duration_s']:g} s of the paper's "
        f"sinusoid, {c['dtype']}; gains: {c['gains_source']}; the controller keeps the nominal "
        "model. Statistics over the successful samples; failed samples (any status other than "
        "ok) are counted, never averaged in. CVaR90 is the mean of the worst 10 % of the "
        "samples, the quantity the tuner minimises.",
        "",
        f"Succeeded {summary['succeeded']}, failed {summary['failed']['count']}"
        + (
            " (" + ", ".join(f"{k}: {v}" for k, v in summary["failed"]["reasons"].items()) + ")"
            if summary["failed"]["count"]
            else ""
        )
        + ".",
        "",
        "| metric | nominal plant | mean | median | p95 | p99 | max | CVaR90 |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for metric, scale, unit, label in REPORTED:
        st = summary[metric]
        cells = [_fmt(st[k], scale) for k in STATS]
        lines.append(
            f"| {label} [{unit}] | {_fmt(nominal.get(metric), scale)} | " + " | ".join(cells) + " |"
        )
    rms = summary["rms_position_error_m"]
    if rms["cvar90"] is not None and nominal.get("rms_position_error_m"):
        lines += [
            "",
            f"CVaR90 / nominal RMS position error: "
            f"{rms['cvar90'] / nominal['rms_position_error_m']:.3g} (the mean RMS error of the "
            "worst 10 % of plants divided by the nominal plant's RMS error; 1 = no degradation).",
        ]
    lines += ["", "## Worst samples (RMS position error)", ""]
    if summary["worst"]:
        lines += ["| sample | RMS error [mm] | max error [mm] |", "|---|---|---|"]
        for w in summary["worst"]:
            lines.append(
                f"| {w['index']} | {_fmt(w['rms_position_error_m'], 1e-3)} "
                f"| {_fmt(w['max_position_error_m'], 1e-3)} |"
            )
    else:
        lines.append("none re-simulated (`--worst 0`)")
    lines += ["", "## Uncertainty box", "", "| quantity | distribution | mode | lo | hi |"]
    lines.append("|---|---|---|---|---|")
    for name, spec in c["uncertainty"].items():
        lines.append(
            f"| {name} | {spec['distribution']} | {spec['mode']} | {spec['lo']:g} "
            f"| {spec['hi']:g} |"
        )
    lines += ["", "## Plots", ""]
    lines += [f"![{name}]({name})" for name in FIGURES]
    lines += [
        "",
        "Per-sample values: `samples.csv` (absolute SI values beside the factors the plots show) "
        "and `samples.npz`; everything above in `summary.json`.",
    ]
    return "\n".join(lines) + "\n"


def terminal_summary(summary: dict, out: Path, sweep_s: float) -> list[str]:
    """The lines printed at the end: absolute values, the CVaR90, and any ratio explained."""
    nominal = summary["nominal"]
    lines = [
        f"wrote {out} ({REPORT_NAME}, {SUMMARY_NAME}, {SAMPLES_CSV}, {SAMPLES_NPZ}, "
        f"{len(FIGURES)} plots)",
        f"{summary['config']['axis']}: {summary['succeeded']}/{summary['samples']} samples ok, "
        f"{summary['failed']['count']} failed"
        + "".join(f", {n} {reason}" for reason, n in summary["failed"]["reasons"].items())
        + f"; sweep {sweep_s:.1f} s (including compilation)",
    ]
    for metric, scale, unit, label in REPORTED[:3]:
        st = summary[metric]
        if st["mean"] is None:
            continue
        lines.append(
            f"{label} [{unit}]: nominal plant {_fmt(nominal.get(metric), scale)}; samples "
            + ", ".join(
                f"{'median' if k == 'p50' else k} {_fmt(st[k], scale)}"
                for k in ("mean", "p50", "p95", "max")
            )
            + f", CVaR90 (mean of the worst 10 %) {_fmt(st['cvar90'], scale)}"
        )
    rms = summary["rms_position_error_m"]
    if rms["cvar90"] is not None and nominal.get("rms_position_error_m"):
        ratio = rms["cvar90"] / nominal["rms_position_error_m"]
        lines.append(
            f"CVaR90 / nominal RMS position error = {ratio:.3g} (the worst 10 % of plants track "
            f"{ratio:.3g} times worse than the nominal plant; 1 = no degradation)"
        )
    return lines


def main(argv: list[str] | None = None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    # Fast XLA CPU options (whole scan as one kernel, a device per core) before JAX starts.
    # Forward sweeps only (no gradient in this process): with XLA's multi-output fusion.
    jh.configure_cpu(devices="auto", multi_output_fusion=True, warn_if_started=False)
    # Every user error is checked here, before any work: arguments, files, the uncertainty
    # box at its bounds, the memory the run needs, and the output directory.
    if not (math.isfinite(args.duration) and args.duration > METRIC_START_S):
        parser.error(
            f"--duration: must be a finite number > {METRIC_START_S:g} s, got {args.duration!r}"
        )
    if args.worst < 0:
        parser.error(f"--worst: must be >= 0, got {args.worst}")
    out = args.out if args.out is not None else Path("runs/robustness") / args.axis
    try:
        uncertainty = (
            jh.default_uncertainty(args.axis)
            if args.config is None
            else jh.load_uncertainty(args.config)
        )
    except ValueError as err:
        parser.error(f"--config: {err}")
    plant = jh.load_axis(args.axis)
    try:
        check_uncertainty_bounds(plant, uncertainty)
    except ValueError as err:
        parser.error(f"--config: {args.config or 'default box'}: {err}")
    gains = None if args.gains is None else _load_gains(parser, args.gains)
    dtype = jnp.float32 if args.float32 else jnp.float64
    try:
        options = jh.SimulationOptions(duration=args.duration)
    except ValueError as err:
        parser.error(f"--duration: {err}")
    sharded = len(jax.devices()) > 1 and not args.single_device
    devices = len(jax.devices()) if sharded else 1
    try:
        check_memory(
            sweep_memory_bytes(
                args.samples,
                options.num_steps,
                np.dtype(dtype).itemsize,
                devices=devices * (1 if args.chunk_size is None else args.chunk_size),
                trajectories=min(args.worst, args.samples) + 1,
            ),
            f"--samples {args.samples} x --duration {args.duration:g} s "
            f"({options.num_steps} control steps)",
        )
    except ValueError as err:
        parser.error(str(err))
    command = "python -m experiments.robustness " + " ".join(sys.argv[1:] if argv is None else argv)
    try:
        outdir = OutputDir(out, command, overwrite=args.overwrite)
    except ValueError as err:
        parser.error(str(err))

    with outdir:
        if gains is None:  # after the user-error checks: the design rules simulate
            gains = jh.design_gains(plant)
        # Sample in float64 and cast: float32 and float64 runs see the same plants.
        try:
            scenarios = jh.sample_scenarios(
                jax.random.key(args.seed), plant, args.samples, uncertainty
            )
        except ValueError as err:
            parser.error(f"--config: sampled plants: {err}")
        scenarios = scenarios.astype(dtype)
        model = jh.batch.nominal_model(scenarios)

        t0 = time.perf_counter()
        result = jh.run_sweep(
            scenarios,
            gains,
            model,
            options=options,
            chunk_size=args.chunk_size,
            sharded=sharded,
            progress=not args.no_progress,
        )
        sweep_s = time.perf_counter() - t0
        summary = jh.summarize(result)
        table = sampled_table(scenarios, uncertainty)

        worst = worst_indices(result, args.worst)
        traj = resimulate(
            scenarios, worst, jax.tree.map(lambda x: jnp.asarray(x, dtype), gains), model, options
        )
        nominal_metrics = {
            k: float(np.asarray(getattr(traj.metrics, k))[0]) for k in jh.loop.METRIC_NAMES
        }
        summary["nominal"] = {
            "status": jh.loop.status_message(int(traj.status[0])),
            **nominal_metrics,
        }
        summary["worst"] = [
            {
                "index": int(i),
                **{
                    k: float(np.asarray(getattr(result.metrics, k))[i])
                    for k in jh.loop.METRIC_NAMES
                },
                "resimulated_rms_position_error_m": float(traj.metrics.rms_position_error_m[j + 1]),
                "parameters": {k: float(v[i]) for k, v in table.items()},
            }
            for j, i in enumerate(worst)
        ]
        fail_idx = np.flatnonzero(~result.ok)
        summary["failed"]["indices"] = [int(i) for i in fail_idx[:100]]
        summary["config"] = {
            "axis": args.axis,
            "samples": args.samples,
            "seed": args.seed,
            "duration_s": args.duration,
            "dtype": np.dtype(dtype).name,
            "devices": devices,
            "chunk_size": args.chunk_size,
            "uncertainty": uncertainty.to_dict(),
            "uncertainty_source": "default" if args.config is None else str(args.config),
            "gains": jh.control.gains_to_dict(gains),
            "gains_source": "design rules" if args.gains is None else str(args.gains),
            "controller_model": "NominalModel.from_plant(nominal plant)",
        }
        summary["timing"] = {"sweep_wall_s_including_compile": sweep_s}

        write_samples(outdir, result, table, _factor_columns(table, plant, scenarios))
        make_figures(outdir.staging, result, table, plant, uncertainty, worst, traj, args.axis)
        text = json.dumps(_json_safe(summary), indent=2, allow_nan=False) + "\n"
        atomic_write_bytes(outdir.file(SUMMARY_NAME), text.encode())
        atomic_write_text(outdir.file(REPORT_NAME), report_markdown(_json_safe(summary)))
        outdir.commit()

    print("\n".join(terminal_summary(_json_safe(summary), out, sweep_s)))
    if summary["failed"]["count"]:
        print(f"{summary['failed']['count']} samples failed", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())

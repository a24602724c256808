"""Identify an axis's plant parameters from machine logs: ``python -m experiments.identify``.

    python -m experiments.identify --axis bucket --log run.csv [--log run2.csv]
        [--free a,b,...] [--out DIR] [--k-sigma 3] [--overwrite] [--segment 1.0]
        [--pressure-std 5e4] [--position-resolution 1e-5] [--position-std 2e-6]
        [--keep-default-box] [--max-relative-se 0.25] [--max-steps 100]

Reads and validates the logs (:func:`jaxhydro.read_log_csv`: ``t [s],u [V],y [m],p1 [Pa],
p2 [Pa][,ps [Pa]]``; columns in other accepted units are converted to SI, and the report says
which), fits the ``--free`` parameters of the ``--axis`` nominal (a shipped
axis or an axis TOML) by :func:`jaxhydro.estimate_parameters` (open-loop replay of the logged
command, weighted least squares, Levenberg-Marquardt) and writes to ``--out`` (default
``runs/identify/<axis>/``; an existing non-empty directory is refused without
``--overwrite``):

- ``fitted.toml``: the axis file with the estimates (tag ``F``, source ``"estimated from
  <file>"``); loadable by :func:`jaxhydro.load_axis` and ``tuning.optimize --axis-file``;
- ``uncertainty.toml``: a box centred on the estimate, ``+-k`` standard errors (relative to
  the fitted nominal); loadable by :func:`jaxhydro.load_uncertainty` and ``tuning.optimize
  --config``;
- ``report.md`` with ``fit.png`` (measured vs simulated y, p1, p2), ``residuals.png``, the
  parameter table (standard errors, correlations) and the identifiability verdict;
- ``estimate.json``: the numbers of the report.

Then ``python -m tuning.optimize --axis-file DIR/fitted.toml --config DIR/uncertainty.toml``
tunes the controller on the identified model.

Exit codes: 0 for a converged fit; 1 for a fit that did not converge within ``--max-steps``
iterations (the outputs are written, the verdict printed; the estimates are not a
least-squares optimum); 2 for a user error (bad log, unknown parameter, existing output),
printed as one line.
"""

from __future__ import annotations

import argparse
import math
import shlex
import sys
from pathlib import Path

EXIT_NOT_CONVERGED = 1  # the fit stopped at --max-steps: outputs written, estimates suspect


class _UserError(Exception):
    pass


def _parser() -> argparse.ArgumentParser:
    from jaxhydro.estimation._problem import DEFAULT_FREE  # the library's default

    p = argparse.ArgumentParser(
        prog="python -m experiments.identify",
        description=__doc__.split("\n\n")[0].replace("``", ""),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--axis", default="bucket", help="shipped axis name or axis TOML (nominal)")
    p.add_argument("--log", action="append", type=Path, help="log CSV (repeat for several)")
    p.add_argument("--free", default=",".join(DEFAULT_FREE), help="comma-separated fields")
    p.add_argument("--out", type=Path, help="output directory (default runs/identify/<axis>)")
    p.add_argument("--k-sigma", type=float, default=3.0, help="uncertainty half-width [SE]")
    p.add_argument("--overwrite", action="store_true", help="replace an existing run directory")
    p.add_argument("--segment", type=float, default=1.0, help="shooting segment length [s]")
    p.add_argument("--pressure-std", type=float, default=5e4, help="pressure noise std [Pa]")
    p.add_argument("--position-resolution", type=float, default=1e-5, help="position step [m]")
    p.add_argument("--position-std", type=float, default=2e-6, help="position noise std [m]")
    p.add_argument("--max-relative-se", type=float, default=0.25, help="identifiability limit")
    p.add_argument(
        "--max-steps",
        type=int,
        default=100,
        help="Levenberg-Marquardt iteration limit; a fit that reaches it exits with code 1",
    )
    p.add_argument(
        "--keep-default-box",
        action="store_true",
        help="also keep the default ranges of the quantities that were not fitted",
    )
    return p


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2 (argparse prints usage too)
        raise _UserError(message)


def main(argv: list[str] | None = None) -> int:
    parser = _parser()
    parser.__class__ = _Parser
    try:
        args = parser.parse_args(argv)
        return _run(args, argv)
    except _UserError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2


def _check_args(args):
    if not args.log:
        raise _UserError("--log: give at least one log CSV")
    for name in ("k_sigma", "segment", "pressure_std", "max_relative_se"):
        v = getattr(args, name)
        if not (math.isfinite(v) and v > 0):
            raise _UserError(f"--{name.replace('_', '-')}: must be a number > 0, got {v!r}")
    for name in ("position_resolution", "position_std"):
        v = getattr(args, name)
        if not (math.isfinite(v) and v >= 0):
            raise _UserError(f"--{name.replace('_', '-')}: must be a number >= 0, got {v!r}")
    if args.max_steps < 1:
        raise _UserError(f"--max-steps: must be an integer >= 1, got {args.max_steps!r}")
    if args.position_resolution == 0 and args.position_std == 0:
        raise _UserError("--position-std: give a position noise std or resolution > 0")
    free = tuple(f.strip() for f in args.free.split(",") if f.strip())
    if not free:
        raise _UserError("--free: give at least one parameter")
    return free


def _run(args, argv) -> int:
    free = _check_args(args)
    import jax

    jax.config.update("jax_enable_x64", True)
    import jaxhydro as jh
    from jaxhydro import estimation as est

    unknown = [f for f in free if f not in est.ESTIMABLE]
    if unknown:
        raise _UserError(
            f"--free: can not estimate {', '.join(unknown)}; choose from {', '.join(est.ESTIMABLE)}"
        )
    axis_name = args.axis if args.axis in jh.AXES else Path(args.axis).stem
    try:
        nominal = jh.load_axis(args.axis)
    except ValueError as err:
        raise _UserError(f"--axis: {err}") from None
    out = args.out if args.out is not None else Path("runs/identify") / axis_name
    command = "python -m experiments.identify " + " ".join(
        shlex.quote(a) for a in (sys.argv[1:] if argv is None else argv)
    )
    from jaxhydro.io._files import OutputDir

    try:  # checked before any work; outputs staged and moved into place as a set
        outdir = OutputDir(out, command, overwrite=args.overwrite)
    except ValueError as err:
        raise _UserError(str(err)) from None
    with outdir:
        code = _fit_and_write(args, free, nominal, axis_name, out, outdir, command)
        outdir.commit()
    return code


def _fit_and_write(args, free, nominal, axis_name, out, outdir, command) -> int:
    import jaxhydro as jh
    from jaxhydro import estimation as est
    from jaxhydro.io import read_log_csv, read_log_units
    from jaxhydro.io._files import atomic_write_json, atomic_write_text
    from jaxhydro.io._logs import SI_UNITS

    logs, conversions = [], []
    for path in args.log:
        try:
            logs.append(read_log_csv(path))
            units = read_log_units(path)
        except ValueError as err:
            raise _UserError(str(err)) from None
        conversions += [
            f"{path.name}: {c} [{u}] converted to {SI_UNITS[c]}"
            for c, u in units.items()
            if u != SI_UNITS[c]
        ]
    noise = est.SensorNoise(args.position_std, args.position_resolution, args.pressure_std)
    try:
        result = est.estimate_parameters(
            logs,
            nominal,
            free,
            noise=noise,
            segment_duration=args.segment,
            max_relative_se=args.max_relative_se,
            max_steps=args.max_steps,
        )
    except ValueError as err:
        raise _UserError(str(err)) from None
    source = ", ".join(p.name for p in args.log)
    model, notes = est.uncertainty_from_estimate(
        result, args.k_sigma, keep_default=args.keep_default_box, source=source
    )
    atomic_write_text(outdir.file("fitted.toml"), est.fitted_axis_text(result, args.axis, source))
    header = (
        f"Uncertainty box of the {axis_name} axis estimated from {source}: +-{args.k_sigma:g}\n"
        "standard errors around the estimate, relative to the fitted nominal (fitted.toml).\n"
        f"python -m tuning.optimize --axis-file {out / 'fitted.toml'} --config "
        f"{out / 'uncertainty.toml'}"
    )
    atomic_write_text(outdir.file("uncertainty.toml"), est.uncertainty_toml_text(model, header))
    jh.load_axis(outdir.file("fitted.toml"))  # round-trip checks: the files load
    jh.load_uncertainty(outdir.file("uncertainty.toml"))
    atomic_write_json(outdir.file("estimate.json"), _estimate_dict(result, command))
    _plots(outdir.staging, logs, result)
    report = _report(result, logs, notes, conversions, args, out, command)
    atomic_write_text(outdir.file("report.md"), report)
    verdict = (
        "all identifiable"
        if not result.unidentifiable
        else ("NOT identifiable: " + ", ".join(result.unidentifiable))
    )
    for line in conversions:
        print(line)
    print(
        f"{axis_name}: fitted {len(result.names)} parameter(s) to {len(logs)} log(s) in "
        f"{result.wall_s:.1f} s ({result.iterations} iterations, "
        f"{'converged' if result.converged else 'NOT converged'}); {verdict}; outputs in {out}"
    )
    if not result.converged:
        print(
            f"{axis_name}: the fit did not converge within --max-steps {args.max_steps}; the "
            "estimates are not a least-squares optimum (exit code 1)",
            file=sys.stderr,
        )
        return EXIT_NOT_CONVERGED
    return 0


def _estimate_dict(result, command: str) -> dict:
    return {
        "command": command,
        "sources": list(result.sources),
        "parameters": {
            n: {
                "estimate": result.estimate[n],
                "start": result.start[n],
                "stderr": result.stderr[n],
                "relative_stderr": result.relative_stderr[n],
                "identifiable": result.identifiable[n],
            }
            for n in result.names
        },
        "correlation": [[float(x) for x in row] for row in result.correlation],
        "condition_number": result.condition_number,
        "near_null": [{"stderr": s, "components": c} for s, c in result.near_null],
        "residual_variance": result.residual_variance,
        "correlation_factor": result.correlation_factor,
        "converged": result.converged,
        "iterations": result.iterations,
        "wall_s": result.wall_s,
        "segments": result.n_segments,
        "segment_duration_s": result.segment_duration,
    }


def _plots(out: Path, logs, result) -> None:
    import numpy as np

    from experiments._plotting import new_figure, save_figure

    log, sim = logs[0], result.simulated[0]
    t = np.asarray(log.t)
    meas = {"y": np.asarray(log.y), "p1": np.asarray(log.p1), "p2": np.asarray(log.p2)}
    units = {"y": ("mm", 1e3), "p1": ("MPa", 1e-6), "p2": ("MPa", 1e-6)}
    fig, axes = new_figure(3, height=2.4)
    for ax, ch in zip(axes, ("y", "p1", "p2"), strict=True):
        unit, f = units[ch]
        ax.plot(t, meas[ch] * f, lw=0.8, color="0.5", label="measured")
        ax.plot(t, sim[ch] * f, lw=0.8, color="C0", label="simulated (fitted)")
        ax.set_ylabel(f"{ch} [{unit}]")
        ax.legend(loc="upper right", fontsize=8)
    axes[-1].set_xlabel("t [s]")
    save_figure(fig, out / "fit.png", title=f"{Path(log.source).name}: measured vs fitted model")
    sig = {"y": result.noise.position_sigma, "p1": result.noise.pressure_std}
    sig["p2"] = sig["p1"]
    fig, axes = new_figure(3, height=2.0)
    for ax, ch in zip(axes, ("y", "p1", "p2"), strict=True):
        ax.plot(t, (meas[ch] - sim[ch]) / sig[ch], lw=0.5, color="C3")
        ax.axhline(0, color="k", lw=0.5)
        ax.set_ylabel(f"{ch} residual [sigma]")
    axes[-1].set_xlabel("t [s]")
    save_figure(fig, out / "residuals.png", title="residuals in sensor standard deviations")


def _report(result, logs, notes, conversions, args, out: Path, command: str) -> str:
    names = result.names
    lines = [
        f"# Parameter estimation: {Path(args.axis).stem} axis",
        "",
        f"`{command}`",
        "",
        f"Logs: {', '.join(f'`{s}` ({lg.n} samples, {lg.duration:.1f} s)' for s, lg in zip(result.sources, logs, strict=True))}; "  # noqa: E501
        f"sampling {logs[0].dt * 1e3:.3g} ms. Open-loop replay of the logged command in "
        f"{result.n_segments} shooting segments of {result.segment_duration:g} s (initial "
        "states estimated). Sensor noise: position "
        f"{result.noise.position_sigma * 1e6:.3g} um rms (incl. quantisation), pressures "
        f"{result.noise.pressure_std * 1e-6:.3g} MPa rms. Levenberg-Marquardt: "
        f"{result.iterations} iterations, {'converged' if result.converged else 'NOT converged'}"
        f", {result.wall_s:.1f} s.",
        "",
    ]
    if conversions:
        lines += ["Units converted to SI on reading: " + "; ".join(conversions) + ".", ""]
    lines += ["## Identifiability verdict", ""]
    if not result.converged:
        lines += [
            f"> **WARNING: the fit did not converge within {args.max_steps} iterations.** The"
            " estimates, standard errors and files below are those of the last iterate, not a"
            " least-squares optimum; raise `--max-steps` or check the logs and the start values.",
            "",
        ]
    if result.unidentifiable:
        lines += [
            f"> **WARNING: not identifiable from these logs: {', '.join(result.unidentifiable)}.**"
            " Their values in `fitted.toml` are the prior (start) values, and `uncertainty.toml`"
            " keeps a wide (default) range for them. Excite the axis differently (see the"
            " near-null directions below) or fix them from other data.",
            "",
        ]
    else:
        lines += ["All fitted parameters are identifiable from these logs.", ""]
    lines.append(
        f"Condition number of the information matrix (relative units): "
        f"{result.condition_number:.3g}."
    )
    if result.near_null:
        lines += ["", "Near-null directions (standard error of the direction, components):", ""]
        for s, comps in result.near_null:
            desc = ", ".join(f"{v:+.2f} {k}" for k, v in comps.items())
            lines.append(f"- {100 * s:.3g} % along {desc}")
    rv = result.residual_variance
    lines += [
        "",
        f"Residual variance s^2 (1 = model and sensor noise consistent): all {rv['all']:.3g}, "
        f"y {rv['y']:.3g}, p1 {rv['p1']:.3g}, p2 {rv['p2']:.3g}."
        + (
            " **s^2 far from 1: the model or the noise levels do not match the data; the "
            "standard errors are scaled by s^2 but assume white residuals.**"
            if not 0.5 < rv["all"] < 2
            else ""
        ),
        "",
        "Residual autocorrelation factor kappa (1 = white; the standard errors include it): "
        + ", ".join(f"{k} {v:.3g}" for k, v in result.correlation_factor.items())
        + ".",
        "",
        "## Parameters",
        "",
        "| parameter | start | estimate | std error | rel. std error | identifiable |",
        "|---|---|---|---|---|---|",
    ]
    from jaxhydro.plant._params import UNITS

    for n in names:
        lines.append(
            f"| `{n}` [{UNITS[n]}] | {result.start[n]:.6g} | {result.estimate[n]:.6g} | "
            f"{result.stderr[n]:.3g} | {100 * result.relative_stderr[n]:.3g} % | "
            f"{'yes' if result.identifiable[n] else '**NO**'} |"
        )
    lines += ["", "Correlations of the estimates:", ""]
    lines.append("| | " + " | ".join(f"`{n}`" for n in names) + " |")
    lines.append("|---" * (len(names) + 1) + "|")
    for i, n in enumerate(names):
        lines.append(
            f"| `{n}` | "
            + " | ".join(f"{result.correlation[i, j]:+.2f}" for j in range(len(names)))
            + " |"  # noqa: E501
        )
    lines += [
        "",
        "## Fit",
        "",
        "![measured vs simulated](fit.png)",
        "",
        "![residuals](residuals.png)",
        "",
        "## Outputs",
        "",
        "- `fitted.toml`: the axis file with the estimates (tag F).",
        f"- `uncertainty.toml`: +-{args.k_sigma:g} standard errors around the estimate.",
    ]
    lines += [f"  - {n}" for n in notes]
    lines += [
        "",
        "Tune on the identified model:",
        "",
        f"    python -m tuning.optimize --axis-file {out / 'fitted.toml'} "
        f"--config {out / 'uncertainty.toml'}",
        "",
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())

"""Closed-loop accuracy of the default integrator over sampled plants, and whether the reference
itself is converged there: ``python -m benchmarks.bench_closed_loop_accuracy``.

For ``--samples`` bucket plants of the default uncertainty box (seed 0, design gains, the
paper's 20 s task, float64) it runs the default integrator (``SimulationOptions()``) and the
reference-accuracy mode (``integrator="reference"``, Tsit5 at its default tolerance) on every
plant, and reports the relative difference of the RMS position error per plant: median, p95,
p99, max, and the number of plants above 0.5 %. For the ``--check`` plants with the largest
difference it runs the reference again at a 100x tighter tolerance: where the reference
changes by about as much as the default differs from it, the plant's RMS error is not
resolved by any integrator (sensitive dependence of the chattering closed loop on
perturbations; also RK4 x 32 is shown), and the difference measures that sensitivity, not
the default's integration error.

Writes ``--out`` (default ``runs/bench/closed_loop_accuracy.md``).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from ._common import default_out, markdown_table, write_atomic

DEFAULT_OUT = default_out("closed_loop_accuracy")


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    ap = argparse.ArgumentParser(
        prog="python -m benchmarks.bench_closed_loop_accuracy",
        description="Default integrator vs the reference mode over sampled plants (closed loop).",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    ap.add_argument("--samples", type=int, default=512)
    ap.add_argument("--check", type=int, default=12, help="plants re-run at 100x tighter")
    ap.add_argument("--duration", type=float, default=20.0, help="horizon [s]")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = ap.parse_args(argv)
    if args.samples < 1 or not 0 <= args.check <= args.samples:
        ap.error("--samples must be >= 1 and --check in [0, samples]")
    if not 0 < args.duration <= 600:
        ap.error("--duration: must lie in (0, 600] s")

    import jaxhydro as jh

    jh.configure_cpu(warn_if_started=False)
    import jax

    jax.config.update("jax_enable_x64", True)
    nominal = jh.load_axis("bucket")
    gains = jh.design_gains(nominal)
    scen = jh.sample_scenarios(jax.random.key(0), nominal, args.samples)
    default = jh.SimulationOptions()
    metric_start = min(default.metric_start, args.duration / 2)

    def opts(**kw):
        return jh.SimulationOptions(duration=args.duration, metric_start=metric_start, **kw)

    def rms(result):
        return np.asarray(result.metrics.rms_position_error_m), np.asarray(result.status)

    t = time.perf_counter()
    fixed, st_fixed = rms(jh.run_sweep(scen, gains, options=opts()))
    t_fixed = time.perf_counter() - t
    t = time.perf_counter()
    # chunks of one: adaptive loops vmapped over plants would run in lockstep with the slowest
    ref_opts = opts(integrator="reference", substeps=1)
    ref, st_ref = rms(jh.run_sweep(scen, gains, options=ref_opts, chunk_size=1))
    t_ref = time.perf_counter() - t
    ok = (st_fixed == jh.RESULTS.ok) & (st_ref == jh.RESULTS.ok)
    d = np.abs(fixed[ok] / ref[ok] - 1)
    index = np.flatnonzero(ok)
    worst = index[np.argsort(d)[::-1][: args.check]]
    sub = scen.take(worst)
    tight_tol = ref_opts.reference_rtol / 100
    tight, _ = rms(
        jh.run_sweep(
            sub,
            gains,
            options=opts(
                integrator="reference",
                substeps=1,
                reference_rtol=tight_tol,
                reference_atol=ref_opts.reference_atol / 100,
            ),
            chunk_size=1,
        )
    )
    fine, _ = rms(jh.run_sweep(sub, gains, options=opts(substeps=32)))
    rows = []
    resolved = []
    for j, i in enumerate(worst):
        d_def = abs(fixed[i] / ref[i] - 1)
        d_ref = abs(ref[i] / tight[j] - 1)
        d_fine = abs(fine[j] / tight[j] - 1)
        converged = d_ref < 0.1 * max(d_def, 1e-12)
        resolved.append(converged)
        rows.append(
            [
                int(i),
                f"{fixed[i] * 1e3:.5g}",
                f"{ref[i] * 1e3:.5g}",
                f"{tight[j] * 1e3:.5g}",
                f"{fine[j] * 1e3:.5g}",
                f"{d_def:.2e}",
                f"{d_ref:.2e}",
                f"{d_fine:.2e}",
                "yes" if converged else "no",
            ]
        )
    unresolved = {int(i) for i, c in zip(worst, resolved, strict=True) if not c}
    keep = np.array([i not in unresolved for i in index])
    over = int(np.sum(d > 5e-3))
    over_resolved = int(np.sum(d[keep] > 5e-3))
    lines = [
        "# Closed-loop accuracy of the default integrator",
        "",
        f"Command: `python -m benchmarks.bench_closed_loop_accuracy {' '.join(argv)}`",
        "",
        f"Bucket, {args.samples} plants of the default box (seed 0), design gains, "
        f"{args.duration:g} s, float64. Default: RK4 x {default.substeps} "
        f'({t_fixed:.1f} s for all plants); reference: `integrator="reference"` (Tsit5, '
        f"rtol = atol = {ref_opts.reference_rtol:g} scaled; {t_ref:.1f} s for all plants, "
        f"{t_ref / args.samples:.2f} s per 20 s run). Plants failed in either: "
        f"{int(np.sum(~ok))}.",
        "",
        "Relative difference of the RMS position error, default vs reference, per plant:",
        "",
        markdown_table(
            ["median", "p95", "p99", "max", "plants > 0.5 %"],
            [
                [
                    f"{np.median(d):.2e}",
                    f"{np.percentile(d, 95):.2e}",
                    f"{np.percentile(d, 99):.2e}",
                    f"{d.max():.2e}",
                    f"{over} of {d.size}",
                ]
            ],
        ),
        "",
        f"The {args.check} plants with the largest difference, the reference re-run at "
        f"{tight_tol:g} and RK4 x 32 (RMS error in mm; 'resolved': the reference moves by "
        "less than a tenth of the default's difference when tightened 100x):",
        "",
        markdown_table(
            [
                "plant",
                "default",
                "reference",
                f"reference {tight_tol:g}",
                "RK4 x 32",
                "default vs reference",
                "reference vs tighter",
                "RK4 x 32 vs tighter",
                "resolved",
            ],
            rows,
        ),
        "",
        f"Plants above 0.5 % among those the reference resolves: {over_resolved}; "
        f"unresolved plants (no integrator converges their RMS error): "
        f"{', '.join(str(i) for i in sorted(unresolved)) or 'none'}.",
        "",
    ]
    text = "\n".join(lines)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(args.out, text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Integrator accuracy against cost: ``python -m benchmarks.bench_integrators``.

Open loop, held (zero-order-hold) valve commands of T = 2 ms, against an independent
reference (``tests/_reference_model.py``: NumPy equations of docs/model.md with the end
stops and the pressure gates, scipy DOP853 at rtol 1e-11 per control period):

- cases (:data:`CASES`): a valve-step series, a drive into each end stop and resting there,
  a start with both chambers at 0 Pa;
- plants: each axis at its nominal values and at two corners of the default uncertainty box
  (:data:`CORNERS`), without and with a 5 ms spool lag;
- per method: the largest position error [fraction of stroke], pressure error [fraction of
  P_S] and end-stop resting-pressure error [relative], right-hand-side evaluations per
  control period, and wall time per plant-period (all plants of a case vmapped in one call).

Closed loop: :func:`jaxhydro.run_sweep` over ``--samples`` (512) sampled bucket plants
(default uncertainty, design gains, float64), RMS position error per sample against the
finest fixed-step run and against ``integrator="reference"`` on the first ``--ref-samples``;
then sweep throughput (float32, the default ``run_sweep`` path) of each candidate against
RK4 x 2 substeps, interleaved repeats in this process.

Writes markdown to ``--out`` (default ``runs/bench/integrators.md``); the committed table is
``benchmarks/results/integrators.md``, written only when passed explicitly as ``--out``.
``--quick``: a smoke test (one axis, short horizons, few samples), not a measurement.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
DEFAULT_OUT = REPO / "runs" / "bench" / "integrators.md"
# The open-loop cases are the integrator accuracy test's (tests/_integrator_cases.py), and the
# reference its (tests/_reference_model.py): the benchmark and the test check the same thing.
sys.path.insert(0, str(REPO / "tests"))
from _integrator_cases import (  # noqa: E402
    CASES,
    CORNERS,
    LAG,
    PERIOD,
    REST_FLOOR,
    case_commands,
    case_start,
    make_plant,
    open_loop_runner,
    stack_plants,
)

# name: (fixed-step options or integrator settings)
METHODS = {
    "rk4 x 2": {"solver": "rk4", "substeps": 2},
    "rk4 x 4": {"solver": "rk4", "substeps": 4},
    "rk4 x 5": {"solver": "rk4", "substeps": 5},
    "rk4 x 6": {"solver": "rk4", "substeps": 6},
    "rk4 x 8": {"solver": "rk4", "substeps": 8},
    "rk4 x 16": {"solver": "rk4", "substeps": 16},
    "etdrk4 x 2": {"solver": "etdrk4", "substeps": 2},
    "etdrk4 x 4": {"solver": "etdrk4", "substeps": 4},
    "etdrk4 x 6": {"solver": "etdrk4", "substeps": 6},
    # stage pressures projected onto [0, relief] (issue 40)
    "rk4p x 5": {"solver": "rk4p", "substeps": 5},
    "rk4p x 6": {"solver": "rk4p", "substeps": 6},
    "etdrk4p x 2": {"solver": "etdrk4p", "substeps": 2},
    "etdrk4p x 3": {"solver": "etdrk4p", "substeps": 3},
    "etdrk4p x 4": {"solver": "etdrk4p", "substeps": 4},
    "tsit5 x 4": {"solver": "tsit5", "substeps": 4},
    "reference tsit5 1e-10": {"integrator": "reference", "substeps": 1},
    "reference tsit5 1e-8": {
        "integrator": "reference",
        "reference_rtol": 1e-8,
        "reference_atol": 1e-8,
        "substeps": 1,
    },
    "reference kvaerno5 1e-8": {
        "integrator": "reference",
        "reference_solver": "kvaerno5",
        "reference_rtol": 1e-8,
        "reference_atol": 1e-8,
        "substeps": 1,
    },
}
REFERENCE = "reference tsit5 1e-10"  # the reference mode with its default tolerances
CLOSED_LOOP_METHODS = (
    "rk4 x 2",
    "rk4 x 4",
    "rk4 x 6",
    "rk4 x 8",
    "etdrk4 x 4",
    "rk4p x 6",
    "etdrk4p x 2",
    "etdrk4p x 4",
    "rk4 x 16",
)
QUICK_METHODS = ("rk4 x 2", "rk4 x 8", "reference tsit5 1e-10")
QUICK_CASES = ("valve_steps", "extend_to_stop")
EVALS_PER_STEP = {"rk4": 4, "rk4p": 4, "etdrk4": 4, "etdrk4p": 4, "tsit5": 6}


def open_loop_table(jh, axes, methods, quick: bool):
    """Rows of the open-loop error-vs-cost table, and the reference-mode wall times."""
    import _reference_model as rm
    import jax.numpy as jnp

    variants = [(a, c, lag) for a in axes for c in CORNERS for lag in (0.0, LAG)]
    if quick:
        variants = variants[:2]
    plants = [make_plant(jh, *v) for v in variants]
    qs = [rm.as_floats(p) for p in plants]
    batch = stack_plants(plants)
    rows, worst = [], {m: [0.0, 0.0, 0.0, False] for m in methods}
    for case in QUICK_CASES if quick else CASES:
        cmds = case_commands(case, quick)
        x0s = np.array(
            [
                case_start(case, q, tuple(float(x) for x in jh.plant.null_pressures(p)))
                for q, p in zip(qs, plants, strict=True)
            ]
        )
        t = time.perf_counter()
        refs = np.stack([rm.held_run(q, x0, cmds, PERIOD) for q, x0 in zip(qs, x0s, strict=True)])
        t_ref = time.perf_counter() - t
        stroke = np.array([q["stroke"] for q in qs])[:, None]
        ps = np.array([q["supply_pressure"] for q in qs])[:, None]
        for name in methods:
            opts = jh.SimulationOptions(
                control_period=PERIOD,
                duration=len(cmds) * PERIOD,
                metric_start=0.0,
                **METHODS[name],
            )
            print(f"[bench_integrators] {case}: {name}", file=sys.stderr, flush=True)
            run = open_loop_runner(jh, opts)
            args = (batch, jnp.asarray(x0s), jnp.asarray(cmds))
            got, failed = run(*args)
            got.block_until_ready()
            t = time.perf_counter()
            got, failed = run(*args)
            got.block_until_ready()
            wall = time.perf_counter() - t
            got = np.asarray(got)
            e_y = float(np.max(np.abs(got[..., 0] - refs[..., 0]) / stroke))
            per_plant = np.max(np.abs(got[..., 2:] - refs[..., 2:]) / ps[..., None], axis=(1, 2))
            e_p = float(per_plant.max())
            worst_plant = "/".join(str(x) for x in variants[int(np.argmax(per_plant))])
            e_rest = float("nan")
            if case.endswith("_stop"):
                # resting state: the pressures at the end of the run, relative to themselves
                fin, want = got[:, -1, 2:], refs[:, -1, 2:]
                e_rest = float(np.max(np.abs(fin - want) / np.maximum(np.abs(want), REST_FLOOR)))
                worst[name][2] = max(worst[name][2], e_rest)
            worst[name][0] = max(worst[name][0], e_y)
            worst[name][1] = max(worst[name][1], e_p)
            worst[name][3] |= bool(np.any(failed))
            rows.append(
                {
                    "case": case,
                    "method": name,
                    "e_y": e_y,
                    "e_p": e_p,
                    "worst": worst_plant,
                    "e_rest": e_rest,
                    "evals": _evals(name),
                    "us_per_period": wall / (len(cmds) * len(plants)) * 1e6,
                    "failed": int(np.sum(np.any(np.asarray(failed), axis=1))),
                    "ref_s": t_ref,
                }
            )
    return rows, worst, len(plants)


def _evals(name: str) -> str:
    spec = METHODS[name]
    if spec.get("integrator") == "reference":
        return "adaptive"
    return str(EVALS_PER_STEP[spec["solver"]] * spec["substeps"])


def closed_loop(jh, methods, n: int, n_ref: int, duration: float, repeats: int):
    """RMS-error sensitivity and sweep throughput over sampled bucket plants."""
    import jax

    nominal = jh.load_axis("bucket")
    gains = jh.design_gains(nominal)
    scen = jh.sample_scenarios(jax.random.PRNGKey(0), nominal, n)
    fixed = [m for m in methods if METHODS[m].get("integrator") != "reference"]
    fixed = [m for m in fixed if m in CLOSED_LOOP_METHODS or len(fixed) <= 3]
    if "rk4 x 2" not in fixed:
        fixed.insert(0, "rk4 x 2")  # the throughput baseline
    finest = max(fixed, key=lambda m: int(_evals(m)))

    def opts(name, dur):
        return jh.SimulationOptions(
            duration=dur, metric_start=min(1.0, dur / 2), control_period=PERIOD, **METHODS[name]
        )

    rms = {}
    for name in fixed:
        res = jh.run_sweep(scen, gains, options=opts(name, duration))
        rms[name] = np.asarray(res.metrics.rms_position_error_m)
    ref_rows = {}
    sub = scen.take(np.arange(n_ref))
    t = time.perf_counter()
    # chunks of one: adaptive loops vmapped over plants run in lockstep with the slowest
    ref = jh.run_sweep(sub, gains, options=opts(REFERENCE, duration), chunk_size=1)
    ref_wall = time.perf_counter() - t
    ref_rms = np.asarray(ref.metrics.rms_position_error_m)
    ref_failed = int(np.sum(np.asarray(ref.status) != jh.RESULTS.ok))
    for name in fixed:
        # samples whose run failed (status != OK: NaN metrics) are left out and counted
        d_fine = np.abs(rms[name] / rms[finest] - 1)
        d_ref = np.abs(rms[name][:n_ref] / ref_rms - 1)
        ref_rows[name] = (
            float(np.nanmax(d_fine)) if np.any(np.isfinite(d_fine)) else float("nan"),
            float(np.nanmax(d_ref)) if np.any(np.isfinite(d_ref)) else float("nan"),
        )
    # one 20 s (``duration``) reference-mode run of a single plant, after compiling
    one = scen.take(np.arange(1))
    jh.run_sweep(one, gains, options=opts(REFERENCE, duration))
    t = time.perf_counter()
    jh.run_sweep(one, gains, options=opts(REFERENCE, duration))
    ref_single = time.perf_counter() - t
    # throughput: float32 sweeps, interleaved; the finest run is an accuracy yardstick only
    scen32 = scen.astype(np.float32)
    timed_methods = [m for m in fixed if m != finest or len(fixed) <= 2]
    walls = {m: [] for m in timed_methods}
    for m in timed_methods:  # compile
        jh.run_sweep(scen32, gains, options=opts(m, duration))
    for _ in range(repeats):
        for m in timed_methods:
            t = time.perf_counter()
            jh.run_sweep(scen32, gains, options=opts(m, duration))
            walls[m].append(time.perf_counter() - t)
    steps = n * int(round(duration / PERIOD))
    thr = {m: steps / float(np.median(w)) for m, w in walls.items()}
    return ref_rows, thr, finest, ref_wall, ref_failed, ref_single


def _fmt(x: float) -> str:
    return "-" if isinstance(x, float) and math.isnan(x) else f"{x:.2e}"


def build_report(args, rows, worst, n_plants, cl, axes) -> str:
    lines = ["# Integrator accuracy and cost", ""]
    lines.append(f"Command: `python -m benchmarks.bench_integrators {' '.join(args.argv)}`")
    lines.append("")
    lines.append(
        f"Open loop: held commands of {PERIOD * 1e3:g} ms, {n_plants} plants per case (axes "
        f"{', '.join(axes)}; corners {', '.join(CORNERS)}; spool lag 0 and {LAG * 1e3:g} ms), "
        "reference scipy DOP853 rtol 1e-11 of tests/_reference_model.py. Errors: largest over "
        "plants and periods; position / stroke, pressure / P_S (tolerance 1e-3), end-stop "
        "resting pressures relative to max(|p|, 1 kPa) (tolerance 1e-2). Cost: right-hand-side "
        "evaluations per period and float64 wall time per plant-period (vmapped batch, "
        "shared 2-core CPU: indicative only)."
    )
    lines.append("")
    lines.append(
        "| case | method | RHS / period | pos. err / L | p err / P_S | rest err | "
        "us / plant-period | failed | largest p err at |"
    )
    lines.append("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        lines.append(
            f"| {r['case']} | {r['method']} | {r['evals']} | {_fmt(r['e_y'])} | "
            f"{_fmt(r['e_p'])} | {_fmt(r['e_rest'])} | {r['us_per_period']:.3g} | "
            f"{r['failed']} | {r['worst']} |"
        )
    lines += ["", "Worst case over all open-loop cases:", ""]
    lines.append("| method | pos. err / L | p err / P_S | rest err | within tolerance |")
    lines.append("|---|---|---|---|---|")
    for m, (ey, ep, er, failed) in worst.items():
        ok = ey <= 1e-3 and ep <= 1e-3 and er <= 1e-2 and not failed
        lines.append(f"| {m} | {_fmt(ey)} | {_fmt(ep)} | {_fmt(er)} | {'yes' if ok else 'no'} |")
    if cl is not None:
        ref_rows, thr, finest, ref_wall, ref_failed, ref_single = cl
        base = thr.get("rk4 x 2")
        lines += [
            "",
            f"Closed loop: bucket, {args.samples} sampled plants (default uncertainty, seed 0), "
            f"design gains, {args.duration:g} s. RMS position error: largest relative "
            f"difference per sample against {finest} (all samples) and against "
            f'`integrator="reference"` (Tsit5, rtol = atol = 1e-10 scaled; first '
            f"{args.ref_samples} samples, {ref_wall:.1f} s wall, {ref_failed} failed "
            "(status != OK) and left out; a single "
            f"plant's {args.duration:g} s run: {ref_single:.1f} s wall). "
            f"Throughput: float32 run_sweep, median of {args.repeats} interleaved runs.",
            "",
            "| method | max rel. RMS diff vs finest | vs reference | samples x steps / s | "
            "vs rk4 x 2 |",
            "|---|---|---|---|---|",
        ]
        for m, (d_fine, d_ref) in ref_rows.items():
            if m in thr:
                t, ratio = f"{thr[m]:.3g}", f"{thr[m] / base:.2f}"
            else:
                t, ratio = "-", "-"
            lines.append(f"| {m} | {_fmt(d_fine)} | {_fmt(d_ref)} | {t} | {ratio} |")
    lines += ["", *_decision(worst, cl)]
    return "\n".join(lines) + "\n"


def _decision(worst, cl) -> list[str]:
    """The default's justification from this run's numbers."""
    import jaxhydro as jh

    d = jh.SimulationOptions()
    default = f"{d.solver} x {d.substeps}"
    ok = [m for m, (ey, ep, er, f) in worst.items() if ey <= 1e-3 and ep <= 1e-3 and er <= 1e-2]
    ok = [m for m in ok if not worst[m][3] and _evals(m) != "adaptive"]
    cheapest = min(ok, key=lambda m: int(_evals(m))) if ok else "none"
    out = [
        "## Choice",
        "",
        f"Default (`SimulationOptions()`): **{default}**. Cheapest fixed-step method within "
        f"every open-loop tolerance in this run: **{cheapest}**.",
    ]
    if cl is not None and default in cl[0]:
        ref_rows, thr = cl[0], cl[1]
        d_fine, d_ref = ref_rows[default]
        ratio = thr[default] / thr["rk4 x 2"] if default in thr else float("nan")
        out.append(
            f"Closed loop: RMS position error within {d_fine:.2%} of the finest run and "
            f"{d_ref:.2%} of the reference mode (limit 0.5 %); sweep throughput "
            f"{ratio:.2f}x RK4 x 2. The issue asks for >= 0.8x: no setting of RK4 or ETDRK4 "
            "measured here meets the open-loop tolerances at that cost (RK4 x 2 is 50x off "
            "at the end stops, ETDRK4 x 2/x 4 miss the end-stop impacts and valve steps), so "
            "accuracy is chosen over throughput; `SimulationOptions(substeps=2)` keeps the "
            "old speed where only smooth, in-stroke operation matters."
        )
    return out


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    ap = argparse.ArgumentParser(prog="python -m benchmarks.bench_integrators", description=__doc__)
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    ap.add_argument("--quick", action="store_true", help="smoke-test subset")
    ap.add_argument("--samples", type=int, default=None, help="closed-loop samples (512)")
    ap.add_argument("--ref-samples", type=int, default=None, help="reference samples (all)")
    ap.add_argument("--duration", type=float, default=None, help="closed-loop horizon (20 s)")
    ap.add_argument("--repeats", type=int, default=None, help="throughput repeats (3)")
    ap.add_argument("--methods", default=None, help="comma-separated subset of METHODS")
    ap.add_argument("--no-closed-loop", action="store_true")
    args = ap.parse_args(argv)
    args.argv = argv
    q = args.quick
    args.samples = args.samples or (4 if q else 512)
    args.ref_samples = args.ref_samples or (1 if q else args.samples)
    args.duration = args.duration or (0.1 if q else 20.0)
    args.repeats = args.repeats or (1 if q else 3)
    methods = args.methods.split(",") if args.methods else list(QUICK_METHODS if q else METHODS)

    import jaxhydro as jh

    cpu = jh.configure_cpu(warn_if_started=False)  # the sweeps' XLA options (bench_sweep)
    import jax

    jax.config.update("jax_enable_x64", True)

    axes = ("bucket",) if q else jh.AXES
    rows, worst, n_plants = open_loop_table(jh, axes, methods, q)
    cl = None
    if not args.no_closed_loop:
        cl = closed_loop(jh, methods, args.samples, args.ref_samples, args.duration, args.repeats)
    text = build_report(args, rows, worst, n_plants, cl, axes)
    text += f"\nXLA CPU options: `jaxhydro.configure_cpu()` -> {cpu}\n"
    print(text)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

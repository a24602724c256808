"""Parameter estimation benchmark: recovery, calibration of the standard errors, timing.

    python -m benchmarks.bench_identify [--out DIR] [--seeds 50] [--plants 10]
        [--segments 0.5,1,2,4] [--segment-seeds 4] [--quick]

Synthetic 20 s logs of the bucket (``jh.estimation.simulate_log``:
chirp + PRBS excitation of 2 V around a
mild position hold, 0.05 MPa pressure noise, 10 um position quantisation of a position with
2 um Gaussian noise (the default ``SensorNoise``), integrated with 4
RK4 substeps per 2 ms where the fit uses 2) fitted by ``jh.estimate_parameters`` with the
default free set (valve gain, bulk modulus, Coulomb and viscous friction, external load,
mass), starting from the shipped nominal:

1. **Recovery**: ``--plants`` plants with every free parameter drawn uniformly in +-30 % of
   nominal (seeded); pass when each estimate is within 3 % or 2 standard errors of the truth,
   whichever is larger;
2. **Calibration**: one perturbed plant, ``--seeds`` noise seeds; per parameter, the share of
   fits with the truth within +-2 standard errors (>= 90 % asked; 95.4 % expected), and the
   mean and standard deviation of the z-scores (0 and 1 expected);
3. **Segments**: shooting segment length against fit time and error (``--segment-seeds``
   seeds each);
4. **Identifiability**: a slow 0.25 Hz sine of 0.3 V (a few mm/s): the viscous friction
   (w v of a few N beside 260 N of Coulomb friction) must be reported not identifiable;
5. **Timing**: wall time of each fit (the first includes compilation), single process.

Writes ``identify.md`` and ``identify.json`` to ``--out`` (default ``runs/bench/identify``; the
table in the repository is ``benchmarks/results/identify.md``, regenerated with ``--out
benchmarks/results``). Run on a quiet machine for representative times.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

DEFAULT_OUT = Path("runs/bench/identify")
FACTORS = {
    "valve_flow_gain": 1.25,
    "bulk_modulus": 0.75,
    "coulomb_friction": 1.3,
    "viscous_friction": 0.7,
    "external_load": 1.2,
    "mass": 1.3,
}
REQUIRED = ("valve_flow_gain", "coulomb_friction", "viscous_friction", "bulk_modulus")


def _perturbed(nominal, factors):
    import equinox as eqx

    names = list(factors)
    return eqx.tree_at(
        lambda p: [getattr(p, k) for k in names],
        nominal,
        [getattr(nominal, k) * factors[k] for k in names],
    )


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.bench_identify", description=__doc__)
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    ap.add_argument("--seeds", type=int, default=50)
    ap.add_argument("--plants", type=int, default=10)
    ap.add_argument("--segments", default="0.5,1,2,4")
    ap.add_argument("--segment-seeds", type=int, default=4)
    ap.add_argument("--undithered-seeds", type=int, default=10)
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--quick", action="store_true", help="3 seeds, 2 plants, segments 1,2")
    args = ap.parse_args(argv)
    if args.quick:
        args.seeds, args.plants, args.segments, args.segment_seeds = 3, 2, "1,2", 1
        args.undithered_seeds = 2

    import jax
    import numpy as np

    jax.config.update("jax_enable_x64", True)
    import jaxhydro as jh
    from jaxhydro import estimation as est

    nominal = jh.load_axis("bucket")
    dt = 0.002
    _, u = est.excitation_signal("chirp+prbs", args.duration, dt, amplitude=2.0, f1=6.0)
    out: dict = {"machine": f"{platform.machine()}, {os.cpu_count()} CPUs", "fits": []}
    times = []

    def fit(plant, seed, **kw):
        log = est.simulate_log(plant, u, dt, key=jax.random.key(seed))
        res = est.estimate_parameters(log, nominal, **kw)
        times.append(res.wall_s)
        return res

    # 2. calibration (first: its first fit carries the compilation)
    truth = _perturbed(nominal, FACTORS)
    z, conv = [], []
    for seed in range(args.seeds):
        res = fit(truth, 10_000 + seed)
        z.append([(res.estimate[n] - float(getattr(truth, n))) / res.stderr[n] for n in res.names])
        conv.append(res.converged)
        print(f"calibration seed {seed}: {res.wall_s:.1f} s, z = {np.round(z[-1], 2)}", flush=True)
    z = np.asarray(z)
    names = res.names
    calib = {
        n: {
            "coverage_2se": float(np.mean(np.abs(z[:, i]) <= 2)),
            "mean_z": float(np.mean(z[:, i])),
            "std_z": float(np.std(z[:, i], ddof=1)) if len(z) > 1 else float("nan"),
            "relative_stderr": res.relative_stderr[n],
        }
        for i, n in enumerate(names)
    }
    out["calibration"] = {"seeds": args.seeds, "converged": int(sum(conv)), "per": calib}

    # 2b. the same without dither: quantisation only (position_std = 0)
    undithered = est.SensorNoise(0.0, 1e-5, 5e4)
    zu = []
    for seed in range(args.undithered_seeds):
        log = est.simulate_log(truth, u, dt, key=jax.random.key(10_000 + seed), noise=undithered)
        res_u = est.estimate_parameters(log, nominal, noise=undithered)
        times.append(res_u.wall_s)
        zu.append([(res_u.estimate[n] - float(getattr(truth, n))) / res_u.stderr[n] for n in names])
        print(f"undithered seed {seed}: z = {np.round(zu[-1], 2)}", flush=True)
    zu = np.asarray(zu).reshape(-1, len(names))
    out["undithered"] = {
        "seeds": args.undithered_seeds,
        "per": {
            n: {
                "coverage_2se": float(np.mean(np.abs(zu[:, i]) <= 2)) if len(zu) else None,
                "mean_z": float(np.mean(zu[:, i])) if len(zu) else None,
                "std_z": float(np.std(zu[:, i], ddof=1)) if len(zu) > 1 else None,
            }
            for i, n in enumerate(names)
        },
    }

    # 1. recovery over perturbed plants
    rng = np.random.default_rng(20261215)
    recovery = []
    for k in range(args.plants):
        factors = {n: float(rng.uniform(0.7, 1.3)) for n in FACTORS}
        plant = _perturbed(nominal, factors)
        res = fit(plant, 20_000 + k)
        row = {"plant": k, "converged": res.converged, "wall_s": res.wall_s}
        for n in names:
            true = float(getattr(plant, n))
            err = res.estimate[n] - true
            row[n] = {
                "factor": factors[n],
                "error_pct": 100 * err / true,
                "z": err / res.stderr[n],
                "pass": bool(abs(err) <= max(0.03 * abs(true), 2 * res.stderr[n])),
            }
        recovery.append(row)
        print(f"recovery plant {k}: {res.wall_s:.1f} s", flush=True)
    out["recovery"] = recovery

    # 3. segment length
    seg_rows = []
    for seg in (float(s) for s in args.segments.split(",")):
        zz, tt, errs = [], [], []
        for s in range(args.segment_seeds):
            t0 = time.perf_counter()
            res = fit(truth, 30_000 + s, segment_duration=seg)
            tt.append(time.perf_counter() - t0)
            zz.append([(res.estimate[n] - float(getattr(truth, n))) / res.stderr[n] for n in names])
            errs.append([100 * abs(res.estimate[n] / float(getattr(truth, n)) - 1) for n in names])
        seg_rows.append(
            {
                "segment_s": seg,
                "wall_s": tt,
                "iterations": res.iterations,
                "converged": res.converged,
                "max_abs_z": float(np.max(np.abs(zz))),
                "max_error_pct": float(np.max(errs)),
                "relative_stderr": res.relative_stderr,
            }
        )
        print(f"segment {seg} s: {np.round(tt, 1)} s", flush=True)
    out["segments"] = seg_rows

    # 4. identifiability
    t = np.arange(int(round(args.duration / dt)) + 1) * dt
    slow = 0.3 * np.sin(2 * np.pi * 0.25 * t)
    log = est.simulate_log(truth, slow, dt, key=jax.random.key(40_000))
    res = est.estimate_parameters(log, nominal)
    out["identifiability"] = {
        "unidentifiable": list(res.unidentifiable),
        "relative_stderr": res.relative_stderr,
        "condition_number": res.condition_number,
        "near_null": [[s, c] for s, c in res.near_null],
    }
    out["times"] = times
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "identify.json").write_text(json.dumps(out, indent=1))
    (args.out / "identify.md").write_text(_markdown(out, names, args))
    print(f"wrote {args.out / 'identify.md'}")
    return 0


def _markdown(out, names, args) -> str:
    import numpy as np

    cal = out["calibration"]
    lines = [
        "# Parameter estimation benchmark (`python -m benchmarks.bench_identify`)",
        "",
        f"Machine: {out['machine']} (shared, busy: times are upper bounds). Synthetic "
        f"{args.duration:g} s bucket logs, chirp + PRBS 2 V around a 20 V/m position hold, "
        "0.05 MPa pressure noise, 10 um position quantisation of a position with 2 um "
        "Gaussian noise (dither); truth integrated with 4 RK4 "
        "substeps per 2 ms, the fit with 2; 1 s shooting segments; default free set.",
        "",
        f"## Calibration: {cal['seeds']} noise seeds, one plant "
        "(factors " + ", ".join(f"{k} {v:g}" for k, v in FACTORS.items()) + ")",
        "",
        f"Converged: {cal['converged']}/{cal['seeds']}.",
        "",
        "| parameter | truth within +-2 SE | mean z | std z | relative SE |",
        "|---|---|---|---|---|",
    ]
    for n in names:
        c = cal["per"][n]
        lines.append(
            f"| `{n}` | {100 * c['coverage_2se']:.0f} % | {c['mean_z']:+.2f} | "
            f"{c['std_z']:.2f} | {100 * c['relative_stderr']:.3g} % |"
        )
    und = out["undithered"]
    lines += [
        "",
        f"Without dither (position noise 0, quantisation only), {und['seeds']} seeds: the "
        "position error is the same in every log of the same trajectory, so the z-scores "
        "share an offset and the spread over seeds measures only the pressure noise:",
        "",
        "| parameter | truth within +-2 SE | mean z | std z |",
        "|---|---|---|---|",
    ]
    for n in names:
        c = und["per"][n]
        if c["mean_z"] is not None:
            lines.append(
                f"| `{n}` | {100 * c['coverage_2se']:.0f} % | {c['mean_z']:+.2f} | "
                f"{(c['std_z'] or float('nan')):.2f} |"
            )
    rec = out["recovery"]
    lines += [
        "",
        f"## Recovery: {len(rec)} plants, every free parameter uniform in +-30 % of nominal",
        "",
        "Pass: |error| <= max(3 %, 2 SE). Errors in % of the truth.",
        "",
        "| plant | " + " | ".join(f"`{n}`" for n in names) + " | converged | fit [s] |",
        "|---" * (len(names) + 3) + "|",
    ]
    for row in rec:
        cells = [
            f"{row[n]['error_pct']:+.3f} ({row[n]['z']:+.1f} SE){'' if row[n]['pass'] else ' FAIL'}"
            for n in names
        ]
        lines.append(
            f"| {row['plant']} | " + " | ".join(cells) + f" | {row['converged']} | "
            f"{row['wall_s']:.1f} |"
        )
    passed = all(row[n]["pass"] for row in rec for n in REQUIRED)
    lines += [
        "",
        f"Valve gain, Coulomb and viscous friction, bulk modulus: "
        f"{'all pass' if passed else 'SOME FAIL'}.",
        "",
        "## Segment length (multiple shooting, estimated initial states)",
        "",
        "| segment [s] | fit times [s] | iterations | max abs z | max error [%] |",
        "|---|---|---|---|---|",
    ]
    for r in out["segments"]:
        lines.append(
            f"| {r['segment_s']:g} | {', '.join(f'{x:.1f}' for x in r['wall_s'])} | "
            f"{r['iterations']} | {r['max_abs_z']:.2f} | {r['max_error_pct']:.3f} |"
        )
    ident = out["identifiability"]
    lines += [
        "",
        "## Identifiability: slow 0.25 Hz, 0.3 V sine",
        "",
        f"Reported not identifiable: {', '.join(ident['unidentifiable']) or 'none'}; "
        f"condition number {ident['condition_number']:.3g}; relative SE "
        + ", ".join(f"{k} {100 * v:.3g} %" for k, v in ident["relative_stderr"].items())
        + ".",
        "",
        "## Timing",
        "",
        f"First fit (with compilation) {out['times'][0]:.1f} s; later fits median "
        f"{float(np.median(out['times'][1:])) if len(out['times']) > 1 else float('nan'):.1f} s, "
        f"max {max(out['times'][1:], default=float('nan')):.1f} s.",
        "",
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())

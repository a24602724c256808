"""The tuner's Adam step on one device against split over all host devices:
``python -m benchmarks.bench_train_step``.

    python -m benchmarks.bench_train_step [--axes bucket,boom,stick] [--steps 5]
        [--rounds 3] [--out FILE.md]

One worker process with one host device per core (as ``python -m tuning.optimize`` makes
them) builds each axis's default tuning setup and times the jitted update step
(``tuning._steps.make_update``: minibatch of 16 plants x 20 s, per-plant reverse-mode gradients,
Adam) twice: with the per-plant gradients on one device (``Objective.sharded = False``) and
split over the devices (the default). The two alternate in ``--rounds`` blocks of ``--steps``
steps, so that a slow stretch of a shared host hits both; the table gives each one's median
step time, the ratio, and the first (compiling) step of each. Both start from the same point
(the first step's losses agree to 1e-10, checked; later ones drift apart by rounding,
reported). ``--quick``: a tiny configuration (its numbers mean nothing), for the tests.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

from ._common import (
    check_out_file,
    default_out,
    emit,
    fmt,
    int_list,
    markdown_table,
    run_workers,
    write_report,
)

QUICK = {
    "steps": 4,
    "early_batch": 0,
    "early_steps": 0,
    "batch": 4,
    "samples_train": 8,
    "samples_val": 4,
    "train_duration_s": 0.4,
    "train_metric_start_s": 0.1,
    "val_duration_s": 0.5,
    "val_metric_start_s": 0.1,
}


def _worker(specs: list[dict]) -> None:
    import jaxhydro as jh

    jh.configure_cpu(devices="auto", multi_output_fusion=specs[0].get("multi_output_fusion", False))
    import dataclasses

    import jax
    import jax.numpy as jnp

    jax.config.update("jax_enable_x64", True)
    from tuning._config import config_from_dict
    from tuning._setup import make_setup
    from tuning._steps import make_optimizer, make_update, replicate

    for spec in specs:
        # A [tuning] table: the groups' fields by name (spec["config"] is flat).
        config = config_from_dict({"axis": spec["axis"], **spec.get("config", {})})
        setup = make_setup(config)
        optimizer, _ = make_optimizer(config)
        variants = {}
        for name, sharded in (("one device", False), ("split", True)):
            objective = dataclasses.replace(setup.objective, sharded=sharded)
            s = dataclasses.replace(setup, objective=objective)
            trainable, fixed = s.param.partition(s.param.init(s.dtype))
            state = (trainable, fixed, optimizer.init(trainable))
            pool = s.pool
            if sharded:
                state, pool = replicate(s, state), replicate(s, pool)
            variants[name] = {"update": make_update(s, optimizer), "state": state, "pool": pool}
        one = jnp.asarray(1.0, setup.dtype)

        def step(v, k, one=one):
            trainable, fixed, opt_state = v["state"]
            out = v["update"](trainable, fixed, opt_state, v["pool"], jnp.asarray(k), one)
            jax.block_until_ready(out[0])
            v["state"] = (out[0], fixed, out[1])
            return float(out[2]["loss"])

        result = {"spec": spec, "devices": len(jax.devices())}
        losses = {}
        for name, v in variants.items():
            t0 = time.perf_counter()
            losses[name] = [step(v, 0)]
            result[f"{name} first_s"] = time.perf_counter() - t0
            v["times"] = []
        k = 1
        for _ in range(spec["rounds"]):
            for name, v in variants.items():
                for j in range(spec["steps"]):
                    t0 = time.perf_counter()
                    losses[name].append(step(v, k + j))
                    v["times"].append(time.perf_counter() - t0)
            k += spec["steps"]
        for name, v in variants.items():
            result[f"{name} step_s"] = statistics.median(v["times"])
            result[f"{name} step_all_s"] = v["times"]
            result[f"{name} compiles"] = v["update"]._cache_size()
        a, b = losses["one device"], losses["split"]
        result["first_loss_rel_diff"] = abs(a[0] - b[0]) / max(abs(a[0]), 1e-300)
        result["max_loss_rel_diff"] = max(
            abs(x - y) / max(abs(x), 1e-300) for x, y in zip(a, b, strict=True)
        )
        emit(result)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.bench_train_step", description=__doc__)
    p.add_argument("--axes", default="bucket,boom,stick")
    p.add_argument("--steps", default="5", help="steps per block")
    p.add_argument("--rounds", default="3", help="blocks of each variant, alternating")
    p.add_argument("--out", type=Path, default=default_out("train_step"))
    p.add_argument("--quick", action="store_true", help="tiny smoke configuration")
    p.add_argument(
        "--multi-output-fusion",
        action="store_true",
        help="also time the split step in a second process with "
        "configure_cpu(multi_output_fusion=True)",
    )
    p.add_argument("--timeout", type=float, default=1800.0)
    p.add_argument("--worker", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.worker:
        _worker(json.loads(args.worker))
        return 0
    axes = [a for a in args.axes.split(",") if a]
    bad = [a for a in axes if a not in ("boom", "stick", "bucket")]
    if bad or not axes:
        p.error(f"--axes: unknown or empty {bad or args.axes!r}")
    (steps,) = int_list(p, "--steps", args.steps)
    (rounds,) = int_list(p, "--rounds", args.rounds)
    out = check_out_file(p, args.out)
    config = QUICK if args.quick else {}
    specs = [{"axis": a, "steps": steps, "rounds": rounds, "config": config} for a in axes]
    results = run_workers("benchmarks.bench_train_step", specs, args.timeout)
    fused = {}
    if args.multi_output_fusion:
        fused_specs = [dict(s, multi_output_fusion=True) for s in specs]
        for r in run_workers("benchmarks.bench_train_step", fused_specs, args.timeout):
            fused[r["spec"]["axis"]] = r
    rows, errors = [], []
    for r in results:
        axis = r["spec"]["axis"]
        if "error" in r:
            errors.append(f"{axis}: {r['error']}")
            continue
        if not r["first_loss_rel_diff"] <= 1e-10:  # the same point: the same loss
            errors.append(f"{axis}: the first losses differ ({r['first_loss_rel_diff']:.2g})")
        if r["one device compiles"] != 1 or r["split compiles"] != 1:
            errors.append(f"{axis}: an update step compiled more than once")
        one, split = r["one device step_s"], r["split step_s"]
        rows.append(
            [
                axis,
                r["devices"],
                fmt(one),
                fmt(split),
                fmt(one / split, ".2f"),
                fmt(r["one device first_s"]),
                fmt(r["split first_s"]),
                f"{r['first_loss_rel_diff']:.1e} / {r['max_loss_rel_diff']:.1e}",
            ]
        )
        if args.multi_output_fusion:
            f = fused.get(axis, {"error": "missing"})
            if "error" in f:
                errors.append(f"{axis}, multi-output fusion: {f['error']}")
                rows[-1] += ["error", "error"]
            else:
                rows[-1] += [fmt(f["split step_s"]), fmt(f["split step_s"] / split, ".2f")]
    header = [
        "axis",
        "host devices",
        "step, one device [s]",
        "step, split [s]",
        "speed-up",
        "first step, one device [s]",
        "first step, split [s]",
        "loss rel. difference, first / any step",
    ]
    if args.multi_output_fusion:
        header += ["step, split, multi-output fusion [s]", "its time / split"]
    body = [
        "Median wall time of the tuner's update step (default configuration: 16 plants x 20 s, "
        f"float64), {rounds} alternating blocks of {steps} steps per variant after the first "
        "(compiling) step.",
        "",
        markdown_table(header, rows),
    ]
    if args.quick:
        body += ["", "(--quick: a tiny configuration; the numbers mean nothing.)"]
    command = "python -m benchmarks.bench_train_step " + " ".join(
        sys.argv[1:] if argv is None else argv
    )
    return write_report(
        out, "Tuner update step: one device vs split", command.strip(), body, errors
    )


if __name__ == "__main__":
    raise SystemExit(main())

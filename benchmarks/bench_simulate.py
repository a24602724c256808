"""Single-trajectory benchmark: ``python -m benchmarks.bench_simulate``.

One 20 s closed-loop run of the bucket axis with design-rule gains (``jax.jit(simulate)``,
trajectory saved), in float32 and float64, with and without the XLA CPU options of
:func:`jaxhydro.configure_cpu` (each setting in its own fresh process, since XLA reads them
when JAX starts): compile time and wall time after compile (median of ``--repeats``). Also
``jax.grad`` of the RMS tracking error with respect to all gains, the tuner's workload.

Writes a markdown table to ``--out`` (default ``runs/bench/simulate.md``; the tracked table
``benchmarks/results/simulate.md`` is updated only when ``--out`` names it) and prints it;
``--quick`` runs a short smoke-test subset (float32, XLA options on, no gradient).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from jaxhydro.io._cli import HelpFormatter, Progress, check_memory, sweep_memory_bytes

from ._common import (
    check_out_file,
    default_out,
    emit,
    fmt,
    load_average,
    machine_info,
    markdown_table,
    positive_float,
    run_workers,
    timed,
    write_atomic,
)

DEFAULT_OUT = default_out("simulate")
DESCRIPTION = (
    "Single-trajectory benchmark: one closed-loop run of an axis with design-rule gains "
    "(jax.jit(simulate)) in float32 and float64, with and without the XLA CPU options of "
    "jaxhydro.configure_cpu, and jax.grad of the RMS error; compile and run times as a "
    "markdown table. --quick runs a short smoke-test subset."
)


def _measure(spec: dict) -> dict:
    import jax
    import jax.numpy as jnp

    import jaxhydro as jh

    dtype = jnp.dtype(spec["dtype"])
    plant = jh.load_axis(spec["axis"])
    gains = jh.design_gains(plant)
    plant = jax.tree.map(lambda x: jnp.asarray(x, dtype), plant)
    gains = jax.tree.map(lambda x: jnp.asarray(x, dtype), gains)
    opts = jh.SimulationOptions(
        duration=spec["duration"], metric_start=min(1.0, spec["duration"] / 2)
    )
    if spec["kind"] == "value":
        fn = jax.jit(lambda p, g: jh.simulate(p, g, options=opts))
    else:

        def loss(g, p):
            return jh.simulate(
                p, g, options=opts, save_trajectory=False
            ).metrics.rms_position_error_m

        fn = jax.jit(lambda p, g: jax.grad(loss)(g, p))
    out = {}

    def run():
        out["last"] = jax.block_until_ready(fn(plant, gains))

    first, walls, cpus, compile_s = timed(run, spec["repeats"])
    wall = float(np.median(walls))
    if spec["kind"] == "value":
        check = float(out["last"].metrics.rms_position_error_m)
    else:
        check = float(out["last"].K)
    return {
        "spec": spec,
        "compile_s": compile_s,
        "wall_s": wall,
        "walls_s": walls,
        "cpu_s": float(np.median(cpus)),
        "check": check,
    }


def worker(specs: list[dict]) -> int:
    import jaxhydro as jh

    cpu = jh.configure_cpu(small_while_loops=specs[0]["xla_options"])
    import jax

    jax.config.update("jax_enable_x64", True)
    for spec in specs:
        try:
            result = _measure(spec)
        except Exception as err:
            result = {"spec": spec, "error": f"{type(err).__name__}: {err}"}
        result["xla_flags"] = cpu["xla_flags"]
        emit(result)
    return 0


def _parse(argv):
    ap = argparse.ArgumentParser(
        prog="python -m benchmarks.bench_simulate",
        description=DESCRIPTION,
        formatter_class=HelpFormatter,
    )
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT, help="markdown table to write")
    ap.add_argument("--quick", action="store_true", help="short smoke-test subset")
    ap.add_argument("--dtypes", default=None, help="default float32,float64")
    ap.add_argument("--duration", type=float, default=None, help="horizon [s]; default 20")
    ap.add_argument("--repeats", type=int, default=None, help="timed runs; default 10, grads 3")
    ap.add_argument("--axis", default="bucket", choices=("boom", "stick", "bucket"))
    ap.add_argument(
        "--no-grad", action="store_true", help="skip the jax.grad rows (implied by --quick)"
    )
    ap.add_argument("--grad", action="store_true", help="with --quick: keep the jax.grad rows")
    ap.add_argument(
        "--xla",
        default=None,
        choices=("on", "off", "both"),
        help="XLA CPU options; default both (--quick: on)",
    )
    ap.add_argument("--timeout", type=float, default=3600.0, help="per worker process [s]")
    ap.add_argument("--worker", type=str, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker is not None:
        return args
    args.dtypes = (args.dtypes or ("float32" if args.quick else "float32,float64")).split(",")
    for d in args.dtypes:
        if d not in ("float32", "float64"):
            ap.error(f"--dtypes: unknown dtype {d!r}; choose float32 or float64")
    positive_float(ap, "--duration", args.duration)
    positive_float(ap, "--timeout", args.timeout)
    if args.repeats is not None and args.repeats < 1:
        ap.error(f"--repeats: must be >= 1, got {args.repeats}")
    args.duration = args.duration or (0.2 if args.quick else 20.0)
    args.repeats = args.repeats or (2 if args.quick else 10)
    args.xla = args.xla or ("on" if args.quick else "both")
    # Compiling the gradient takes 15-30 s: too slow for a smoke test.
    args.no_grad = args.no_grad or (args.quick and not args.grad)
    steps = int(round(args.duration / 0.002))
    try:
        # One trajectory saved, and (for the gradient) one carry stored per step.
        check_memory(
            sweep_memory_bytes(1, steps, 8, trajectories=2),
            f"--duration {args.duration:g} s ({steps} control steps)",
        )
    except ValueError as err:
        ap.error(str(err))
    check_out_file(ap, args.out)
    return args


def main(argv=None) -> int:
    from jaxhydro.loop._options import SimulationOptions  # the default integrator every call runs

    argv = list(sys.argv[1:] if argv is None else argv)
    args = _parse(argv)
    if args.worker is not None:
        import json

        return worker(json.loads(args.worker))
    info = machine_info()
    load_before = load_average()
    settings = {"on": [True], "off": [False], "both": [False, True]}[args.xla]
    kinds = ("value",) if args.no_grad else ("value", "grad")
    groups = []
    for xla in settings:
        group = []
        for kind in kinds:
            for dtype in args.dtypes:
                repeats = args.repeats if kind == "value" else max(1, min(3, args.repeats))
                group.append(
                    {
                        "axis": args.axis,
                        "dtype": dtype,
                        "kind": kind,
                        "duration": args.duration,
                        "repeats": repeats,
                        "xla_options": xla,
                    }
                )
        groups.append(group)
    results = []
    # Each configuration compiles in its own worker: no separate compiling phase here. A
    # tqdm bar on a terminal, periodic plain lines in a log.
    total = sum(len(g) for g in groups)
    with Progress(total, "bench_simulate", "config", compiling=False, interval=30.0) as bar:
        for group in groups:
            results += run_workers("benchmarks.bench_simulate", group, args.timeout)
            bar.update(len(group))
    load_after = load_average()

    def find(kind, dtype, xla):
        return next(
            (
                r
                for r in results
                if "error" not in r
                and r["spec"]["kind"] == kind
                and r["spec"]["dtype"] == dtype
                and r["spec"]["xla_options"] == xla
            ),
            None,
        )

    rows = []
    for kind in kinds:
        for dtype in args.dtypes:
            for xla in settings:
                r = find(kind, dtype, xla)
                if r is None:
                    continue
                base = find(kind, dtype, False)
                speedup = base["wall_s"] / r["wall_s"] if (xla and base) else None
                rows.append(
                    [
                        "simulate" if kind == "value" else "jax.grad (8 gains)",
                        dtype,
                        "configure_cpu()" if xla else "JAX defaults",
                        fmt(r["compile_s"], ".2f"),
                        fmt(r["wall_s"] * 1e3, ".1f"),
                        fmt(r["cpu_s"] * 1e3, ".1f"),
                        len(r["walls_s"]),
                        fmt(speedup, ".1f"),
                    ]
                )
    header = [
        "call",
        "dtype",
        "XLA options",
        "compile [s]",
        "wall [ms]",
        "CPU [ms]",
        "repeats",
        "speed-up",
    ]
    flags = next((r["xla_flags"] for r in results if r.get("spec", {}).get("xla_options")), "")
    steps = int(round(args.duration / 0.002))
    lines = [
        "# Single-trajectory benchmark",
        "",
        f"Command: `python -m benchmarks.bench_simulate {' '.join(argv)}`".replace("  ", " "),
        "",
        f"Machine: {info['cpu']}, {info['cores']} usable cores; Python {info['python']}, "
        f"JAX {info['jax']}; {info['date']}. Load average (1/5/15 min) before: "
        f"{load_before}; after: {load_after}.",
        "",
        f"Workload: `jax.jit(simulate)` of the {args.axis} axis, design-rule gains, "
        f"{args.duration:g} s = {steps} control steps, the default integrator (RK4 x "
        f"{SimulationOptions().substeps} substeps), trajectory saved; "
        "`jax.grad` of rms_position_error_m with respect to all 8 gains (no trajectory). "
        "Wall = median after a first (compiling) call; compile = JAX's tracing + lowering + "
        "XLA compile time in that first call (jax.monitoring events).",
        "",
        "`configure_cpu()` sets XLA_FLAGS=`" + (flags or "?") + "` (whole scan as one kernel); "
        "user XLA_FLAGS at start: `" + (info["user_xla_flags"] or "(none)") + "`.",
        "",
        markdown_table(header, rows),
        "",
        "`speed-up`: wall time with JAX defaults over wall time with configure_cpu(), same "
        "run. Caveat: the machine is shared, so wall times vary between runs; the CPU column "
        "and the ratios are steadier.",
        "",
    ]
    errors = [r for r in results if "error" in r]
    if errors:
        lines += ["Errors:", ""] + [f"- {r['spec']}: {r['error']}" for r in errors] + [""]
    text = "\n".join(lines)
    write_atomic(args.out, text)
    print(text)
    return 1 if errors else 0


if __name__ == "__main__":
    raise SystemExit(main())

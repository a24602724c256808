"""Cost of one gradient of the robust tuning loss against one forward pass of the same batch.

    python -m benchmarks.bench_gradient [--axis bucket] [--batches 64] [--horizon 4]
        [--dtypes float32,float64] [--modes reverse,forward,...] [--repeats 5]

For every dtype it times, interleaved (so that load from other processes hits every variant
alike) and after compilation:

- ``loss``: the forward pass (robust loss of the batch, metrics only);
- ``reverse``: the tuner's default, reverse mode through the simulator's checkpointed scan
  (one carry stored per step, the body recomputed backwards), per-sample gradients combined
  with the loss's weights (failed samples masked exactly);
- ``forward``: forward mode, one ``jax.jvp`` per trainable gain batched with ``vmap``
  (nothing stored per step);
- ``reverse_batch``: ``jax.value_and_grad`` of the batch loss (checkpointed scan);
- ``reverse_stored``: the same with the checkpoint disabled, so that the scan stores every
  step's residuals;

and reports the best time of each, its ratio to the loss, the compile time, and the temporary
memory XLA allocates (``compiled.memory_analysis()``) at the horizon and at twice it, which
shows whether memory grows with the number of control steps. Writes a markdown table to
``--out`` (default ``runs/bench/gradient.md``) and prints it.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import statistics
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402

import jaxhydro as jh  # noqa: E402
from jaxhydro.io._cli import HelpFormatter, check_memory, sweep_memory_bytes  # noqa: E402
from jaxhydro.io._files import atomic_write_text  # noqa: E402
from tuning._gains import GainParametrisation  # noqa: E402
from tuning._objective import Objective, cast_floats  # noqa: E402

from ._common import check_out_file, default_out, int_list, positive_float  # noqa: E402

MODES = ("reverse", "forward", "reverse_batch", "reverse_stored")


@contextlib.contextmanager
def _no_checkpoint():
    """Trace with ``jax.checkpoint`` as the identity: the scan stores every residual."""
    original = jax.checkpoint

    def identity(fun, *args, **kwargs):
        return fun

    jax.checkpoint = identity
    try:
        yield
    finally:
        jax.checkpoint = original


def _setup(axis, batch, horizon, dtype):
    nominal = jh.load_axis(axis)
    param = GainParametrisation(jh.design_gains(nominal))
    scen = jh.sample_scenarios(jax.random.key(0), nominal, batch, jh.default_uncertainty(axis))
    scen = cast_floats(scen, dtype)
    model = jax.tree.map(lambda x: jnp.asarray(x, dtype), jh.NominalModel.from_plant(nominal))
    options = jh.SimulationOptions(duration=horizon, metric_start=min(1.0, horizon / 4))
    obj = Objective(param, model, options, jh.LossConfig())
    train, fixed = param.partition(param.init(dtype))
    return obj, train, fixed, scen


def _functions(obj):
    def loss(train, fixed, scen):
        return obj.split_loss(train, fixed, scen)[0]

    def mode(name):
        def fun(train, fixed, scen):
            value, grad, _ = obj.value_and_grad(train, fixed, scen, name)
            return value, grad

        return fun

    def reverse_batch(train, fixed, scen):
        (value, _), grad = jax.value_and_grad(obj.split_loss, has_aux=True)(train, fixed, scen)
        return value, grad

    def reverse_stored(train, fixed, scen):
        with _no_checkpoint():
            return reverse_batch(train, fixed, scen)

    return {
        "loss": loss,
        "forward": mode("forward"),
        "reverse": mode("reverse"),
        "reverse_batch": reverse_batch,
        "reverse_stored": reverse_stored,
    }


def _compile(fun, args):
    t0 = time.perf_counter()
    compiled = jax.jit(fun).lower(*args).compile()
    seconds = time.perf_counter() - t0
    mem = compiled.memory_analysis()
    temp = getattr(mem, "temp_size_in_bytes", None) if mem is not None else None
    return compiled, seconds, temp


def run(axis, batch, horizon, dtypes, modes, repeats, memory=True):
    rows = []
    for dtype_name in dtypes:
        dtype = jnp.dtype(dtype_name)
        obj, train, fixed, scen = _setup(axis, batch, horizon, dtype)
        funs = _functions(obj)
        names = ["loss", *modes]
        compiled, compile_s, temp = {}, {}, {}
        for name in names:
            compiled[name], compile_s[name], temp[name] = _compile(funs[name], (train, fixed, scen))
            jax.block_until_ready(compiled[name](train, fixed, scen))  # warm-up
        # Memory at twice the horizon (compile only).
        temp2 = {n: None for n in names}
        if memory:
            obj2, train2, fixed2, scen2 = _setup(axis, batch, 2 * horizon, dtype)
            funs2 = _functions(obj2)
            temp2 = {n: _compile(funs2[n], (train2, fixed2, scen2))[2] for n in names}
        times = {n: [] for n in names}
        for _ in range(repeats):
            for name in names:
                t0 = time.perf_counter()
                jax.block_until_ready(compiled[name](train, fixed, scen))
                times[name].append(time.perf_counter() - t0)
        # Gradient agreement between the modes.
        grads = {m: compiled[m](train, fixed, scen)[1] for m in modes}
        ref = jnp.stack(jax.tree.leaves(grads[modes[0]]))
        base = min(times["loss"])
        for name in names:
            err = None
            if name in modes:
                g = jnp.stack(jax.tree.leaves(grads[name]))
                err = float(jnp.max(jnp.abs(g - ref)) / jnp.max(jnp.abs(ref)))
            rows.append(
                {
                    "batch": batch,
                    "dtype": dtype_name,
                    "variant": name,
                    "best_s": min(times[name]),
                    "median_s": statistics.median(times[name]),
                    "ratio": min(times[name]) / base,
                    "compile_s": compile_s[name],
                    "temp_MiB": None if temp[name] is None else temp[name] / 2**20,
                    "temp2_MiB": None if temp2[name] is None else temp2[name] / 2**20,
                    "grad_rel_diff": err,
                }
            )
    return rows


def table(rows, axis, horizon, repeats) -> str:
    first = next((r["variant"] for r in rows if r["grad_rel_diff"] is not None), "")
    steps = int(round(horizon / 0.002))
    lines = [
        f"# Gradient cost of the robust loss ({axis}, horizon {horizon:g} s = "
        f"{steps} control steps, best of {repeats}, interleaved)",
        "",
        f"Command: `python -m benchmarks.bench_gradient {' '.join(sys.argv[1:])}`".rstrip(),
        "",
        f"XLA_FLAGS: `{os.environ.get('XLA_FLAGS', '')}`",
        "",
        "| batch | dtype | variant | best [s] | median [s] | x loss | compile [s] | temp MiB "
        f"({horizon:g} s) | temp MiB ({2 * horizon:g} s) | grad rel. diff vs {first} |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]

    def mib(x):
        return "n/a" if x is None else f"{x:.1f}"

    for r in rows:
        diff = "" if r["grad_rel_diff"] is None else f"{r['grad_rel_diff']:.1e}"
        lines.append(
            f"| {r['batch']} | {r['dtype']} | {r['variant']} | {r['best_s']:.3f} | "
            f"{r['median_s']:.3f} | "
            f"{r['ratio']:.2f} | {r['compile_s']:.1f} | {mib(r['temp_MiB'])} | "
            f"{mib(r['temp2_MiB'])} | {diff} |"
        )
    return "\n".join(lines) + "\n"


DESCRIPTION = (
    "Cost of one gradient of the robust tuning loss (reverse, forward and batch modes) against "
    "one forward pass of the same batch, with compile times and XLA's temporary memory; "
    "writes a markdown table and prints it."
)


def _parse(argv):
    parser = argparse.ArgumentParser(
        prog="python -m benchmarks.bench_gradient",
        description=DESCRIPTION,
        formatter_class=HelpFormatter,
    )
    parser.add_argument("--axis", default="bucket", choices=jh.AXES)
    parser.add_argument("--batches", default="64", help="comma-separated batch sizes")
    parser.add_argument("--horizon", type=float, default=4.0, help="simulated time [s]")
    parser.add_argument("--dtypes", default="float32,float64")
    parser.add_argument("--modes", default=",".join(MODES))
    parser.add_argument("--repeats", type=int, default=5, help="timed runs of each mode")
    parser.add_argument("--out", type=Path, default=default_out("gradient"))
    parser.add_argument("--no-memory", action="store_true", help="skip the 2x-horizon compile")
    parser.add_argument(
        "--no-cpu-config", action="store_true", help="XLA defaults (no jh.configure_cpu)"
    )
    args = parser.parse_args(argv)
    args.modes = [m for m in args.modes.split(",") if m]
    bad = [m for m in args.modes if m not in MODES]
    if bad or not args.modes:
        parser.error(f"--modes: unknown mode(s) {bad}; choose from {MODES}")
    args.dtypes = [d for d in args.dtypes.split(",") if d]
    for d in args.dtypes:
        if d not in ("float32", "float64"):
            parser.error(f"--dtypes: unknown dtype {d!r}; choose float32 or float64")
    args.batches = int_list(parser, "--batches", args.batches)
    positive_float(parser, "--horizon", args.horizon)
    if args.repeats < 1:
        parser.error(f"--repeats: must be >= 1, got {args.repeats}")
    steps = int(round(args.horizon / 0.002))
    try:
        # The stored-residuals mode keeps every step of the batch (twice the horizon for the
        # memory check): about a trajectory per sample.
        check_memory(
            sweep_memory_bytes(max(args.batches), 2 * steps, 8, trajectories=max(args.batches)),
            f"--batches {max(args.batches)} x --horizon {args.horizon:g} s ({steps} steps)",
        )
    except ValueError as err:
        parser.error(str(err))
    check_out_file(parser, args.out)
    return args


def main(argv=None) -> int:
    args = _parse(argv)
    if not args.no_cpu_config:
        # The CLI's XLA CPU options (scans as one kernel), set before JAX starts.
        jh.configure_cpu()
    rows = []
    for batch in args.batches:
        rows += run(
            args.axis,
            batch,
            args.horizon,
            args.dtypes,
            args.modes,
            args.repeats,
            not args.no_memory,
        )
    text = table(rows, args.axis, args.horizon, args.repeats)
    print(text)
    atomic_write_text(args.out, text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

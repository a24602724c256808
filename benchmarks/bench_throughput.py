"""Sweep throughput against baselines measured in the same run: ``python -m
benchmarks.bench_throughput``.

Kernels, each timed in its own fresh process (the XLA CPU options are fixed when JAX starts),
interleaved over ``--rounds`` rounds so that load drifting on a shared machine hits them
alike:

- ``run_sweep``: :func:`jaxhydro.run_sweep` of this checkout on the bucket axis at the default
  uncertainty box (``--noise none`` sets every plant's pressure-noise level to 0);
- ``baseline``: the same sweep by jaxhydro at git revision ``--baseline-rev`` (checked out into
  a temporary directory with ``git worktree``; the "previous code" of a redesign);
- ``yardstick``: the independent hand-written kernel ``run.py`` in ``--yardstick DIR`` (the
  project's throughput yardstick; never copied into this repository), when the directory
  exists.

Each process compiles, then reports the median wall time of ``--repeats`` calls, as million
sample-steps per second (N x control steps / s). Same XLA options for all: the small-while-
loop threshold of :func:`jaxhydro.configure_cpu` and one host device. The table gives the
median over rounds and every ratio to ``run_sweep`` computed round by round (then the
median), so a busy moment inflates neither side. Writes ``--out`` (default
``runs/bench/throughput.md``; never a tracked file unless asked).

``--paired`` times run_sweep and the yardstick's own kernel (its ``kernels.py`` and
``model.py`` imported from ``--yardstick DIR`` and set up as its ``run.py`` does, never
copied) in one process per round and dtype, call by call alternately, and gives their ratio
as the median over all pairs of adjacent calls: on a host whose load changes over minutes,
as this project's shared machines do, separate processes can each meet another load (their
round-by-round ratios spread by 2x), adjacent calls seconds apart meet the same.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from jaxhydro.io._cpu import (
    DEFAULT_SMALL_WHILE_LOOP_BYTES,
    MULTI_OUTPUT_FUSION_OPTION,
    SMALL_WHILE_LOOP_OPTION,
)

from ._common import (
    REPO,
    checkout_baseline,
    load_average,
    markdown_table,
    parse_dtypes,
    remove_baseline,
    write_report,
)

DEFAULT_OUT = Path("runs/bench/throughput.md")
DEFAULT_YARDSTICK = REPO.parent / "shared" / "bench" / "yardstick"
# jaxhydro.configure_cpu(multi_output_fusion=True)'s backend options, for both kernels alike.
XLA_OPTIONS = (
    f"--xla_backend_extra_options={SMALL_WHILE_LOOP_OPTION}={DEFAULT_SMALL_WHILE_LOOP_BYTES},"
    f"{MULTI_OUTPUT_FUSION_OPTION}"
)
# How the reports name them.
OPTIONS_TEXT = "XLA small-while-loop and multi-output-fusion options"

# Runs with whichever jaxhydro is first on sys.path (this checkout, or a baseline revision's).
_SETUP = r"""
import json, statistics, sys, time
import jax
jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
import equinox as eqx
import jaxhydro as jh
n, steps, reps = int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[4])
dtype, noise, substeps = sys.argv[3], sys.argv[5], sys.argv[6]
plant = jh.load_axis("bucket")
gains = jh.design_gains(plant)
scen = jh.sample_scenarios(jax.random.key(0), plant, n)
if noise == "none":
    scen = eqx.tree_at(lambda s: s.plant.pressure_noise_std, scen, jnp.zeros(n))
scen = scen.astype(jnp.dtype(dtype))
extra = {} if substeps == "default" else {"substeps": int(substeps)}
opts = jh.SimulationOptions(duration=steps * 0.002, metric_start=min(1.0, steps * 0.001), **extra)
"""
_SWEEP_WORKER = (
    _SETUP
    + r"""
t0 = time.perf_counter()
r = jh.run_sweep(scen, gains, options=opts, chunk_size=None)
first = time.perf_counter() - t0
walls = []
for _ in range(reps):
    w0 = time.perf_counter()
    r = jh.run_sweep(scen, gains, options=opts, chunk_size=None)
    walls.append(time.perf_counter() - w0)
w = statistics.median(walls)
ok = float((r.status == 0).mean())
print(json.dumps(dict(first_call_s=first, wall_s=w, msteps_per_s=n * steps / w / 1e6, ok=ok,
                      rms_mean=float(r.metrics.rms_position_error_m.mean()))))
"""
)


# --paired: run_sweep (as _SWEEP_WORKER) and the yardstick's own kernel (its kernels.py and
# model.py imported from the --yardstick folder, set up as its run.py does) compiled in one
# process, then timed call by call alternately.
_PAIRED_WORKER = (
    _SETUP
    + r"""
yard = sys.argv[7]
sys.path.insert(0, yard)
import kernels as K, model as m
P, Mo = K.sample(n, extras=True)
dt = jnp.dtype(dtype)
f = jax.jit(jax.vmap(K.make_sim(extras=True, n=2, dtype=dt, nsteps=steps), in_axes=(0, 0, None)))
yargs = [{k: jnp.asarray(v, dt) for k, v in d.items()} for d in (P, Mo, m.GAINS0)]
def sweep():
    return jh.run_sweep(scen, gains, options=opts, chunk_size=None)
def yardstick():
    return jax.block_until_ready(f(*yargs))
r = sweep(); yardstick()
walls = {"run_sweep": [], "yardstick": []}
for i in range(reps):
    for name in (("run_sweep", "yardstick") if i % 2 == 0 else ("yardstick", "run_sweep")):
        t0 = time.perf_counter()
        (sweep if name == "run_sweep" else yardstick)()
        walls[name].append(time.perf_counter() - t0)
ratios = [y / s for s, y in zip(walls["run_sweep"], walls["yardstick"])]
rate = {k: n * steps / statistics.median(w) / 1e6 for k, w in walls.items()}
ok = float((r.status == 0).mean())
print(json.dumps(dict(run_sweep=rate["run_sweep"], yardstick=rate["yardstick"],
                      pair_ratios=ratios, ok=ok)))
"""
)


def _env():
    env = dict(os.environ)
    flags = env.get("XLA_FLAGS", "")
    if "--xla_backend_extra_options" not in flags:
        env["XLA_FLAGS"] = (flags + " " + XLA_OPTIONS).strip()
    env.pop("PYTHONPATH", None)
    return env


def _run_worker(
    code: str, cwd: Path, args, dtype: str, extra=(), pythonpath: Path | None = None
) -> dict:
    """A worker script in a fresh process: its last stdout line as JSON, or the error."""
    env = _env()
    if pythonpath is not None:
        env["PYTHONPATH"] = str(pythonpath)
    cmd = [sys.executable, "-c", code, str(args.n), str(args.steps), dtype]
    cmd += [str(args.repeats), args.noise, str(args.substeps), *extra]
    proc = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        return {"error": proc.stderr.strip().splitlines()[-1:] or ["failed"]}
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _run_sweep(cwd: Path, args, dtype: str, pythonpath: Path | None = None) -> dict:
    return _run_worker(_SWEEP_WORKER, cwd, args, dtype, pythonpath=pythonpath)


def _run_paired(directory: Path, args, dtype: str) -> dict:
    return _run_worker(_PAIRED_WORKER, REPO, args, dtype, extra=[str(directory.resolve())])


def _run_yardstick(directory: Path, args, dtype: str) -> dict:
    """The yardstick's row for ``dtype``. run.py times float32, then float64, in one
    process: stopped once it has printed the row asked for (a float32 row then costs no
    float64 run, which on a shared host also keeps the rounds short)."""
    cmd = [sys.executable, "run.py", str(args.n), str(args.steps), str(args.repeats)]
    with tempfile.TemporaryFile("w+") as err:
        proc = subprocess.Popen(
            cmd, cwd=directory, env=_env(), stdout=subprocess.PIPE, stderr=err, text=True
        )
        try:
            for line in proc.stdout:
                try:
                    row = json.loads(line)
                except ValueError:
                    continue
                if row.get("dtype") == dtype:
                    return row
        finally:
            proc.kill()
            proc.wait()
        err.seek(0)
        tail = err.read().strip().splitlines()[-1:]
    if proc.returncode not in (0, -9):
        return {"error": tail or ["failed"]}
    return {"error": [f"yardstick printed no {dtype} row"]}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m benchmarks.bench_throughput",
        description="Sweep throughput against the previous code and the yardstick.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--n", type=int, default=4096, help="samples")
    p.add_argument("--steps", type=int, default=5000, help="control steps (2 ms each)")
    p.add_argument("--dtypes", default="float32,float64")
    p.add_argument("--repeats", type=int, default=3, help="timed calls per process")
    p.add_argument("--rounds", type=int, default=2, help="interleaved rounds")
    p.add_argument("--noise", choices=("default", "none"), default="default")
    p.add_argument(
        "--substeps",
        default="default",
        help="RK4 substeps per period for both jaxhydro kernels (default: each one's default)",
    )
    p.add_argument("--baseline-rev", default=None, help="git revision of the previous code")
    p.add_argument("--yardstick", type=Path, default=DEFAULT_YARDSTICK, help="run.py's folder")
    p.add_argument(
        "--paired",
        action="store_true",
        help="time run_sweep and the yardstick's kernel in one process per round and dtype, "
        "call by call alternately; their ratio: the median over all pairs of adjacent calls",
    )
    p.add_argument("--out", type=Path, default=DEFAULT_OUT)
    p.add_argument("--quick", action="store_true", help="tiny sizes: a smoke test")
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    if args.quick:
        args.n, args.steps, args.repeats, args.rounds = 8, 50, 1, 1
    dtypes = parse_dtypes(args.dtypes)
    if dtypes is None:
        return 2
    if args.out.exists() and args.out.is_dir():
        print(f"error: --out: {args.out} is a directory", file=sys.stderr)
        return 2
    yardstick = args.yardstick if (args.yardstick / "run.py").exists() else None
    if args.paired and yardstick is None:
        print(f"error: --paired: no run.py in {args.yardstick}", file=sys.stderr)
        return 2
    kernels = ["run_sweep"]
    checkout = checkout_baseline(args.baseline_rev)
    if checkout is None:
        return 2
    baseline = checkout[1]
    if baseline is not None:
        kernels.append("baseline")
    if yardstick is not None:
        kernels.append("yardstick")
    load_before = load_average()
    results: dict = {(k, d): [] for k in kernels for d in dtypes}
    pairs: dict = {d: [] for d in dtypes}
    try:
        for r in range(args.rounds):
            for d in dtypes:
                order = kernels if r % 2 == 0 else kernels[::-1]
                if args.paired:  # run_sweep and the yardstick from one process
                    order = [k for k in order if k not in ("run_sweep", "yardstick")]
                    both = _run_paired(yardstick, args, d)
                    print(json.dumps({"round": r, "paired": True, "dtype": d, **both}), flush=True)
                    for k in ("run_sweep", "yardstick"):
                        row = both if "error" in both else {"msteps_per_s": both[k]}
                        results[(k, d)].append(row)
                    pairs[d] += both.get("pair_ratios", [])
                for k in order:
                    if k == "run_sweep":
                        row = _run_sweep(REPO, args, d)
                    elif k == "baseline":
                        row = _run_sweep(baseline, args, d, pythonpath=baseline)
                    else:
                        row = _run_yardstick(yardstick, args, d)
                    print(json.dumps({"round": r, "kernel": k, "dtype": d, **row}), flush=True)
                    results[(k, d)].append(row)
    finally:
        remove_baseline(baseline)
    header = ["kernel", "dtype", "M sample-steps/s (median)", "ratio run_sweep / kernel"]
    rows, errors = [], []
    for d in dtypes:
        for k in kernels:
            runs = results[(k, d)]
            good = [x["msteps_per_s"] for x in runs if "msteps_per_s" in x]
            errors += [f"{k} {d}: {x['error']}" for x in runs if "error" in x]
            ratios = [
                a["msteps_per_s"] / b["msteps_per_s"]
                for a, b in zip(results[("run_sweep", d)], runs, strict=True)
                if "msteps_per_s" in a and "msteps_per_s" in b
            ]
            if args.paired and k == "yardstick":
                ratios = pairs[d]
            rows.append(
                [
                    k,
                    d,
                    f"{statistics.median(good):.3g}" if good else "-",
                    f"{statistics.median(ratios):.3f}" if ratios else "-",
                ]
            )
    paired_text = (
        f" Paired: run_sweep and the yardstick's kernel (imported from its folder, set up as "
        f"its run.py) in one process per round and dtype, timed call by call alternately; "
        f"their ratio is the median over all {args.rounds * args.repeats} pairs of adjacent "
        f"calls (the rates: medians over rounds of each process's median call)."
        if args.paired
        else ""
    )
    body = [
        f"N = {args.n} bucket samples (default box, noise {args.noise}), {args.steps} control "
        f"steps, RK4 x {args.substeps} substeps (yardstick: its own RK4 x 2), median of "
        f"{args.repeats} calls after compile per process, {args.rounds} interleaved "
        f"round(s); one host device, {OPTIONS_TEXT}.{paired_text}"
        f" Baseline revision: {args.baseline_rev or '-'}; yardstick: "
        f"{'yes' if yardstick else 'not found'}. A ratio above 1: run_sweep is faster. "
        f"Load average before: {load_before}.",
        "",
        markdown_table(header, rows),
    ]
    command = f"python -m benchmarks.bench_throughput {' '.join(argv or sys.argv[1:])}"
    title = "Sweep throughput against the previous code and the yardstick"
    return write_report(args.out, title, command, body, errors)


if __name__ == "__main__":
    raise SystemExit(main())

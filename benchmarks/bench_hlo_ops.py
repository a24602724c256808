"""What one control step of a sweep computes, by operation: ``python -m
benchmarks.bench_hlo_ops``.

Counts the operations in the loop body of the optimised HLO that XLA:CPU compiles (the same
XLA options as ``bench_throughput``), recursing into every fusion, for

- ``run_sweep``: one chunk of :func:`jaxhydro.run_sweep`'s compiled program (bucket, default
  box with noise, 128 samples);
- ``baseline``: the same at git revision ``--baseline-rev`` (a ``git worktree``);
- ``yardstick``: the independent hand-written kernel in ``--yardstick DIR`` (never copied
  into this repository), when the folder exists.

A count is of instructions in the program text, one per operation and element of the batch,
not of machine instructions: a division, square root or transcendental costs many
multiplications on a CPU, an integer shift less than one. Writes ``--out`` (default
``runs/bench/hlo_ops.md``).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

from ._common import (
    REPO,
    checkout_baseline,
    markdown_table,
    parse_dtypes,
    remove_baseline,
    write_report,
)
from .bench_throughput import DEFAULT_YARDSTICK, XLA_OPTIONS, _env

DEFAULT_OUT = Path("runs/bench/hlo_ops.md")
# Listed first in the table, in this order; the others follow by count.
EXPENSIVE = ("divide", "sqrt", "rsqrt", "exponential", "tanh", "log-plus-one", "log")

_COUNTER = r"""
import collections, re
def count_ops(text):
    comps, cur = {}, None
    for line in text.splitlines():
        m = re.match(r"^(?:ENTRY )?(%?[\w.\-]+) ", line)
        if m and line.rstrip().endswith("{"):
            cur = m.group(1)
            comps[cur] = []
        elif cur:
            comps[cur].append(line)
    bodies = re.findall(r"body=(%?[\w.\-]+)", text)
    assert len(bodies) == 1, f"expected one while loop, found {len(bodies)}"
    skip = {"fusion", "get-tuple-element", "parameter", "constant", "tuple", "bitcast",
            "broadcast"}
    ops = collections.Counter()
    def walk(name):
        for line in comps[name]:
            m = re.search(r"\s([a-z][\w\-]*)\((?:%|\))", line)
            if not m:
                continue
            for callee in re.findall(r"calls=(%?[\w.\-]+)", line):
                walk(callee)
            if m.group(1) not in skip:
                ops[m.group(1)] += 1
    walk(bodies[0])
    fusions = sum(1 for line in comps[bodies[0]] if re.search(r"\sfusion\(", line))
    return dict(ops), fusions
"""

_SWEEP_WORKER = (
    _COUNTER
    + r"""
import json, sys
import jax
jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
import jaxhydro as jh
from jaxhydro.batch import _sweep as _sweep
dtype, substeps = sys.argv[1], int(sys.argv[2])
plant = jh.load_axis("bucket")
scen = jh.sample_scenarios(jax.random.key(0), plant, 128).astype(jnp.dtype(dtype))
opts = jh.SimulationOptions(duration=0.2, metric_start=0.1, substeps=substeps)
make, text = _sweep._chunk_function, {}
def capture(*a, **k):
    fn = make(*a, **k)
    def call(*args):
        text["hlo"] = fn.lower(*args).compile().as_text()
        return fn(*args)
    return call
_sweep._chunk_function = capture
jh.run_sweep(scen, jh.design_gains(plant), options=opts, chunk_size=128)
ops, fusions = count_ops(text["hlo"])
print(json.dumps({"ops": ops, "fusions": fusions}))
"""
)

_YARDSTICK_WORKER = (
    _COUNTER
    + r"""
import json, sys
import jax
jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
import kernels as K, model as m
dtype = jnp.dtype(sys.argv[1])
P, Mo = K.sample(128, extras=True)
sim = K.make_sim(extras=True, n=2, dtype=dtype, nsteps=100)
f = jax.jit(jax.vmap(sim, in_axes=(0, 0, None)))
args = [{k: jnp.asarray(v, dtype) for k, v in d.items()} for d in (P, Mo, m.GAINS0)]
ops, fusions = count_ops(f.lower(*args).compile().as_text())
print(json.dumps({"ops": ops, "fusions": fusions}))
"""
)


def _count(cmd: list[str], cwd: Path, pythonpath: Path | None = None) -> dict:
    env = _env()
    if pythonpath is not None:
        env["PYTHONPATH"] = str(pythonpath)
    proc = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        return {"error": (proc.stderr.strip().splitlines() or ["failed"])[-1]}
    return json.loads(proc.stdout.strip().splitlines()[-1])


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m benchmarks.bench_hlo_ops",
        description="Operations per control step in the compiled loop body, by kind.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--dtypes", default="float32,float64")
    p.add_argument("--substeps", type=int, default=2, help="RK4 substeps (the yardstick's: 2)")
    p.add_argument("--baseline-rev", default=None, help="git revision of the previous code")
    p.add_argument("--yardstick", type=Path, default=DEFAULT_YARDSTICK, help="run.py's folder")
    p.add_argument("--out", type=Path, default=DEFAULT_OUT)
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    dtypes = parse_dtypes(args.dtypes)
    if dtypes is None:
        return 2
    if args.substeps < 1:
        print(f"error: --substeps: must be >= 1, got {args.substeps}", file=sys.stderr)
        return 2
    if args.out.exists() and args.out.is_dir():
        print(f"error: --out: {args.out} is a directory", file=sys.stderr)
        return 2
    checkout = checkout_baseline(args.baseline_rev)
    if checkout is None:
        return 2
    baseline = checkout[1]
    yardstick = args.yardstick if (args.yardstick / "kernels.py").exists() else None
    counts: dict = {}
    try:
        for d in dtypes:
            sweep = [sys.executable, "-c", _SWEEP_WORKER, d, str(args.substeps)]
            counts[("run_sweep", d)] = _count(sweep, REPO)
            if baseline is not None:
                counts[("baseline", d)] = _count(sweep, baseline, pythonpath=baseline)
            if yardstick is not None:
                cmd = [sys.executable, "-c", _YARDSTICK_WORKER, d]
                counts[("yardstick", d)] = _count(cmd, yardstick)
    finally:
        remove_baseline(baseline)
    errors = [f"{k} {d}: {c['error']}" for (k, d), c in counts.items() if "error" in c]
    good = {key: c for key, c in counts.items() if "error" not in c}
    columns = list(good)
    kinds = {k for c in good.values() for k in c["ops"]}
    rest = sorted(
        kinds - set(EXPENSIVE), key=lambda k: -max(c["ops"].get(k, 0) for c in good.values())
    )
    order = [k for k in EXPENSIVE if k in kinds] + rest
    header = ["operation"] + [f"{k} {d}" for k, d in columns]
    rows = [[k] + [good[c]["ops"].get(k, 0) for c in columns] for k in order]
    rows.append(["all operations"] + [sum(good[c]["ops"].values()) for c in columns])
    rows.append(["fusions (kernels) in the body"] + [good[c]["fusions"] for c in columns])
    body = [
        "Operations per control step and sample in the while-loop body of the optimised HLO "
        "(recursing into fusions): run_sweep's chunk program (bucket, default box with noise, "
        f"128 samples, RK4 x {args.substeps}), the yardstick's (RK4 x 2). XLA_FLAGS: "
        f"`{XLA_OPTIONS}`. Baseline revision: {args.baseline_rev or '-'}.",
        "",
        markdown_table(header, rows),
    ]
    command = f"python -m benchmarks.bench_hlo_ops {' '.join(argv or sys.argv[1:])}"
    return write_report(args.out, "Operations per control step", command.strip(), body, errors)


if __name__ == "__main__":
    raise SystemExit(main())

"""Sweep throughput on one accelerator against N: ``python -m benchmarks.bench_gpu``.

Runs :func:`jaxhydro.run_sweep` on the bucket axis at the default uncertainty box for N from
4096 to 262,144 samples (``--sizes``), in float32 and float64, in one chunk per call (the
whole batch on the device: ``chunk_size = N``), and reports for each (dtype, N): compile time
(first call minus the median call), the median wall time of ``--repeats`` calls, throughput
in million sample-steps per second, and the device's peak memory (``memory_stats()`` where
the backend has it, the process's peak RSS on a CPU). Each dtype runs in a fresh process so
that its compile cache and memory are its own.

It runs wherever JAX runs: on a CPU ``--quick`` (N = 64, 256; 200 steps) keeps it a smoke
test that CI exercises. On a machine with a GPU, run it as one prepared command, e.g.
``python -m benchmarks.bench_gpu --out runs/bench/gpu.md`` (about 5 minutes on one H100 for
the default sizes and 5000 steps), and record the table in ``benchmarks/results/gpu.md``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

from ._common import REPO, markdown_table, write_report

DEFAULT_OUT = Path("runs/bench/gpu.md")
DEFAULT_SIZES = "4096,16384,65536,262144"

_WORKER = r"""
import json, resource, statistics, sys, time
import jax
jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
import jaxhydro as jh
dtype, sizes = sys.argv[1], [int(s) for s in sys.argv[2].split(",")]
steps, reps = int(sys.argv[3]), int(sys.argv[4])
dev = jax.devices()[0]
plant = jh.load_axis("bucket")
gains = jh.design_gains(plant)
opts = jh.SimulationOptions(duration=steps * 0.002, metric_start=min(1.0, steps * 0.001))
for n in sizes:
    scen = jh.sample_scenarios(jax.random.key(0), plant, n).astype(jnp.dtype(dtype))
    t0 = time.perf_counter()
    r = jh.run_sweep(scen, gains, options=opts, chunk_size=n)
    first = time.perf_counter() - t0
    walls = []
    for _ in range(reps):
        w0 = time.perf_counter()
        r = jh.run_sweep(scen, gains, options=opts, chunk_size=n)
        walls.append(time.perf_counter() - w0)
    w = statistics.median(walls)
    stats = dev.memory_stats() if hasattr(dev, "memory_stats") else None
    peak = (stats or {}).get("peak_bytes_in_use")
    if peak is None:
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    print(json.dumps(dict(dtype=dtype, n=n, steps=steps, device=str(dev.device_kind),
        platform=dev.platform, compile_s=max(first - w, 0.0), wall_s=w,
        msteps_per_s=n * steps / w / 1e6, peak_memory_mb=peak / 2**20,
        ok_fraction=float((r.status == 0).mean()))), flush=True)
"""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m benchmarks.bench_gpu",
        description="Sweep throughput, compile time and memory against N on one device.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--sizes", default=DEFAULT_SIZES, help="comma-separated sample counts")
    p.add_argument("--dtypes", default="float32,float64")
    p.add_argument("--steps", type=int, default=5000, help="control steps (2 ms each)")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--out", type=Path, default=DEFAULT_OUT)
    p.add_argument("--quick", action="store_true", help="N = 64, 256 and 200 steps (smoke test)")
    return p


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.quick:
        args.sizes, args.steps, args.repeats = "64,256", 200, 1
    try:
        sizes = [int(s) for s in args.sizes.split(",")]
    except ValueError:
        parser.error(f"--sizes: expected comma-separated integers, got {args.sizes!r}")
    if not all(n >= 1 for n in sizes):
        parser.error("--sizes: every size must be >= 1")
    dtypes = args.dtypes.split(",")
    if not set(dtypes) <= {"float32", "float64"}:
        parser.error(f"--dtypes: choose from float32, float64, got {args.dtypes!r}")
    if args.out.is_dir():
        parser.error(f"--out: {args.out} is a directory")
    rows, errors = [], []
    for dtype in dtypes:
        cmd = [sys.executable, "-c", _WORKER, dtype, ",".join(map(str, sizes))]
        cmd += [str(args.steps), str(args.repeats)]
        proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, check=False)
        for line in proc.stdout.splitlines():
            r = json.loads(line)
            print(line, flush=True)
            rows.append(
                [
                    r["platform"],
                    r["device"],
                    r["dtype"],
                    r["n"],
                    f"{r['compile_s']:.2f}",
                    f"{r['wall_s']:.3f}",
                    f"{r['msteps_per_s']:.3g}",
                    f"{r['peak_memory_mb']:.0f}",
                    f"{r['ok_fraction']:.3f}",
                ]
            )
        if proc.returncode != 0:
            errors.append(f"{dtype}: " + " | ".join(proc.stderr.strip().splitlines()[-3:]))
    header = ["platform", "device", "dtype", "N", "compile [s]", "wall [s]"]
    header += ["M sample-steps/s", "peak memory [MB]", "ok fraction"]
    body = [
        f"run_sweep, bucket, default uncertainty box, {args.steps} control steps, one chunk of N "
        f"per call, median of {args.repeats} calls after compile.",
        "",
        markdown_table(header, rows),
    ]
    command = f"python -m benchmarks.bench_gpu {' '.join(argv or sys.argv[1:])}"
    return write_report(args.out, "Sweep throughput against N on one device", command, body, errors)


if __name__ == "__main__":
    raise SystemExit(main())

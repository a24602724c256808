"""Sweep throughput against the chunk size, per dtype: ``python -m benchmarks.bench_chunks``.

:func:`jaxhydro.run_sweep` compiles one vmapped program for a chunk of samples. Every control
step touches every sample's state in the chunk, so the chunk size trades vector length
(longer loops amortise the per-step overhead) against the working set (a chunk's state,
~40 scalars per sample, should stay in the core's cache). This script measures that trade
on the machine at hand: for each dtype and chunk size it runs the same N samples (the
bucket at the default box), each configuration in a fresh process, and reports the
throughput and the working set per chunk, and what :func:`jaxhydro.batch.auto_chunk_size`
picks on this host (a power of two whose state fills at most ``L2_FRACTION`` of a core's L2
cache, the rule read off ``benchmarks/results/chunks_amd_mof.md``). ``--substeps`` sets the
RK4 substeps per period (default: jaxhydro's, 6; ``benchmarks/results/chunks_amd_x2.md`` is
``--substeps 2``).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

from ._common import REPO, default_substeps, markdown_table, write_report
from .bench_throughput import OPTIONS_TEXT, _env

DEFAULT_OUT = Path("runs/bench/chunks.md")

_WORKER = r"""
import json, statistics, sys, time
import jax
jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
import jaxhydro as jh
n, steps, dtype = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3]
chunk, reps, substeps = int(sys.argv[4]), int(sys.argv[5]), int(sys.argv[6])
plant = jh.load_axis("bucket")
gains = jh.design_gains(plant)
scen = jh.sample_scenarios(jax.random.key(0), plant, n).astype(jnp.dtype(dtype))
opts = jh.SimulationOptions(
    duration=steps * 0.002, metric_start=min(1.0, steps * 0.001), substeps=substeps
)
jh.run_sweep(scen, gains, options=opts, chunk_size=chunk)
walls = []
for _ in range(reps):
    w0 = time.perf_counter()
    jh.run_sweep(scen, gains, options=opts, chunk_size=chunk)
    walls.append(time.perf_counter() - w0)
w = statistics.median(walls)
print(json.dumps(dict(msteps_per_s=n * steps / w / 1e6)))
"""


def _auto_line(n: int, dtypes: list[str], rates: dict, substeps: int) -> str:
    """What :func:`jaxhydro.batch.auto_chunk_size` picks on this host, against the rows."""
    import jaxhydro as jh
    from jaxhydro.batch._sweep import l2_cache_bytes

    parts = []
    for dtype in dtypes:
        itemsize = 4 if dtype == "float32" else 8
        opts = jh.SimulationOptions(substeps=substeps)
        pick = jh.batch.auto_chunk_size(n, opts, itemsize=itemsize)
        text = f"{dtype} {pick}"
        if (dtype, pick) in rates:
            best = max(r for (d, _), r in rates.items() if d == dtype)
            text += f" ({rates[dtype, pick] / best:.2f} of the best row"
            if (dtype, 2048) in rates:
                text += f", {rates[dtype, pick] / rates[dtype, 2048]:.2f}x chunk 2048"
            text += ")"
        parts.append(text)
    return (
        f"`auto_chunk_size` on this host (L2 {l2_cache_bytes() // 1024} KiB per core): "
        + ", ".join(parts)
        + "."
    )


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m benchmarks.bench_chunks",
        description="Sweep throughput against the chunk size, per dtype.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--n", type=int, default=8192, help="samples per sweep")
    p.add_argument("--steps", type=int, default=2000, help="control steps")
    p.add_argument("--chunks", default="256,512,1024,2048,4096,8192")
    p.add_argument("--dtypes", default="float32,float64")
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument(
        "--substeps", type=int, default=None, help="RK4 substeps per period (default: jaxhydro's)"
    )
    p.add_argument("--out", type=Path, default=DEFAULT_OUT)
    p.add_argument("--quick", action="store_true", help="tiny sizes (smoke test)")
    return p


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.quick:
        args.n, args.steps, args.chunks, args.repeats = 16, 50, "4,16", 1
    try:
        chunks = [int(c) for c in args.chunks.split(",")]
    except ValueError:
        parser.error(f"--chunks: expected comma-separated integers, got {args.chunks!r}")
    dtypes = args.dtypes.split(",")
    substeps = args.substeps if args.substeps is not None else default_substeps()
    if substeps < 1:
        parser.error(f"--substeps: expected an integer >= 1, got {substeps}")
    if not set(dtypes) <= {"float32", "float64"}:
        parser.error(f"--dtypes: choose from float32, float64, got {args.dtypes!r}")
    rows, best, errors, rates = [], {}, [], {}
    for dtype in dtypes:
        for chunk in chunks:
            cmd = [sys.executable, "-c", _WORKER, str(args.n), str(args.steps), dtype]
            cmd += [str(chunk), str(args.repeats), str(substeps)]
            proc = subprocess.run(
                cmd, cwd=REPO, env=_env(), capture_output=True, text=True, check=False
            )
            if proc.returncode != 0:
                errors.append(f"{dtype} {chunk}: {proc.stderr.strip().splitlines()[-1:]}")
                continue
            rate = json.loads(proc.stdout.strip().splitlines()[-1])["msteps_per_s"]
            print(json.dumps({"dtype": dtype, "chunk": chunk, "msteps_per_s": rate}), flush=True)
            itemsize = 4 if dtype == "float32" else 8
            rows.append([dtype, chunk, f"{chunk * 40 * itemsize / 1024:.0f}", f"{rate:.3g}"])
            rates[dtype, chunk] = rate
            if rate > best.get(dtype, (0, 0))[1]:
                best[dtype] = (chunk, rate)
    header = ["dtype", "chunk size", "state working set [KiB] (~40 values/sample)"]
    header += ["M sample-steps/s"]
    body = [
        f"N = {args.n} bucket samples, default box, {args.steps} control steps of RK4 x "
        f"{substeps}, one device, "
        f"{OPTIONS_TEXT}, median of {args.repeats} calls after compile.",
        "",
        markdown_table(header, rows),
        "",
        "Best: " + ", ".join(f"{d} chunk {c} ({r:.3g})" for d, (c, r) in best.items()) + ".",
        "",
        _auto_line(args.n, dtypes, rates, substeps),
    ]
    command = f"python -m benchmarks.bench_chunks {' '.join(argv or sys.argv[1:])}"
    title = "Sweep throughput against the chunk size"
    return write_report(args.out, title, command, body, errors)


if __name__ == "__main__":
    raise SystemExit(main())

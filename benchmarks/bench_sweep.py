"""Sweep throughput benchmark: ``python -m benchmarks.bench_sweep``.

Measures, in one run on one machine, the robustness sweep (:func:`jaxhydro.run_sweep` over
:func:`jaxhydro.sample_scenarios` of the bucket axis at the default uncertainty, 20 s
horizon = 10,000 control periods) for N = 1, 64, 1024, 4096 samples in float32 and float64:

- throughput in samples x control steps per second (median wall time of ``--repeats`` runs
  after a first, compiling run) and the CPU time of the same runs;
- compile time (first run minus the median run);
- peak memory (``ru_maxrss`` of a fresh worker process per configuration);
- the ratio against (a) a plain ``scipy.integrate.solve_ivp`` LSODA loop over samples of the
  same model (:mod:`benchmarks.scipy_baseline`; a few samples over a short horizon,
  extrapolated per control step) and (b) a hand-written fixed-step ``lax.scan`` RK4 of the
  same closed loop (:mod:`benchmarks.rk4_baseline`), run with the same chunking, sharding
  and XLA options as the sweep;
- float32 against float64 on the summary statistics;
- the project's throughput yardstick, the independent hand-written kernel ``run.py`` in
  ``--yardstick DIR`` (default :data:`DEFAULT_YARDSTICK`, the shared bench folder next to
  the checkout; never copied into this repository), run as a subprocess beside
  ``run_sweep`` at the largest N in the same invocation, with the same XLA options and
  one device each, at the yardstick's integrator (RK4 x 2), interleaved over two rounds
  (:mod:`benchmarks.bench_throughput`'s workers).

Writes a markdown table to ``--out`` (default ``runs/bench/sweep.md``; the tracked table
``benchmarks/results/sweep.md`` is updated only when ``--out`` names it) and prints it.
``--quick`` runs a small subset (a smoke test, not a measurement). The XLA CPU options of
:func:`jaxhydro.configure_cpu` (whole-loop kernels, one host device per core) are on unless
``--no-xla-options``; a user's own ``XLA_FLAGS`` are kept.

Timings on a shared machine are noisy: each configuration runs ``--repeats`` times and the
median is reported, the ratios compare runs made in the same invocation, and the load average
before and after is recorded.
"""

from __future__ import annotations

import argparse
import functools
import sys
from pathlib import Path

import numpy as np

from jaxhydro.io._cli import HelpFormatter, Progress, check_memory, sweep_memory_bytes

from ._common import (
    REPO,
    check_out_file,
    default_out,
    default_substeps,
    emit,
    fmt,
    int_list,
    load_average,
    machine_info,
    markdown_table,
    peak_rss_mb,
    positive_float,
    rss_mb,
    run_workers,
    timed,
    write_atomic,
)

DEFAULT_OUT = default_out("sweep")
DEFAULT_YARDSTICK = REPO.parent / "shared" / "bench" / "yardstick"
SUMMARY_METRICS = ("rms_position_error_m", "rms_force_error_N", "saturation_fraction")
SUMMARY_STATS = ("mean", "p50", "p95")
CONTROL_PERIOD = 0.002


def _options(jh, spec):
    return jh.SimulationOptions(
        control_period=CONTROL_PERIOD,
        duration=spec["duration"],
        metric_start=min(1.0, spec["duration"] / 2),
    )


@functools.cache
def _axis(axis: str):
    import jaxhydro as jh

    plant = jh.load_axis(axis)
    return plant, jh.design_gains(plant)


def _scenarios(jax, jh, spec, n):
    plant, gains = _axis(spec["axis"])
    # Sampled in float64 and cast, so both precisions see the same plants.
    scen = jh.sample_scenarios(jax.random.key(spec["seed"]), plant, n)
    return plant, gains, scen


def _summary(jh, metrics, status) -> dict:
    result = jh.SweepResult(metrics, np.asarray(status, np.int32))
    s = jh.summarize(result, SUMMARY_METRICS)
    return {
        "failed": s["failed"],
        "stats": {m: {k: s[m][k] for k in SUMMARY_STATS} for m in SUMMARY_METRICS},
        "rms_position_error_m": np.asarray(metrics.rms_position_error_m, float).tolist(),
    }


def _rk4_sweep(jax, jh, scen, gains, opts, sharded):
    """The hand-written RK4 over the batch, chunked and sharded as run_sweep does it."""
    import jax.numpy as jnp
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    from .rk4_baseline import simulate_rk4

    n = scen.size
    dtype = jnp.result_type(scen.plant.mass)
    devices = jax.device_count() if sharded else 1
    chunk = jh.batch.auto_chunk_size(n, opts, np.dtype(dtype).itemsize, devices) * devices
    model = jax.tree.map(lambda x: jnp.asarray(x, dtype), jh.NominalModel.from_plant(scen.nominal))
    gains = jax.tree.map(lambda x: jnp.asarray(x, dtype), gains)
    key_impl = jax.random.key_impl(scen.noise_key)
    keys = np.asarray(jax.random.key_data(scen.noise_key))
    plant_np = jax.tree.map(np.asarray, scen.plant)
    p1, p2 = (np.asarray(p, dtype) for p in scen.initial_pressures)

    def one(plant, p1, p2, key_data, gains, model):
        key = jax.random.wrap_key_data(key_data, impl=key_impl)
        metrics, status = simulate_rk4(
            plant,
            gains,
            model,
            duration=opts.duration,
            period=opts.control_period,
            substeps=opts.substeps,
            metric_start=opts.metric_start,
            initial_pressures=(p1, p2),
            noise_key=key,
        )
        return metrics, status

    fn = jax.vmap(one, in_axes=(0, 0, 0, 0, None, None))
    put = jnp.asarray
    if sharded:
        mesh = Mesh(np.asarray(jax.devices()), ("batch",))
        batch, shared = PartitionSpec("batch"), PartitionSpec()
        fn = jax.shard_map(
            fn,
            mesh=mesh,
            in_specs=(batch, batch, batch, batch, shared, shared),
            out_specs=batch,
            check_vma=False,
        )
        sharding = NamedSharding(mesh, batch)

        def put(x):
            return jax.device_put(np.ascontiguousarray(x), sharding)

    fn = jax.jit(fn)

    def run():
        parts, statuses = [], []
        for start in range(0, n, chunk):
            stop = min(start + chunk, n)
            index = np.arange(start, start + chunk)
            index = np.where(index < stop, index, start)

            def take(x, index=index):
                return put(np.asarray(x)[index])

            metrics, status = fn(
                jax.tree.map(take, plant_np), take(p1), take(p2), take(keys), gains, model
            )
            parts.append({k: np.asarray(v)[: stop - start] for k, v in metrics.items()})
            statuses.append(np.asarray(status)[: stop - start])
        metrics = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
        return jh.loop.Metrics(**metrics), np.concatenate(statuses)

    return run, chunk


def _measure_jax(spec: dict) -> dict:
    import jax
    import jax.numpy as jnp

    import jaxhydro as jh

    n, dtype = spec["n"], jnp.dtype(spec["dtype"])
    plant, gains, scen = _scenarios(jax, jh, spec, n)
    scen = scen.astype(dtype)
    opts = _options(jh, spec)
    sharded = jax.device_count() > 1 and n >= jax.device_count()
    out = {}
    if spec["engine"] == "sweep":

        def run():
            r = jh.run_sweep(scen, gains, options=opts, sharded=sharded)
            out["last"] = (r.metrics, r.status)

        devices = jax.device_count() if sharded else 1
        chunk = jh.batch.auto_chunk_size(n, opts, dtype.itemsize, devices) * devices
    else:
        rk4, chunk = _rk4_sweep(jax, jh, scen, gains, opts, sharded)

        def run():
            out["last"] = rk4()

    setup_rss = rss_mb()
    first, walls, cpus, compile_s = timed(run, spec["repeats"])
    wall = float(np.median(walls))
    steps = opts.num_steps
    return {
        "spec": spec,
        "devices": jax.device_count() if sharded else 1,
        "chunk": chunk,
        "first_s": first,
        "compile_s": compile_s,
        "wall_s": wall,
        "walls_s": walls,
        "cpu_s": float(np.median(cpus)),
        "sample_steps_per_s": n * steps / wall,
        "setup_rss_mb": setup_rss,
        "peak_rss_mb": peak_rss_mb(),
        **_summary(jh, *out["last"]),
    }


def _measure_scipy(spec: dict) -> dict:
    import time

    import jax
    import jax.numpy as jnp

    import jaxhydro as jh

    from .scipy_baseline import GAIN_FIELDS, MODEL_FIELDS, PLANT_FIELDS, simulate_scipy

    k = spec["n"]
    plant, gains, scen = _scenarios(jax, jh, spec, spec["pool"])
    model = jh.NominalModel.from_plant(plant)
    opts = _options(jh, spec)
    steps = opts.num_steps
    g = {name: float(getattr(gains, name)) for name in GAIN_FIELDS}
    m = {name: float(getattr(model, name)) for name in MODEL_FIELDS}
    sim = jax.jit(
        lambda p, p0, key: (
            jh.simulate(
                p,
                gains,
                model,
                options=opts,
                initial_pressures=p0,
                noise_key=key,
                save_trajectory=False,
            ).metrics.rms_position_error_m
        )
    )
    times, rel, infos = [], [], []
    for i in range(k):
        pl = jax.tree.map(lambda x, i=i: x[i], scen.plant)
        p0 = (scen.initial_pressures[0][i], scen.initial_pressures[1][i])
        key = scen.noise_key[i]
        noise = np.asarray(jax.random.normal(key, (steps, 2), jnp.float64) * pl.pressure_noise_std)
        t0 = time.perf_counter()
        metrics, info = simulate_scipy(
            {name: float(getattr(pl, name)) for name in PLANT_FIELDS},
            g,
            m,
            (float(p0[0]), float(p0[1])),
            noise,
            duration=opts.duration,
            period=opts.control_period,
            metric_start=opts.metric_start,
        )
        times.append(time.perf_counter() - t0)
        infos.append(info)
        if spec["check"] and info["aborted_at"] is None:
            ref = float(sim(pl, p0, key))
            rel.append(abs(metrics["rms_position_error_m"] - ref) / ref)
    total = float(np.sum(times))
    done = int(sum(info["steps"] for info in infos))
    # Conservative throughput: over the samples that LSODA finished (a stalled period costs
    # ~1e5 evaluations and would make scipy look slower still).
    clean = [i for i, info in enumerate(infos) if info["aborted_at"] is None] or range(k)
    clean_steps = sum(infos[i]["steps"] for i in clean)
    clean_time = float(sum(times[i] for i in clean))
    return {
        "spec": spec,
        "devices": 1,
        "wall_s": total,
        "steps_done": done,
        "per_step_ms": clean_time / max(clean_steps, 1) * 1e3,
        "per_step_ms_all": total / max(done, 1) * 1e3,
        "sample_steps_per_s": clean_steps / clean_time,
        "solver_failures": int(sum(info["failures"] for info in infos)),
        "aborted": [
            {"sample": i, "at_s": info["aborted_at"]}
            for i, info in enumerate(infos)
            if info["aborted_at"] is not None
        ],
        "rms_rel_diff_vs_simulate_max": float(np.max(rel)) if rel else None,
        "peak_rss_mb": peak_rss_mb(),
    }


def worker(specs: list[dict]) -> int:
    import jaxhydro as jh

    # Before anything starts JAX's backend: the XLA options and the device count.
    cpu = jh.configure_cpu(
        devices=specs[0]["devices"],
        small_while_loops=specs[0]["xla_options"],
        # Forward sweeps only: the multi-output fusion that configure_cpu offers as an opt-in.
        multi_output_fusion=specs[0]["xla_options"] and specs[0].get("multi_output_fusion", True),
    )
    import jax

    jax.config.update("jax_enable_x64", True)
    for spec in specs:
        try:
            result = _measure_scipy(spec) if spec["engine"] == "scipy" else _measure_jax(spec)
        except Exception as err:  # report, and keep measuring the others
            result = {"spec": spec, "error": f"{type(err).__name__}: {err}"}
        result["xla_flags"] = cpu["xla_flags"]
        result["device_count"] = jax.device_count()
        emit(result)
    return 0


DESCRIPTION = (
    "Sweep throughput benchmark: jaxhydro.run_sweep of the bucket axis at the default "
    "uncertainty against a scipy LSODA loop and a hand-written RK4 scan, for several sample "
    "counts and float32/float64; writes a markdown table and prints it. Each configuration "
    "runs in a fresh worker process; --quick runs a small smoke-test subset."
)


def _parse(argv):
    ap = argparse.ArgumentParser(
        prog="python -m benchmarks.bench_sweep",
        description=DESCRIPTION,
        formatter_class=HelpFormatter,
    )
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT, help="markdown table to write")
    ap.add_argument("--quick", action="store_true", help="small smoke-test subset")
    ap.add_argument(
        "--sizes", type=str, default=None, help="comma-separated N values; default 1,64,1024,4096"
    )
    ap.add_argument("--dtypes", type=str, default=None, help="default float32,float64")
    ap.add_argument("--duration", type=float, default=None, help="horizon [s]; default 20")
    ap.add_argument("--repeats", type=int, default=None, help="timed runs per config; default 3")
    ap.add_argument("--axis", default="bucket", choices=("boom", "stick", "bucket"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--devices", default="auto", help="host devices: 'auto' (one per core) or N")
    ap.add_argument(
        "--no-xla-options", action="store_true", help="without jaxhydro.configure_cpu options"
    )
    ap.add_argument("--scipy-samples", type=int, default=None, help="scipy samples; default 3")
    ap.add_argument(
        "--scipy-duration", type=float, default=None, help="scipy horizon [s]; default 1"
    )
    ap.add_argument("--no-rk4", action="store_true", help="skip the hand-written RK4 baseline")
    ap.add_argument(
        "--no-variants",
        action="store_true",
        help="skip the headline config's one-device and no-XLA-options runs",
    )
    ap.add_argument(
        "--yardstick",
        type=Path,
        default=DEFAULT_YARDSTICK,
        help="folder of the yardstick's run.py (skipped when absent)",
    )
    ap.add_argument("--no-yardstick", action="store_true", help="skip the yardstick rows")
    ap.add_argument("--timeout", type=float, default=3600.0, help="per worker process [s]")
    ap.add_argument("--worker", type=str, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker is not None:
        return args
    quick = args.quick
    args.sizes = int_list(ap, "--sizes", args.sizes or ("4" if quick else "1,64,1024,4096"))
    args.dtypes = (args.dtypes or ("float32" if quick else "float32,float64")).split(",")
    for d in args.dtypes:
        if d not in ("float32", "float64"):
            ap.error(f"--dtypes: unknown dtype {d!r}; choose float32 or float64")
    positive_float(ap, "--duration", args.duration)
    positive_float(ap, "--scipy-duration", args.scipy_duration)
    positive_float(ap, "--timeout", args.timeout)
    for name in ("repeats", "scipy_samples"):
        value = getattr(args, name)
        if value is not None and value < 1:
            ap.error(f"--{name.replace('_', '-')}: must be >= 1, got {value}")
    args.duration = args.duration or (0.2 if quick else 20.0)
    args.repeats = args.repeats or (1 if quick else 3)
    args.scipy_samples = args.scipy_samples or (1 if quick else 3)
    args.scipy_duration = args.scipy_duration or (0.05 if quick else 1.0)
    args.variants = not (args.no_variants or quick)
    if args.devices != "auto":
        try:
            args.devices = int(args.devices)
        except ValueError:
            ap.error(f"--devices: 'auto' or an integer >= 1, got {args.devices!r}")
        if args.devices < 1:
            ap.error(f"--devices: must be >= 1, got {args.devices}")
    steps = int(round(args.duration / CONTROL_PERIOD))
    try:
        check_memory(
            sweep_memory_bytes(max(args.sizes), steps, 8, trajectories=0)
            + args.scipy_samples * int(round(args.scipy_duration / CONTROL_PERIOD)) * 64,
            f"--sizes {max(args.sizes)} x --duration {args.duration:g} s ({steps} control steps)",
        )
    except ValueError as err:
        ap.error(str(err))
    check_out_file(ap, args.out)
    return args


def _specs(args) -> list[list[dict]]:
    """Worker groups: one process per configuration (isolated peak memory), or one for all
    with --quick."""
    base = {
        "axis": args.axis,
        "seed": args.seed,
        "devices": args.devices,
        "xla_options": not args.no_xla_options,
        "repeats": args.repeats,
    }
    specs = []
    for dtype in args.dtypes:
        for n in args.sizes:
            engines = ("sweep",) if args.no_rk4 else ("rk4", "sweep")
            for engine in engines:
                specs.append(
                    dict(base, engine=engine, dtype=dtype, n=n, duration=args.duration, variant="")
                )
    if args.variants:
        # What each XLA CPU option is worth, on the headline configuration.
        head = dict(
            base, engine="sweep", dtype="float32", n=max(args.sizes), duration=args.duration
        )
        repeats = max(1, min(args.repeats, 2))
        if args.devices == "auto" or args.devices > 1:
            specs.append(dict(head, devices=1, repeats=repeats, variant="one device"))
        if not args.no_xla_options:
            specs.append(dict(head, xla_options=False, repeats=repeats, variant="no XLA options"))
            for dtype in args.dtypes:
                specs.append(
                    dict(
                        head,
                        dtype=dtype,
                        multi_output_fusion=False,
                        repeats=repeats,
                        variant="no multi-output fusion",
                    )
                )
    specs.append(
        dict(
            base,
            engine="scipy",
            dtype="float64",
            n=args.scipy_samples,
            pool=max(args.sizes + [args.scipy_samples]),
            duration=args.scipy_duration,
            # cross-check against simulate (one more compile; skipped in the smoke test)
            check=not args.quick,
            variant="",
        )
    )
    return [specs] if args.quick else [[s] for s in specs]


def _report(args, argv, info, results, load_before, load_after) -> str:
    ok = [r for r in results if "error" not in r]
    errors = [r for r in results if "error" in r]
    scipy = next((r for r in ok if r["spec"]["engine"] == "scipy"), None)

    def find(engine, dtype, n, variant=""):
        return next(
            (
                r
                for r in ok
                if r["spec"]["engine"] == engine
                and r["spec"]["dtype"] == dtype
                and r["spec"]["n"] == n
                and r["spec"]["variant"] == variant
            ),
            None,
        )

    steps = int(round(args.duration / CONTROL_PERIOD))
    rows = []
    for dtype in args.dtypes:
        for n in args.sizes:
            rk4 = find("rk4", dtype, n)
            for engine in ("sweep", "rk4"):
                r = find(engine, dtype, n)
                if r is None:
                    continue
                vs_rk4 = r["wall_s"] / rk4["wall_s"] if (engine == "sweep" and rk4) else None
                cpu_rk4 = r["cpu_s"] / rk4["cpu_s"] if (engine == "sweep" and rk4) else None
                vs_scipy = r["sample_steps_per_s"] / scipy["sample_steps_per_s"] if scipy else None
                agree = None
                if engine == "sweep" and rk4:
                    a = np.asarray(r["rms_position_error_m"])
                    b = np.asarray(rk4["rms_position_error_m"])
                    agree = float(np.median(np.abs(a - b) / np.maximum(np.abs(b), 1e-30)))
                rows.append(
                    [
                        "run_sweep" if engine == "sweep" else "hand-written RK4",
                        dtype,
                        n,
                        f"{r['devices']} (chunk {r['chunk']})",
                        fmt(r["compile_s"], ".1f"),
                        fmt(r["wall_s"], ".3g"),
                        fmt(r["cpu_s"], ".3g"),
                        fmt(r["sample_steps_per_s"], ".3g"),
                        fmt(r["peak_rss_mb"], ".0f"),
                        fmt(vs_rk4, ".2f"),
                        fmt(cpu_rk4, ".2f"),
                        fmt(vs_scipy, ".0f"),
                        r["failed"]["count"],
                        fmt(agree, ".1e"),
                    ]
                )
    header = [
        "engine",
        "dtype",
        "N",
        "devices",
        "compile [s]",
        "wall [s]",
        "CPU [s]",
        "samples x steps / s",
        "peak RSS [MB]",
        "time / RK4",
        "CPU / RK4",
        "x scipy",
        "failed",
        "median rel. diff vs RK4",
    ]
    lines = [
        "# Sweep benchmark",
        "",
        f"Command: `python -m benchmarks.bench_sweep {' '.join(argv)}`".replace("  ", " "),
        "",
        f"Machine: {info['cpu']}, {info['cores']} usable cores; Python {info['python']}, "
        f"JAX {info['jax']}; {info['date']}. Load average (1/5/15 min) before: "
        f"{load_before}; after: {load_after}.",
        "",
        f"Workload: {args.axis} axis, default uncertainty (`sample_scenarios`, seed "
        f"{args.seed}), design-rule gains, {args.duration:g} s horizon = {steps} control "
        f"steps of {CONTROL_PERIOD * 1e3:g} ms, RK4 x {default_substeps()} substeps (the "
        "default); wall = median of "
        f"{args.repeats} runs after a first (compiling) run; compile = JAX's tracing + "
        "lowering + XLA compile time in that first run (jax.monitoring events).",
        "",
        "XLA options: "
        + (
            "none (`--no-xla-options`)"
            if args.no_xla_options
            else f"`jaxhydro.configure_cpu(devices={args.devices!r})` -> XLA_FLAGS=`"
            + (ok[0]["xla_flags"] if ok else "?")
            + f"`, {ok[0]['device_count'] if ok else '?'} host devices"
        )
        + "; user XLA_FLAGS at start: `"
        + (info["user_xla_flags"] or "(none)")
        + "`.",
        "",
        markdown_table(header, rows),
        "",
        "`time / RK4`, `CPU / RK4`: wall and CPU time of run_sweep over those of the "
        "hand-written lax.scan RK4 (same equations, chunks, sharding and options) in the same "
        "run; each runs in its own process, so under changing load the CPU ratio is the "
        "steadier one. `x scipy`: per-sample throughput (wall) over that of the scipy loop "
        "below (its finished samples). `median rel. diff vs RK4`: per-sample "
        "rms_position_error_m of run_sweep against the RK4 baseline (same samples). Peak RSS "
        "is ru_maxrss of the worker process (Python + JAX + data; one process per "
        "configuration unless --quick).",
        "",
    ]
    if scipy:
        lines += [
            f"scipy baseline: `solve_ivp(method='LSODA', rtol=1e-6)` per control period, "
            f"{scipy['spec']['n']} samples x {scipy['spec']['duration']:g} s "
            f"({scipy['steps_done']} periods completed"
            + (
                "; aborted (LSODA stalled, > 1e5 right-hand-side evaluations in one period, "
                "at the p = 0 cavitation bound): "
                + ", ".join(
                    f"sample {a['sample']} at t = {a['at_s']:.3f} s" for a in scipy["aborted"]
                )
                if scipy["aborted"]
                else ""
            )
            + f"; all periods: {scipy['per_step_ms_all']:.3g} ms each): finished samples "
            f"{scipy['per_step_ms']:.3g} ms per control step = "
            f"{scipy['per_step_ms'] * 1e-3 * steps:.3g} s "
            f"per sample at {args.duration:g} s (extrapolated), "
            f"{scipy['sample_steps_per_s']:.3g} samples x steps / s; solver failures "
            f"{scipy['solver_failures']}"
            + (
                "; its rms position error agrees with `simulate` (float64) to "
                f"{scipy['rms_rel_diff_vs_simulate_max']:.1e} (max relative)."
                if scipy["rms_rel_diff_vs_simulate_max"] is not None
                else "."
            ),
            "",
        ]
    if "float32" in args.dtypes and "float64" in args.dtypes:
        agree_rows = []
        for n in args.sizes:
            a, b = find("sweep", "float32", n), find("sweep", "float64", n)
            if a is None or b is None:
                continue
            row = [n]
            for m in SUMMARY_METRICS:
                for s in SUMMARY_STATS:
                    x, y = a["stats"][m][s], b["stats"][m][s]
                    row.append(
                        fmt(abs(x - y) / abs(y) * 100, ".2f")
                        if x is not None and y not in (None, 0)
                        else ("0" if x == y else "-")
                    )
            agree_rows.append(row)
        lines += [
            "float32 vs float64 (run_sweep, same samples): |f32 - f64| / |f64| of the summary "
            "statistics [%]",
            "",
            markdown_table(
                ["N"] + [f"{m} {s}" for m in SUMMARY_METRICS for s in SUMMARY_STATS],
                agree_rows,
            ),
            "",
        ]
    head = find("sweep", "float32", max(args.sizes))
    if head is not None:
        lines += [
            f"Headline: {max(args.sizes)} samples x {steps} steps, float32: "
            f"**{head['wall_s']:.2f} s** wall after compile ({head['cpu_s']:.2f} s CPU), "
            f"compile {head['compile_s']:.1f} s.",
            "",
        ]
        variant_rows = []
        variants = [("one device", "float32"), ("no XLA options", "float32")]
        variants += [("no multi-output fusion", d) for d in args.dtypes]
        for variant, dtype in variants:
            r = find("sweep", dtype, max(args.sizes), variant)
            base = find("sweep", dtype, max(args.sizes))
            if r is None or base is None:
                continue
            variant_rows.append(
                [
                    variant,
                    dtype,
                    r["devices"],
                    fmt(r["compile_s"], ".1f"),
                    fmt(r["wall_s"], ".3g"),
                    fmt(r["cpu_s"], ".3g"),
                    fmt(r["sample_steps_per_s"], ".3g"),
                    fmt(r["wall_s"] / base["wall_s"], ".2f"),
                    fmt(r["cpu_s"] / base["cpu_s"], ".2f"),
                ]
            )
        if variant_rows:
            lines += [
                f"What the options are worth (run_sweep, N = {max(args.sizes)}, same run; "
                "ratios against the row of the main table with the same dtype and N, which has "
                "them all):",
                "",
                markdown_table(
                    [
                        "without",
                        "dtype",
                        "devices",
                        "compile [s]",
                        "wall [s]",
                        "CPU [s]",
                        "samples x steps / s",
                        "wall / with",
                        "CPU / with",
                    ],
                    variant_rows,
                ),
                "",
            ]
    if errors:
        lines += ["Errors:", ""] + [f"- {r['spec']}: {r['error']}" for r in errors] + [""]
    lines += [
        "Caveat: the machine is shared with other jobs, so absolute wall times vary between "
        "runs (compare the CPU column and the ratios measured in the same run); with all "
        "cores free, wall time is about CPU time / devices.",
        "",
    ]
    return "\n".join(lines)


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = _parse(argv)
    if args.worker is not None:
        import json

        return worker(json.loads(args.worker))
    info = machine_info()
    load_before = load_average()
    groups = _specs(args)
    results = []
    # Each configuration compiles in its own worker: no separate compiling phase here. A
    # tqdm bar on a terminal, periodic plain lines in a log.
    total = sum(len(g) for g in groups)
    with Progress(total, "bench_sweep", "config", compiling=False, interval=30.0) as bar:
        for group in groups:
            results += run_workers("benchmarks.bench_sweep", group, args.timeout)
            bar.update(len(group))
    text = _report(args, argv, info, results, load_before, load_average())
    if not args.no_yardstick and (args.yardstick / "run.py").exists():
        text += yardstick_section(args, results)
    write_atomic(args.out, text)
    print(text)
    return 1 if any("error" in r for r in results) else 0


def yardstick_section(args, results) -> str:
    """Markdown: run_sweep against the yardstick at the largest N, per dtype (module doc)."""
    import json
    import statistics
    from types import SimpleNamespace

    from .bench_throughput import OPTIONS_TEXT, _run_sweep, _run_yardstick

    n = max(args.sizes)
    steps = int(round(args.duration / CONTROL_PERIOD))
    cfg = SimpleNamespace(n=n, steps=steps, repeats=args.repeats, noise="default", substeps=2)
    rounds = 1 if args.quick else 2
    scipy = [r for r in results if r.get("spec", {}).get("engine") == "scipy" and "error" not in r]
    scipy_rate = scipy[0]["sample_steps_per_s"] if scipy else None
    lines = [
        "",
        f"Against the yardstick (`{args.yardstick.name}/run.py`, independent hand-written kernel, "
        f"no noise, 2 metrics): N = {n}, {steps} control steps, RK4 x 2 in both, one device, "
        f"{OPTIONS_TEXT}, median of the timed calls per process, {rounds} "
        "interleaved round(s); ratio = run_sweep / yardstick per round, then the median "
        "(above 1: run_sweep faster).",
        "",
    ]
    header = ["dtype", "run_sweep M sample-steps/s", "yardstick M sample-steps/s", "ratio"]
    header += ["run_sweep x scipy"] if scipy_rate else []
    rows = []
    for d in args.dtypes:
        got = {"run_sweep": [], "yardstick": []}
        for r in range(rounds):  # interleaved: a busy moment hits both kernels alike
            for name in ("run_sweep", "yardstick") if r == 0 else ("yardstick", "run_sweep"):
                if name == "run_sweep":
                    row = _run_sweep(REPO, cfg, d)
                else:
                    row = _run_yardstick(args.yardstick, cfg, d)
                print(json.dumps({"round": r, "kernel": name, "dtype": d, **row}), flush=True)
                got[name].append(row)
        sweep, yard = got["run_sweep"], got["yardstick"]
        ok = [
            (a, b)
            for a, b in zip(sweep, yard, strict=True)
            if "msteps_per_s" in a and "msteps_per_s" in b
        ]
        if not ok:
            errors = [x.get("error") for x in sweep + yard if "error" in x]
            rows.append([d, "error", "error", f"{errors[:1]}"] + ([""] if scipy_rate else []))
            continue
        a = statistics.median(x["msteps_per_s"] for x, _ in ok)
        b = statistics.median(y["msteps_per_s"] for _, y in ok)
        ratio = statistics.median(x["msteps_per_s"] / y["msteps_per_s"] for x, y in ok)
        row = [d, f"{a:.3g}", f"{b:.3g}", f"{ratio:.3g}"]
        if scipy_rate:
            row.append(f"{a * 1e6 / scipy_rate:.0f}")
        rows.append(row)
    lines.append(markdown_table(header, rows))
    if scipy_rate:
        lines.append("")
        lines.append(
            "`run_sweep x scipy`: per-sample throughput of this one-device RK4 x 2 run over the "
            "scipy LSODA loop's above (single core, finished samples)."
        )
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    raise SystemExit(main())

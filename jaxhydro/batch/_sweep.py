"""Vectorised robustness sweeps: many uncertain plants in one jit-compiled, vmapped call.

:func:`run_sweep` simulates every scenario of a :class:`~jaxhydro.Scenarios` batch with
``simulate(..., save_trajectory=False)`` (streaming metrics only), in chunks of a fixed size
so that memory stays bounded for any N: the function is compiled once for the chunk shape, the
last chunk is padded with copies of a valid sample and the padding is dropped. Each sample
keeps its own status flag; :func:`summarize` reports failed samples (count and reason) and
computes every statistic over the successful ones only.

**Across devices.** With ``sharded=True`` each call takes ``chunk_size`` samples per device,
placed with a ``NamedSharding`` over a 1-D ``Mesh`` of all ``jax.devices()`` (axis
``"batch"``, the batch axis split; gains and the nominal model replicated), and
``jax.shard_map`` runs the same vmapped program of ``chunk_size`` samples on every device. A
device runs the per-sample computation of the single-device run on a chunk of the same size:
the status flags and the accumulated sums are bitwise identical. One caveat, measured and
tested: the final division of a sum by the (sample-independent) step count may differ by
1 ulp, because XLA rewrites ``x / broadcast(count)`` as ``x * (1 / count)`` in the
single-partition program but keeps the division in the SPMD-partitioned one (relative
difference <= 2e-16 in float64). On a CPU,
``XLA_FLAGS=--xla_force_host_platform_device_count=2`` (set before JAX initialises) makes two
host devices that use both cores.

**Multi-host.** The same code runs on several hosts (processes): call
``jax.distributed.initialize()`` (coordinator address, process count and id from the cluster
environment, or given explicitly) at the start of every process, before any other JAX call,
then run the same script everywhere with the same seed. ``jax.devices()`` then lists the
devices of all hosts and the mesh spans them; every process samples the same scenarios from the
same key and builds its global chunk with ``jax.make_array_from_callback``, which only
materialises the shards of its own devices; results are gathered to every process with
``multihost_utils.process_allgather``, so :func:`summarize` and the outputs are identical on
all hosts (write files from ``jax.process_index() == 0`` only)::

    import jax, jaxhydro as jh
    jax.distributed.initialize()          # one process per host
    scen = jh.sample_scenarios(jax.random.key(seed), plant, 100_000)
    result = jh.run_sweep(scen, gains, sharded=True)
    if jax.process_index() == 0:
        print(jh.summarize(result))
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from jaxtyping import Int

from ..control._gains import Gains, NominalModel
from ..control._systems import ControlSystem
from ..loop._closed_loop import RESULTS, SimulationResult, simulate, status_message
from ..loop._metrics import METRIC_NAMES, AbstractMetric, Metrics
from ..loop._options import SimulationOptions
from ..loop._references import check_reference
from ..loop._sensors import AbstractSensor
from ._uncertainty import Scenarios

# Memory bound of one chunk's per-sample arrays (noise drawn up front, scan inputs).
DEFAULT_CHUNK_BYTES = 256 * 2**20
MAX_CHUNK_SIZE = 4096
MIN_CHUNK_SIZE = 32
# Values per sample that every control step reads and writes (plant, spool, observer and
# controller states, stage temporaries, metric accumulators): ~40 scalars.
STATE_VALUES_PER_SAMPLE = 40
# Fraction of a core's L2 cache that one chunk's state may fill on a CPU. Measured
# (``python -m benchmarks.bench_chunks``, AMD EPYC, 512 KiB L2 per core, N = 4096). Without
# multi-output fusion (``benchmarks/results/chunks_amd.md``) the best chunks were float32 128
# and float64 64 (a state of 20 KiB), 40-80 KiB within ~10 %, and throughput fell by 18-29 %
# at 160 KiB. With it (``jaxhydro.configure_cpu(multi_output_fusion=True)``, more values
# live per sample: ``benchmarks/results/chunks_amd_mof.md``) the knee is earlier: 20 KiB
# best again, 40 KiB 0.87x in float32, 80 KiB 0.71x in float64. 1/16 puts both dtypes at the
# 20 KiB chunk. Below 64 samples the per-step overhead shows (chunk 32: 0.82-0.84x the best).
L2_FRACTION = 1 / 16
# Measured at the default RK4 x 6. At RK4 x 2 (``benchmarks/results/chunks_amd_x2.md``, two
# rounds, noisy) float32 chunks of 512-1024 ran up to 1.2x chunk 128 and float64 was flat;
# a rule with a 3x larger budget at x 2 (float32 512, float64 256), timed against this one
# interleaved (``benchmarks/results/throughput_chunk_x2.md``), gave 1.03x in float32 and
# 0.98x in float64: within the host's noise, so the rule does not depend on the substeps.
# Per-core L2 assumed where the operating system does not report it: the smallest of current
# x86 server and laptop cores.
FALLBACK_L2_BYTES = 512 * 1024
# Per-sample memory of a chunk: the scan's carry and the vmapped temporaries of one step
# (noise is drawn in the loop; nothing grows with the horizon when no trajectory is saved).
_PER_SAMPLE_BYTES = 64 * 1024
SUMMARY_METRICS = ("rms_position_error_m", "rms_force_error_N", "saturation_fraction")
STATISTICS = ("mean", "p50", "p95", "p99", "max", "cvar90")
_BATCH_AXIS = "batch"


class SweepResult(eqx.Module):
    """Per-sample output of :func:`run_sweep` (host NumPy arrays, leading axis N)."""

    metrics: Metrics  # every field [N]
    status: Int[np.ndarray, " N"]  # simulate's bit field per sample (0 ok; status_message)
    extra_metrics: dict = eqx.field(default_factory=dict)  # {name: [N]} of metrics=(...)

    @property
    def size(self) -> int:
        return int(np.shape(self.status)[0])

    @property
    def ok(self) -> np.ndarray:
        """Samples with status ok *and* finite metrics (the ones statistics are taken over)."""
        finite = np.all([np.isfinite(getattr(self.metrics, k)) for k in METRIC_NAMES], axis=0)
        return (np.asarray(self.status) == RESULTS.ok) & finite

    def failure_reasons(self) -> list[str]:
        """Reason per sample: ``"ok"``, ``status_message`` text or ``"non-finite metrics"``."""
        ok = self.ok
        out = []
        for s, good in zip(np.asarray(self.status), ok, strict=True):
            if good:
                out.append("ok")
            elif s != RESULTS.ok:
                out.append(status_message(int(s)))
            else:
                out.append("non-finite metrics")
        return out


def _cast(tree, dtype):
    return jax.tree.map(lambda x: jnp.asarray(x, dtype), tree)


def sweep_dtype(scenarios: Scenarios):
    """Float dtype of the sweep: that of the sampled plants."""
    return jnp.result_type(scenarios.plant.mass)


def nominal_model(scenarios: Scenarios, model: NominalModel | None = None) -> NominalModel:
    """The controller's model: ``model``, or ``NominalModel.from_plant(scenarios.nominal)``."""
    if model is None:
        if scenarios.nominal is None:
            raise ValueError(
                "run_sweep: model is None and the scenarios carry no nominal plant; pass "
                "model=NominalModel.from_plant(nominal)"
            )
        model = NominalModel.from_plant(scenarios.nominal)
    return _cast(model, sweep_dtype(scenarios))


def _gains_axis(gains, n: int):
    nd = {np.ndim(x) for x in jax.tree.leaves(gains)}
    if nd == {0}:
        return None
    if nd == {1} and all(np.shape(x)[0] == n for x in jax.tree.leaves(gains)):
        return 0
    raise ValueError(f"run_sweep: gains must be scalars or batched with leading axis {n}")


def simulate_scenario(
    scenario: Scenarios,
    gains: Gains | ControlSystem,
    model: NominalModel,
    *,
    options: SimulationOptions = SimulationOptions(),
    sensor: AbstractSensor | None = None,
    metrics: tuple[AbstractMetric, ...] = (),
    save_trajectory: bool = False,
) -> SimulationResult:
    """:func:`~jaxhydro.simulate` of ONE scenario (a ``Scenarios`` whose leaves are unbatched,
    e.g. inside ``jax.vmap``): its plant, initial pressures, noise key and task."""
    return simulate(
        scenario.plant,
        gains,
        model,
        options=options,
        task=scenario.task,
        sensor=sensor,
        metrics=metrics,
        initial_pressures=scenario.initial_pressures,
        noise_key=scenario.noise_key,
        save_trajectory=save_trajectory,
    )


def simulate_scenarios(
    scenarios: Scenarios,
    gains: Gains | ControlSystem,
    model: NominalModel | None = None,
    *,
    options: SimulationOptions = SimulationOptions(),
    sensor: AbstractSensor | None = None,
    metrics: tuple[AbstractMetric, ...] = (),
    save_trajectory: bool = False,
) -> SimulationResult:
    """``jax.vmap(simulate)`` over a whole batch, in one call (no chunking, no host transfer).

    Pure and differentiable: the building block for robust losses (e.g. the mean over the
    batch of ``metrics.rms_position_error_m`` as a function of ``gains``). ``gains`` (flat
    :class:`Gains` or a :class:`ControlSystem`) is shared by all samples (scalar leaves) or
    batched with leading axis N. Each scenario's task (if any) is simulated with it.
    """
    model = nominal_model(scenarios, model)
    dtype = sweep_dtype(scenarios)
    gains = _cast(gains, dtype)

    def one(scenario, g):
        return simulate_scenario(
            scenario,
            g,
            model,
            options=options,
            sensor=sensor,
            metrics=metrics,
            save_trajectory=save_trajectory,
        )

    axis = _gains_axis(gains, scenarios.size)
    batch = Scenarios(*scenarios._batch()[:3], None, scenarios.task)
    return jax.vmap(one, in_axes=(0, axis))(batch, gains)


@functools.lru_cache(maxsize=32)
def _chunk_function(
    options: SimulationOptions, gains_axis, with_noise: bool, key_impl, mesh, sensor, metrics
):
    """Jitted (plant, p1, p2, key data, task, gains, model) -> (metrics, status, extra) for
    one chunk.

    With a ``mesh``, ``shard_map`` runs the same vmapped per-sample program on each device's
    block of the batch (gains and model replicated), so a device computes exactly what the
    single-device function computes for a block of the same size.
    """

    def one(plant, p1, p2, key_data, task, gains, model):
        key = None
        if with_noise and key_impl is None:
            key = key_data
        elif with_noise:
            key = jax.random.wrap_key_data(key_data, impl=key_impl)
        result = simulate(
            plant,
            gains,
            model,
            options=options,
            task=task,
            sensor=sensor,
            metrics=metrics,
            initial_pressures=(p1, p2),
            noise_key=key,
            save_trajectory=False,
        )
        return result.metrics, result.status, result.extra_metrics

    fn = jax.vmap(one, in_axes=(0, 0, 0, 0, 0, gains_axis, None))
    if mesh is not None:
        batch, shared = PartitionSpec(_BATCH_AXIS), PartitionSpec()
        gains_spec = shared if gains_axis is None else batch
        fn = jax.shard_map(
            fn,
            mesh=mesh,
            in_specs=(batch, batch, batch, batch, batch, gains_spec, shared),
            out_specs=batch,
            # The scan's initial carry is built from replicated values and becomes
            # per-device inside the loop; the body has no collectives to check.
            check_vma=False,
        )
    return jax.jit(fn)


@functools.cache
def l2_cache_bytes() -> int:
    """Per-core L2 cache of this host [bytes], from Linux sysfs; else :data:`FALLBACK_L2_BYTES`."""
    root = Path("/sys/devices/system/cpu/cpu0/cache")
    try:
        for index in sorted(root.glob("index*")):
            level = (index / "level").read_text().strip()
            kind = (index / "type").read_text().strip()
            if level == "2" and kind in ("Unified", "Data"):
                text = (index / "size").read_text().strip().upper()
                scale = {"K": 1024, "M": 2**20}.get(text[-1:], 1)
                return int(text.rstrip("KM")) * scale
    except (OSError, ValueError):
        pass
    return FALLBACK_L2_BYTES


def auto_chunk_size(
    n: int,
    options: SimulationOptions,
    itemsize: int = 8,
    devices: int = 1,
    budget_bytes: int = DEFAULT_CHUNK_BYTES,
    cache_bytes: int | None = None,
) -> int:
    """Samples per device per compiled call, from the cache size and the dtype.

    On a CPU, the largest power of two whose per-step state (:data:`STATE_VALUES_PER_SAMPLE`
    values of ``itemsize`` bytes per sample) fills at most :data:`L2_FRACTION` of a core's L2
    cache (``cache_bytes``; default :func:`l2_cache_bytes`), at least
    :data:`MIN_CHUNK_SIZE`: on the AMD EPYC host (512 KiB) 64 samples in float64 and 128 in
    float32, the best chunks measured with and without XLA's multi-output fusion
    (``benchmarks/results/chunks_amd_mof.md``, ``chunks_amd.md``; see :data:`L2_FRACTION`).
    On an accelerator, :data:`MAX_CHUNK_SIZE`. Both within ``budget_bytes`` of memory per
    device (:data:`_PER_SAMPLE_BYTES` per sample) and no larger than needed to hold N samples
    on ``devices`` devices.

    Sensor noise is drawn inside the loop, so a chunk's memory does not grow with the horizon
    (``options`` is kept for the signature and a future trajectory-saving mode). Chunking does
    not change results beyond rounding (other vector widths compile to other kernels).
    """
    del options
    if jax.default_backend() == "cpu":
        cache = l2_cache_bytes() if cache_bytes is None else int(cache_bytes)
        fit = int(cache * L2_FRACTION) // (STATE_VALUES_PER_SAMPLE * int(itemsize))
        best = max(MIN_CHUNK_SIZE, fit)
    else:
        best = MAX_CHUNK_SIZE
    size = max(1, min(MAX_CHUNK_SIZE, best, budget_bytes // _PER_SAMPLE_BYTES))
    size = 2 ** int(np.floor(np.log2(size)))
    return max(1, min(size, -(-n // devices)))


def _batch_mesh() -> Mesh:
    return Mesh(np.asarray(jax.devices()), (_BATCH_AXIS,))


def _to_global(x: np.ndarray, sharding) -> jax.Array:
    # Works single- and multi-host: each process materialises only its own devices' shards.
    return jax.make_array_from_callback(x.shape, sharding, lambda index: x[index])


def _to_host(x: jax.Array) -> np.ndarray:
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        return np.asarray(multihost_utils.process_allgather(x, tiled=True))
    return np.asarray(x)


def run_sweep(
    scenarios: Scenarios,
    gains: Gains | ControlSystem,
    model: NominalModel | None = None,
    *,
    options: SimulationOptions = SimulationOptions(),
    sensor: AbstractSensor | None = None,
    metrics: tuple[AbstractMetric, ...] = (),
    chunk_size: int | None = None,
    sharded: bool = False,
    progress: bool = False,
) -> SweepResult:
    """Simulate every scenario (closed loop, ``save_trajectory=False``), chunked.

    **Arguments:**

    - ``scenarios``: batch of N true plants, each with its task if the batch has one
      (:func:`~jaxhydro.sample_scenarios`, :meth:`~jaxhydro.Scenarios.with_task`).
    - ``gains``: flat :class:`Gains` or any :class:`ControlSystem`, shared (scalar leaves)
      or per sample (leading axis N).
    - ``sensor``, ``metrics``: as in :func:`~jaxhydro.simulate` (extra metrics come back in
      ``SweepResult.extra_metrics``).
    - ``model``: the controller's nominal model; default
      ``NominalModel.from_plant(scenarios.nominal)``: only the true plant varies.
    - ``options``: static simulation configuration.
    - ``chunk_size``: samples per device per compiled call (a call takes
      ``chunk_size x devices`` samples when ``sharded``); default :func:`auto_chunk_size`.
    - ``sharded``: split each chunk over all ``jax.devices()`` (module docstring).
    - ``progress``: report progress over the chunks on stderr (a compiling phase, then a
      tqdm bar on a terminal or periodic plain lines in a log; :class:`jaxhydro._cli.Progress`).

    The float dtype is that of the sampled plants; gains and model are cast to it. Returns
    per-sample metrics and status as NumPy arrays; nothing is averaged here.
    """
    n = scenarios.size
    if options.unroll_substeps is None:  # batched forward runs: unrolled substeps are fastest
        options = dataclasses.replace(options, unroll_substeps=True)
    dtype = sweep_dtype(scenarios)
    model = nominal_model(scenarios, model)
    gains = _cast(gains, dtype)
    gains_axis = _gains_axis(gains, n)
    if scenarios.task is not None:  # before any work: a clear error naming the sample
        check_reference(
            scenarios.task.reference,
            scenarios.plant.stroke,
            options.duration,
            options.control_period,
        )
    devices = len(jax.devices()) if sharded else 1
    if chunk_size is None:
        chunk_size = auto_chunk_size(n, options, np.dtype(dtype).itemsize, devices)
    elif not (isinstance(chunk_size, (int, np.integer)) and chunk_size >= 1):
        raise ValueError(f"run_sweep: chunk_size must be an integer >= 1, got {chunk_size!r}")
    chunk_size = int(chunk_size) * devices  # samples per call

    # Host copies of the batch; noise keys travel as raw key data (shardable uint32).
    plant_np = jax.tree.map(np.asarray, scenarios.plant)
    p1_np, p2_np = (np.asarray(p, dtype) for p in scenarios.initial_pressures)
    keys = scenarios.noise_key
    key_impl = None
    if jnp.issubdtype(keys.dtype, jax.dtypes.prng_key):
        key_impl = jax.random.key_impl(keys)
        keys = jax.random.key_data(keys)
    keys_np = np.asarray(keys)
    # Noise of zero rms is exactly zero: skip drawing it when no sample is noisy.
    with_noise = bool(np.any(plant_np.pressure_noise_std != 0))
    gains_np = jax.tree.map(np.asarray, gains)
    task_np = jax.tree.map(np.asarray, scenarios.task)
    mesh = _batch_mesh() if sharded else None
    fn = _chunk_function(options, gains_axis, with_noise, key_impl, mesh, sensor, tuple(metrics))
    if sharded:
        batch_sharding = NamedSharding(mesh, PartitionSpec(_BATCH_AXIS))
        replicated = NamedSharding(mesh, PartitionSpec())

        def put_batch(x):
            return _to_global(np.ascontiguousarray(x), batch_sharding)

        def put_shared(x):
            return _to_global(np.asarray(x), replicated)
    else:
        put_batch = put_shared = jnp.asarray
    model_dev = jax.tree.map(put_shared, model)
    gains_dev = jax.tree.map(put_shared, gains_np) if gains_axis is None else None

    starts = range(0, n, chunk_size)
    bar = None
    if progress:
        from ..io._cli import Progress

        # A "compiling" phase first: the rate and ETA start after the first compiled call.
        bar = Progress(n, "sweep", "sample")
    metric_parts, status_parts, extra_parts = [], [], []

    def collect(pending):
        (chunk_metrics, status, extra), count = pending
        metric_parts.append(jax.tree.map(lambda x: _to_host(x)[:count], chunk_metrics))
        status_parts.append(_to_host(status)[:count])
        extra_parts.append(jax.tree.map(lambda x: _to_host(x)[:count], extra))
        if bar is not None:
            bar.update(count)

    pending = None
    try:
        for start in starts:
            stop = min(start + chunk_size, n)
            # Pad the last chunk with copies of its first (valid) sample; dropped in collect.
            index = np.arange(start, start + chunk_size)
            index = np.where(index < stop, index, start)

            def take(x, index=index):
                return put_batch(np.asarray(x)[index])

            args = (
                jax.tree.map(take, plant_np),
                take(p1_np),
                take(p2_np),
                take(keys_np),
                jax.tree.map(take, task_np),
                gains_dev if gains_axis is None else jax.tree.map(take, gains_np),
                model_dev,
            )
            # Dispatch this chunk (asynchronous), then fetch the previous one: at most two
            # chunks in flight, and the host work overlaps the computation.
            current = (fn(*args), stop - start)
            if bar is not None:
                bar.compiled()  # jit compiles synchronously at the first call
            if pending is not None:
                collect(pending)
            pending = current
        if pending is not None:
            collect(pending)
    finally:
        if bar is not None:
            bar.close()
    concat = functools.partial(jax.tree.map, lambda *xs: np.concatenate(xs))
    return SweepResult(
        concat(*metric_parts),
        np.concatenate(status_parts).astype(np.int32),
        concat(*extra_parts),
    )


def _statistics(values: np.ndarray) -> dict[str, float | None]:
    if values.size == 0:
        return {k: None for k in STATISTICS}
    v = np.sort(values.astype(np.float64))
    worst = v[-max(1, int(np.ceil(0.1 * v.size))) :]  # the worst 10 % (at least one sample)
    p50, p95, p99 = np.percentile(v, [50, 95, 99])
    return {
        "mean": float(np.mean(v)),
        "p50": float(p50),
        "p95": float(p95),
        "p99": float(p99),
        "max": float(v[-1]),
        "cvar90": float(np.mean(worst)),
    }


def summarize(result: SweepResult, metrics: tuple[str, ...] | None = None) -> dict[str, Any]:
    """Summary of a sweep (the content of ``summary.json``).

    ``{"samples": N, "succeeded": n_ok, "failed": {"count": n, "reasons": {text: count}},
    <metric>: {"mean", "p50", "p95", "p99", "max", "cvar90"}, ...}`` for every metric in
    ``metrics`` (by default all of :data:`~jaxhydro.loop.METRIC_NAMES`, which include
    rms_position_error_m, rms_force_error_N and saturation_fraction, then the sweep's extra
    metrics). Statistics are over
    the successful samples only (status ok and finite metrics); a failed sample is never
    folded in. ``cvar90`` is the mean of the worst (largest) 10 %, at least one sample.
    Percentiles interpolate linearly (``numpy.percentile``). Statistics are ``None`` when
    no sample succeeded.
    """
    ok = result.ok
    reasons: dict[str, int] = {}
    for r in result.failure_reasons():
        if r != "ok":
            reasons[r] = reasons.get(r, 0) + 1
    out: dict[str, Any] = {
        "samples": result.size,
        "succeeded": int(ok.sum()),
        "failed": {"count": int((~ok).sum()), "reasons": reasons},
    }
    if metrics is None:
        metrics = METRIC_NAMES + tuple(result.extra_metrics)
    for name in metrics:
        if name in result.extra_metrics:
            values = result.extra_metrics[name]
        elif name in METRIC_NAMES:
            values = getattr(result.metrics, name)
        else:
            raise ValueError(f"summarize: unknown metric {name!r}")
        out[name] = _statistics(np.asarray(values)[ok])
    return out


def failed_indices(result: SweepResult) -> Int[np.ndarray, " F"]:
    """Indices of the failed samples."""
    return np.flatnonzero(~result.ok)


__all__ = [
    "SweepResult",
    "run_sweep",
    "simulate_scenario",
    "simulate_scenarios",
    "summarize",
    "auto_chunk_size",
    "failed_indices",
]

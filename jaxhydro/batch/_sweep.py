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
the status flags and the accumulated sums are bitwise identical. One caveat (tested): the
final division of a sum by the (sample-independent) step count may differ by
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
from ._chunks import auto_chunk_size, run_chunks
from ._scenarios import Scenarios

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
        return failure_reasons(self.status, self.ok)


def failure_reasons(status, ok) -> list[str]:
    """Reason per sample: ``"ok"`` where ``ok``, else the ``status`` bits' message
    (:func:`~jaxhydro.loop.status_message`), or ``"non-finite metrics"`` with no bit set."""
    out = []
    for s, good in zip(np.asarray(status), np.asarray(ok), strict=True):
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
    """Jitted (plant, p1, p2, key data, task, gains, model, numbers) -> (metrics, status,
    extra) for one chunk. ``options`` is the static part of the run's options (its numbers
    ``None``); ``numbers`` the other part, combined with it inside the program.

    With a ``mesh``, ``shard_map`` runs the same vmapped per-sample program on each device's
    block of the batch (gains and model replicated), so a device computes exactly what the
    single-device function computes for a block of the same size.
    """

    def one(plant, p1, p2, key_data, task, gains, model, numbers):
        key = None
        if with_noise and key_impl is None:
            key = key_data
        elif with_noise:
            key = jax.random.wrap_key_data(key_data, impl=key_impl)
        result = simulate(
            plant,
            gains,
            model,
            options=eqx.combine(numbers, options),
            task=task,
            sensor=sensor,
            metrics=metrics,
            initial_pressures=(p1, p2),
            noise_key=key,
            save_trajectory=False,
        )
        return result.metrics, result.status, result.extra_metrics

    fn = jax.vmap(one, in_axes=(0, 0, 0, 0, 0, gains_axis, None, None))
    if mesh is not None:
        batch, shared = PartitionSpec(_BATCH_AXIS), PartitionSpec()
        gains_spec = shared if gains_axis is None else batch
        fn = jax.shard_map(
            fn,
            mesh=mesh,
            in_specs=(batch, batch, batch, batch, batch, gains_spec, shared, shared),
            out_specs=batch,
            # The scan's initial carry is built from replicated values and becomes
            # per-device inside the loop; the body has no collectives to check.
            check_vma=False,
        )
    return jax.jit(fn)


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
    # The options' numbers (tolerances, thresholds, metric_start) are arguments of the
    # compiled program; only the static fields key it.
    numbers, program_options = eqx.partition(options, lambda _: True)
    fn = _chunk_function(
        program_options, gains_axis, with_noise, key_impl, mesh, sensor, tuple(metrics)
    )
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

    bar = None
    if progress:
        from ..io._cli import Progress

        # A "compiling" phase first: the rate and ETA start after the first compiled call.
        bar = Progress(n, "sweep", "sample")
    metric_parts, status_parts, extra_parts = [], [], []

    def call(index):
        def take(x):
            return put_batch(np.asarray(x)[index])

        return fn(
            jax.tree.map(take, plant_np),
            take(p1_np),
            take(p2_np),
            take(keys_np),
            jax.tree.map(take, task_np),
            gains_dev if gains_axis is None else jax.tree.map(take, gains_np),
            model_dev,
            numbers,
        )

    def collect(outputs, count):
        chunk_metrics, status, extra = outputs
        metric_parts.append(jax.tree.map(lambda x: _to_host(x)[:count], chunk_metrics))
        status_parts.append(_to_host(status)[:count])
        extra_parts.append(jax.tree.map(lambda x: _to_host(x)[:count], extra))
        if bar is not None:
            bar.update(count)

    run_chunks(n, chunk_size, call, collect, bar)
    concat = functools.partial(jax.tree.map, lambda *xs: np.concatenate(xs))
    return SweepResult(
        concat(*metric_parts),
        np.concatenate(status_parts).astype(np.int32),
        concat(*extra_parts),
    )


__all__ = [
    "SweepResult",
    "run_sweep",
    "simulate_scenario",
    "simulate_scenarios",
]

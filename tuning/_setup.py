"""The fixed inputs of a tuning run (:class:`Setup`), its result (:class:`RunResult`) and the
per-setup cache of compiled functions (:func:`cached`).

Both methods (:func:`tuning.run_adam`, :func:`tuning.run_cmaes`) minimise the same robust loss
(:mod:`jaxhydro.batch._losses`) of minibatches drawn from the same training pool, and are
validated on the same held-out plants (another seed), with the full 20 s task, through
:func:`jaxhydro.run_sweep` and :func:`jaxhydro.summarize`. Budgets are counted in simulated
trajectories (one plant simulated once over the training horizon): Adam uses ``steps x
batch``; CMA-ES gets as many (``generations x popsize x cmaes_batch``).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp

import jaxhydro as jh

from ._barriers import SlidingBarrier, make_barrier
from ._config import TuningConfig
from ._gains import GainParametrisation
from ._objective import Objective, cast_floats


@dataclasses.dataclass
class Setup:
    """Everything fixed for one run (built by :func:`make_setup`)."""

    config: TuningConfig
    nominal: jh.PlantParams
    param: GainParametrisation
    objective: Objective  # training horizon
    pool: jh.Scenarios  # training pool
    val: jh.Scenarios  # held-out validation plants
    val_options: jh.SimulationOptions
    uncertainty: jh.UncertaintyModel
    dtype: Any

    @property
    def model(self) -> jh.NominalModel:
        return self.objective.model


@functools.lru_cache(maxsize=8)
def make_setup(config: TuningConfig) -> Setup:
    """Sample the training pool and validation set and build the objective.

    Cached on the (hashable, frozen) config: the same config gives the same :class:`Setup`
    object, so that compiled functions (:func:`cached`) are reused across runs in one
    process (tests, ``--resume`` in a notebook). Use ``dataclasses.replace`` to vary it.
    """
    dtype = jnp.dtype(config.dtype)
    nominal = jh.load_axis(config.axis)
    uncertainty = config.uncertainty_model()
    param = GainParametrisation(jh.design_gains(nominal), config.trainable, config.gain_bounds())
    # Sample in float64 (when enabled) and cast, so float32 runs see the same plants.
    tasks = config.task_distribution()
    horizon = max(config.budget.train_duration_s, config.validation.val_duration_s)

    def draw(seed, n):
        key = jax.random.key(seed)
        task = None
        if tasks is not None:  # each scenario its own task; held out with the seed
            task = jh.sample_tasks(jax.random.fold_in(key, 0x7A5C), nominal, n, tasks, horizon)
        return jh.sample_scenarios(key, nominal, n, uncertainty, task=task)

    pool = draw(config.seed, config.budget.samples_train)
    val = draw(config.seed + config.budget.val_seed_offset, config.budget.samples_val)
    pool, val = cast_floats(pool, dtype), cast_floats(val, dtype)
    model = cast_floats(jh.NominalModel.from_plant(nominal), dtype)
    barrier = None
    if config.barrier.barrier_weight > 0:
        barrier = make_barrier(
            nominal,
            uncertainty,
            config.train_options(),
            weight=config.barrier.barrier_weight,
            onset=config.barrier.barrier_onset,
            edge_damping=float(config.barrier.barrier_edge_damping),
            modal_scale=float(config.barrier.barrier_modal_scale),
            light_modal_scale=float(config.barrier.barrier_light_modal_scale),
        )
    sliding = None
    if config.barrier.sliding_weight > 0:
        sliding = SlidingBarrier(
            jh.loop.SlidingGainDemand(jh.NominalModel.from_plant(nominal)),
            weight=float(config.barrier.sliding_weight),
            onset=float(config.barrier.sliding_onset),
        )
    limit = None  # [tuning.loss] chattering_limit_V_per_s replaces the design's
    if "chattering_limit_V_per_s" not in dict(config.loss):
        limit = jnp.asarray(design_chattering_limit(config, pool, param, model, dtype), dtype)
    objective = Objective(
        param,
        model,
        config.train_options(),
        config.loss_config(),
        outlier_factor=float(config.optimiser.outlier_factor),
        barrier=barrier,
        sliding=sliding,
        chattering_limit=limit,
        # Split the minibatch over the host devices only where they divide it (the same
        # decision for the gradients and for replicate(): no half-sharded run).
        sharded=len(jax.devices()) > 1
        and all(
            b % len(jax.devices()) == 0 for b in (config.budget.batch, config.budget.early_batch)
        ),
    )
    return Setup(
        config, nominal, param, objective, pool, val, config.val_options(), uncertainty, dtype
    )


DESIGN_TV_SAMPLES = 512  # pool plants whose design-gain chattering sets the loss's limit
# Where the loss's chattering hinge starts, as a share of the verdict's limit: held-out plants
# chatter a little more than the training plants the hinge sees (docs/tuning.md, "Loss").
CHATTERING_MARGIN = 0.9


def design_chattering_limit(config: TuningConfig, pool, param, model, dtype) -> float:
    """The loss's chattering limit TV_lim [V/s] (:class:`jaxhydro.LossConfig`,
    ``Objective.chattering_limit``): :data:`CHATTERING_MARGIN` x the report's
    ``chattering_limit_ratio`` x the p95 total variation rate of the valve command at the
    design gains, over the first :data:`DESIGN_TV_SAMPLES` training-pool plants (the
    validation options: the program that the learning curve's sweeps use). The verdict checks
    the same ratio on the validation set; the loss's hinge keeps the training plants under it
    (docs/tuning.md, "Loss"); ``[tuning.loss] chattering_limit_V_per_s`` replaces it (0: off).
    """
    ratio = config.report.chattering_limit_ratio
    n = min(DESIGN_TV_SAMPLES, pool.size)
    options = config.val_options()
    gains = param.gains(param.init(dtype))
    sharded = len(jax.devices()) > 1
    result = jh.run_sweep(pool.take(slice(0, n)), gains, model, options=options, sharded=sharded)
    p95 = jh.summarize(result)["control_total_variation_V"]["p95"]
    return float(CHATTERING_MARGIN * ratio * p95 / jh.batch.scored_time(options))


_CACHE: dict = {}


def cached(setup: Setup, name: str, build):
    """``build()`` once per (name, objective, config, dtype), e.g. a jitted function.

    Keyed on the objective's identity (a strong reference is kept, so the id stays unique), so
    a ``dataclasses.replace(setup, objective=custom)`` gets its own compiled functions.
    """
    key = (name, id(setup.objective), setup.config, str(setup.dtype))
    hit = _CACHE.get(key)
    if hit is None:
        if len(_CACHE) > 32:
            _CACHE.clear()
        hit = _CACHE[key] = (setup.objective, build())
    return hit[1]


@dataclasses.dataclass
class RunResult:
    """What :func:`tuning.run_adam` and :func:`tuning.run_cmaes` return."""

    theta: jh.Gains  # final log-gains (complete)
    history: dict  # {"train": [...], "validation": [...]}
    before: dict  # validation summary of the design-rule gains
    after: dict  # validation summary of the tuned gains
    before_result: jh.SweepResult
    after_result: jh.SweepResult
    # Traces (compiles) of the Adam update step in this process for this setup, over every
    # run that reused it (1: compiled once); 0 for CMA-ES.
    trace_count: int = 0
    wall_s: float = 0.0  # [s] wall time of the run, validations included
    # The run's background jobs (tuning._background.Background): the worst-case searches of
    # the checks, started during the run (the report collects them); None: none.
    background: Any = None

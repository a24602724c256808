"""A tuning run: problem setup, validation, the Adam loop and the CMA-ES baseline.

Both methods minimise the same robust loss (:mod:`jaxhydro.batch._losses`) of minibatches drawn
from the same training pool, and are validated on the same held-out plants (another seed),
with the full 20 s task, through :func:`jaxhydro.run_sweep` and :func:`jaxhydro.summarize`.
Budgets are counted in simulated trajectories (one plant simulated once over the training
horizon): Adam uses ``steps x batch``; CMA-ES gets as many (``generations x popsize x
cmaes_batch``).

Reproducibility and ``--resume``: the training pool, the validation set and every minibatch
are functions of the seed and the step index only (``fold_in(key, step)``), and a checkpoint
holds the optimiser state (Adam moments and step count; for CMA-ES the losses it was told, from
which the strategy is rebuilt by replaying its ask/tell sequence from the seed, checked
against digests of the candidates) and the history, with no pickle (:mod:`tuning._io`). A
resumed run therefore repeats the computation an uninterrupted run would do, bit for bit.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import hashlib
import json
import time
from pathlib import Path
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

import jaxhydro as jh

from ._config import TuningConfig
from ._gains import GainParametrisation
from ._io import ResumeError, load_checkpoint, save_checkpoint
from ._objective import Objective, SlidingBarrier, cast_floats, make_barrier, simulate_one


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
    horizon = max(config.train_duration_s, config.val_duration_s)

    def draw(seed, n):
        key = jax.random.key(seed)
        task = None
        if tasks is not None:  # each scenario its own task; held out with the seed
            task = jh.sample_tasks(jax.random.fold_in(key, 0x7A5C), nominal, n, tasks, horizon)
        return jh.sample_scenarios(key, nominal, n, uncertainty, task=task)

    pool = draw(config.seed, config.samples_train)
    if config.edge_fraction > 0:
        pool = edge_weighted(pool, nominal, uncertainty, config)
    val = draw(config.seed + config.val_seed_offset, config.samples_val)
    pool, val = cast_floats(pool, dtype), cast_floats(val, dtype)
    model = cast_floats(jh.NominalModel.from_plant(nominal), dtype)
    barrier = None
    if config.barrier_weight > 0:
        barrier = make_barrier(
            nominal,
            uncertainty,
            config.train_options(),
            weight=config.barrier_weight,
            onset=config.barrier_onset,
            edge_damping=float(config.barrier_edge_damping),
            modal_scale=float(config.barrier_modal_scale),
            light_modal_scale=float(config.barrier_light_modal_scale),
        )
    sliding = None
    if config.sliding_weight > 0:
        sliding = SlidingBarrier(
            jh.loop.SlidingGainDemand(jh.NominalModel.from_plant(nominal)),
            weight=float(config.sliding_weight),
            onset=float(config.sliding_onset),
        )
    objective = Objective(
        param,
        model,
        config.train_options(),
        config.loss_config(),
        outlier_factor=float(config.outlier_factor),
        barrier=barrier,
        sliding=sliding,
        # Split the minibatch over the host devices only where they divide it (the same
        # decision for the gradients and for replicate(): no half-sharded run).
        sharded=len(jax.devices()) > 1
        and all(b % len(jax.devices()) == 0 for b in (config.batch, config.early_batch)),
    )
    return Setup(
        config, nominal, param, objective, pool, val, config.val_options(), uncertainty, dtype
    )


def edge_weighted(pool: jh.Scenarios, nominal, uncertainty, config: TuningConfig):
    """The pool with ``config.edge_fraction`` of its plants pushed towards the box's faces.

    A plant's box coordinates ``z`` (:func:`jaxhydro.batch.box_from_scenarios`; uniform for
    the default box's uniform and log-uniform quantities) become ``1/2 + sign(d) |d|^g / 2``,
    ``d = 2 z - 1``, ``g = config.edge_exponent``: a monotone map of each coordinate that keeps
    its side of the box, so a plant near a corner moves nearer it. The chosen plants (a
    seeded random share) keep their noise keys and tasks; the others are unchanged bit for
    bit. Why: on the bucket the tuned gains' limit cycles sat in the corner valve gain >= 1.3x,
    bulk modulus <= 0.77x, mass >= 1.7x (0.17 % of the box's plants), which a 16-plant
    minibatch of a uniform pool hardly ever holds (tuning/README.md).
    """
    z = jh.batch.box_from_scenarios(pool, uncertainty, nominal)
    d = 2.0 * z - 1.0
    z_edge = 0.5 + 0.5 * np.sign(d) * np.abs(d) ** float(config.edge_exponent)
    dtype = jnp.result_type(pool.plant.mass)
    moved = jh.batch.scenarios_from_box(
        jnp.asarray(z_edge, dtype), nominal, uncertainty, pool.noise_key
    )
    rng = np.random.default_rng([config.seed, 0xED6E])
    chosen = rng.random(pool.size) < config.edge_fraction
    mask = jnp.asarray(chosen)

    def pick(a, b):
        m = mask.reshape(mask.shape + (1,) * (jnp.ndim(a) - 1))
        return jnp.where(m, b, a)

    plant = jax.tree.map(pick, pool.plant, moved.plant)
    p0 = tuple(
        pick(a, b) for a, b in zip(pool.initial_pressures, moved.initial_pressures, strict=True)
    )
    return jh.Scenarios(plant, p0, pool.noise_key, pool.nominal, pool.task)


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


# -- validation ---------------------------------------------------------------------------


def evaluate(setup: Setup, theta: jh.Gains, scenarios=None, options=None):
    """Sweep ``scenarios`` (default: the validation set) with the gains of ``theta``.

    Returns ``(summary, result)``: ``summary`` is :func:`jaxhydro.summarize`'s dict (the sweep
    CLI's ``summary.json`` form) plus a ``"loss"`` entry with the robust loss of the set and
    its parts; ``result`` the per-sample :class:`~jaxhydro.SweepResult`.
    """
    scenarios = setup.val if scenarios is None else scenarios
    options = setup.val_options if options is None else options
    gains = setup.param.gains(theta)
    # Sharded over all host devices when there are several (jh.configure_cpu(devices="auto")):
    # the sweep's results are then identical to a single-device run.
    sharded = len(jax.devices()) > 1
    result = jh.run_sweep(scenarios, gains, setup.model, options=options, sharded=sharded)
    return summarize_result(setup, result, options), result


def summarize_result(setup: Setup, result: jh.SweepResult, options=None) -> dict:
    """:func:`jaxhydro.summarize` of ``result`` plus its robust loss (``"loss"``)."""
    options = setup.val_options if options is None else options
    summary = jh.summarize(result)
    metrics = jax.tree.map(lambda x: jnp.asarray(x, setup.dtype), result.metrics)
    _, info = jh.robust_loss(
        metrics,
        jnp.asarray(result.status),
        setup.objective.loss_config,
        scored_time=jh.batch.scored_time(options),
    )
    summary["loss"] = {f.name: float(getattr(info, f.name)) for f in dataclasses.fields(info)}
    return summary


def curve_size(setup: Setup) -> int:
    """Validation plants of the learning curve: the first ``val_curve_samples`` (0: all)."""
    n = setup.config.val_curve_samples
    return setup.val.size if n == 0 else min(n, setup.val.size)


def validation_record(step: int, trajectories: int, summary: dict) -> dict:
    """One row of the validation history."""
    pos = summary["rms_position_error_m"]
    return {
        "step": step,
        "trajectories": trajectories,
        "loss": summary["loss"]["loss"],
        "loss_mean": summary["loss"]["mean"],
        "loss_cvar": summary["loss"]["cvar"],
        "failed": summary["failed"]["count"],
        "rms_position_mean_m": pos["mean"],
        "rms_position_p95_m": pos["p95"],
        "rms_position_cvar90_m": pos["cvar90"],
        "saturation_mean": summary["saturation_fraction"]["mean"],
        "control_tv_p95_V": summary["control_total_variation_V"]["p95"],
    }


def minibatch(
    pool: jh.Scenarios, key, step, size: int, extra=None, overlap: bool = False
) -> jh.Scenarios:
    """Minibatch ``step``: ``size`` pool samples, a function of (key, step) only.

    ``extra`` (adversarial plants, fixed size ``a``): the batch is ``size - a`` pool samples
    followed by ``extra``, so the budget per step stays ``size``.

    ``overlap``: the pool part is two halves ``H(step), H(step + 1)`` (each ``(size - a) / 2``
    distinct samples drawn by ``fold_in(key, .)``), so consecutive minibatches share a half:
    the paired acceptance test compares the loss of the shared half before and after a step.
    Without it: ``size - a`` distinct samples.
    """
    n_extra = 0 if extra is None else extra.size
    n = size - n_extra
    if overlap:
        half = n // 2

        def draw(s):
            return jax.random.choice(jax.random.fold_in(key, s), pool.size, (half,), replace=False)

        index = jnp.concatenate([draw(step), draw(step + 1)])
    else:
        index = jax.random.choice(jax.random.fold_in(key, step), pool.size, (n,), replace=False)
    batch = pool.take(index)
    return batch if extra is None else batch.concatenate(extra)


def paired_halves(costs, config: TuningConfig, size: int | None = None):
    """Per-sample costs (failure cost for invalid samples) of the two pool halves of an
    overlapping minibatch (:func:`minibatch`) of ``size`` plants (``config.batch``):
    ``(head, tail)``, the shared-with-previous and the shared-with-next half, each
    ``[(size - a) / 2]``."""
    size = config.batch if size is None else size
    half = (size - (config.adversarial_keep if config.adversarial_every else 0)) // 2
    total = costs.total
    return total[:half], total[half : 2 * half]


def paired_ratio(head, ref, floor: float) -> float:
    """The largest per-plant cost ratio of the shared half, after / before the step; costs
    below ``floor`` count as ``floor`` (a plant whose cost grows from nearly nothing to still
    nothing is no warning)."""
    head, ref = np.asarray(head, np.float64), np.asarray(ref, np.float64)
    ratio = np.maximum(head, floor) / np.maximum(ref, floor)
    return float(np.max(np.where(np.isfinite(ratio), ratio, np.inf)))


# -- Adam ---------------------------------------------------------------------------------


def make_optimizer(config: TuningConfig):
    """Adam with linear warm-up and cosine decay, after global-norm gradient clipping."""
    schedule = optax.warmup_cosine_decay_schedule(
        init_value=config.learning_rate * 0.1,
        peak_value=config.learning_rate,
        warmup_steps=min(config.warmup_steps, max(config.steps - 1, 0)),
        decay_steps=max(config.steps, config.warmup_steps + 1),
        end_value=config.learning_rate * config.final_lr_fraction,
    )
    adam = optax.adam(schedule, b1=config.adam_b1, b2=config.adam_b2)
    return optax.chain(optax.clip_by_global_norm(config.clip_norm), adam), schedule


def uses_paired_test(setup: Setup) -> bool:
    """Whether the Adam run applies the paired acceptance test: reverse mode, and the
    objective's own loss (a subclass with another loss has no per-sample costs)."""
    config = setup.config
    own_loss = type(setup.objective).loss is Objective.loss
    return config.accept_factor > 0 and config.gradient_mode == "reverse" and own_loss


class TraceCounter:
    """Counts how often a function is traced (a retrace means a recompile)."""

    def __init__(self):
        self.count = 0


def make_update(
    setup: Setup, optimizer, counter: TraceCounter | None = None, size: int | None = None
):
    """The jitted Adam step ``(trainable, fixed, opt_state, pool, step, lr_scale) ->
    (trainable, opt_state, stats)`` on minibatches of ``size`` plants (``config.batch``).

    The minibatch is selected inside (from the pool, by step index), so the function's
    argument shapes never change and it compiles once. ``lr_scale`` multiplies the step (the
    pool monitor halves it after a rejected step).
    """
    config, param, objective = setup.config, setup.param, setup.objective
    # The minibatch key is an argument, not a constant of the program: the compiled step is
    # then the same for every seed, and a later run loads it from the persistent compilation
    # cache (jaxhydro.io._cache) instead of compiling it again.
    key = jax.random.key(config.seed)
    paired = uses_paired_test(setup)
    size = config.batch if size is None else size

    def update(trainable, fixed, opt_state, pool, step, lr_scale, extra=None):
        return _update(trainable, fixed, opt_state, pool, step, lr_scale, extra, key)

    @jax.jit
    def _update(trainable, fixed, opt_state, pool, step, lr_scale, extra, key):
        if counter is not None:
            counter.count += 1  # Python side effect: runs only while tracing
        batch = minibatch(pool, key, step, size, extra, overlap=paired)
        if paired:
            loss, grad, info, costs = objective.value_grad_and_costs(trainable, fixed, batch)
            head, tail = paired_halves(costs, config, size)
        else:
            loss, grad, info = objective.value_and_grad(
                trainable, fixed, batch, config.gradient_mode
            )
            head = tail = jnp.full((), jnp.nan, loss.dtype)  # unused without the test
        relax = config.barrier_step > 0 and objective.barrier is not None
        if relax:  # the penalty's gradient stays out of the clipping and Adam's moments
            g_barrier = jax.grad(lambda t: objective.penalty(eqx.combine(t, fixed)))(trainable)
            grad = jax.tree.map(jnp.subtract, grad, g_barrier)
        # optax computes decay ** count with an int32 count: allowed under the standard
        # promotion rules, refused under "strict" (which the test suite enables).
        with jax.numpy_dtype_promotion("standard"):
            updates, opt_state = optimizer.update(grad, opt_state, trainable)
        updates = jax.tree.map(lambda u: u * lr_scale.astype(u.dtype), updates)
        if config.max_step > 0:  # trust region in log-gain space
            updates = jax.tree.map(
                lambda u: jnp.clip(u, -config.max_step, config.max_step), updates
            )
        before = trainable
        trainable = param.project(optax.apply_updates(trainable, updates))
        if config.barrier_projection:
            trainable = objective.project_onto_barrier(trainable, fixed, before)
        if relax:  # barrier_step of the way back to the onset of every exceeded ratio
            target = objective.project_onto_barrier(trainable, fixed, None)
            a = config.barrier_step
            trainable = param.project(
                jax.tree.map(lambda x, y: x + jnp.asarray(a, x.dtype) * (y - x), trainable, target)
            )
        stats = {
            "loss": loss,
            "grad_norm": optax.tree.norm(grad),
            "info": info,
            "head": head,
            "tail": tail,
        }
        return trainable, opt_state, stats

    return _key_bound(update, _update, key)


def _key_bound(wrapper, jitted, key):
    """``wrapper`` (which calls ``jitted`` with ``key`` as its last argument) with the
    compiled program exposed: ``_cache_size`` (compile-once tests), ``jitted`` and ``key``."""
    wrapper._cache_size = jitted._cache_size
    wrapper.jitted, wrapper.key = jitted, key
    return wrapper


def replicate(setup: Setup, tree):
    """``tree``'s arrays replicated over all host devices when the objective is sharded
    (:attr:`Objective.sharded`), else ``tree`` unchanged."""
    if not setup.objective.sharded or len(jax.devices()) < 2:
        return tree
    from jax.sharding import NamedSharding, PartitionSpec

    from jaxhydro.batch._sweep import _batch_mesh

    replicated = NamedSharding(_batch_mesh(), PartitionSpec())
    return jax.tree.map(lambda x: jax.device_put(x, replicated) if eqx.is_array(x) else x, tree)


def unreplicate(tree):
    """``tree``'s arrays as plain single-device arrays (the inverse of :func:`replicate`)."""
    return jax.tree.map(lambda x: jnp.asarray(np.asarray(x)) if eqx.is_array(x) else x, tree)


def _counted_update(setup, optimizer):
    """``(counter, update, early_update)``: the update steps of both minibatch sizes (the
    early one ``None`` without an early phase), tracing counted together."""
    counter = TraceCounter()
    config = setup.config
    early = (
        make_update(setup, optimizer, counter, config.early_batch) if config.early_batch else None
    )
    return counter, make_update(setup, optimizer, counter), early


class _Progress:
    """The tuner's progress: :class:`jaxhydro.io._cli.Progress` (a "compiling" phase apart, so
    the ETA counts only compiled steps; a tqdm bar on a terminal, a plain line every 10 s in
    a log) plus ``write`` for validation lines and ``set_postfix`` for the bar."""

    def __init__(self, total, desc, initial=0, enabled=True):
        from jaxhydro.io._cli import Progress

        self._p = Progress(total, desc, "step", enabled=enabled)
        self._p.n = int(initial)
        self._enabled = enabled

    def write(self, text: str) -> None:
        if not self._enabled:
            return
        bar = self._p._bar
        if bar is not None:
            bar.write(text)
        else:
            print(text, file=self._p.file, flush=True)

    def update(self, k: int = 1) -> None:
        self._p.compiled()  # after the first step has returned: compilation is over
        self._p.update(k)

    def set_postfix(self, **values) -> None:
        if self._p._bar is not None:
            self._p._bar.set_postfix(**values)

    def close(self) -> None:
        self._p.close()


def _progress(total, desc, initial=0, enabled=True):
    return _Progress(total, desc, initial, enabled)


def _info_dict(info) -> dict[str, float]:
    return {f.name: float(getattr(info, f.name)) for f in dataclasses.fields(info)}


@dataclasses.dataclass
class RunResult:
    theta: jh.Gains  # final log-gains (complete)
    history: dict  # {"train": [...], "validation": [...]}
    before: dict  # validation summary of the design-rule gains
    after: dict  # validation summary of the tuned gains
    before_result: jh.SweepResult
    after_result: jh.SweepResult
    trace_count: int = 0
    wall_s: float = 0.0


def _wall(t_start):
    return time.perf_counter() - t_start


def _validate_into(setup, theta, step, trajectories, history, bar=None, wall_s=0.0, *, full=False):
    """Validate ``theta`` and append a learning-curve record; ``wall_s``: the run's wall time
    so far, of which the time spent in earlier validations is subtracted (``record["wall_s"]``:
    the optimiser's own wall time).

    The curve record is on the first :func:`curve_size` validation plants. ``full``: sweep the
    whole validation set (the design gains and the result), take the curve record from the
    same sweep's first plants and return ``(summary, result)`` of the whole set; otherwise
    sweep the curve plants only and return ``None``.
    """
    t0 = time.perf_counter()
    n = curve_size(setup)
    if full or n == setup.val.size:
        summary, result = evaluate(setup, theta)
        if n == setup.val.size:
            curve = summary
        else:
            curve = summarize_result(setup, jax.tree.map(lambda x: x[:n], result))
        out = (summary, result)
    else:
        curve, _ = evaluate(setup, theta, setup.val.take(slice(0, n)))
        out = None
    record = validation_record(step, trajectories, curve)
    record["samples"] = n
    spent = history.get("validation_wall_s", 0.0)
    record["wall_s"] = max(float(wall_s) - spent, 0.0)
    history["validation_wall_s"] = spent + (time.perf_counter() - t0)
    history["validation"].append(record)
    if bar is not None:
        bar.write(
            f"validation @ step {step} ({n} plants): loss {record['loss']:.4g}, RMS position "
            f"error CVaR90 {record['rms_position_cvar90_m'] * 1e3:.3f} mm, "
            f"p95 {record['rms_position_p95_m'] * 1e3:.3f} mm, failed {record['failed']}"
        )
    return out


def _check_resume(payload: dict, config: TuningConfig, out_dir: Path):
    saved = payload.get("config")
    current = json.loads(json.dumps(_config_key(config)))  # as the checkpoint holds it
    if saved != current:
        saved = saved if isinstance(saved, dict) else {}
        differ = sorted(k for k in set(saved) | set(current) if saved.get(k) != current.get(k))
        detail = "; ".join(
            f"{k}: checkpoint {saved.get(k)!r}, now {current.get(k)!r}" for k in differ[:4]
        )
        raise ResumeError(
            f"--resume: the checkpoint in {out_dir} was written with another configuration "
            f"({detail}{'; ...' if len(differ) > 4 else ''}); resume with the same arguments "
            "and config file, or start afresh without --resume"
        )


def _config_key(config: TuningConfig) -> dict:
    return config.to_dict()


def make_pool_loss(setup: Setup):
    """Jitted robust loss of the whole training pool (training horizon, forward only)."""
    objective = setup.objective

    @jax.jit
    def pool_loss(trainable, fixed, pool):
        return objective.split_loss(trainable, fixed, pool)

    return pool_loss


def monitor_pool(setup: Setup) -> jh.Scenarios:
    """The plants the pool monitor evaluates: the first ``monitor_samples`` of the pool."""
    n = setup.config.monitor_samples
    return setup.pool if n in (0, setup.pool.size) else setup.pool.take(slice(0, n))


def adversarial_search(setup: Setup, theta, round_index: int):
    """Worst plants of the box for ``theta``'s gains, searched from random pool plants.

    Returns ``(scenarios, values, evaluations)``: the ``adversarial_keep`` worst (by the
    per-sample cost, training horizon) and the trajectories spent.
    """
    from jaxhydro.batch._worst_case import box_from_scenarios, worst_case

    config = setup.config
    key = jax.random.fold_in(jax.random.key(config.seed), 0x414456 + round_index)  # "ADV"
    index = np.asarray(
        jax.random.choice(key, setup.pool.size, (config.adversarial_starts,), replace=False)
    )
    starts = setup.pool.take(index)
    result = worst_case(
        setup.param.gains(theta),
        setup.nominal,
        setup.uncertainty,
        setup.model,
        options=setup.objective.options,
        starts=config.adversarial_starts,
        steps=config.adversarial_steps,
        objective="cost",
        loss_config=setup.objective.loss_config,
        simulate_fn=simulate_one,
        dtype=setup.dtype,
        initial=(box_from_scenarios(starts, setup.uncertainty, setup.nominal), starts.noise_key),
        task=starts.task,  # each start searched under its pool plant's task
    )
    keep = result.scenarios.take(slice(0, config.adversarial_keep))
    keep = cast_floats(keep, setup.dtype)
    return keep, result.value[: config.adversarial_keep], result.evaluations


def average_iterate(avg_sum, avg_weight: float, trainable, decay: float):
    """One step of the bias-corrected exponential moving average of the iterates:
    ``(avg_sum, avg_weight)``. ``avg_sum`` starts at zeros and ``avg_weight`` at 0;
    :func:`averaged_point` weighs the iterate of k steps ago by ``decay ** k`` (normalised),
    so the first average is the first iterate itself (no pull towards zero)."""
    avg_weight = decay * avg_weight + (1.0 - decay)
    avg_sum = jax.tree.map(
        lambda a, x: jnp.asarray(decay, a.dtype) * a + jnp.asarray(1.0 - decay, x.dtype) * x,
        avg_sum,
        trainable,
    )
    return avg_sum, avg_weight


def averaged_point(avg_sum, avg_weight: float):
    """The average of the iterates, ``avg_sum / avg_weight`` (:func:`average_iterate`)."""
    return jax.tree.map(lambda a: a / jnp.asarray(avg_weight, a.dtype), avg_sum)


def run_adam(
    setup: Setup,
    out_dir: str | Path,
    *,
    resume: bool = False,
    progress: bool = True,
    stop_after: int | None = None,
    on_checkpoint=None,
) -> RunResult | None:
    """Gradient descent (Adam) on the log-gains. Returns ``None`` if stopped early.

    The default optimiser is stable without undoing steps (``tuning/README.md``: float64
    gradients, per-plant gradient outlier clipping, a per-step trust region). The result is the
    last point, or, with the pool monitor on, the point with the best monitored pool loss.

    **Pool monitor** (``monitor_every > 0``, off by default): every ``monitor_every`` steps the
    robust loss of the training pool (or its first ``monitor_samples`` plants; training
    horizon, forward only) is evaluated. A step that raises it above ``reject_factor`` times
    the best value so far is rejected: parameters and optimiser state go back to the best point
    and the learning rate is halved (doubled again, up to the schedule's, at each new best).
    Its trajectories count in the budget.

    **Adversarial training** (``adversarial_every > 0``): every ``adversarial_every`` steps a
    worst-case search (:func:`jaxhydro.worst_case`, per-sample cost, from random pool plants)
    refreshes a buffer of ``adversarial_keep`` plants that every following minibatch contains
    (in place of as many pool plants). Its trajectories count in the budget.

    **Iterate averaging** (``average_decay > 0``): the learning curve and the result are the
    bias-corrected exponential moving average of the iterates (:func:`average_iterate`); the
    minibatch losses and ``gain_*`` of ``history["train"]`` stay those of the iterates.

    ``history["train"][i]["trajectories"]`` counts every simulated training-horizon
    trajectory so far: minibatches, monitor and adversarial searches.
    """
    config, param = setup.config, setup.param
    out_dir = Path(out_dir)
    t_start = time.perf_counter()
    optimizer, schedule = make_optimizer(config)
    theta0 = param.init(setup.dtype)
    trainable, fixed = param.partition(theta0)
    opt_state = optimizer.init(trainable)
    best = (trainable, opt_state)
    prev = (trainable, opt_state)  # the point before the last accepted step (paired test)
    # Iterate averaging: the running weighted sum of the iterates and its total weight.
    avg_sum = jax.tree.map(jnp.zeros_like, trainable)
    avg = {"weight": 0.0}
    monitor = {"best_loss": None, "best_step": 0, "lr_scale": 1.0, "rejected": []}
    paired = uses_paired_test(setup)
    # Paired acceptance test: the shared half's per-plant costs before the current point's step.
    accept = {"ref": None, "rejected": [], "can_undo": False}
    counts = {"train": 0, "monitor": 0, "adversarial": 0}
    adversarial = config.adversarial_every > 0
    extra = setup.pool.take(slice(0, config.adversarial_keep)) if adversarial else None
    step = 0
    history: dict[str, list] = {"train": [], "validation": [], "monitor": [], "adversarial": []}
    before = None
    if resume:
        like = (trainable, opt_state, trainable, opt_state, _extra_arrays(extra), *prev, avg_sum)
        payload, arrays = load_checkpoint(out_dir, like)
        _check_resume(payload, config, out_dir)
        trainable, opt_state = arrays[0], arrays[1]
        best = (arrays[2], arrays[3])
        extra = _extra_from_arrays(arrays[4], setup.pool.nominal)
        prev = (arrays[5], arrays[6])
        avg_sum = arrays[7]
        step, history, before = payload["step"], payload["history"], payload["before"]
        monitor, counts, accept = payload["monitor"], payload["counts"], payload["accept"]
        avg = payload["average"]
    # The sharded update returns arrays replicated over the host devices; its inputs start
    # out that way too, so that the second call sees the same shardings (no recompile).
    trainable, fixed, opt_state, best, prev, extra, avg_sum = replicate(
        setup, (trainable, fixed, opt_state, best, prev, extra, avg_sum)
    )
    pool = replicate(setup, setup.pool)
    # counter.count: how often the update step was traced (compiled) in this process for this
    # setup, over every run that reused it; 1 means it compiled once.
    counter, update, early_update = cached(
        setup, "adam_update", lambda: _counted_update(setup, optimizer)
    )
    pool_loss = cached(setup, "pool_loss", lambda: make_pool_loss(setup))
    watched = monitor_pool(setup)
    bar = _progress(config.steps, f"adam {config.axis}", step, progress)
    before_result = None

    def total():
        return counts["train"] + counts["monitor"] + counts["adversarial"]

    def save():
        _save(
            out_dir,
            config,
            step,
            history,
            before,
            (trainable, opt_state, *best, _extra_arrays(extra), *prev, avg_sum),
            on_checkpoint,
            extra={"monitor": monitor, "counts": counts, "accept": accept, "average": avg},
        )

    def check_pool():
        nonlocal trainable, opt_state, best
        value, info = pool_loss(trainable, fixed, watched)
        counts["monitor"] += watched.size
        value = float(value)
        record = {"step": step, "pool_loss": value, "failed": float(info.failed)}
        finite = np.isfinite(value)
        if monitor["best_loss"] is None or (finite and value <= monitor["best_loss"]):
            monitor["best_loss"], monitor["best_step"] = value, step
            best = (trainable, opt_state)
            # A new best: let the step size recover (doubling, up to the schedule's own).
            monitor["lr_scale"] = min(1.0, 2.0 * monitor["lr_scale"])
            record["action"] = "best"
        elif not finite or value > config.reject_factor * monitor["best_loss"]:
            trainable, opt_state = best
            monitor["lr_scale"] *= 0.5
            monitor["rejected"].append(step)
            record["action"] = f"rejected: back to step {monitor['best_step']}"
            bar.write(
                f"step {step}: pool loss {value:.4g} > {config.reject_factor:g} x best "
                f"{monitor['best_loss']:.4g} (step {monitor['best_step']}); back to the best "
                f"point, learning rate x {monitor['lr_scale']:g}"
            )
        else:
            record["action"] = "kept"
        history["monitor"].append(record)

    def refresh_adversarial():
        nonlocal extra
        rnd = len(history["adversarial"])
        found, values, spent = adversarial_search(setup, eqx.combine(trainable, fixed), rnd)
        extra = replicate(setup, found)
        counts["adversarial"] += spent
        history["adversarial"].append(
            {"step": step, "costs": [float(v) for v in values], "trajectories": spent}
        )

    def evaluated():
        """The point the curve and the result report: the iterate, or its average."""
        if not config.average_decay or avg["weight"] == 0.0:
            return trainable
        return averaged_point(avg_sum, avg["weight"])

    try:
        if before is None:
            before, before_result = _validate_into(setup, theta0, 0, 0, history, bar, full=True)
            if config.monitor_every:
                check_pool()
            if adversarial:
                refresh_adversarial()
            save()
        done_here = 0
        while step < config.steps:
            step_update = early_update if step < config.early_steps else update
            new_trainable, new_opt_state, stats = step_update(
                trainable,
                fixed,
                opt_state,
                pool,
                jnp.asarray(step),
                jnp.asarray(monitor["lr_scale"], setup.dtype),
                extra,
            )
            info = _info_dict(stats["info"])
            ratio = None
            if step == config.early_steps and config.early_steps:
                # The first full-size minibatch's halves are not the last early one's.
                accept["ref"] = None
            if paired and accept["ref"] is not None:
                # The current point came from the last step; this minibatch's first half is
                # that step's second half: the same plants, before and after it.
                ratio = paired_ratio(stats["head"], accept["ref"], config.accept_floor)
            where = f"training step {step}"
            try:
                jh.batch.check_failures(stats["info"], setup.objective.loss_config, where)
                too_many = None
            except jh.batch.TooManyFailuresError as err:
                too_many = err
            worse = ratio is not None and not ratio <= config.accept_factor  # NaN: worse
            if paired and accept["can_undo"] and (worse or too_many is not None):
                # Undo the last step (parameters and Adam moments) and halve the step size;
                # this step's gradient, taken at the rejected point, is discarded. Also when
                # the point fails too many plants of this batch (a cliff's far side).
                trainable, opt_state = prev
                monitor["lr_scale"] *= 0.5
                accept["ref"] = None
                accept["can_undo"] = False
                accept["rejected"].append(step)
                action = "undid the previous step"
            else:
                if too_many is not None:  # nothing to undo: the run stops
                    raise too_many
                prev = (trainable, opt_state)
                trainable, opt_state = new_trainable, new_opt_state
                if paired:
                    accept["ref"] = [float(c) for c in np.asarray(stats["tail"])]
                    accept["can_undo"] = True
                    monitor["lr_scale"] = min(1.0, monitor["lr_scale"] * config.accept_recovery)
                action = "accepted"
            step += 1
            done_here += 1
            counts["train"] += config.batch_at(step - 1)
            if config.average_decay:
                avg_sum, avg["weight"] = average_iterate(
                    avg_sum, avg["weight"], trainable, config.average_decay
                )
            if config.monitor_every and (step % config.monitor_every == 0 or step == config.steps):
                check_pool()
            if adversarial and step % config.adversarial_every == 0 and step < config.steps:
                refresh_adversarial()
            record = {
                "step": step,
                "trajectories": total(),
                "train_trajectories": counts["train"],
                "loss": float(stats["loss"]),
                "grad_norm": float(stats["grad_norm"]),
                "learning_rate": float(schedule(step - 1)) * monitor["lr_scale"],
                "paired_ratio": ratio,
                "action": action,
                **{f"info_{k}": v for k, v in info.items() if k != "loss"},
                **{
                    f"gain_{k}": v
                    for k, v in param.gains_dict(eqx.combine(trainable, fixed)).items()
                },
            }
            history["train"].append(record)
            bar.update(1)
            bar.set_postfix(loss=f"{record['loss']:.4g}", failed=int(info["failed"]))
            if config.validates_at(step):
                _validate_into(
                    setup,
                    eqx.combine(evaluated(), fixed),
                    step,
                    total(),
                    history,
                    bar,
                    _wall(t_start),
                )
            if step % config.checkpoint_every == 0 or step == config.steps:
                save()
            if stop_after is not None and done_here >= stop_after and step < config.steps:
                return None
        final = best[0] if config.monitor_every else evaluated()
        # Back to plain (uncommitted) arrays: later checks then run on one device as usual.
        theta = unreplicate(eqx.combine(final, fixed))
        after, after_result = _validate_into(
            setup, theta, step, total(), history, bar, _wall(t_start), full=True
        )
        after["selected_step"] = monitor["best_step"] if config.monitor_every else step
        after["trajectories"] = dict(counts, total=total())
    finally:
        bar.close()
    if before_result is None:  # resumed: the sweep of the design gains is cheap to redo
        before_result = evaluate(setup, theta0)[1]
    return RunResult(
        theta,
        history,
        before,
        after,
        before_result,
        after_result,
        counter.count,
        time.perf_counter() - t_start,
    )


def _extra_arrays(extra):
    """The adversarial buffer as plain arrays (PRNG keys as their key data; the tasks, if
    any) for checkpoints."""
    if extra is None:
        return None
    return (extra.plant, extra.initial_pressures, jax.random.key_data(extra.noise_key), extra.task)


def _extra_from_arrays(arrays, nominal):
    if arrays is None:
        return None
    plant, p0, key_data, task = arrays
    keys = jax.random.wrap_key_data(jnp.asarray(key_data))
    return jh.Scenarios(plant, tuple(p0), keys, nominal, task)


def _save(out_dir, config, step, history, before, arrays, on_checkpoint, extra=None):
    payload = {"config": _config_key(config), "step": step, "history": history, "before": before}
    if extra:
        payload.update(extra)
    save_checkpoint(out_dir, payload, arrays)
    if on_checkpoint is not None:
        on_checkpoint(step)


# -- CMA-ES -------------------------------------------------------------------------------


def cmaes_generations(config: TuningConfig) -> int:
    """Generations that spend the Adam budget (``steps x batch`` trajectories)."""
    per_generation = config.cmaes_popsize * config.cmaes_batch
    return max(1, config.train_trajectories // per_generation)


def make_population_loss(setup: Setup):
    """Jitted ``(vectors [P, n], pool, generation) -> losses [P], failed [P]``."""
    config, param, objective = setup.config, setup.param, setup.objective
    key = jax.random.fold_in(jax.random.key(config.seed), 0x434D41)  # "CMA"

    def population_loss(vectors, pool, generation):
        return _population_loss(vectors, pool, generation, key)

    @jax.jit  # the key an argument: one program for every seed (see make_update)
    def _population_loss(vectors, pool, generation, key):
        batch = minibatch(pool, key, generation, config.cmaes_batch)

        def one(v):
            loss, info = objective.loss(param.theta_from_vector(v, setup.dtype), batch)
            return loss, info.failed

        return jax.vmap(one)(vectors)

    return _key_bound(population_loss, _population_loss, key)


def run_cmaes(
    setup: Setup,
    out_dir: str | Path,
    *,
    resume: bool = False,
    progress: bool = True,
    stop_after: int | None = None,
    on_checkpoint=None,
) -> RunResult | None:
    """CMA-ES (pycma) on the same loss, log-gains in the same box, the same budget."""
    import cma

    config, param = setup.config, setup.param
    out_dir = Path(out_dir)
    t_start = time.perf_counter()
    generations = cmaes_generations(config)
    lo, hi = param.vector_bounds()
    theta0 = param.init(setup.dtype)
    per_generation = config.cmaes_popsize * config.cmaes_batch
    history: dict[str, list] = {"train": [], "validation": [], "monitor": []}
    before = None
    gen = 0
    # pycma draws from NumPy's global generator: keep a private copy of its state, swapped in
    # around every call into pycma and saved in the checkpoint, so a resumed run draws the
    # same candidates as an uninterrupted one whatever else uses np.random meanwhile.
    caller_state = np.random.get_state()
    payload = None
    np.random.seed(config.seed + 1)
    es = cma.CMAEvolutionStrategy(
        np.zeros(len(param.trainable)),
        config.cmaes_sigma0,
        {
            "bounds": [lo.tolist(), hi.tolist()],
            "popsize": config.cmaes_popsize,
            "seed": config.seed + 1,  # pycma treats seed 0 as "random"
            "verbose": -9,
            "maxiter": generations,
            # A private generator for the samples, so that nothing else drawing from NumPy's
            # global generator changes the candidates.
            "randn": np.random.RandomState(config.seed + 1).randn,
        },
    )
    rng_state = np.random.get_state()
    np.random.set_state(caller_state)
    # Every generation's candidates (digest) and losses: the checkpoint of the strategy.
    tells: list[dict] = []
    if resume:
        payload, _ = load_checkpoint(out_dir, ())
        _check_resume(payload, config, out_dir)
        gen, history, before = payload["step"], payload["history"], payload["before"]
        # Rebuild the strategy by replaying its ask/tell sequence with the saved losses (no
        # simulation): deterministic from the seed, checked candidate by candidate.
        for i, told in enumerate(payload["cmaes_tells"]):
            with _numpy_rng(rng_state) as state:
                candidates = np.asarray(es.ask())
                if _digest(candidates) != told["candidates"]:
                    raise ResumeError(
                        f"--resume: replaying CMA-ES generation {i} from the checkpoint in "
                        f"{out_dir} gave other candidates (another pycma or NumPy version?); "
                        "start afresh without --resume"
                    )
                es.tell(list(candidates), [float(v) for v in told["losses"]])
            rng_state = state[0]
            tells.append(told)
    population_loss = cached(setup, "cmaes_population", lambda: make_population_loss(setup))
    pool_loss = cached(setup, "pool_loss", lambda: make_pool_loss(setup))
    # The same pool monitor as Adam's, at the same budget points: the result is the
    # distribution mean with the best pool loss (early stopping on training data).
    monitor = (
        payload["monitor"]
        if resume
        else {"best_loss": None, "best_step": 0, "best": None, "trajectories": 0}
    )
    monitor_budget = max(config.monitor_every, 1) * config.batch
    watched = monitor_pool(setup)

    def check_pool(vector):
        if not config.monitor_every:
            monitor.update(best_step=gen, best=np.asarray(vector).tolist())
            return
        train, fixed = param.partition(param.theta_from_vector(vector, setup.dtype))
        value = float(pool_loss(train, fixed, watched)[0])
        monitor["trajectories"] += watched.size
        history.setdefault("monitor", []).append({"step": gen, "pool_loss": value})
        if monitor["best_loss"] is None or (np.isfinite(value) and value <= monitor["best_loss"]):
            monitor.update(best_loss=value, best_step=gen, best=np.asarray(vector).tolist())

    bar = _progress(generations, f"cmaes {config.axis}", gen, progress)
    before_result = None
    # Validate when the budget crosses a multiple of the Adam run's validation interval.
    val_budget = config.val_every * config.batch
    try:
        if before is None:
            before, before_result = _validate_into(setup, theta0, 0, 0, history, bar, full=True)
            if config.monitor_every:
                check_pool(np.zeros(len(param.trainable)))
            _save_cma(out_dir, config, gen, history, before, tells, monitor, on_checkpoint)
        done_here = 0
        while gen < generations:
            with _numpy_rng(rng_state) as state:
                candidates = np.asarray(es.ask())
            rng_state = state[0]
            losses, failed = population_loss(
                jnp.asarray(candidates, setup.dtype), setup.pool, jnp.asarray(gen)
            )
            losses, failed = np.asarray(losses, np.float64), np.asarray(failed)
            # Invalid runs of exploratory candidates are scored (failure cost) and are part of
            # a black-box search; the run stops only when the generation's best candidate
            # fails more than the budget (the distribution has left the valid region).
            best_i = int(np.argmin(np.where(np.isfinite(losses), losses, np.inf)))
            fraction = failed[best_i] / config.cmaes_batch
            if fraction > setup.objective.loss_config.max_failure_fraction:
                raise jh.batch.TooManyFailuresError(
                    f"CMA-ES generation {gen}: the best candidate's {int(failed[best_i])} of "
                    f"{config.cmaes_batch} simulations failed, more than max_failure_fraction = "
                    f"{setup.objective.loss_config.max_failure_fraction:g}"
                )
            with _numpy_rng(rng_state) as state:
                es.tell(list(candidates), losses.tolist())
            rng_state = state[0]
            tells.append({"candidates": _digest(candidates), "losses": losses.tolist()})
            gen += 1
            done_here += 1
            # The distribution mean mapped into the box (pycma's es.mean is the unbounded
            # genotype and may lie outside the bounds; xfavorite is its bounded phenotype).
            mean = np.asarray(es.result.xfavorite)
            previous = gen * per_generation - per_generation
            if (gen * per_generation) // monitor_budget > previous // monitor_budget or (
                gen == generations
            ):
                check_pool(mean)
            trajectories = gen * per_generation + monitor["trajectories"]
            record = {
                "step": gen,
                "trajectories": trajectories,
                "loss": float(np.min(losses)),
                "loss_median": float(np.median(losses)),
                "sigma": float(es.sigma),
                **{
                    f"gain_{k}": v
                    for k, v in param.gains_dict(param.theta_from_vector(mean)).items()
                },
            }
            history["train"].append(record)
            bar.update(1)
            bar.set_postfix(loss=f"{record['loss']:.4g}", sigma=f"{es.sigma:.3g}")
            crossed = (gen * per_generation) // val_budget > previous // val_budget
            if crossed and gen < generations:
                _validate_into(
                    setup,
                    param.theta_from_vector(mean, setup.dtype),
                    gen,
                    trajectories,
                    history,
                    bar,
                    _wall(t_start),
                )
            if gen % config.checkpoint_every == 0 or gen == generations:
                _save_cma(out_dir, config, gen, history, before, tells, monitor, on_checkpoint)
            if stop_after is not None and done_here >= stop_after and gen < generations:
                return None
        # The distribution mean (pycma's estimate of the optimum under noise) with the best
        # pool loss.
        theta = param.theta_from_vector(np.asarray(monitor["best"]), setup.dtype)
        spent = gen * per_generation + monitor["trajectories"]
        after, after_result = _validate_into(
            setup, theta, gen, spent, history, bar, _wall(t_start), full=True
        )
        after["selected_step"] = monitor["best_step"]
        after["trajectories"] = {
            "train": gen * per_generation,
            "monitor": monitor["trajectories"],
            "adversarial": 0,
            "total": spent,
        }
    finally:
        bar.close()
    if before_result is None:
        before_result = evaluate(setup, theta0)[1]
    return RunResult(
        theta,
        history,
        before,
        after,
        before_result,
        after_result,
        0,
        time.perf_counter() - t_start,
    )


def _save_cma(out_dir, config, gen, history, before, tells, monitor, on_checkpoint):
    _save(
        out_dir,
        config,
        gen,
        history,
        before,
        (),
        on_checkpoint,
        extra={"cmaes_tells": tells, "monitor": monitor},
    )


def _digest(candidates) -> str:
    """SHA-256 (hex, 16 digits) of a generation's candidates, exact float64 bytes."""
    return hashlib.sha256(np.ascontiguousarray(candidates, np.float64).tobytes()).hexdigest()[:16]


@contextlib.contextmanager
def _numpy_rng(state):
    """Run with NumPy's global generator in ``state``; yields a list holding the new state."""
    caller = np.random.get_state()
    np.random.set_state(state)
    out = [state]
    try:
        yield out
    finally:
        out[0] = np.random.get_state()
        np.random.set_state(caller)


def trajectories_to_reach(history: dict, target: float, key: str = "loss") -> int | None:
    """Simulated trajectories at the first validation whose ``key`` (the robust loss, or
    e.g. ``"rms_position_cvar90_m"``) is <= ``target``."""
    for rec in history["validation"]:
        if rec.get(key) is not None and rec[key] <= target and rec["trajectories"] > 0:
            return int(rec["trajectories"])
    return None


__all__ = [
    "Setup",
    "RunResult",
    "make_setup",
    "evaluate",
    "run_adam",
    "run_cmaes",
    "make_update",
    "make_optimizer",
    "make_population_loss",
    "make_pool_loss",
    "cmaes_generations",
    "trajectories_to_reach",
]

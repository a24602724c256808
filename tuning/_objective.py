"""The tuning objective: robust loss of a batch of closed-loop runs, and its gradient.

:class:`Objective` bundles what is fixed during a tuning run (gain parametrisation, the
controller's nominal model, simulation options, loss configuration) and evaluates

    theta -> gains = design exp(theta) -> vmap(simulate_one) over the batch -> robust loss
                                                                              (+ barrier)

with each sample's cost raised by the sliding-demand penalty
(:class:`tuning._barriers.SlidingBarrier`) where its own trajectory asks for a larger sliding
gain than K (eq. 19 along the run).

Every per-sample simulation of the tuner goes through :func:`simulate_one` (training
minibatches, CMA-ES candidates, the worst-case search): the one place to
extend when scenarios carry more than a plant (a task: reference, load).

Gradients with respect to the trainable log-gains come in two modes:

- ``"reverse"`` (default): reverse mode through the scan, whose body is checkpointed, with
  per-sample gradients so that failed samples are dropped exactly and per-plant gradient
  outliers can be clipped (:meth:`Objective._reverse_masked`).
- ``"forward"``: forward-mode AD, one ``jax.jvp`` per trainable gain, batched with ``vmap``
  over the basis vectors (what ``jax.jacfwd`` does). Memory is independent of the number of
  control steps; a failed sample's tangent is dropped by ``jnp.where``.

**Per-plant gradient outliers** (``outlier_factor = c > 0``): each valid plant's gradient is
scaled down to at most ``c`` times the median per-plant gradient norm of the batch before the
loss's weights combine them (:func:`tuning._gradients.clip_outliers`). See docs/design.md,
Per-plant gradient outliers.

**Stability barrier** (:class:`tuning._barriers.StabilityBarrier`): a penalty on the margins
the design rules know, zero inside a safe region, added to the loss.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

import jaxhydro as jh

from ._barriers import SlidingBarrier, StabilityBarrier
from ._gains import GainParametrisation
from ._gradients import clip_outliers, forward_value_and_grad, shard_over_batch

GRADIENT_MODES = ("forward", "reverse")


def simulate_one(plant, gains, model, options, initial_pressures, noise_key, task=None, metrics=()):
    """One closed-loop run for the tuner (metrics only). THE per-sample simulation of tuning/.

    Every training, candidate and worst-case evaluation goes through this function;
    ``task`` (reference and load of one scenario, or ``None``: the paper's sinusoid) is passed
    to :func:`jaxhydro.simulate` only when given.
    """
    kwargs = {} if task is None else {"task": task}
    return jh.simulate(
        plant,
        gains,
        model,
        options=options,
        initial_pressures=initial_pressures,
        noise_key=noise_key,
        save_trajectory=False,
        metrics=metrics,
        **kwargs,
    )


def _scenario_axes(scenarios: jh.Scenarios):
    """The batched per-sample arguments of :func:`simulate_one` (task only when present)."""
    task = getattr(scenarios, "task", None)
    base = (scenarios.plant, scenarios.initial_pressures, scenarios.noise_key)
    return base if task is None else (*base, task)


def simulate_batch(scenarios: jh.Scenarios, gains, model, options, metrics=()):
    """``vmap`` of :func:`simulate_one` over a batch of scenarios (shared gains)."""

    def one(plant, p0, key, task=None):
        return simulate_one(plant, gains, model, options, p0, key, task, metrics)

    return jax.vmap(one)(*_scenario_axes(scenarios))


class Objective(eqx.Module):
    """Robust loss of the closed loop as a function of the log-gains ``theta``."""

    param: GainParametrisation
    model: jh.NominalModel
    options: jh.SimulationOptions = eqx.field(static=True)
    loss_config: jh.LossConfig = eqx.field(static=True)
    outlier_factor: float = eqx.field(static=True, default=0.0)  # 0: no outlier clipping
    barrier: StabilityBarrier | None = None
    sliding: SlidingBarrier | None = None
    # TV_lim [V/s] of the loss's chattering hinge (jaxhydro.batch.sample_costs): a traced
    # value, bound as an argument of the compiled steps (tuning._steps.run_constants), so that
    # every seed's steps are one program; None: LossConfig.chattering_limit_V_per_s applies.
    chattering_limit: jax.Array | None = None
    # Split the per-sample gradients of a batch over all host devices (``shard_map``) when
    # there are several and they divide the batch; each device computes exactly what the
    # single-device vmap computes for its block (the results are the same).
    sharded: bool = eqx.field(static=True, default=False)

    @property
    def scored_time(self) -> float:
        return jh.batch.scored_time(self.options)

    @property
    def metrics(self) -> tuple:
        """The extra streaming metrics the loss needs (the sliding demand, when used)."""
        return () if self.sliding is None else (self.sliding.metric,)

    def simulate(self, theta, scenarios: jh.Scenarios, options=None):
        """``vmap(simulate_one)`` of the batch with the gains of ``theta`` (metrics only)."""
        gains = self.param.gains(theta)
        return simulate_batch(
            scenarios,
            gains,
            self.model,
            self.options if options is None else options,
            self.metrics,
        )

    def sample_costs(self, result, gains):
        """Per-sample :class:`jaxhydro.batch.SampleCosts` of a batch or one run, the sliding
        penalty (when used) added to ``total``."""
        costs = jh.batch.sample_costs(
            result.metrics,
            result.status,
            self.loss_config,
            scored_time=self.scored_time,
            chattering_limit=self.chattering_limit,
        )
        if self.sliding is None:
            return costs
        extra = self.sliding.cost(result.extra_metrics, gains, costs.valid)
        return eqx.tree_at(lambda c: c.total, costs, costs.total + extra)

    def penalty(self, theta):
        """The stability barrier of ``theta``'s gains (0 without a barrier)."""
        if self.barrier is None:
            return jnp.zeros((), jnp.result_type(*jax.tree.leaves(theta)))
        return self.barrier(self.param.gains(theta))

    def loss(self, theta, scenarios: jh.Scenarios):
        """``(loss, info)`` of the batch (``theta`` complete: both halves)."""
        result = self.simulate(theta, scenarios)
        costs = self.sample_costs(result, self.param.gains(theta))
        loss, info = jh.batch.aggregate(costs, self.loss_config)
        return loss + self.penalty(theta), info

    def split_loss(self, trainable, fixed, scenarios: jh.Scenarios):
        return self.loss(eqx.combine(trainable, fixed), scenarios)

    def value_and_grad(self, trainable, fixed, scenarios: jh.Scenarios, mode: str = "reverse"):
        """``(loss, grad, info)``; ``grad`` is shaped like ``trainable``.

        ``mode``: ``"reverse"`` (per-sample, masked, outliers clipped) or ``"forward"`` (jvp
        per trainable gain, O(1) memory in the horizon; no outlier clipping).
        """
        if mode == "forward":
            return forward_value_and_grad(lambda t: self.split_loss(t, fixed, scenarios), trainable)
        if mode != "reverse":
            raise ValueError(f"gradient mode: unknown {mode!r}; choose from {GRADIENT_MODES}")
        if type(self).loss is not Objective.loss:
            # A subclass's own loss: plain reverse mode through it (a failed sample's NaN can
            # reach the gradient; use mode="forward" where that matters).
            (loss, info), grad = jax.value_and_grad(self.split_loss, has_aux=True)(
                trainable, fixed, scenarios
            )
            return loss, grad, info
        return self._reverse_masked(trainable, fixed, scenarios)[:3]

    def value_grad_and_costs(self, trainable, fixed, scenarios: jh.Scenarios):
        """``(loss, grad, info, costs)``: reverse mode as :meth:`value_and_grad`, plus the
        per-sample :class:`jaxhydro.batch.SampleCosts` (the paired acceptance test uses them)."""
        if type(self).loss is not Objective.loss:
            raise ValueError("value_grad_and_costs: needs the Objective's own loss")
        return self._reverse_masked(trainable, fixed, scenarios)

    def per_sample_grads(self, trainable, fixed, scenarios):
        """``(costs, grads)``: per-sample costs and their gradients (leading axis N)."""
        options, param, metrics = self.options, self.param, self.metrics

        # Everything array-valued is an argument (nothing traced is closed over), so that
        # the sharded form below passes it to every device as a replicated input.
        def per_sample(train, fixed, model, plant, p0, key, task=None):
            gains = param.gains(eqx.combine(train, fixed))
            result = simulate_one(plant, gains, model, options, p0, key, task, metrics)
            costs = self.sample_costs(result, gains)
            return costs.total, costs

        args = _scenario_axes(scenarios)
        batched = jax.vmap(
            jax.value_and_grad(per_sample, has_aux=True),
            in_axes=(None, None, None) + (0,) * len(args),
        )
        devices = len(jax.devices())
        if self.sharded and devices > 1 and scenarios.size % devices == 0:
            batched = shard_over_batch(batched, len(args))
        (_, costs), grads = batched(trainable, fixed, self.model, *args)
        return costs, grads

    def _reverse_masked(self, trainable, fixed, scenarios):
        """Reverse mode with per-sample gradients, so that failed samples drop out exactly.

        In a batch gradient a failed sample's zero cotangent meets its NaN partials inside the
        scan (``0 * nan = nan``) and poisons the shared gains' gradient. Here each sample's
        cost gradient is computed on its own (``vmap`` of ``value_and_grad``: the same work
        as one batch gradient), optionally clipped (``outlier_factor``), and combined with the
        aggregation's weights ``dL/dc_i`` (mean + CVaR) by ``jnp.where``, which selects rather
        than multiplies.
        """
        config = self.loss_config
        costs, grads = self.per_sample_grads(trainable, fixed, scenarios)
        loss, info = jh.batch.aggregate(costs, config)
        grads = clip_outliers(grads, costs.valid, self.outlier_factor)

        def total_loss(total):
            return jh.batch.aggregate(eqx.tree_at(lambda c: c.total, costs, total), config)[0]

        weights = jax.grad(total_loss)(costs.total)

        def combine(g):
            w = weights.reshape(weights.shape + (1,) * (g.ndim - 1))
            valid = costs.valid.reshape(w.shape)
            return jnp.sum(jnp.where(valid, w * g, jnp.zeros_like(g)), axis=0)

        grad = jax.tree.map(combine, grads)
        if self.barrier is not None:
            value, g_barrier = jax.value_and_grad(lambda t: self.penalty(eqx.combine(t, fixed)))(
                trainable
            )
            loss = loss + value
            grad = jax.tree.map(jnp.add, grad, g_barrier)
        return loss, grad, info, costs


def cast_floats(tree, dtype):
    """Cast every floating-point leaf of ``tree`` to ``dtype`` (Python floats included).

    Scenarios are sampled in float64 and then cast, so a float32 run sees the same plants as a
    float64 one (sampling directly in float32 would draw different numbers from the same key).
    """

    def cast(x):
        if isinstance(x, float) or (hasattr(x, "dtype") and jnp.issubdtype(x.dtype, jnp.floating)):
            return jnp.asarray(x, dtype)
        return x

    return jax.tree.map(cast, tree)

"""The tuning objective: robust loss of a batch of closed-loop runs, and its gradient.

:class:`Objective` bundles what is fixed during a tuning run (gain parametrisation, the
controller's nominal model, simulation options, loss configuration) and evaluates

    theta -> gains = design exp(theta) -> vmap(simulate) over the batch -> robust loss

Gradients with respect to the trainable log-gains come in two modes:

- ``"forward"``: forward-mode AD, one ``jax.jvp`` per trainable gain, batched with
  ``vmap`` over the basis vectors (what ``jax.jacfwd`` does), so the simulation's primal is
  computed once and the 7 tangents ride along the same scan. Memory is independent of the
  number of control steps (nothing is stored for a backward pass), and a failed sample's
  NaN can not leak into the gradient: its tangent is dropped by ``jnp.where`` (the loss's
  double-where masking), not multiplied by zero.
- ``"reverse"`` (default): reverse mode through the scan, whose body is checkpointed (the
  simulator's scan stores each step's carry and recomputes the body backwards), with
  per-sample gradients so that failed samples are dropped exactly (:meth:`_reverse_masked`).
  Memory grows with the horizon by one carry per step (about as much as the pre-drawn sensor
  noise the forward pass already holds).

Measured with the CLI's XLA options (``benchmarks/bench_gradient.py``, bucket, 64 plants,
4 s): reverse 2.5x (float64) / 3.2x (float32) the forward pass, forward mode 5.1x / 8.3x.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jax.flatten_util import ravel_pytree

import jaxhydro as jh

from ._gains import GainParametrisation

GRADIENT_MODES = ("forward", "reverse")


class Objective(eqx.Module):
    """Robust loss of the closed loop as a function of the log-gains ``theta``."""

    param: GainParametrisation
    model: jh.NominalModel
    options: jh.SimulationOptions = eqx.field(static=True)
    loss_config: jh.LossConfig = eqx.field(static=True)

    @property
    def scored_time(self) -> float:
        return jh.scored_time(self.options)

    def simulate(self, theta: jh.Gains, scenarios: jh.Scenarios, options=None):
        """``vmap(simulate)`` of the batch with the gains of ``theta`` (metrics only)."""
        gains = self.param.gains(theta)
        return jh.simulate_scenarios(
            scenarios, gains, self.model, options=self.options if options is None else options
        )

    def loss(self, theta: jh.Gains, scenarios: jh.Scenarios):
        """``(loss, info)`` of the batch (``theta`` complete: both halves)."""
        result = self.simulate(theta, scenarios)
        return jh.robust_loss(
            result.metrics, result.status, self.loss_config, scored_time=self.scored_time
        )

    def split_loss(self, trainable: jh.Gains, fixed: jh.Gains, scenarios: jh.Scenarios):
        return self.loss(eqx.combine(trainable, fixed), scenarios)

    def value_and_grad(
        self,
        trainable: jh.Gains,
        fixed: jh.Gains,
        scenarios: jh.Scenarios,
        mode: str = "forward",
    ):
        """``(loss, grad, info)``; ``grad`` is shaped like ``trainable``.

        ``mode``: ``"forward"`` (jvp per trainable gain, O(1) memory in the horizon) or
        ``"reverse"`` (module docstring).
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
        return self._reverse_masked(trainable, fixed, scenarios)

    def _reverse_masked(self, trainable, fixed, scenarios):
        """Reverse mode with per-sample gradients, so that failed samples drop out exactly.

        In a batch gradient a failed sample's zero cotangent meets its NaN partials inside the
        scan (``0 * nan = nan``) and poisons the shared gains' gradient. Here each sample's
        cost gradient is computed on its own (``vmap`` of ``value_and_grad``: the same work
        as one batch gradient), and combined with the aggregation's weights
        ``dL/dc_i`` (mean + CVaR) by ``jnp.where``, which selects rather than multiplies.
        """
        config, options, model = self.loss_config, self.options, self.model
        scored = self.scored_time

        def per_sample(train, plant, p0, key):
            gains = self.param.gains(eqx.combine(train, fixed))
            result = jh.simulate(
                plant,
                gains,
                model,
                options=options,
                initial_pressures=p0,
                noise_key=key,
                save_trajectory=False,
            )
            costs = jh.sample_costs(result.metrics, result.status, config, scored_time=scored)
            return costs.total, costs

        batched = jax.vmap(jax.value_and_grad(per_sample, has_aux=True), in_axes=(None, 0, 0, 0))
        (_, costs), grads = batched(
            trainable, scenarios.plant, scenarios.initial_pressures, scenarios.noise_key
        )
        loss, info = jh.aggregate(costs, config)

        def total_loss(total):
            return jh.aggregate(eqx.tree_at(lambda c: c.total, costs, total), config)[0]

        weights = jax.grad(total_loss)(costs.total)

        def combine(g):
            w = weights.reshape(weights.shape + (1,) * (g.ndim - 1))
            valid = costs.valid.reshape(w.shape)
            return jnp.sum(jnp.where(valid, w * g, jnp.zeros_like(g)), axis=0)

        return loss, jax.tree.map(combine, grads), info


def forward_value_and_grad(fun, params):
    """Value, gradient and aux of a scalar ``fun(params) -> (value, aux)`` by forward mode.

    One ``jax.jvp`` per scalar parameter along the basis vectors, vectorised with ``vmap``:
    the primal (and ``aux``) are computed once, unbatched; the result matches
    ``jax.value_and_grad(fun, has_aux=True)`` up to rounding.
    """
    vector, unravel = ravel_pytree(params)

    def flat(v):
        return fun(unravel(v))

    def push(tangent):
        return jax.jvp(flat, (vector,), (tangent,), has_aux=True)

    basis = jnp.eye(vector.size, dtype=vector.dtype)
    value, derivative, aux = jax.vmap(push, out_axes=(None, 0, None))(basis)
    return value, unravel(derivative), aux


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

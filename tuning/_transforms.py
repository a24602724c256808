"""The step-shaping pieces of the Adam run as optax transformations (:func:`make_optimizer`).

The update of one step, in this order (each floating-point operation as it was before the
pieces became transformations, so that a run's results stay the same bit for bit):

1. ``optax.clip_by_global_norm(clip_norm)``: the gradient's global norm capped;
2. ``optax.adam(schedule)``: Adam's moments, times ``-schedule(count)`` (warm-up and cosine
   decay, :func:`make_schedule`);
3. :func:`scale_by_lr_scale`: times the run's learning-rate scale ``s`` (the paired test
   halves it after a rejected step; it recovers afterwards), which lives in the optimiser
   state and is set by :func:`set_lr_scale`;

then :func:`apply_and_project`: ``theta + u`` projected onto the gain box.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax
from jaxtyping import Array, Float

from ._config import TuningConfig


class LrScaleState(NamedTuple):
    """State of :func:`scale_by_lr_scale`."""

    lr_scale: Float[Array, ""]  # [-] factor on the step, set by the loop (set_lr_scale)


def scale_by_lr_scale() -> optax.GradientTransformation:
    """Multiply every update by the scale held in the state, ``u -> u * s``.

    ``s`` starts at 1 (in the dtype of the first parameter leaf) and is not changed by the
    update: the run sets it (:func:`set_lr_scale`) before each step. The product is taken in
    the update's dtype (``s`` cast to it).
    """

    def init_fn(params):
        leaves = jax.tree.leaves(params)
        dtype = jnp.result_type(leaves[0]) if leaves else jnp.float64
        return LrScaleState(lr_scale=jnp.ones((), dtype))

    def update_fn(updates, state, params=None):
        del params
        s = state.lr_scale
        return jax.tree.map(lambda u: u * s.astype(u.dtype), updates), state

    return optax.GradientTransformation(init_fn, update_fn)


def set_lr_scale(opt_state, lr_scale):
    """``opt_state`` with the :func:`scale_by_lr_scale` state's scale replaced by ``lr_scale``
    (cast to the state's dtype). Raises ``ValueError`` if the state has no such piece."""
    found = []

    def swap(node):
        if isinstance(node, LrScaleState):
            found.append(True)
            return LrScaleState(jnp.asarray(lr_scale).astype(node.lr_scale.dtype))
        return node

    out = jax.tree.map(swap, opt_state, is_leaf=lambda n: isinstance(n, LrScaleState))
    if not found:
        raise ValueError("opt_state: no scale_by_lr_scale state to set the lr_scale of")
    return out


def apply_and_project(params, updates, project):
    """``project(optax.apply_updates(params, updates))``: the step, then the projection onto
    the feasible set (the gain box: :meth:`GainParametrisation.project`, i.e.
    ``optax.projections.projection_box``)."""
    return project(optax.apply_updates(params, updates))


def make_schedule(config: TuningConfig) -> optax.Schedule:
    """Linear warm-up from ``learning_rate / 10`` over ``warmup_steps`` steps (at most
    ``steps - 1``), then cosine decay to ``learning_rate * final_lr_fraction`` at ``steps``."""
    return optax.warmup_cosine_decay_schedule(
        init_value=config.optimiser.learning_rate * 0.1,
        peak_value=config.optimiser.learning_rate,
        warmup_steps=min(config.optimiser.warmup_steps, max(config.budget.steps - 1, 0)),
        decay_steps=max(config.budget.steps, config.optimiser.warmup_steps + 1),
        end_value=config.optimiser.learning_rate * config.optimiser.final_lr_fraction,
    )


def make_optimizer(config: TuningConfig):
    """``(optimizer, schedule)``: the chain of the module docstring (global-norm clipping,
    Adam with the schedule, the learning-rate scale)."""
    schedule = make_schedule(config)
    optimizer = optax.chain(
        optax.clip_by_global_norm(config.optimiser.clip_norm),
        optax.adam(schedule, b1=config.optimiser.adam_b1, b2=config.optimiser.adam_b2),
        scale_by_lr_scale(),
    )
    return optimizer, schedule

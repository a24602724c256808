"""The optimiser steps of a tuning run: minibatches, the jitted Adam update (its optax
chain: :mod:`tuning._transforms`) and the paired test's cost halves."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

import jaxhydro as jh

from ._acceptance import paired_ratio as paired_ratio
from ._config import TuningConfig
from ._objective import Objective
from ._setup import Setup
from ._transforms import apply_and_project, set_lr_scale
from ._transforms import make_optimizer as make_optimizer


def minibatch(pool: jh.Scenarios, key, step, size: int, overlap: bool = False) -> jh.Scenarios:
    """Minibatch ``step``: ``size`` pool samples, a function of (key, step) only.

    ``overlap``: two halves ``H(step), H(step + 1)`` (each ``size / 2`` distinct samples drawn
    by ``fold_in(key, .)``), so consecutive minibatches share a half: the paired acceptance
    test compares the loss of the shared half before and after a step. Without it: ``size``
    distinct samples.
    """
    if overlap:
        half = size // 2

        def draw(s):
            return jax.random.choice(jax.random.fold_in(key, s), pool.size, (half,), replace=False)

        index = jnp.concatenate([draw(step), draw(step + 1)])
    else:
        index = jax.random.choice(jax.random.fold_in(key, step), pool.size, (size,), replace=False)
    return pool.take(index)


def paired_halves(costs, config: TuningConfig, size: int | None = None):
    """Per-sample costs (failure cost for invalid samples) of the two pool halves of an
    overlapping minibatch (:func:`minibatch`) of ``size`` plants (``config.budget.batch``):
    ``(head, tail)``, the shared-with-previous and the shared-with-next half, each
    ``[size / 2]``."""
    size = config.budget.batch if size is None else size
    half = size // 2
    total = costs.total
    return total[:half], total[half : 2 * half]


def uses_paired_test(setup: Setup) -> bool:
    """Whether the Adam run applies the paired acceptance test: reverse mode, and the
    objective's own loss (a subclass with another loss has no per-sample costs)."""
    config = setup.config
    own_loss = type(setup.objective).loss is Objective.loss
    return config.optimiser.accept_factor > 0 and config.gradient_mode == "reverse" and own_loss


class TraceCounter:
    """Counts how often a function is traced (a retrace means a recompile)."""

    def __init__(self):
        self.count = 0


def make_update(
    setup: Setup, optimizer, counter: TraceCounter | None = None, size: int | None = None
):
    """The jitted Adam step ``(trainable, fixed, opt_state, pool, step, lr_scale) ->
    (trainable, opt_state, stats)`` on minibatches of ``size`` plants (``config.budget.batch``).

    The minibatch is selected inside (from the pool, by step index), so the function's
    argument shapes never change and it compiles once. ``lr_scale`` multiplies the step (the
    paired test halves it after a rejected step): it is set into the
    optimiser state's :func:`tuning._transforms.scale_by_lr_scale` piece, which the returned
    state holds too (``optimizer`` from :func:`make_optimizer`; one without that piece raises
    ``ValueError`` at the first call).
    """
    config, param = setup.config, setup.param
    # The minibatch key and the chattering limit are arguments, not constants of the program
    # (run_constants).
    bound = run_constants(setup.objective, jax.random.key(config.seed))
    paired = uses_paired_test(setup)
    size = config.budget.batch if size is None else size

    def update(trainable, fixed, opt_state, pool, step, lr_scale):
        return _update(trainable, fixed, opt_state, pool, step, lr_scale, bound)

    @jax.jit
    def _update(trainable, fixed, opt_state, pool, step, lr_scale, bound):
        if counter is not None:
            counter.count += 1  # Python side effect: runs only while tracing
        key, objective = bind_constants(setup.objective, bound)
        batch = minibatch(pool, key, step, size, overlap=paired)
        if paired:
            loss, grad, info, costs = objective.value_grad_and_costs(trainable, fixed, batch)
            head, tail = paired_halves(costs, config, size)
        else:
            loss, grad, info = objective.value_and_grad(
                trainable, fixed, batch, config.gradient_mode
            )
            head = tail = jnp.full((), jnp.nan, loss.dtype)  # unused without the test
        # The optimiser chain (tuning._transforms.make_optimizer) scales the step by the
        # lr_scale held in its state: set it to this step's.
        opt_state = set_lr_scale(opt_state, lr_scale)
        # optax computes decay ** count with an int32 count: allowed under the standard
        # promotion rules, refused under "strict" (which the test suite enables).
        with jax.numpy_dtype_promotion("standard"):
            updates, opt_state = optimizer.update(grad, opt_state, trainable)
        trainable = apply_and_project(trainable, updates, param.project)
        stats = {
            "loss": loss,
            "grad_norm": optax.tree.norm(grad),
            "info": info,
            "head": head,
            "tail": tail,
        }
        return trainable, opt_state, stats

    return key_bound(update, _update, bound)


def run_constants(objective: Objective, key):
    """What a compiled step takes as its last argument instead of closing over it: the
    minibatch key and the objective's chattering limit. As arguments, not constants of the
    program, they leave the compiled step the same for every seed, so that a later run loads
    it from the persistent compilation cache (jaxhydro.io._cache)."""
    return key, objective.chattering_limit


def bind_constants(objective: Objective, bound):
    """``(key, objective)`` inside a compiled step: :func:`run_constants`' values, the
    objective with its chattering limit the step's argument."""
    key, limit = bound
    if limit is not None:
        objective = eqx.tree_at(lambda o: o.chattering_limit, objective, limit)
    return key, objective


def key_bound(wrapper, jitted, bound):
    """``wrapper`` (which calls ``jitted`` with ``bound``, :func:`run_constants`, as its last
    argument) with the compiled program exposed: ``_cache_size`` (compile-once tests),
    ``jitted`` and ``bound``."""
    wrapper._cache_size = jitted._cache_size
    wrapper.jitted, wrapper.bound = jitted, bound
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


def counted_update(setup, optimizer):
    """``(counter, update, early_update)``: the update steps of both minibatch sizes (the
    early one ``None`` without an early phase), tracing counted together."""
    counter = TraceCounter()
    config = setup.config
    early = (
        make_update(setup, optimizer, counter, config.budget.early_batch)
        if config.budget.early_batch
        else None
    )
    return counter, make_update(setup, optimizer, counter), early

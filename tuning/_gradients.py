"""Gradient helpers of the tuning objective: per-plant outlier clipping, forward mode, and the
split of per-sample gradients over the host devices."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.flatten_util import ravel_pytree


def clip_outliers(grads, valid, factor: float):
    """Scale each valid sample's gradient to at most ``factor`` x the median sample norm.

    ``grads``: a pytree with leading axis N (per-sample gradients). ``factor <= 0``: unchanged.
    Invalid samples are ignored in the median (their gradient is dropped later anyway).
    """
    if not factor or factor <= 0:
        return grads
    leaves = jax.tree.leaves(grads)
    sq = sum(
        jnp.reshape(jnp.where(jnp.isfinite(x), x, 0.0) ** 2, (x.shape[0], -1)).sum(1)
        for x in leaves
    )
    norm = jnp.sqrt(sq)
    finite_valid = valid & jnp.isfinite(norm)
    # Median of the valid norms: invalid ones are replaced by +/- inf in equal numbers would
    # bias it, so use nanmedian on a masked copy.
    median = jnp.nanmedian(jnp.where(finite_valid, norm, jnp.nan))
    limit = factor * jnp.where(jnp.isfinite(median) & (median > 0), median, jnp.inf)
    scale = jnp.where(finite_valid & (norm > limit), limit / jnp.where(norm > 0, norm, 1.0), 1.0)

    def apply(x):
        return x * scale.reshape(scale.shape + (1,) * (x.ndim - 1)).astype(x.dtype)

    return jax.tree.map(apply, grads)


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


def shard_over_batch(fn, n_batched: int):
    """``fn(train, fixed, model, *batched)`` split over all host devices along the batch axis
    (``shard_map`` on the sweep's mesh): the first three arguments replicated, the outputs
    batched."""
    from jax.sharding import PartitionSpec

    from jaxhydro.batch._sweep import _BATCH_AXIS, _batch_mesh

    batch, shared = PartitionSpec(_BATCH_AXIS), PartitionSpec()
    return jax.shard_map(
        fn,
        mesh=_batch_mesh(),
        in_specs=(shared, shared, shared) + (batch,) * n_batched,
        out_specs=batch,
        # The scan's carry starts from replicated values and becomes per-device in the loop.
        check_vma=False,
    )

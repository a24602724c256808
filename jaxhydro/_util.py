"""Small array and random-stream helpers shared by every layer."""

from __future__ import annotations

import zlib
from typing import Any

import jax
import jax.numpy as jnp
from jaxtyping import Array


def is_concrete(x: Any) -> bool:
    """True when ``x`` is a value, not a tracer or shape placeholder (checks can run on it)."""
    return not isinstance(x, jax.core.Tracer) and not isinstance(x, jax.ShapeDtypeStruct)


def all_concrete(*xs) -> bool:
    """True when every argument is concrete (:func:`is_concrete`)."""
    return all(is_concrete(x) for x in xs)


def float_array(x) -> Array:
    """``x`` as a JAX array of an inexact dtype (integers become the default float)."""
    x = jnp.asarray(x)
    return x if jnp.issubdtype(x.dtype, jnp.inexact) else x.astype(jnp.result_type(float))


def stream_id(name: str) -> int:
    """A stable 31-bit integer for ``name``: the random stream folded in for that quantity."""
    return zlib.crc32(name.encode()) & 0x7FFFFFFF

"""Task loads: external forces on the piston that depend on time, position and velocity.

The plant's own ``external_load`` (gravity of the linkage reflected to the rod, a constant,
uncertain in the robustness box) always acts. A *task load* adds to it: a force opposing
extension [N], a function ``load(t, y, v)`` evaluated at every stage of the integrator, so
it enters the force balance of eq. 1 exactly like the constant load:

    m y'' = A1 p1 - A2 p2 - F_friction(v) - F_ext - F_task(t, y, v) + F_endstop(y, v)

Extension point: subclass :class:`AbstractLoad` and implement ``__call__``; the scan body,
the sweep driver and the tuner take any load unchanged.
"""

from __future__ import annotations

import abc

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import ArrayLike


class AbstractLoad(eqx.Module):
    """A task force opposing extension, ``F(t, y, v)`` [N] (module docstring)."""

    @abc.abstractmethod
    def __call__(self, t: ArrayLike, position: ArrayLike, velocity: ArrayLike) -> ArrayLike:
        """Force [N] at time ``t`` [s], piston position ``y`` [m] and velocity ``v`` [m/s]."""
        raise NotImplementedError


class NoLoad(AbstractLoad):
    """No task load (the paper's free-space motion): 0 N."""

    def __call__(self, t, position, velocity):
        return jnp.zeros_like(jnp.asarray(position))


class ConstantLoad(AbstractLoad):
    """A constant extra force opposing extension [N] (negative: assisting)."""

    force: ArrayLike  # [N]

    def __call__(self, t, position, velocity):
        return self.force + jnp.zeros_like(jnp.asarray(position))

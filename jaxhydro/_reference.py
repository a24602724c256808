"""Reference trajectories y_d(t) with analytic derivatives."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import ArrayLike


class SinusoidReference(eqx.Module):
    """``y_d = center + amplitude sin(omega t)`` (paper Section V) [m].

    Calling it returns ``(y_d, y_d', y_d'', y_d''')`` in m, m/s, m/s^2, m/s^3.
    """

    center: ArrayLike
    amplitude: ArrayLike
    omega: ArrayLike  # [rad/s]

    def __call__(self, t):
        s, c = jnp.sin(self.omega * t), jnp.cos(self.omega * t)
        a, w = self.amplitude, self.omega
        return self.center + a * s, a * w * c, -a * w**2 * s, -a * w**3 * c


def paper_reference(stroke: ArrayLike) -> SinusoidReference:
    """``y_d = L/2 + 0.4 L sin(0.1 pi t)``: the Section V sinusoid, 20 s period."""
    return SinusoidReference(0.5 * stroke, 0.4 * stroke, 0.1 * jnp.pi)

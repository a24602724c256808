"""Sensors of the closed loop: what the controller measures of the plant (extension point).

A sensor turns the true plant state at sample ``t_k`` into a :class:`Measurement`. The
default, :class:`PressureNoiseSensor`, reads the position exactly (or quantised) and each
chamber pressure with additive Gaussian noise of rms ``plant.pressure_noise_std`` (an
uncertain plant quantity, so each sampled plant has its own noise level).

**Noise at the cost of its use.** The noise of sample ``k`` is drawn inside the loop from a
counter-based generator, ``normal(fold_in(key, k), (2,))`` (threefry): nothing is stored per
step, memory is independent of the horizon, and a run's noise depends only on its key and the
step index, so the same seed gives the same noise whatever the chunking or device count of a
sweep, and float32 and float64 runs draw the same numbers. With no key (or ``key=None`` in :func:`~jaxhydro.simulate`) no noise is drawn at all.
"""

from __future__ import annotations

import abc

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import ArrayLike, PRNGKeyArray


class Measurement(eqx.Module):
    """Sampled sensor readings."""

    position: ArrayLike  # y_m [m]
    p_cap: ArrayLike  # p1_m [Pa]
    p_rod: ArrayLike  # p2_m [Pa]


class AbstractSensor(eqx.Module):
    """Measurement model (module docstring)."""

    @abc.abstractmethod
    def __call__(self, state, plant, key: PRNGKeyArray | None, step: ArrayLike) -> Measurement:
        """Readings of the plant ``state`` at sample ``step``; ``key``: this run's noise key."""
        raise NotImplementedError


def pressure_noise(key: PRNGKeyArray, step: ArrayLike, dtype) -> tuple:
    """Two independent standard normals for sample ``step`` of the run keyed by ``key``.

    Drawn in float32 whatever ``dtype`` (then cast), so float32 and float64 runs of the same
    scenario see the same noise.
    """
    z = jax.random.normal(jax.random.fold_in(key, step), (2,), jnp.float32).astype(dtype)
    return z[0], z[1]


class PressureNoiseSensor(AbstractSensor):
    """Exact (optionally quantised) position; pressures with Gaussian noise (default sensor).

    ``position_resolution`` [m]: quantisation step of the position encoder (0: exact).
    """

    position_resolution: float = eqx.field(static=True, default=0.0)

    def __check_init__(self):
        if not self.position_resolution >= 0:
            raise ValueError(
                "PressureNoiseSensor.position_resolution: must be >= 0 m, "
                f"got {self.position_resolution!r}"
            )

    def __call__(self, state, plant, key, step):
        y = state.position
        if self.position_resolution > 0:
            y = self.position_resolution * jnp.round(y / self.position_resolution)
        if key is None:
            return Measurement(y, state.p_cap, state.p_rod)
        z1, z2 = pressure_noise(key, step, jnp.result_type(state.p_cap))
        std = plant.pressure_noise_std
        return Measurement(y, state.p_cap + std * z1, state.p_rod + std * z2)

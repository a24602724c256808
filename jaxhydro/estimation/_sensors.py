"""Sensor noise model of the logs: the weights of the fit and the noise of synthetic logs."""

from __future__ import annotations

import math

import equinox as eqx


class SensorNoise(eqx.Module):
    """Sensor noise model: white Gaussian noise per channel, position quantisation.

    - ``position_std``: Gaussian noise of the position sensor [m], added before quantisation
      (the default 2 um dithers the quantisation, so that its error is random, as that of a
      real sensor with electrical noise);
    - ``position_resolution``: quantisation step ``q`` of the position sensor [m] (0 = none);
    - ``pressure_std``: Gaussian noise of each pressure transducer [Pa] (also ``ps``).

    The fit weights the position by ``1 / position_sigma`` and the pressures by
    ``1 / pressure_std``. Raises ``ValueError`` for a negative or non-numeric field, for
    ``position_std = position_resolution = 0`` and for ``pressure_std = 0``.
    """

    position_std: float = eqx.field(static=True, default=2e-6)
    position_resolution: float = eqx.field(static=True, default=1e-5)
    pressure_std: float = eqx.field(static=True, default=5e4)

    def __check_init__(self):
        for name in ("position_std", "position_resolution", "pressure_std"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not v >= 0:
                raise ValueError(f"SensorNoise.{name}: must be a number >= 0, got {v!r}")
        if self.position_sigma <= 0:
            raise ValueError("SensorNoise.position_std: position_std or resolution must be > 0")
        if self.pressure_std <= 0:
            raise ValueError("SensorNoise.pressure_std: must be > 0 (weights are 1/std)")

    @property
    def position_sigma(self) -> float:
        """Standard deviation of the position error, sqrt(std^2 + q^2/12) [m]."""
        return math.sqrt(self.position_std**2 + self.position_resolution**2 / 12)

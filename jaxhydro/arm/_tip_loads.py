"""Forces on the bucket tip: a constant force, and the soil's reaction to the cutting edge.

A tip load maps time and the tip's state to the force on the cutting edge D2 (world frame,
x forward, y up) [N], which :func:`~jaxhydro.arm.simulate_arm` turns into joint torques
``J_tip^T F`` at every stage of its integration. Extension point: subclass
:class:`AbstractTipLoad`.

The soil (:class:`TipSoilLoad`) is the single axis's :class:`~jaxhydro.plant.SoilContactLoad`
(Hunt-Crossley contact and McKyes' cutting terms) acting on the tool itself: with the ground
surface at height ``y_s`` [m], the cutting edge's depth and penetration rate are

    d = max(y_s - y_tip, 0),      d' = -y_tip',

the soil pushes the edge back up with ``N = max(0, k d + c d d')`` and resists its motion
along the surface with the cutting force ``(a1 d + a2 d^2) tanh(x_tip' / v_s)``:

    F = w(t) (-(a1 d + a2 d^2) tanh(x_tip' / v_s),  N),

with the window ``w(t)`` of :class:`~jaxhydro.plant.SoilContactLoad` (the soil present from
``engaged_from`` to ``engaged_until``, smooth ramps of ``ramp_time``). Above the surface the
force is zero, and it is continuous at first contact (zero at ``d = 0``).

:func:`tip_soil` gives the tool-coordinate parameters of a shipped soil
(``jaxhydro/data/soil.toml``, whose values are in cylinder coordinates of a mini excavator axis
with the tool-to-cylinder lever ratio ``r = 3`` stated there): a tool travel ``r d`` per
cylinder travel ``d`` and a tool force ``F / r`` per cylinder force ``F`` give ``k_tool =
k / r^2``, ``c_tool = c / r^3``, ``a1_tool = a1 / r^2``, ``a2_tool = a2 / r^3`` and
``v_s,tool = r v_s``.
"""

from __future__ import annotations

import abc
import math
from pathlib import Path

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from .._util import all_concrete as _all_concrete
from .._util import float_array as _float_array
from ..plant._loads import SoilParams, load_soil, soil_window

SOIL_LEVER_RATIO = 3.0  # r: tool travel per cylinder travel of jaxhydro/data/soil.toml [1]


class AbstractTipLoad(eqx.Module):
    """A force on the bucket's cutting edge as a function of time and the tip's state."""

    @abc.abstractmethod
    def __call__(
        self, t: ArrayLike, tip: Float[Array, "2"], tip_velocity: Float[Array, "2"]
    ) -> Float[Array, "2"]:
        """``(F_x, F_y)`` [N], world frame, at time ``t`` [s] with the tip at ``tip`` [m]
        moving at ``tip_velocity`` [m/s]."""
        raise NotImplementedError


class ConstantTipForce(AbstractTipLoad):
    """The same force ``(F_x, F_y)`` [N] at all times."""

    force: Float[Array, "2"] = eqx.field(converter=_float_array)  # [N], world frame

    def __check_init__(self):
        if jnp.shape(self.force)[-1:] != (2,):
            raise ValueError(
                f"ConstantTipForce.force: must be (F_x, F_y), got shape {jnp.shape(self.force)}"
            )

    def __call__(self, t, tip, tip_velocity):
        return jnp.broadcast_to(self.force, jnp.shape(tip)).astype(jnp.result_type(tip))


class TipSoilLoad(AbstractTipLoad):
    """The soil's reaction to the cutting edge below the ground surface (module docstring).

    ``soil`` holds tool-coordinate parameters (:func:`tip_soil`): ``stiffness`` k [N/m],
    ``damping`` c [N s/m^2], ``cutting_linear`` a1 [N/m], ``cutting_quadratic`` a2 [N/m^2],
    ``cutting_velocity`` v_s [m/s]. ``ValueError`` naming the field for a non-finite surface or
    a negative ramp time.
    """

    surface: Float[Array, ""] = eqx.field(converter=_float_array)  # ground height y_s [m]
    soil: SoilParams  # tool coordinates
    engaged_from: Float[Array, ""] = eqx.field(converter=_float_array, default=-math.inf)  # [s]
    engaged_until: Float[Array, ""] = eqx.field(converter=_float_array, default=math.inf)  # [s]
    ramp_time: Float[Array, ""] = eqx.field(converter=_float_array, default=0.0)  # [s]

    def __check_init__(self):
        if not isinstance(self.soil, SoilParams):
            raise ValueError(f"TipSoilLoad.soil: must be SoilParams, got {self.soil!r}")
        if _all_concrete(self.surface, self.ramp_time):
            if not bool(jnp.all(jnp.isfinite(self.surface))):
                raise ValueError("TipSoilLoad.surface: must be finite [m]")
            if not bool(jnp.all(self.ramp_time >= 0)):
                raise ValueError("TipSoilLoad.ramp_time: must be >= 0 s")

    def __call__(self, t, tip, tip_velocity):
        s = self.soil
        depth = jnp.maximum(self.surface - tip[1], 0.0)
        rate = -tip_velocity[1]
        normal = jnp.maximum(depth * (s.stiffness + s.damping * rate), 0.0)
        cutting = depth * (s.cutting_linear + s.cutting_quadratic * depth)
        along = -cutting * jnp.tanh(tip_velocity[0] / s.cutting_velocity)
        t = jnp.asarray(t, self.surface.dtype)
        w = soil_window(t, self.engaged_from, self.engaged_until, self.ramp_time)
        return w * jnp.stack([along, normal])


def tip_soil(
    soil: str | Path | SoilParams = "medium_clay", lever_ratio: float = SOIL_LEVER_RATIO
) -> SoilParams:
    """Tool-coordinate soil parameters from cylinder-coordinate ones (module docstring):
    a shipped soil's name (``jaxhydro/data/soil.toml``), a soil TOML's path or
    :class:`~jaxhydro.plant.SoilParams`, and the lever ratio ``r`` [1] their values assume.
    ``ValueError`` for ``r <= 0``."""
    if not (isinstance(lever_ratio, (int, float)) and lever_ratio > 0):
        raise ValueError(f"tip_soil: lever_ratio must be a number > 0, got {lever_ratio!r}")
    s = soil if isinstance(soil, SoilParams) else load_soil(soil)
    r = float(lever_ratio)
    return SoilParams(
        stiffness=s.stiffness / r**2,
        damping=s.damping / r**3,
        cutting_linear=s.cutting_linear / r**2,
        cutting_quadratic=s.cutting_quadratic / r**3,
        cutting_velocity=s.cutting_velocity * r,
    )


__all__ = ["SOIL_LEVER_RATIO", "AbstractTipLoad", "ConstantTipForce", "TipSoilLoad", "tip_soil"]

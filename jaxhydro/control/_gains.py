"""Sliding-mode force controller (paper eqs. 5-20) and the position loop (eq. 21).

The controller only knows its *nominal* model (the paper's hat values) and measurements of
position and chamber pressures; the true plant is in :class:`~jaxhydro.PlantParams`.
"""

from __future__ import annotations

import numbers
from collections.abc import Mapping
from pathlib import Path

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import ArrayLike

from .._util import is_concrete
from ..io._files import read_json
from ..plant._params import NOMINAL_FIELDS, PlantParams, chamber_volumes, hydraulic_force
from ..plant._valve import regularised_sqrt


class Gains(eqx.Module):
    """Controller and observer gains (the quantities the tuner adjusts)."""

    K: ArrayLike  # sliding gain, eq. 20 [N/s]
    phi: ArrayLike  # boundary-layer width of tanh(S/phi), eq. 20 [N]
    k_p: ArrayLike  # position gain, eq. 21 [N/m]
    k_v: ArrayLike  # velocity gain, eq. 21 [N s/m]
    L1: ArrayLike  # observer velocity-injection gain, eq. 23 [1/s]
    L2: ArrayLike  # observer friction-injection gain, eq. 23 [1/s^2]
    M: ArrayLike  # observer switching gain, eq. 25 [kg m/s]
    gamma: ArrayLike  # observer boundary layer on the position error, eq. 25 [m]

    def __check_init__(self):
        # Concrete values only: traced ones (inside jit/vmap/grad) are the run-time tier,
        # reported by the simulation's status (RESULTS.nonfinite_input).
        values = {k: getattr(self, k) for k in GAIN_NAMES}
        if all(is_concrete(v) for v in values.values()):
            check_gain_values(values)


GAIN_NAMES = ("K", "phi", "k_p", "k_v", "L1", "L2", "M", "gamma")
# Sign constraints: L1 = 2 omega_o - w/m (design rule) may take either sign; the rest are > 0.
_ANY_SIGN = ("L1",)


def check_gain_values(values: Mapping, where: str = "gains") -> None:
    """Raise ``ValueError`` naming the first non-numeric, non-finite or non-positive gain.

    ``values`` maps every name of :data:`GAIN_NAMES` to a number or array; every gain but
    ``L1`` must be > 0 (``K`` and ``phi`` set eq. 20's switching term, ``k_p``, ``k_v`` eq.
    21's position loop, ``L2``, ``M``, ``gamma`` the observer, eqs. 23-25).
    """
    for k in GAIN_NAMES:
        v = values[k]
        if isinstance(v, (bool, np.bool_, str)):
            raise ValueError(f"{where}: field {k!r} is not a number: {v!r}")
        try:
            a = np.asarray(v, dtype=np.float64)
        except (TypeError, ValueError, OverflowError):
            raise ValueError(f"{where}: field {k!r} is not a number: {v!r}") from None
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{where}: field {k!r} must be finite, got {v!r}")
        if k not in _ANY_SIGN and not np.all(a > 0):
            raise ValueError(f"{where}: field {k!r} must be > 0, got {v!r}")


def gains_from_dict(values: dict) -> Gains:
    """Build :class:`Gains` from ``{name: value}``; ``ValueError`` names a bad field."""
    if not isinstance(values, Mapping):
        raise ValueError(f"gains: expected an object {{name: value}}, got {type(values).__name__}")
    missing = [k for k in GAIN_NAMES if k not in values]
    unknown = [k for k in values if k not in GAIN_NAMES]
    if missing:
        raise ValueError(f"gains: missing field(s) {', '.join(missing)}")
    if unknown:
        raise ValueError(f"gains: unknown field(s) {', '.join(map(str, unknown))}")
    out = {}
    for k in GAIN_NAMES:
        v = values[k]
        # Strict: booleans and strings are not numbers (float("1e3") and float(True) would
        # silently accept them).
        if isinstance(v, (bool, np.bool_, str)) or not isinstance(v, numbers.Real):
            raise ValueError(f"gains: field {k!r} is not a number: {v!r}")
        try:
            out[k] = float(v)
        except OverflowError:  # an integer beyond the float range
            raise ValueError(f"gains: field {k!r} must be finite, got {v!r}") from None
    return Gains(**out)  # Gains.__check_init__: finite, and > 0 but for L1


def load_gains(path) -> Gains:
    """Read a gains JSON file (a flat ``{name: value}`` object, as the tuner writes).

    Raises ``ValueError`` starting with the path for a missing, unreadable or malformed file.
    """
    path = Path(path)
    values = read_json(path, "gains file")
    if not isinstance(values, dict):
        raise ValueError(f"{path}: expected a JSON object {{name: value}}")
    try:
        return gains_from_dict(values)
    except ValueError as err:
        raise ValueError(f"{path}: {err}") from None


def gains_to_dict(gains: Gains) -> dict[str, float]:
    return {k: float(getattr(gains, k)) for k in GAIN_NAMES}


def _from_plant(cls, plant: PlantParams, c_gain_scale: float = 1.0):
    """The nominal model that matches ``plant`` (optionally with a scaled C_gain_hat)."""
    values = {name: getattr(plant, name) for name in NOMINAL_FIELDS}
    return cls(**values, c_gain=plant.c_gain * c_gain_scale)


# The controller's model holds the "hat" value of every plant field marked ``nominal`` in
# PlantParams' metadata (declared there once), plus C_gain_hat = k_v_hat beta_hat (eq. 8),
# which the controller uses instead of the valve gain.
NominalModel = type(eqx.Module)(
    "NominalModel",
    (eqx.Module,),
    {
        "__module__": __name__,
        "__qualname__": "NominalModel",
        "__doc__": (
            "The controller's nominal model of the axis (the paper's hat values), SI units.\n\n"
            "Fields: the plant fields marked ``nominal`` in "
            ":data:`~jaxhydro.plant.PLANT_FIELD_INFO` "
            f"({', '.join(NOMINAL_FIELDS)}) and ``c_gain`` (C_gain_hat of eq. 8 "
            "[m^3 Pa^0.5/(s V)]). ``NominalModel.from_plant(plant, c_gain_scale=1.0)`` builds "
            "the model that matches a plant."
        ),
        "__annotations__": {name: ArrayLike for name in (*NOMINAL_FIELDS, "c_gain")},
        "from_plant": classmethod(_from_plant),
    },
)


def force_drift(position, velocity, p_cap, p_rod, bulk_modulus, leakage, model):
    """A(x) of eq. 5-6 (corrected, notes "Force dynamics") [N/s].

    ``A = -beta (A1^2/V1 + A2^2/V2) v - beta C_ip (p1 - p2) (A1/V1 + A2/V2)``. The first term
    is the hydraulic damping that eq. 20 cancels with its nominal value.
    """
    v1, v2 = chamber_volumes(position, model)
    a1, a2 = model.area_cap, model.area_rod
    return -bulk_modulus * (a1**2 / v1 + a2**2 / v2) * velocity - bulk_modulus * leakage * (
        p_cap - p_rod
    ) * (a1 / v1 + a2 / v2)


def valve_gain_factor(position, p_cap, p_rod, extend, model):
    """Z(x, sign u) of eq. 7 (corrected) [sqrt(Pa)/m^3 * m^2], always > 0.

    ``extend`` selects the u >= 0 branch. Square roots are regularised as in the plant's
    orifice model; Z is floored at a small positive value so eq. 20 never divides by zero.
    """
    v1, v2 = chamber_volumes(position, model)
    ps, pt, ptr = model.supply_pressure, model.tank_pressure, model.transition_pressure
    dp1 = jnp.where(extend, ps - p_cap, p_cap - pt)
    dp2 = jnp.where(extend, p_rod - pt, ps - p_rod)
    z = (
        model.area_cap * regularised_sqrt(dp1, ptr) / v1
        + model.area_rod * regularised_sqrt(dp2, ptr) / v2
    )
    z_floor = 1e-3 * model.area_cap * jnp.sqrt(ps) / (model.dead_volume_cap + model.dead_volume_rod)
    return jnp.maximum(z, z_floor)


class SlidingModeOutput(eqx.Module):
    """Valve command and the quantities it was computed from."""

    u: ArrayLike  # saturated valve command [V]
    u_unsaturated: ArrayLike  # eq. 20 before saturation [V]
    sliding: ArrayLike  # S = F - F_d [N]
    drift_hat: ArrayLike  # A_hat(x) [N/s]
    z: ArrayLike  # Z on the chosen branch


def sliding_mode_control(
    position,
    velocity,
    p_cap,
    p_rod,
    force_desired,
    force_desired_dot,
    gains: Gains,
    model: NominalModel,
) -> SlidingModeOutput:
    """Smoothed sliding-mode law, eq. 20: ``u = (F_d' - A_hat - K tanh(S/phi)) / (C_hat Z)``.

    Since ``C_hat Z > 0`` on both valve branches, u has the sign of the numerator, so the
    branch of Z is chosen by the numerator's sign (notes "Force dynamics").
    """
    force = hydraulic_force(p_cap, p_rod, model)
    sliding = force - force_desired
    drift_hat = force_drift(
        position, velocity, p_cap, p_rod, model.bulk_modulus, model.leakage, model
    )
    numerator = force_desired_dot - drift_hat - gains.K * jnp.tanh(sliding / gains.phi)
    z = valve_gain_factor(position, p_cap, p_rod, numerator >= 0, model)
    u_raw = numerator / (model.c_gain * z)
    u = jnp.clip(u_raw, -model.max_voltage, model.max_voltage)
    return SlidingModeOutput(u, u_raw, sliding, drift_hat, z)


def desired_force(
    reference,
    position,
    velocity_hat,
    friction_hat,
    gains: Gains,
    model: NominalModel,
    friction_compensation: bool,
):
    """Desired force of eq. 21 [N].

    ``F_d = m y_d'' - k_v (v_hat - y_d') - k_p (y - y_d) + g_hat``, where
    ``g_hat = w_hat v_hat + Ff_hat`` with the observer's lumped friction/load estimate, or
    ``g_hat = w_hat v_hat + F_load_hat`` (known viscous friction and nominal load only) with
    friction compensation off.
    """
    y_d, yd_d, ydd_d, _ = reference
    g_hat = model.viscous_friction * velocity_hat + (
        friction_hat if friction_compensation else model.external_load
    )
    return (
        model.mass * ydd_d
        - gains.k_v * (velocity_hat - yd_d)
        - gains.k_p * (position - y_d)
        + g_hat
    )


def desired_force_rate_model(
    reference,
    velocity_hat,
    accel_hat,
    friction_hat_rate,
    gains: Gains,
    model: NominalModel,
    friction_compensation: bool,
):
    """Model-based F_d' [N/s]: eq. 21 differentiated with the observer's acceleration.

    ``F_d' = m y_d''' - k_v (a_hat - y_d'') - k_p (v_hat - y_d') + w_hat a_hat + Ff_hat'``.
    """
    _, yd_d, ydd_d, yddd_d = reference
    rate = (
        model.mass * yddd_d
        - gains.k_v * (accel_hat - ydd_d)
        - gains.k_p * (velocity_hat - yd_d)
        + model.viscous_friction * accel_hat
    )
    return rate + (friction_hat_rate if friction_compensation else 0.0)

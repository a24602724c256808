"""Physical parameters of one electrohydraulic axis (the *true* plant), and their loading.

All values are SI: m, m^2, m^3, kg, N, Pa, s, V. Shipped axis files live in
``jaxhydro/data/{boom,stick,bucket}.toml``; each value there carries its unit and provenance.
"""

from __future__ import annotations

import dataclasses
import numbers
import tomllib
import warnings
from collections.abc import Mapping
from importlib import resources
from pathlib import Path
from typing import Any

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import ArrayLike

from .._util import is_concrete as _is_concrete
from ..io._files import read_toml

AXES = ("boom", "stick", "bucket")


# Documented physical ranges of each field (hydraulic axes from a 0.1 t robot to a 100 t
# excavator, generously): a value outside gets a warning when a file or dict is loaded.
PLAUSIBLE = {
    "area_cap": (1e-05, 1.0),
    "area_rod": (1e-05, 1.0),
    "stroke": (0.01, 10.0),
    "dead_volume_cap": (1e-07, 1.0),
    "dead_volume_rod": (1e-07, 1.0),
    "mass": (1.0, 1000000.0),
    "external_load": (-10000000.0, 10000000.0),
    "viscous_friction": (0.0, 10000000.0),
    "coulomb_friction": (0.0, 1000000.0),
    "stribeck_ratio": (1.0, 5.0),
    "stribeck_velocity": (0.0001, 1.0),
    "friction_smoothing_velocity": (1e-05, 0.1),
    "valve_flow_gain": (1e-11, 1e-06),
    "supply_pressure": (100000.0, 100000000.0),
    "tank_pressure": (0.0, 10000000.0),
    "relief_pressure": (100000.0, 100000000.0),
    "bulk_modulus": (10000000.0, 10000000000.0),
    "leakage": (0.0, 1e-09),
    "max_voltage": (0.1, 100.0),
    "spool_time_constant": (0.0, 1.0),
    "transition_pressure": (100.0, 10000000.0),
    "end_stop_stiffness": (10000.0, 1000000000000.0),
    "end_stop_damping": (0.0, 1000000000.0),
    "pressure_noise_std": (0.0, 10000000.0),
}


class PlausibilityWarning(UserWarning):
    """A plant value outside the documented physical range of its field."""


def _param(unit: str, sign: str, *, uncertain: bool = False, nominal: bool = False, doc: str):
    """One plant field, declared once: its unit, sign constraint, whether the robustness box
    may vary it (``uncertain``), whether the controller's nominal model holds its "hat" value
    (``nominal``), and what it is. Validation, TOML loading, the nominal model and the
    uncertainty model all read this metadata."""
    return eqx.field(
        metadata={
            "unit": unit,
            "sign": sign,
            "uncertain": uncertain,
            "nominal": nominal,
            "doc": doc,
        }
    )


class PlantParams(eqx.Module):
    """True physical parameters of one axis (paper eqs. 1-3; notes: "Plant").

    Every field is a scalar (or, after batching, an array with a leading sample axis); its
    unit, sign constraint and role are declared once, in the field's metadata
    (:data:`PLANT_FIELD_INFO`).
    """

    area_cap: ArrayLike = _param("m^2", "positive", nominal=True, doc="A1, cap-side piston area")
    area_rod: ArrayLike = _param("m^2", "positive", nominal=True, doc="A2, rod-side annulus area")
    stroke: ArrayLike = _param("m", "positive", nominal=True, doc="L, cylinder stroke")
    dead_volume_cap: ArrayLike = _param("m^3", "positive", nominal=True, doc="V_L1")
    dead_volume_rod: ArrayLike = _param("m^3", "positive", nominal=True, doc="V_L2")
    mass: ArrayLike = _param(
        "kg", "positive", uncertain=True, nominal=True, doc="mass reflected to the rod"
    )
    external_load: ArrayLike = _param(
        "N", "any", uncertain=True, nominal=True, doc="constant load opposing extension"
    )
    viscous_friction: ArrayLike = _param(
        "N s/m", "non_negative", uncertain=True, nominal=True, doc="w"
    )
    coulomb_friction: ArrayLike = _param("N", "non_negative", uncertain=True, doc="F_c")
    stribeck_ratio: ArrayLike = _param(
        "1", "at_least_one", uncertain=True, doc="F_s / F_c, 1 = no Stribeck effect"
    )
    stribeck_velocity: ArrayLike = _param("m/s", "positive", uncertain=True, doc="v_s")
    friction_smoothing_velocity: ArrayLike = _param(
        "m/s", "positive", doc="tanh smoothing of Coulomb friction"
    )
    valve_flow_gain: ArrayLike = _param(
        "m^3/(s V Pa^0.5)", "positive", uncertain=True, doc="k_v = K_v C_d sqrt(2/rho)"
    )
    supply_pressure: ArrayLike = _param("Pa", "positive", uncertain=True, nominal=True, doc="P_S")
    tank_pressure: ArrayLike = _param("Pa", "non_negative", uncertain=True, nominal=True, doc="P_T")
    relief_pressure: ArrayLike = _param(
        "Pa", "positive", uncertain=True, doc="upper bound on chamber pressure"
    )
    bulk_modulus: ArrayLike = _param(
        "Pa", "positive", uncertain=True, nominal=True, doc="beta, effective oil bulk modulus"
    )
    leakage: ArrayLike = _param(
        "m^3/(s Pa)", "non_negative", uncertain=True, nominal=True, doc="C_ip, cross-piston"
    )
    max_voltage: ArrayLike = _param("V", "positive", nominal=True, doc="valve input saturation")
    spool_time_constant: ArrayLike = _param(
        "s", "non_negative", uncertain=True, doc="first-order spool lag, 0 = none"
    )
    transition_pressure: ArrayLike = _param(
        "Pa", "positive", nominal=True, doc="laminar/turbulent transition of the orifice model"
    )
    end_stop_stiffness: ArrayLike = _param("N/m", "positive", doc="end-stop contact stiffness")
    end_stop_damping: ArrayLike = _param("N s/m", "non_negative", doc="end-stop contact damping")
    pressure_noise_std: ArrayLike = _param(
        "Pa", "non_negative", uncertain=True, doc="rms noise of each pressure transducer"
    )

    def __check_init__(self):
        # Only concrete values can be checked here; traced values (inside jit/vmap) are the
        # run-time tier and are reported by the simulation's status flag instead.
        values = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        if all(_is_concrete(v) for v in values.values()):
            check_plant_values(values)

    @property
    def c_gain(self):
        """C_gain = K_v C_d sqrt(2/rho) beta (paper eq. 8) [m^3 Pa^0.5/(s V)]."""
        return self.valve_flow_gain * self.bulk_modulus


PLANT_FIELD_INFO = {f.name: dict(f.metadata) for f in dataclasses.fields(PlantParams)}
PLANT_FIELDS = tuple(PLANT_FIELD_INFO)
UNITS = {k: v["unit"] for k, v in PLANT_FIELD_INFO.items()}
UNCERTAIN_FIELDS = tuple(k for k, v in PLANT_FIELD_INFO.items() if v["uncertain"])
NOMINAL_FIELDS = tuple(k for k, v in PLANT_FIELD_INFO.items() if v["nominal"])
_POSITIVE = tuple(k for k, v in PLANT_FIELD_INFO.items() if v["sign"] == "positive")
_NON_NEGATIVE = tuple(k for k, v in PLANT_FIELD_INFO.items() if v["sign"] == "non_negative")


def check_names(given, expected, kind: str, where: str) -> None:
    """``ValueError`` (``"<where>: missing <kind>(s) ..."`` or ``"... unknown <kind>(s) ..."``)
    unless the names ``given`` are exactly ``expected``."""
    missing = [k for k in expected if k not in given]
    if missing:
        raise ValueError(f"{where}: missing {kind}(s) {', '.join(missing)}")
    unknown = [k for k in given if k not in expected]
    if unknown:
        raise ValueError(f"{where}: unknown {kind}(s) {', '.join(map(str, unknown))}")


def check_plant_values(values: dict[str, Any], where: str = "plant parameters") -> None:
    """Raise ``ValueError`` naming the first missing, unknown, non-finite or unphysical field."""
    check_names(values, PLANT_FIELDS, "field", where)
    arr = {}
    for k in PLANT_FIELDS:
        try:
            a = np.asarray(values[k], dtype=float)
        except (TypeError, ValueError, OverflowError):
            raise ValueError(f"{where}: field {k!r} is not a number: {values[k]!r}") from None
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{where}: field {k!r} is not finite: {values[k]!r}")
        arr[k] = a
    for k in _POSITIVE:
        if not np.all(arr[k] > 0):
            raise ValueError(f"{where}: field {k!r} must be > 0 [{UNITS[k]}], got {values[k]!r}")
    for k in _NON_NEGATIVE:
        if not np.all(arr[k] >= 0):
            raise ValueError(f"{where}: field {k!r} must be >= 0 [{UNITS[k]}], got {values[k]!r}")
    for k in (k for k, v in PLANT_FIELD_INFO.items() if v["sign"] == "at_least_one"):
        if not np.all(arr[k] >= 1):
            raise ValueError(f"{where}: field {k!r} must be >= 1, got {values[k]!r}")
    if not np.all(arr["area_rod"] < arr["area_cap"]):
        raise ValueError(
            f"{where}: field 'area_rod' must be smaller than 'area_cap' (single-rod cylinder)"
        )
    if not np.all(arr["tank_pressure"] < arr["supply_pressure"]):
        raise ValueError(f"{where}: field 'supply_pressure' must exceed 'tank_pressure'")
    if not np.all(arr["relief_pressure"] >= arr["supply_pressure"]):
        raise ValueError(f"{where}: field 'relief_pressure' must be >= 'supply_pressure'")


def plant_from_dict(values: dict[str, Any], where: str = "plant parameters") -> PlantParams:
    """Build validated :class:`PlantParams` from a ``{field: value}`` mapping of scalars.

    Strict types: each value must be a real number (booleans, strings and lists are
    rejected with a ``ValueError`` naming the field). A value outside the documented physical
    range of its field (:data:`PLAUSIBLE`) gives a :class:`PlausibilityWarning`.
    """
    if not isinstance(values, Mapping):
        raise ValueError(f"{where}: expected a table of fields, got {type(values).__name__}")
    for k, v in values.items():
        if not isinstance(k, str):
            raise ValueError(f"{where}: field names must be strings, got {k!r}")
        if isinstance(v, (bool, np.bool_, str)) or not isinstance(v, numbers.Real):
            raise ValueError(f"{where}: field {k!r} must be a number, got {v!r}")
    check_plant_values(values, where)
    for k in PLANT_FIELDS:
        lo, hi = PLAUSIBLE[k]
        if not lo <= float(values[k]) <= hi:
            warnings.warn(
                f"{where}: field {k!r} = {values[k]!r} [{UNITS[k]}] is outside its documented "
                f"physical range [{lo:g}, {hi:g}]; check the unit and the value",
                PlausibilityWarning,
                stacklevel=2,
            )
    return PlantParams(**{k: float(values[k]) for k in PLANT_FIELDS})


def read_axis_file(path: str | Path) -> tuple[PlantParams, dict[str, dict[str, str]]]:
    """Load an axis TOML file: returns the parameters and each field's unit/tag/source."""
    return _from_toml(read_toml(path, "axis file"), str(path))


def _from_toml(data: dict, where: str) -> tuple[PlantParams, dict[str, dict[str, str]]]:
    if "parameters" not in data or not isinstance(data["parameters"], dict):
        raise ValueError(f"{where}: missing [parameters] table")
    values, provenance = {}, {}
    for name, entry in data["parameters"].items():
        if not isinstance(entry, dict) or "value" not in entry:
            raise ValueError(f"{where}: field {name!r} needs a table with a 'value' key")
        if name in UNITS and entry.get("unit", UNITS[name]) != UNITS[name]:
            raise ValueError(
                f"{where}: field {name!r} has unit {entry['unit']!r}, expected {UNITS[name]!r}"
            )
        values[name] = entry["value"]
        provenance[name] = {k: str(entry.get(k, "")) for k in ("unit", "tag", "source")}
    return plant_from_dict(values, where), provenance


def load_axis(axis: str | Path) -> PlantParams:
    """Nominal parameters of a shipped axis (``"boom"``, ``"stick"``, ``"bucket"``) or a file.

    The shipped values are a representative set for a 0.5-1.5 t mini excavator, not the
    measured values of a particular machine.
    """
    return axis_provenance(axis)[0]


def axis_provenance(axis: str | Path) -> tuple[PlantParams, dict[str, dict[str, str]]]:
    """Like :func:`load_axis`, also returning each field's unit, tag and source."""
    if isinstance(axis, str) and axis in AXES:
        text = resources.files("jaxhydro").joinpath("data", f"{axis}.toml").read_text()
        return _from_toml(tomllib.loads(text), f"axis {axis!r}")
    path = Path(axis)
    if not path.exists():
        raise ValueError(f"axis: unknown axis {str(axis)!r}; choose from {AXES} or give a file")
    return read_axis_file(path)


def hydraulic_natural_frequency(plant: PlantParams, position: ArrayLike | None = None):
    """Undamped hydraulic natural frequency [rad/s] at ``position`` (default mid-stroke).

    omega_h^2 = beta/M (A1^2/V1 + A2^2/V2), the stiffness of the two oil columns.
    """
    y = plant.stroke / 2 if position is None else position
    return (hydraulic_stiffness(plant, y) / plant.mass) ** 0.5


def fold_divisions(x) -> bool:
    """Whether the plant's equations are evaluated with fewer divisions for values like ``x``:
    in float32 (and narrower), not in float64 (:func:`~jaxhydro.plant.plant_vector_field`)."""
    return jnp.finfo(jnp.result_type(x)).bits <= 32


def chamber_volumes(position, geometry):
    """V1 = V_L1 + A1 y, V2 = V_L2 + A2 (L - y) [m^3] (the printed eq. 2 omits the areas).

    ``geometry``: anything with the cylinder fields (:class:`PlantParams` or the controller's
    :class:`~jaxhydro.NominalModel`): the one place the chamber volumes are written.
    """
    v1 = geometry.dead_volume_cap + geometry.area_cap * position
    v2 = geometry.dead_volume_rod + geometry.area_rod * (geometry.stroke - position)
    return v1, v2


def hydraulic_force(p_cap, p_rod, geometry):
    """F = A1 p1 - A2 p2 [N] (eq. 4), for the plant or the nominal model's areas."""
    return geometry.area_cap * p_cap - geometry.area_rod * p_rod


def hydraulic_stiffness(geometry, position, bulk_modulus=None):
    """Oil-column stiffness ``beta (A1^2/V1 + A2^2/V2)`` [N/m] at ``position``."""
    beta = geometry.bulk_modulus if bulk_modulus is None else bulk_modulus
    v1, v2 = chamber_volumes(position, geometry)
    return beta * (geometry.area_cap**2 / v1 + geometry.area_rod**2 / v2)


__all__ = [
    "AXES",
    "PlantParams",
    "load_axis",
    "axis_provenance",
    "read_axis_file",
    "plant_from_dict",
    "hydraulic_natural_frequency",
    "chamber_volumes",
    "hydraulic_force",
    "hydraulic_stiffness",
]

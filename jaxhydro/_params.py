"""Physical parameters of one electrohydraulic axis (the *true* plant), and their loading.

All values are SI: m, m^2, m^3, kg, N, Pa, s, V. Shipped axis files live in
``jaxhydro/data/{boom,stick,bucket}.toml``; each value there carries its unit and provenance.
"""

from __future__ import annotations

import dataclasses
from importlib import resources
from pathlib import Path
from typing import Any

import equinox as eqx
import jax
import numpy as np
import tomllib
from jaxtyping import ArrayLike

AXES = ("boom", "stick", "bucket")


class PlantParams(eqx.Module):
    """True physical parameters of one axis (paper eqs. 1-3; notes: "Plant").

    Every field is a scalar (or, after batching, an array with a leading sample axis).
    """

    area_cap: ArrayLike  # A1, cap-side piston area [m^2]
    area_rod: ArrayLike  # A2, rod-side annulus area [m^2]
    stroke: ArrayLike  # L [m]
    dead_volume_cap: ArrayLike  # V_L1 [m^3]
    dead_volume_rod: ArrayLike  # V_L2 [m^3]
    mass: ArrayLike  # mass reflected to the rod [kg]
    external_load: ArrayLike  # constant load opposing extension [N]
    viscous_friction: ArrayLike  # w [N s/m]
    coulomb_friction: ArrayLike  # F_c [N]
    stribeck_ratio: ArrayLike  # F_s / F_c, 1 = no Stribeck effect [-]
    stribeck_velocity: ArrayLike  # [m/s]
    friction_smoothing_velocity: ArrayLike  # tanh smoothing of Coulomb friction [m/s]
    valve_flow_gain: ArrayLike  # k_v = K_v C_d sqrt(2/rho) [m^3/(s V sqrt(Pa))]
    supply_pressure: ArrayLike  # P_S [Pa]
    tank_pressure: ArrayLike  # P_T [Pa]
    relief_pressure: ArrayLike  # upper bound on chamber pressure [Pa]
    bulk_modulus: ArrayLike  # beta [Pa]
    leakage: ArrayLike  # C_ip, cross-piston leakage [m^3/(s Pa)]
    max_voltage: ArrayLike  # valve input saturation [V]
    spool_time_constant: ArrayLike  # first-order spool lag, 0 = none [s]
    transition_pressure: ArrayLike  # laminar/turbulent transition of the orifice model [Pa]
    end_stop_stiffness: ArrayLike  # [N/m]
    end_stop_damping: ArrayLike  # [N s/m]
    pressure_noise_std: ArrayLike  # rms noise of each pressure transducer [Pa]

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


PLANT_FIELDS = tuple(f.name for f in dataclasses.fields(PlantParams))

UNITS = {
    "area_cap": "m^2",
    "area_rod": "m^2",
    "stroke": "m",
    "dead_volume_cap": "m^3",
    "dead_volume_rod": "m^3",
    "mass": "kg",
    "external_load": "N",
    "viscous_friction": "N s/m",
    "coulomb_friction": "N",
    "stribeck_ratio": "1",
    "stribeck_velocity": "m/s",
    "friction_smoothing_velocity": "m/s",
    "valve_flow_gain": "m^3/(s V Pa^0.5)",
    "supply_pressure": "Pa",
    "tank_pressure": "Pa",
    "relief_pressure": "Pa",
    "bulk_modulus": "Pa",
    "leakage": "m^3/(s Pa)",
    "max_voltage": "V",
    "spool_time_constant": "s",
    "transition_pressure": "Pa",
    "end_stop_stiffness": "N/m",
    "end_stop_damping": "N s/m",
    "pressure_noise_std": "Pa",
}

_POSITIVE = (
    "area_cap",
    "area_rod",
    "stroke",
    "dead_volume_cap",
    "dead_volume_rod",
    "mass",
    "stribeck_velocity",
    "friction_smoothing_velocity",
    "valve_flow_gain",
    "supply_pressure",
    "relief_pressure",
    "bulk_modulus",
    "max_voltage",
    "transition_pressure",
    "end_stop_stiffness",
)
_NON_NEGATIVE = (
    "viscous_friction",
    "coulomb_friction",
    "tank_pressure",
    "leakage",
    "spool_time_constant",
    "end_stop_damping",
    "pressure_noise_std",
)


def _is_concrete(x: Any) -> bool:
    return not isinstance(x, jax.core.Tracer) and not isinstance(x, jax.ShapeDtypeStruct)


def check_plant_values(values: dict[str, Any], where: str = "plant parameters") -> None:
    """Raise ``ValueError`` naming the first missing, unknown, non-finite or unphysical field."""
    missing = [k for k in PLANT_FIELDS if k not in values]
    if missing:
        raise ValueError(f"{where}: missing field(s) {', '.join(missing)}")
    unknown = [k for k in values if k not in PLANT_FIELDS]
    if unknown:
        raise ValueError(f"{where}: unknown field(s) {', '.join(unknown)}")
    arr = {}
    for k in PLANT_FIELDS:
        try:
            a = np.asarray(values[k], dtype=float)
        except (TypeError, ValueError):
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
    if not np.all(arr["stribeck_ratio"] >= 1):
        raise ValueError(f"{where}: field 'stribeck_ratio' must be >= 1 (static >= Coulomb)")
    if not np.all(arr["area_rod"] < arr["area_cap"]):
        raise ValueError(
            f"{where}: field 'area_rod' must be smaller than 'area_cap' (single-rod cylinder)"
        )
    if not np.all(arr["tank_pressure"] < arr["supply_pressure"]):
        raise ValueError(f"{where}: field 'supply_pressure' must exceed 'tank_pressure'")
    if not np.all(arr["relief_pressure"] >= arr["supply_pressure"]):
        raise ValueError(f"{where}: field 'relief_pressure' must be >= 'supply_pressure'")


def plant_from_dict(values: dict[str, Any], where: str = "plant parameters") -> PlantParams:
    """Build validated :class:`PlantParams` from a ``{field: value}`` mapping."""
    check_plant_values(values, where)
    return PlantParams(**{k: float(values[k]) for k in PLANT_FIELDS})


def read_axis_file(path: str | Path) -> tuple[PlantParams, dict[str, dict[str, str]]]:
    """Load an axis TOML file: returns the parameters and each field's unit/tag/source."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as err:
        raise ValueError(f"{path}: not valid TOML: {err}") from None
    return _from_toml(data, str(path))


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
    v1 = plant.dead_volume_cap + plant.area_cap * y
    v2 = plant.dead_volume_rod + plant.area_rod * (plant.stroke - y)
    k = plant.bulk_modulus * (plant.area_cap**2 / v1 + plant.area_rod**2 / v2)
    return (k / plant.mass) ** 0.5


__all__ = [
    "AXES",
    "PlantParams",
    "load_axis",
    "axis_provenance",
    "read_axis_file",
    "plant_from_dict",
    "hydraulic_natural_frequency",
]

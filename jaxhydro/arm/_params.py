"""Geometry and inertia of the planar three-joint arm (boom, stick, bucket), and their loading.

Frames. The chassis frame is the world frame: x forward, y up, metres. Each link carries a
frame with its origin at the link's inboard joint pin (boom: A1, stick: B3, bucket: C4) that
is parallel to the world frame in the arm's *reference pose*, the pose in which the parameter
file gives its pins. The joint angles ``q = (q1, q2, q3)`` [rad] are the relative rotations
boom/chassis, stick/boom and bucket/stick, counter-clockwise positive (boom up), zero in the
reference pose. Pin names follow MathWorks' "Excavator Design with Simscape" (docs/arm.md):

====  =============================================  ==========
pin   joins                                          frame
====  =============================================  ==========
A1    chassis - boom (joint 1)                       chassis
A2    chassis - boom cylinder base                   chassis
B1    boom - boom cylinder rod end                   boom
B2    boom - stick cylinder base                     boom
B3    boom - stick (joint 2)                         boom
C1    stick - stick cylinder rod end                 stick
C2    stick - bucket cylinder base                   stick
C3    stick - rocker pivot of the bucket linkage     stick
C4    stick - bucket (joint 3)                       stick
E1    rocker - coupler - bucket cylinder rod end     (solved)
D1    bucket - coupler                               bucket
D2    bucket cutting edge (tip)                      bucket
====  =============================================  ==========

Shipped arms live in ``jaxhydro/data/arm_<name>.toml``; each value there carries its unit,
tag and source.
"""

from __future__ import annotations

import dataclasses
import numbers
from collections.abc import Mapping
from importlib import resources
from pathlib import Path
from typing import Any

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .._util import is_concrete as _is_concrete
from ..io._files import parse_toml, read_toml
from ..plant._params import AXES, check_names  # AXES: the joints in order

ARMS = ("large", "mini")

PIN_NAMES = ("A1", "A2", "B1", "B2", "B3", "C1", "C2", "C3", "C4", "E1", "D1", "D2")

# TOML parameters: name -> (unit, sign, shape). "com" values are points in the world frame at
# the reference pose, like the pins.
PARAMETER_UNITS: dict[str, tuple[str, str, tuple[int, ...]]] = {
    **{f"{link}_mass": ("kg", "positive", ()) for link in AXES},
    **{f"{link}_inertia": ("kg m^2", "positive", ()) for link in AXES},
    **{f"{link}_com": ("m", "any", (2,)) for link in AXES},
    **{f"{axis}_retracted_length": ("m", "positive", ()) for axis in AXES},
    **{f"{axis}_stroke": ("m", "positive", ()) for axis in AXES},
    "gravity": ("m/s^2", "non_negative", ()),
}


class ArmGeometry(eqx.Module):
    """Kinematic data of the arm: pins in the frames of the bodies they are fixed to
    (module docstring), the bucket four-bar and the three cylinders.

    Array leaves may carry leading batch axes (``jax.vmap`` over a batch of arms).
    """

    base_pin: Float[Array, "2"]  # A1, joint 1, chassis frame [m]
    boom_cylinder_base: Float[Array, "2"]  # A2, chassis frame [m]
    boom_cylinder_rod: Float[Array, "2"]  # B1, boom frame [m]
    stick_cylinder_base: Float[Array, "2"]  # B2, boom frame [m]
    stick_pin: Float[Array, "2"]  # B3, joint 2, boom frame [m]
    stick_cylinder_rod: Float[Array, "2"]  # C1, stick frame [m]
    bucket_cylinder_base: Float[Array, "2"]  # C2, stick frame [m]
    rocker_pin: Float[Array, "2"]  # C3, rocker pivot, stick frame [m]
    bucket_pin: Float[Array, "2"]  # C4, joint 3, stick frame [m]
    coupler_pin: Float[Array, "2"]  # D1, bucket frame [m]
    bucket_tip: Float[Array, "2"]  # D2, cutting edge, bucket frame [m]
    rocker_length: Float[Array, ""]  # |C3 E1| [m]
    coupler_length: Float[Array, ""]  # |E1 D1| [m]
    linkage_branch: Float[Array, ""]  # +1: E1 left of C3->D1, -1: right (assembly branch) [1]
    retracted_length: Float[Array, "3"]  # pin-to-pin length at full retraction, per axis [m]
    stroke: Float[Array, "3"]  # cylinder stroke, per axis (boom, stick, bucket) [m]

    def __check_init__(self):
        values = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        if all(_is_concrete(v) for v in values.values()):
            _check_geometry(values)


class ArmParams(eqx.Module):
    """The arm: its geometry, the inertia of its three links, and gravity.

    Links are rigid; the cylinders and the bucket linkage's rocker and coupler are massless
    (docs/arm.md, "Model"). ``link_com`` is in each link's own frame.
    """

    geometry: ArmGeometry  # pins, four-bar and cylinders
    link_mass: Float[Array, "3"]  # boom, stick, bucket [kg]
    link_com: Float[Array, "3 2"]  # centre of mass of each link, in the link's frame [m]
    link_inertia: Float[Array, "3"]  # moment of inertia about the centre of mass [kg m^2]
    gravity: Float[Array, ""]  # gravitational acceleration, along -y [m/s^2]

    def __check_init__(self):
        values = {
            "link_mass": self.link_mass,
            "link_com": self.link_com,
            "link_inertia": self.link_inertia,
            "gravity": self.gravity,
        }
        if all(_is_concrete(v) for v in values.values()):
            _check_inertia(values)


_POINT_FIELDS = (
    "base_pin",
    "boom_cylinder_base",
    "boom_cylinder_rod",
    "stick_cylinder_base",
    "stick_pin",
    "stick_cylinder_rod",
    "bucket_cylinder_base",
    "rocker_pin",
    "bucket_pin",
    "coupler_pin",
    "bucket_tip",
)


def _check_shape(name: str, v: Any, trailing: tuple[int, ...], where: str) -> None:
    shape = np.shape(v)
    if shape[len(shape) - len(trailing) :] != trailing:
        raise ValueError(
            f"{where}: field {name!r} must have trailing shape {trailing}, got shape {shape}"
        )


def _check_geometry(values: dict[str, Any], where: str = "arm geometry") -> None:
    for name in _POINT_FIELDS:
        _check_shape(name, values[name], (2,), where)
    for name in ("retracted_length", "stroke"):
        _check_shape(name, values[name], (3,), where)
    for name, v in values.items():
        a = np.asarray(v, dtype=float)
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{where}: field {name!r} is not finite: {v!r}")
    for name in ("rocker_length", "coupler_length", "retracted_length", "stroke"):
        if not np.all(np.asarray(values[name]) > 0):
            raise ValueError(f"{where}: field {name!r} must be > 0 [m], got {values[name]!r}")
    if not np.all(np.abs(np.asarray(values["linkage_branch"])) == 1):
        raise ValueError(
            f"{where}: field 'linkage_branch' must be +1 or -1, got {values['linkage_branch']!r}"
        )


def _check_inertia(values: dict[str, Any], where: str = "arm parameters") -> None:
    for name, trailing in (("link_mass", (3,)), ("link_com", (3, 2)), ("link_inertia", (3,))):
        _check_shape(name, values[name], trailing, where)
    for name, v in values.items():
        if not np.all(np.isfinite(np.asarray(v, dtype=float))):
            raise ValueError(f"{where}: field {name!r} is not finite: {v!r}")
    for name, unit in (("link_mass", "kg"), ("link_inertia", "kg m^2")):
        a = np.asarray(values[name])
        if not np.all(a > 0):
            bad = AXES[int(np.argmin(a.reshape(-1, 3).min(axis=0)))]
            raise ValueError(
                f"{where}: field {name!r} must be > 0 [{unit}] for every link, got "
                f"{values[name]!r} ({bad})"
            )
    if not np.all(np.asarray(values["gravity"]) >= 0):
        raise ValueError(f"{where}: field 'gravity' must be >= 0 [m/s^2], got {values['gravity']}")


def _number(v: Any, where: str) -> float:
    if isinstance(v, (bool, np.bool_, str)) or not isinstance(v, numbers.Real):
        raise ValueError(f"{where}: must be a number, got {v!r}")
    x = float(v)
    if not np.isfinite(x):
        raise ValueError(f"{where}: must be finite, got {v!r}")
    return x


def _value(v: Any, shape: tuple[int, ...], where: str) -> float | np.ndarray:
    if shape == ():
        return _number(v, where)
    if not isinstance(v, (list, tuple)) or len(v) != shape[0]:
        raise ValueError(f"{where}: must be a list of {shape[0]} numbers [x, y], got {v!r}")
    return np.array([_number(x, where) for x in v])


def arm_from_reference_pose(
    pins: Mapping[str, Any], values: Mapping[str, Any], where: str = "arm"
) -> ArmParams:
    """Build :class:`ArmParams` from pins and centres of mass in the world frame at the
    reference pose (``{"A1": [x, y], ...}``, every name of :data:`PIN_NAMES`) and the other
    parameters (``{"boom_mass": 227.3, ...}``, every name of :data:`PARAMETER_UNITS`).

    The link frames are the world frame moved to each link's joint pin (module docstring);
    the rocker and coupler lengths are ``|C3 E1|`` and ``|E1 D1|``, and the assembly branch is
    the side of the line C3 -> D1 on which E1 lies. ``ValueError`` naming the field for a
    missing, unknown, non-numeric, non-finite or non-positive value, coincident pins of one
    linkage bar, and a reference pose whose four-bar does not close (E1 on the line C3-D1).
    """
    check_names(pins, PIN_NAMES, "pin", where)
    check_names(values, PARAMETER_UNITS, "parameter", where)
    p = {k: _value(pins[k], (2,), f"{where}: pin {k!r}") for k in PIN_NAMES}
    v = {
        k: _value(values[k], s, f"{where}: parameter {k!r}")
        for k, (_, _, s) in PARAMETER_UNITS.items()
    }
    for k, (unit, sign, _) in PARAMETER_UNITS.items():
        if sign == "positive" and not v[k] > 0:
            raise ValueError(f"{where}: parameter {k!r} must be > 0 [{unit}], got {values[k]!r}")
        if sign == "non_negative" and not v[k] >= 0:
            raise ValueError(f"{where}: parameter {k!r} must be >= 0 [{unit}], got {values[k]!r}")
    for a, b, what in (
        ("A1", "B3", "boom"),
        ("B3", "C4", "stick"),
        ("C4", "D2", "bucket"),
        ("C3", "E1", "rocker"),
        ("E1", "D1", "coupler"),
        ("C4", "D1", "bucket crank"),
        ("C3", "C4", "linkage ground"),
        ("A1", "A2", "boom cylinder base"),
        ("A1", "B1", "boom cylinder rod end"),
        ("B3", "B2", "stick cylinder base"),
        ("B3", "C1", "stick cylinder rod end"),
    ):
        if np.hypot(*(p[a] - p[b])) < 1e-6:
            raise ValueError(f"{where}: pins {a} and {b} coincide ({what} of zero length)")
    u, w = p["D1"] - p["C3"], p["E1"] - p["C3"]
    cross = u[0] * w[1] - u[1] * w[0]
    if abs(cross) < 1e-9 * np.hypot(*u) * np.hypot(*w):
        raise ValueError(
            f"{where}: pin 'E1' lies on the line C3-D1: the bucket four-bar is at a dead point "
            "in the reference pose and its assembly branch is undefined"
        )

    def arr(x):
        return jnp.asarray(x, dtype=jnp.result_type(float))

    geometry = ArmGeometry(
        base_pin=arr(p["A1"]),
        boom_cylinder_base=arr(p["A2"]),
        boom_cylinder_rod=arr(p["B1"] - p["A1"]),
        stick_cylinder_base=arr(p["B2"] - p["A1"]),
        stick_pin=arr(p["B3"] - p["A1"]),
        stick_cylinder_rod=arr(p["C1"] - p["B3"]),
        bucket_cylinder_base=arr(p["C2"] - p["B3"]),
        rocker_pin=arr(p["C3"] - p["B3"]),
        bucket_pin=arr(p["C4"] - p["B3"]),
        coupler_pin=arr(p["D1"] - p["C4"]),
        bucket_tip=arr(p["D2"] - p["C4"]),
        rocker_length=arr(np.hypot(*(p["E1"] - p["C3"]))),
        coupler_length=arr(np.hypot(*(p["E1"] - p["D1"]))),
        linkage_branch=arr(np.sign(cross)),
        retracted_length=arr([v[f"{a}_retracted_length"] for a in AXES]),
        stroke=arr([v[f"{a}_stroke"] for a in AXES]),
    )
    origins = {"boom": p["A1"], "stick": p["B3"], "bucket": p["C4"]}
    return ArmParams(
        geometry=geometry,
        link_mass=arr([v[f"{a}_mass"] for a in AXES]),
        link_com=arr(np.stack([v[f"{a}_com"] - origins[a] for a in AXES])),
        link_inertia=arr([v[f"{a}_inertia"] for a in AXES]),
        gravity=arr(v["gravity"]),
    )


def _entries(data: dict, table: str, units: Mapping[str, str], where: str):
    if table not in data or not isinstance(data[table], dict):
        raise ValueError(f"{where}: missing [{table}] table")
    values, provenance = {}, {}
    for name, entry in data[table].items():
        if not isinstance(entry, dict) or "value" not in entry:
            raise ValueError(f"{where}: {table}.{name} needs a table with a 'value' key")
        if name in units and entry.get("unit") != units[name]:
            raise ValueError(
                f"{where}: {table}.{name} has unit {entry.get('unit')!r}, expected {units[name]!r}"
            )
        values[name] = entry["value"]
        provenance[name] = {k: str(entry.get(k, "")) for k in ("unit", "tag", "source")}
    return values, provenance


def _from_toml(data: dict, where: str) -> tuple[ArmParams, dict[str, dict[str, str]]]:
    pins, pin_prov = _entries(data, "pins", dict.fromkeys(PIN_NAMES, "m"), where)
    units = {k: u for k, (u, _, _) in PARAMETER_UNITS.items()}
    values, prov = _entries(data, "parameters", units, where)
    params = arm_from_reference_pose(pins, values, where)
    from ._kinematics import check_arm  # the closure and stroke checks need the kinematics

    check_arm(params, where)
    return params, {**pin_prov, **prov}


def read_arm_file(path: str | Path) -> tuple[ArmParams, dict[str, dict[str, str]]]:
    """Load an arm TOML file: returns the parameters and each value's unit/tag/source."""
    return _from_toml(read_toml(path, "arm file"), str(path))


def arm_provenance(name_or_path: str | Path) -> tuple[ArmParams, dict[str, dict[str, str]]]:
    """Like :func:`load_arm`, also returning each pin's and value's unit, tag and source."""
    if isinstance(name_or_path, str) and name_or_path in ARMS:
        text = resources.files("jaxhydro").joinpath("data", f"arm_{name_or_path}.toml")
        where = f"arm {name_or_path!r}"
        return _from_toml(parse_toml(text.read_text(), where), where)
    path = Path(name_or_path)
    try:
        is_file = path.is_file()
    except OSError:
        is_file = False
    if not is_file:
        raise ValueError(
            f"arm: {str(name_or_path)!r} is neither a shipped arm ({', '.join(ARMS)}) nor a file"
        )
    return read_arm_file(path)


def load_arm(name_or_path: str | Path) -> ArmParams:
    """A shipped arm (``"large"``: design A of MathWorks' Simscape excavator, ``"mini"``: a
    mini-excavator arm whose cylinders are the shipped axes, link lengths of a 1.5-2 t machine
    and masses light enough for those cylinders to hold it, docs/arm.md) or an arm file.

    A file holds ``[pins.<name>]`` tables (``value = [x, y]``, ``unit = "m"``, world frame at
    the reference pose) for every pin of :data:`PIN_NAMES` and ``[parameters.<name>]`` tables
    for every name of :data:`PARAMETER_UNITS`, each with ``value``, ``unit`` (must match),
    ``tag`` and ``source``. ``ValueError`` names the file and the field of anything invalid:
    missing or unknown entries, a wrong unit, a non-positive mass, inertia or length, a four-bar
    that cannot close at the reference pose or over the bucket stroke, a stroke that passes a
    dead point of its linkage, or a reference pose outside the strokes.
    """
    return arm_provenance(name_or_path)[0]


__all__ = [
    "ARMS",
    "AXES",
    "ArmGeometry",
    "ArmParams",
    "PARAMETER_UNITS",
    "PIN_NAMES",
    "arm_from_reference_pose",
    "arm_provenance",
    "load_arm",
    "read_arm_file",
]

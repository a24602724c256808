"""Task loads: external forces on the piston that depend on time, position and velocity.

The plant's own ``external_load`` (gravity of the linkage reflected to the rod, a constant,
uncertain in the robustness box) always acts. A *task load* adds to it: a force opposing
extension [N], a function ``load(t, y, v)`` evaluated at every stage of the integrator, so
it enters the force balance of eq. 1 exactly like the constant load:

    m y'' = A1 p1 - A2 p2 - F_friction(v) - F_ext - F_task(t, y, v) + F_endstop(y, v)

Loads (equinox's abstract/final pattern: each concrete class is final):

- :class:`NoLoad`, :class:`ConstantLoad`: none, or a constant extra force;
- :class:`StepLoad`: a load arriving at ``t0``, optionally with a smooth rise;
- :class:`LoadProfile`: piecewise linear in time through samples (e.g. from a CSV file);
- :class:`SoilContactLoad`: soil resistance past a contact position, growing with penetration
  depth and velocity (Hunt-Crossley spring-damper plus McKyes' cutting resistance), with its
  soil parameters (:class:`SoilParams`) in ``jaxhydro/data/soil.toml`` (:func:`load_soil`);
- :class:`SumLoad`: the sum of several loads.

Extension point: subclass :class:`AbstractLoad` and implement ``__call__``; the scan body,
the sweep driver and the tuner take any load unchanged. Loads are pure, ``jit``/``vmap``/
``grad``-safe; array leaves may carry a leading batch axis (a batch of tasks).
"""

from __future__ import annotations

import abc
import math
from importlib import resources
from pathlib import Path
from typing import Any

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from .._util import all_concrete as _all_concrete
from .._util import float_array as _float_array
from ..io._files import config_number, parse_toml, pick_table, read_samples_csv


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


def _smoothstep(x: Array) -> Array:
    """Quintic smoothstep 10 x^3 - 15 x^4 + 6 x^5 of ``x`` clipped to [0, 1] (C2)."""
    x = jnp.clip(x, 0.0, 1.0)
    return x**3 * (10.0 + x * (-15.0 + 6.0 * x))


def _rise(t: Array, t0: Array, rise_time: Array) -> Array:
    """0 before ``t0``, 1 after ``t0 + rise_time`` (quintic smoothstep; a step if 0)."""
    smooth = rise_time > 0
    safe = jnp.where(smooth, rise_time, 1.0)
    return jnp.where(smooth, _smoothstep((t - t0) / safe), (t >= t0).astype(safe.dtype))


def soil_window(t: Array, engaged_from, engaged_until, ramp_time) -> Array:
    """w(t) in [0, 1]: 0 before ``engaged_from``, rising to 1 over ``ramp_time`` [s], back to 0
    over ``ramp_time`` after ``engaged_until`` (quintic steps; hard switches if 0)."""
    return _rise(t, engaged_from, ramp_time) * (1.0 - _rise(t, engaged_until, ramp_time))


class StepLoad(AbstractLoad):
    """A load ``force`` [N] arriving at ``time`` t0 (e.g. the bucket meeting a rock).

    ``F(t) = force * s((t - t0) / rise_time)`` with s the quintic smoothstep
    10 x^3 - 15 x^4 + 6 x^5 clipped to [0, 1] (C2 in time), so the full force is reached at
    ``t0 + rise_time``; with ``rise_time = 0`` a step, ``F = force`` for ``t >= t0``.
    """

    force: Float[Array, "*batch"] = eqx.field(converter=_float_array)  # [N]
    time: Float[Array, "*batch"] = eqx.field(converter=_float_array)  # t0 [s]
    rise_time: Float[Array, "*batch"] = eqx.field(converter=_float_array, default=0.0)  # [s]

    def __check_init__(self):
        if _all_concrete(self.force, self.time, self.rise_time):
            for name in ("force", "time", "rise_time"):
                if not np.all(np.isfinite(np.asarray(getattr(self, name)))):
                    raise ValueError(f"StepLoad.{name}: must be finite")
            if not np.all(np.asarray(self.rise_time) >= 0):
                raise ValueError(f"StepLoad.rise_time: must be >= 0 s, got {self.rise_time}")

    def __call__(self, t, position, velocity):
        t = jnp.asarray(t, self.force.dtype)
        return self.force * _rise(t, self.time, self.rise_time) + jnp.zeros_like(position)


class LoadProfile(AbstractLoad):
    """A force [N] piecewise linear in time through samples ``(t_i, F_i)``.

    Linear interpolation between samples (``jnp.interp``); before the first and after the
    last sample the end values hold. :meth:`from_csv` reads a file with header
    ``t [s],force [N]``.
    """

    times: Float[Array, "*batch n"] = eqx.field(converter=_float_array)  # increasing [s]
    forces: Float[Array, "*batch n"] = eqx.field(converter=_float_array)  # [N]

    def __check_init__(self):
        t, f = self.times, self.forces
        if t.ndim < 1 or t.shape != f.shape or t.shape[-1] < 1:
            raise ValueError(
                f"LoadProfile: times and forces need the same shape (n >= 1 samples), got "
                f"{t.shape} and {f.shape}"
            )
        if _all_concrete(t, f):
            t, f = np.asarray(t), np.asarray(f)
            if not (np.all(np.isfinite(t)) and np.all(np.isfinite(f))):
                raise ValueError("LoadProfile: times and forces must be finite")
            bad = np.argwhere(np.diff(t, axis=-1) <= 0)
            if bad.size:
                i = int(bad[0][-1]) + 1
                raise ValueError(f"LoadProfile.times: sample {i} does not increase strictly")

    @classmethod
    def from_csv(cls, path: str | Path) -> LoadProfile:
        """Load samples from a CSV file with header ``t [s],force [N]`` (time increasing).

        ``ValueError`` names the column and row of a bad file (missing column, wrong unit,
        non-numeric or non-finite value, time not increasing, no rows).
        """
        t, f = read_samples_csv(path, (("t", "s"), ("force", "N")), min_rows=1)
        return cls(t, f)

    def __call__(self, t, position, velocity):
        t = jnp.asarray(t, self.times.dtype)
        return jnp.interp(t, self.times, self.forces) + jnp.zeros_like(position)


# --- soil contact ---------------------------------------------------------------------------------

SOIL_FIELDS = ("stiffness", "damping", "cutting_linear", "cutting_quadratic", "cutting_velocity")
SOIL_UNITS = {
    "stiffness": "N/m",
    "damping": "N s/m^2",
    "cutting_linear": "N/m",
    "cutting_quadratic": "N/m^2",
    "cutting_velocity": "m/s",
}


class SoilParams(eqx.Module):
    """Soil resistance parameters in cylinder coordinates (see :class:`SoilContactLoad`).

    Shipped soils: ``jaxhydro/data/soil.toml`` (:func:`load_soil`), with provenance.
    """

    stiffness: Float[Array, "*batch"] = eqx.field(converter=_float_array)  # k [N/m]
    damping: Float[Array, "*batch"] = eqx.field(converter=_float_array)  # c [N s/m^2]
    cutting_linear: Float[Array, "*batch"] = eqx.field(converter=_float_array)  # a1 [N/m]
    cutting_quadratic: Float[Array, "*batch"] = eqx.field(converter=_float_array)  # a2 [N/m^2]
    # v_s, velocity scale of the smoothed sign tanh(d'/v_s) of the cutting term [m/s]
    cutting_velocity: Float[Array, "*batch"] = eqx.field(converter=_float_array)

    def __check_init__(self):
        values = {name: getattr(self, name) for name in SOIL_FIELDS}
        if _all_concrete(*values.values()):
            check_soil_values(values, "SoilParams")


def check_soil_values(values: dict[str, Any], where: str) -> None:
    """``ValueError`` naming the first missing, non-finite or negative soil field."""
    for name in SOIL_FIELDS:
        if name not in values:
            raise ValueError(f"{where}.{name}: missing")
        try:
            x = np.asarray(values[name], dtype=float)
        except (TypeError, ValueError):
            raise ValueError(f"{where}.{name}: not a number: {values[name]!r}") from None
        if not np.all(np.isfinite(x)):
            raise ValueError(f"{where}.{name}: must be finite, got {values[name]!r}")
        if name == "cutting_velocity":
            if not np.all(x > 0):
                raise ValueError(f"{where}.{name}: must be > 0 [m/s], got {values[name]!r}")
        elif not np.all(x >= 0):
            raise ValueError(
                f"{where}.{name}: must be >= 0 [{SOIL_UNITS[name]}], got {values[name]!r}"
            )


def _soil_table(entry: Any, where: str) -> SoilParams:
    if not isinstance(entry, dict):
        raise ValueError(f"{where}: expected a table of soil fields, got {entry!r}")
    unknown = [k for k in entry if k not in SOIL_FIELDS + ("note",)]
    if unknown:
        raise ValueError(
            f"{where}: unknown field(s) {', '.join(unknown)}; allowed {SOIL_FIELDS + ('note',)}"
        )
    values = {}
    for name in SOIL_FIELDS:
        if name not in entry:
            raise ValueError(f"{where}.{name}: missing")
        spec = entry[name]
        if not isinstance(spec, dict) or "value" not in spec:
            raise ValueError(f"{where}.{name}: needs a table with 'value' and 'unit'")
        bad = [k for k in spec if k not in ("value", "unit", "tag", "source")]
        if bad:
            raise ValueError(f"{where}.{name}: unknown key(s) {', '.join(bad)}")
        unit = spec.get("unit")
        if unit != SOIL_UNITS[name]:
            raise ValueError(f"{where}.{name}.unit: expected {SOIL_UNITS[name]!r}, got {unit!r}")
        values[name] = config_number(spec["value"], f"{where}.{name}.value")
    check_soil_values(values, where)
    return SoilParams(**values)


def _read_soils(text: str, where: str) -> dict[str, Any]:
    data = parse_toml(text, where)
    unknown = [k for k in data if k != "soil"]
    if unknown:
        raise ValueError(f"{where}: unknown top-level table(s) {', '.join(unknown)}")
    if not isinstance(data.get("soil"), dict) or not data["soil"]:
        raise ValueError(f"{where}: missing [soil.<name>] table(s)")
    return data["soil"]


def _shipped_soils() -> dict[str, Any]:
    text = resources.files("jaxhydro").joinpath("data", "soil.toml").read_text()
    return _read_soils(text, "soil.toml")


def soil_names() -> tuple[str, ...]:
    """Names of the soils shipped in ``jaxhydro/data/soil.toml``."""
    return tuple(_shipped_soils())


def load_soil(path_or_name: str | Path, name: str | None = None) -> SoilParams:
    """Soil parameters: a shipped soil by name, or the ``[soil.<name>]`` table of a file.

    Shipped: ``"loose_sand"``, ``"medium_clay"``, ``"dense_clay"`` (``soil_names()``). A file
    holds one or more tables like

    ```toml
    [soil.my_clay.stiffness]
    value = 1.0e5
    unit = "N/m"          # must match: stiffness N/m, damping N s/m^2, cutting_linear N/m,
    tag = "E"             # cutting_quadratic N/m^2, cutting_velocity m/s
    source = "why"
    ```

    with every field of :class:`SoilParams`; ``name`` picks one (needed when the file holds
    several). ``ValueError`` names the file, soil and field of anything invalid.
    """
    shipped = _shipped_soils()
    if isinstance(path_or_name, str) and path_or_name in shipped and name is None:
        return _soil_table(shipped[path_or_name], f"soil.toml: soil.{path_or_name}")
    path = Path(path_or_name)
    try:
        is_file = path.is_file()
    except OSError:  # e.g. a name too long for the filesystem
        is_file = False
    if not is_file:
        raise ValueError(
            f"soil: {str(path_or_name)!r} is neither a shipped soil ({', '.join(shipped)}) nor "
            "a file"
        )
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as err:
        raise ValueError(f"{path}: cannot read soil file: {err}") from None
    soils = _read_soils(text, str(path))
    name, table = pick_table(soils, name, str(path), "soil")
    return _soil_table(table, f"{path}: soil.{name}")


class SoilContactLoad(AbstractLoad):
    """Resistance of the soil to a tool pushed into it past a contact position.

    Penetration depth and rate in cylinder coordinates, with ``direction`` = +1 if the axis
    penetrates by extending, -1 by retracting:

        d = direction (y - contact_position),   d' = direction v,   d+ = max(d, 0)

    Resistance (a force on the tool opposing penetration, never pulling it in):

        R = max(0, k d+ + c d+ d'  +  (a1 d+ + a2 d+^2) tanh(d' / v_s))
        F_task = direction w(t) R        [N, opposing extension, as every task load]

    - ``k d+ + c d+ d'``: the Hunt-Crossley contact law with exponent n = 1 (K. H. Hunt and
      F. R. E. Crossley, "Coefficient of restitution interpreted as damping in vibroimpact",
      J. Appl. Mech. 42(2), 1975): a spring whose damping grows with the depth, so the force
      is continuous (zero) at first contact.
    - ``(a1 d + a2 d^2) sgn(d')``: the leading terms of McKyes' fundamental earthmoving
      equation, F = w (gamma g d^2 N_gamma + c d N_c + q d N_q + c_a d N_a) (E. McKyes,
      *Soil Cutting and Tillage*, Elsevier 1985, ch. 4; after Reece 1964): the cohesion,
      adhesion and surcharge terms give a1, the soil-weight term a2. Cutting resists motion,
      so its sign is that of the cutting velocity, smoothed as tanh(d'/v_s).

    Simplifications: one axis in cylinder coordinates (the tool depth and cutting force are
    mapped to the cylinder through a constant lever ratio r, folded into k, c, a1, a2: a1 =
    r^2 a1_tool, a2 = r^3 a2_tool); the tool depth is the cylinder travel past the contact
    position; the N factors are constants (no rake-angle or velocity dependence); no soil
    accumulation in the bucket, no inertia of the moved soil; ``max(0, .)`` keeps the soil from
    pulling (no adhesion on withdrawal). The soil is present while the window w(t) is open:
    w rises from 0 to 1 over ``ramp_time`` after ``engaged_from`` and falls back over
    ``ramp_time`` after ``engaged_until`` (quintic smoothstep; a hard switch if 0), modelling
    the other axes lifting the tool out of the soil; by default always present.
    """

    contact_position: Float[Array, "*batch"] = eqx.field(converter=_float_array)  # [m]
    soil: SoilParams
    direction: int = eqx.field(static=True, default=1)  # +1 penetrate by extending, -1 retract
    engaged_from: Float[Array, "*batch"] = eqx.field(
        converter=_float_array, default=-math.inf
    )  # soil present from [s]
    engaged_until: Float[Array, "*batch"] = eqx.field(
        converter=_float_array, default=math.inf
    )  # tool lifted out from [s]
    ramp_time: Float[Array, "*batch"] = eqx.field(converter=_float_array, default=0.0)  # [s]

    def __check_init__(self):
        if self.direction not in (1, -1):
            raise ValueError(f"SoilContactLoad.direction: must be +1 or -1, got {self.direction}")
        if not isinstance(self.soil, SoilParams):
            raise ValueError(f"SoilContactLoad.soil: must be SoilParams, got {self.soil!r}")
        if _all_concrete(self.contact_position, self.ramp_time):
            if not np.all(np.isfinite(np.asarray(self.contact_position))):
                raise ValueError("SoilContactLoad.contact_position: must be finite")
            if not np.all(np.asarray(self.ramp_time) >= 0):
                raise ValueError("SoilContactLoad.ramp_time: must be >= 0 s")

    def resistance(self, position: ArrayLike, velocity: ArrayLike) -> Array:
        """R >= 0 [N]: the soil's resistance to penetration, with the window open."""
        s = self.soil
        sign = float(self.direction)
        depth = jnp.maximum(sign * (position - self.contact_position), 0.0)
        rate = sign * velocity
        contact = depth * (s.stiffness + s.damping * rate)
        cutting = depth * (s.cutting_linear + s.cutting_quadratic * depth)
        return jnp.maximum(contact + cutting * jnp.tanh(rate / s.cutting_velocity), 0.0)

    def window(self, t: ArrayLike) -> Array:
        """w(t) in [0, 1]: whether the soil is present (class docstring)."""
        t = jnp.asarray(t, self.contact_position.dtype)
        return soil_window(t, self.engaged_from, self.engaged_until, self.ramp_time)

    def __call__(self, t, position, velocity):
        return float(self.direction) * self.window(t) * self.resistance(position, velocity)


class SumLoad(AbstractLoad):
    """The sum of several task loads [N] (e.g. soil contact plus a payload step)."""

    loads: tuple[AbstractLoad, ...]

    def __check_init__(self):
        for load in self.loads:
            if not isinstance(load, AbstractLoad):
                raise ValueError(f"SumLoad.loads: entries must be AbstractLoad, got {load!r}")

    def __call__(self, t, position, velocity):
        total = jnp.zeros_like(jnp.asarray(position))
        for load in self.loads:
            total = total + load(t, position, velocity)
        return total


__all__ = [
    "AbstractLoad",
    "NoLoad",
    "ConstantLoad",
    "StepLoad",
    "LoadProfile",
    "SoilParams",
    "SoilContactLoad",
    "SumLoad",
    "SOIL_FIELDS",
    "SOIL_UNITS",
    "load_soil",
    "soil_names",
]

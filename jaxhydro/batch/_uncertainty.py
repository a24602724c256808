"""Declarative plant uncertainty and seeded sampling of batched robustness scenarios.

An :class:`UncertaintyModel` lists which quantities of the *true* plant vary and how; the
controller keeps its nominal model (``NominalModel.from_plant(nominal)``, the paper's hat
values), so only the plant, its initial chamber pressures and its sensor noise change from one
scenario to the next. :func:`~jaxhydro.sample_scenarios` (``_scenarios.py``) draws ``n`` of
them as one batched pytree (:class:`~jaxhydro.Scenarios`, leading axis ``n``), ready for
``jax.vmap(simulate)`` or :func:`~jaxhydro.run_sweep`; :func:`check_uncertainty_bounds`
refuses a box that can sample an invalid plant.

Quantities are :class:`~jaxhydro.PlantParams` field names plus ``initial_pressure_cap`` and
``initial_pressure_rod`` (p1, p2 at t = 0). Each is drawn from

- ``"uniform"`` on ``[lo, hi]``;
- ``"log_uniform"`` on ``[lo, hi]`` (uniform in log; needs ``lo > 0``; median sqrt(lo hi));
- ``"normal"`` with ``mean`` and ``std``, kept inside ``[lo, hi]`` either by truncation
  (``bounds = "truncate"``, a truncated normal) or by clipping (``bounds = "clip"``, which puts
  probability mass on the bounds);

and the draw is read in one of three ``mode`` s:

- ``"relative"``: a factor on the nominal value (``value = nominal * draw``);
- ``"absolute"``: the value itself, in SI units;
- ``"fraction"`` (initial pressures only): a fraction of the sampled plant's supply range,
  ``p = P_T + draw (P_S - P_T)``, so "anywhere in [P_T, P_S]" stays true when P_S varies.

Initial pressures that are not listed are the null pressures of each sampled plant (at rest,
holding its load with a centred valve). Each quantity gets its own random stream,
``fold_in(key, crc32(name))``, so adding or removing one quantity leaves the samples of the
others unchanged, and the same key always gives identical samples.

The true C_gain of eq. 8 is ``valve_flow_gain * bulk_modulus``: the default box varies the valve
factor by +-40 % (the paper's claim) and the bulk modulus independently, so the true-to-nominal
C_gain ratio spans 0.3-1.68.
"""

from __future__ import annotations

import itertools
import math
import tomllib
from importlib import resources
from pathlib import Path
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, PRNGKeyArray

from .._util import stream_id as _stream_id
from ..io._files import config_number, read_toml
from ..plant._params import (
    AXES,
    PLANT_FIELDS,
    UNCERTAIN_FIELDS,
    UNITS,
    PlantParams,
    check_plant_values,
)

DISTRIBUTIONS = ("uniform", "log_uniform", "normal")
MODES = ("relative", "absolute", "fraction")
BOUNDS = ("truncate", "clip")
INITIAL_PRESSURES = ("initial_pressure_cap", "initial_pressure_rod")
QUANTITIES = PLANT_FIELDS + INITIAL_PRESSURES
# Geometry and numerical settings are not physical uncertainties of a given machine (and the
# nominal model's geometry must match the plant's): PlantParams' field metadata says which
# fields may vary.
_NOT_UNCERTAIN = tuple(q for q in PLANT_FIELDS if q not in UNCERTAIN_FIELDS)
UNCERTAIN_QUANTITIES = tuple(q for q in QUANTITIES if q not in _NOT_UNCERTAIN)
_SPEC_KEYS = ("distribution", "mode", "lo", "hi", "mean", "std", "bounds", "note")


class Uncertain(eqx.Module):
    """How one quantity varies (module docstring). All fields are static configuration."""

    quantity: str = eqx.field(static=True)
    distribution: str = eqx.field(static=True, default="uniform")
    lo: float = eqx.field(static=True, default=1.0)
    hi: float = eqx.field(static=True, default=1.0)
    mode: str = eqx.field(static=True, default="relative")
    mean: float | None = eqx.field(static=True, default=None)  # "normal" only
    std: float | None = eqx.field(static=True, default=None)  # "normal" only
    bounds: str = eqx.field(static=True, default="truncate")  # "normal" only
    note: str = eqx.field(static=True, default="")  # why this range (provenance)

    def __check_init__(self):
        where = f"uncertainty.{self.quantity}"
        if self.quantity not in QUANTITIES:
            raise ValueError(
                f"uncertainty: unknown quantity {self.quantity!r}; choose from "
                f"{', '.join(UNCERTAIN_QUANTITIES)}"
            )
        if self.quantity in _NOT_UNCERTAIN:
            raise ValueError(
                f"{where}: {self.quantity!r} is geometry or a numerical setting, not sampled; "
                f"choose from {', '.join(UNCERTAIN_QUANTITIES)}"
            )
        if self.distribution not in DISTRIBUTIONS:
            raise ValueError(
                f"{where}.distribution: unknown {self.distribution!r}; choose from {DISTRIBUTIONS}"
            )
        if self.mode not in MODES:
            raise ValueError(f"{where}.mode: unknown {self.mode!r}; choose from {MODES}")
        if self.mode == "fraction" and self.quantity not in INITIAL_PRESSURES:
            raise ValueError(f"{where}.mode: 'fraction' is only for {INITIAL_PRESSURES}")
        if self.quantity in INITIAL_PRESSURES and self.mode == "relative":
            raise ValueError(
                f"{where}.mode: initial pressures have no nominal value; use 'fraction' "
                "(of [P_T, P_S]) or 'absolute' [Pa]"
            )
        if self.bounds not in BOUNDS:
            raise ValueError(f"{where}.bounds: unknown {self.bounds!r}; choose from {BOUNDS}")
        for name in ("lo", "hi"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"{where}.{name}: must be a finite number, got {v!r}")
        if self.lo > self.hi:
            raise ValueError(f"{where}.lo: lo = {self.lo!r} exceeds hi = {self.hi!r}")
        if self.distribution == "log_uniform" and not self.lo > 0:
            raise ValueError(f"{where}.lo: log_uniform needs lo > 0, got {self.lo!r}")
        if self.mode == "fraction" and not (0 <= self.lo and self.hi <= 1):
            raise ValueError(f"{where}.lo/hi: fractions of [P_T, P_S] must lie in [0, 1]")
        # Every uncertain quantity is a non-negative physical value (or factor on one).
        if not self.lo >= 0:
            raise ValueError(f"{where}.lo: {self.quantity!r} can not be negative, got {self.lo!r}")
        if self.distribution == "normal":
            for name in ("mean", "std"):
                v = getattr(self, name)
                if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                    raise ValueError(f"{where}.{name}: 'normal' needs a finite {name}, got {v!r}")
            if not self.std > 0:
                raise ValueError(f"{where}.std: must be > 0, got {self.std!r}")
            if not self.lo <= self.mean <= self.hi:
                raise ValueError(f"{where}.mean: must lie in [lo, hi], got {self.mean!r}")
        else:
            for name in ("mean", "std"):
                if getattr(self, name) is not None:
                    raise ValueError(f"{where}.{name}: only used by the 'normal' distribution")

    def sample_draws(self, key: PRNGKeyArray, n: int, dtype=None) -> Float[Array, " n"]:
        """``n`` raw draws (factors, values or fractions, per ``mode``) for this quantity."""
        dtype = jnp.result_type(float) if dtype is None else dtype
        key = jax.random.fold_in(key, _stream_id(self.quantity))
        lo, hi = jnp.asarray(self.lo, dtype), jnp.asarray(self.hi, dtype)
        if self.lo == self.hi:
            return jnp.full((n,), lo)
        if self.distribution == "uniform":
            return jax.random.uniform(key, (n,), dtype, lo, hi)
        if self.distribution == "log_uniform":
            x = jax.random.uniform(key, (n,), dtype, jnp.log(lo), jnp.log(hi))
            return jnp.clip(jnp.exp(x), lo, hi)  # exp(log(hi)) may round just above hi
        mean, std = jnp.asarray(self.mean, dtype), jnp.asarray(self.std, dtype)
        if self.bounds == "clip":
            return jnp.clip(mean + std * jax.random.normal(key, (n,), dtype), lo, hi)
        z = jax.random.truncated_normal(key, (lo - mean) / std, (hi - mean) / std, (n,), dtype)
        return jnp.clip(mean + std * z, lo, hi)

    def to_dict(self) -> dict[str, Any]:
        out = {"distribution": self.distribution, "mode": self.mode, "lo": self.lo, "hi": self.hi}
        if self.distribution == "normal":
            out.update(mean=self.mean, std=self.std, bounds=self.bounds)
        if self.note:
            out["note"] = self.note
        return out


class UncertaintyModel(eqx.Module):
    """Which true-plant quantities are uncertain and how (a tuple of :class:`Uncertain`).

    Static configuration (no array leaves): hashable, safe to close over in ``jit``.
    """

    quantities: tuple[Uncertain, ...] = eqx.field(static=True, default=())

    def __check_init__(self):
        seen = set()
        for q in self.quantities:
            if not isinstance(q, Uncertain):
                raise ValueError(f"uncertainty: entries must be Uncertain, got {q!r}")
            if q.quantity in seen:
                raise ValueError(f"uncertainty: quantity {q.quantity!r} is given twice")
            seen.add(q.quantity)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(q.quantity for q in self.quantities)

    def __getitem__(self, name: str) -> Uncertain:
        for q in self.quantities:
            if q.quantity == name:
                return q
        raise KeyError(name)

    def without(self, *names: str) -> UncertaintyModel:
        """The same model with ``names`` held at their nominal values."""
        unknown = [n for n in names if n not in self.names]
        if unknown:
            raise ValueError(f"uncertainty: not in this model: {', '.join(unknown)}")
        return UncertaintyModel(tuple(q for q in self.quantities if q.quantity not in names))

    def replace(self, spec: Uncertain) -> UncertaintyModel:
        """Add ``spec``, or replace the entry for the same quantity."""
        rest = tuple(q for q in self.quantities if q.quantity != spec.quantity)
        return UncertaintyModel(rest + (spec,))

    def to_dict(self) -> dict[str, dict[str, Any]]:
        """``{quantity: spec}``, the content of a TOML file's ``[uncertainty]`` table."""
        return {q.quantity: q.to_dict() for q in self.quantities}


def uncertainty_from_dict(table: dict[str, Any], where: str = "uncertainty") -> UncertaintyModel:
    """Build an :class:`UncertaintyModel` from ``{quantity: {distribution, lo, hi, ...}}``.

    ``ValueError`` names the quantity and field of any bad entry.
    """
    if not isinstance(table, dict):
        raise ValueError(f"{where}: expected a table of quantities, got {type(table).__name__}")
    specs = []
    for name, entry in table.items():
        if name not in QUANTITIES or name in _NOT_UNCERTAIN:
            raise ValueError(
                f"{where}: unknown quantity {name!r}; choose from {', '.join(UNCERTAIN_QUANTITIES)}"
            )
        if not isinstance(entry, dict):
            raise ValueError(f"{where}.{name}: needs a table with lo and hi, got {entry!r}")
        unknown = [k for k in entry if k not in _SPEC_KEYS]
        if unknown:
            raise ValueError(
                f"{where}.{name}: unknown field(s) {', '.join(map(str, unknown))}; allowed "
                f"{_SPEC_KEYS}"
            )
        for k in ("lo", "hi"):
            if k not in entry:
                raise ValueError(f"{where}.{name}.{k}: missing")
        kwargs = dict(entry)
        for k in ("lo", "hi", "mean", "std"):
            if k in kwargs:
                kwargs[k] = config_number(kwargs[k], f"{where}.{name}.{k}")
        for k in ("distribution", "mode", "bounds", "note"):
            if k in kwargs and not isinstance(kwargs[k], str):
                raise ValueError(f"{where}.{name}.{k}: must be a string, got {kwargs[k]!r}")
        try:
            specs.append(Uncertain(quantity=name, **kwargs))
        except ValueError as err:
            msg = str(err).replace("uncertainty.", f"{where}.", 1)
            raise ValueError(msg) from None
    return UncertaintyModel(tuple(specs))


def load_uncertainty(path: str | Path) -> UncertaintyModel:
    """Load an uncertainty model from TOML: an ``[uncertainty.<quantity>]`` table per quantity.

    ```toml
    [uncertainty.valve_flow_gain]
    distribution = "uniform"   # "uniform" | "log_uniform" | "normal"
    mode = "relative"          # "relative" (factor on nominal) | "absolute" (SI) | "fraction"
    lo = 0.6
    hi = 1.4
    ```

    A shipped axis name (``"boom"``, ``"stick"``, ``"bucket"``) loads its default. Raises
    ``ValueError`` naming the file, quantity and field of anything invalid (unknown quantity,
    unknown field or distribution, lo > hi, non-positive log-uniform bound, ...).
    """
    if isinstance(path, str) and path in AXES:
        return default_uncertainty(path)
    return _from_toml(read_toml(path, "uncertainty file"), str(path))


def _from_toml(data: dict, where: str) -> UncertaintyModel:
    unknown = [k for k in data if k not in ("uncertainty", "axis")]
    if unknown:
        raise ValueError(f"{where}: unknown top-level table(s) {', '.join(unknown)}")
    if "uncertainty" not in data:
        raise ValueError(f"{where}: missing [uncertainty] table")
    return uncertainty_from_dict(data["uncertainty"], f"{where}: uncertainty")


def default_uncertainty(axis: str = "bucket") -> UncertaintyModel:
    """The default uncertainty box of an axis (``docs/parameters.md``, "Uncertainty ranges").

    Shipped as ``jaxhydro/data/uncertainty_default.toml`` (the ranges are relative, so they
    are the same for every axis).
    """
    if axis not in AXES:
        raise ValueError(f"axis: unknown axis {axis!r}; choose from {AXES}")
    text = resources.files("jaxhydro").joinpath("data", "uncertainty_default.toml").read_text()
    return _from_toml(tomllib.loads(text), "uncertainty_default.toml")


_MAX_CORNER_QUANTITIES = 14  # 2^14 corners checked at once; beyond that, pairs of bounds


def _bound_value(spec: Uncertain, draw: float, base: dict[str, float]) -> float:
    return base[spec.quantity] * draw if spec.mode == "relative" else draw


def _plant_values(base: dict[str, Any], changes: dict[str, Any]) -> dict[str, Any]:
    values = dict(base, **changes)
    # As in the sampler: the relief bound is raised to the (sampled) supply pressure.
    values["relief_pressure"] = np.maximum(values["relief_pressure"], values["supply_pressure"])
    return values


def check_uncertainty_bounds(
    nominal: PlantParams, uncertainty: UncertaintyModel, where: str = "uncertainty"
) -> None:
    """Refuse an uncertainty box that can sample an invalid plant, before any simulation.

    Builds the plants at the bounds of every range (each bound alone, the others nominal;
    then every corner of the box, so that pairs such as ``tank_pressure`` against
    ``supply_pressure`` are checked together) and validates them as :class:`PlantParams`
    does. Every distribution draws inside ``[lo, hi]``, so a box whose corners are valid
    only samples valid plants for the per-field constraints and the pairwise orderings
    (``tank_pressure < supply_pressure``). Initial pressures given in ``"absolute"`` mode
    must lie in [0, the largest relief pressure of the box] [Pa].

    Raises ``ValueError`` naming ``where``, the quantity and the bound (``lo``/``hi``), and
    the plant value it gives, e.g. ``uncertainty.mass.lo: lo = 0 gives mass = 0 [kg]: ...``.
    """
    base = {k: float(np.asarray(getattr(nominal, k))) for k in PLANT_FIELDS}
    check_plant_values(base, "nominal plant")
    specs = [q for q in uncertainty.quantities if q.quantity not in INITIAL_PRESSURES]
    for q in specs:
        for bound in ("lo", "hi"):
            draw = getattr(q, bound)
            value = _bound_value(q, draw, base)
            try:
                check_plant_values(_plant_values(base, {q.quantity: value}), "plant")
            except ValueError as err:
                raise ValueError(
                    f"{where}.{q.quantity}.{bound}: {bound} = {draw:g} ({q.mode}) gives "
                    f"{q.quantity} = {value:g} [{UNITS[q.quantity]}], an invalid plant "
                    f"({str(err).removeprefix('plant: ')})"
                ) from None
    if len(specs) >= 2:
        if len(specs) <= _MAX_CORNER_QUANTITIES:
            groups = [specs]
        else:
            groups = [list(pair) for pair in itertools.combinations(specs, 2)]
        for group in groups:
            corners = np.array(list(itertools.product((0, 1), repeat=len(group))), bool)
            changes = {
                q.quantity: np.where(
                    corners[:, i], _bound_value(q, q.hi, base), _bound_value(q, q.lo, base)
                )
                for i, q in enumerate(group)
            }
            try:
                check_plant_values(_plant_values(base, changes), "plant")
            except ValueError:
                pass
            else:
                continue
            for row in corners:  # find one failing corner to name it
                pick = {q.quantity: ("hi" if row[i] else "lo") for i, q in enumerate(group)}
                one = {
                    q.quantity: _bound_value(q, getattr(q, pick[q.quantity]), base) for q in group
                }
                try:
                    check_plant_values(_plant_values(base, one), "plant")
                except ValueError as err:
                    corner = ", ".join(
                        f"{where}.{name}.{b} ({name} = {one[name]:g})" for name, b in pick.items()
                    )
                    raise ValueError(
                        f"{where}: the corner {corner} of the box gives an invalid plant "
                        f"({str(err).removeprefix('plant: ')})"
                    ) from None
    relief_max = max(
        (_bound_value(q, q.hi, base) for q in specs if q.quantity == "relief_pressure"),
        default=base["relief_pressure"],
    )
    supply_max = max(
        (_bound_value(q, q.hi, base) for q in specs if q.quantity == "supply_pressure"),
        default=base["supply_pressure"],
    )
    p_max = max(relief_max, supply_max)
    for name in INITIAL_PRESSURES:
        if name in uncertainty.names and uncertainty[name].mode == "absolute":
            q = uncertainty[name]
            if q.hi > p_max:
                raise ValueError(
                    f"{where}.{name}.hi: hi = {q.hi:g} Pa exceeds the largest relief pressure "
                    f"of the box ({p_max:g} Pa)"
                )


__all__ = [
    "BOUNDS",
    "DISTRIBUTIONS",
    "INITIAL_PRESSURES",
    "MODES",
    "QUANTITIES",
    "UNCERTAIN_QUANTITIES",
    "Uncertain",
    "UncertaintyModel",
    "check_uncertainty_bounds",
    "default_uncertainty",
    "load_uncertainty",
    "uncertainty_from_dict",
]

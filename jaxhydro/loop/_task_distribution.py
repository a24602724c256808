"""Distributions of tasks, declared in TOML: :class:`TaskDistribution` and its loaders.

A :class:`TaskDistribution` declares, like the plant uncertainty box, how the tasks of a sweep
or of robust tuning vary; it is read from TOML (:func:`load_task_distribution`; the shipped
defaults in ``jaxhydro/data/tasks_default.toml``, :func:`default_task_distribution`) and
sampled by :func:`~jaxhydro.sample_tasks`.

Kinds and their quantities (units; "fraction" means a fraction of the stroke L):

- ``"paper"``: ``center`` [fraction] (0.5), ``amplitude`` [fraction] (0.4), ``period`` [s]
  (20): y_d = L (center + amplitude sin(2 pi t / period)), no load.
- ``"point_to_point"``: ``start`` [fraction] (initial rest position), ``target`` [fraction]
  (each move's end, drawn independently per move), ``move_duration`` [s] (per move),
  ``dwell`` [s] (rest after each move), ``start_time`` [s] (rest before the first); settings
  ``moves`` (number of moves; 0 = enough to fill the duration) and ``profile``. No load.
- ``"digging"``: the cycle of :func:`~jaxhydro.loop.digging_reference` for ``axis``, with
  ``depth`` and ``drag`` [fraction] (travel past the soil contact), ``time_scale`` [-] (on the
  phase durations), ``start_time`` [s], and a :class:`~jaxhydro.plant.SoilContactLoad` of the soil
  ``soil`` with factors ``stiffness`` (on k), ``damping`` (on c), ``cutting`` (on a1 and a2)
  and ``ramp_time`` [s] (the soil window's ramps).

Each quantity is a fixed number or a ``{distribution = "uniform" | "log_uniform", lo, hi}``
table; each gets its own random stream ``fold_in(key, crc32(name))`` (as the plant
uncertainty does), so the same key gives identical tasks, and adding a quantity leaves the
draws of the others unchanged.
"""

from __future__ import annotations

import math
from importlib import resources
from pathlib import Path
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import PRNGKeyArray

from .._util import stream_id as _stream_id
from ..io._files import parse_toml, pick_table
from ..plant._loads import load_soil, soil_names
from ._digging import DIGGING_CYCLES
from ._references import PROFILES

KINDS = ("paper", "point_to_point", "digging")
DISTRIBUTIONS = ("uniform", "log_uniform")

# kind -> quantity -> (default: number or (distribution, lo, hi), unit, lower bound, upper
# bound, bound strict?)
_FRACTION = (0.0, 1.0, False)
KIND_QUANTITIES: dict[str, dict[str, tuple]] = {
    "paper": {
        "center": (0.5, "fraction of L", *_FRACTION),
        "amplitude": (0.4, "fraction of L", *_FRACTION),
        "period": (20.0, "s", 0.0, math.inf, True),
    },
    "point_to_point": {
        "start": (0.5, "fraction of L", *_FRACTION),
        "target": (("uniform", 0.15, 0.85), "fraction of L", *_FRACTION),
        "move_duration": (("uniform", 1.0, 3.0), "s", 0.0, math.inf, True),
        "dwell": (("uniform", 0.5, 2.0), "s", 0.0, math.inf, False),
        "start_time": (0.5, "s", 0.0, math.inf, False),
    },
    "digging": {
        "depth": (("uniform", 0.03, 0.08), "fraction of L", *_FRACTION),
        "drag": (("uniform", 0.02, 0.05), "fraction of L", *_FRACTION),
        "time_scale": (1.0, "1", 0.0, math.inf, True),
        "start_time": (0.5, "s", 0.0, math.inf, False),
        "stiffness": (1.0, "factor on the soil's k", 0.0, math.inf, False),
        "damping": (1.0, "factor on the soil's c", 0.0, math.inf, False),
        "cutting": (1.0, "factor on the soil's a1, a2", 0.0, math.inf, False),
        "ramp_time": (0.3, "s", 0.0, math.inf, False),
    },
}
_SETTINGS = {
    "paper": ("kind", "note"),
    "point_to_point": ("kind", "note", "moves", "profile"),
    "digging": ("kind", "note", "axis", "soil", "profile"),
}


class Sampled(eqx.Module):
    """How one task quantity varies: ``distribution`` on ``[lo, hi]`` (lo = hi: fixed).

    Static configuration. Units per quantity: module docstring.
    """

    quantity: str = eqx.field(static=True)
    distribution: str = eqx.field(static=True, default="uniform")
    lo: float = eqx.field(static=True, default=0.0)
    hi: float = eqx.field(static=True, default=0.0)
    note: str = eqx.field(static=True, default="")

    def sample(self, key: PRNGKeyArray, shape: tuple[int, ...], dtype) -> jax.Array:
        """Draws of shape ``shape`` from this quantity's own stream of ``key``."""
        key = jax.random.fold_in(key, _stream_id(self.quantity))
        lo, hi = jnp.asarray(self.lo, dtype), jnp.asarray(self.hi, dtype)
        if self.lo == self.hi:
            return jnp.full(shape, lo)
        if self.distribution == "uniform":
            return jax.random.uniform(key, shape, dtype, lo, hi)
        x = jax.random.uniform(key, shape, dtype, jnp.log(lo), jnp.log(hi))
        return jnp.clip(jnp.exp(x), lo, hi)

    def to_dict(self) -> Any:
        if self.lo == self.hi and not self.note:
            return self.lo
        out: dict[str, Any] = {"distribution": self.distribution, "lo": self.lo, "hi": self.hi}
        if self.note:
            out["note"] = self.note
        return out


def _check_sampled(kind: str, q: Sampled, where: str) -> None:
    table = KIND_QUANTITIES[kind]
    if q.quantity not in table:
        raise ValueError(
            f"{where}: unknown quantity {q.quantity!r} for kind {kind!r}; choose from "
            f"{', '.join(table)}"
        )
    w = f"{where}.{q.quantity}"
    if q.distribution not in DISTRIBUTIONS:
        raise ValueError(
            f"{w}.distribution: unknown {q.distribution!r}; choose from {DISTRIBUTIONS}"
        )
    for name in ("lo", "hi"):
        v = getattr(q, name)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ValueError(f"{w}.{name}: must be a finite number, got {v!r}")
    if q.lo > q.hi:
        raise ValueError(f"{w}.lo: lo = {q.lo!r} exceeds hi = {q.hi!r}")
    if q.distribution == "log_uniform" and not q.lo > 0:
        raise ValueError(f"{w}.lo: log_uniform needs lo > 0, got {q.lo!r}")
    _, unit, lower, upper, strict = table[q.quantity]
    if (q.lo <= lower if strict else q.lo < lower) or q.hi > upper:
        rel = ">" if strict else ">="
        rng = f"{rel} {lower:g}" + (f" and <= {upper:g}" if math.isfinite(upper) else "")
        raise ValueError(f"{w}: must be {rng} [{unit}], got [{q.lo!r}, {q.hi!r}]")


class TaskDistribution(eqx.Module):
    """A distribution of tasks of one ``kind`` (module docstring). Static configuration.

    ``quantities`` holds every quantity of the kind (defaults filled in); ``moves`` (0: fill
    the duration) and ``profile`` for point-to-point and digging moves, ``axis`` and ``soil``
    (a shipped soil name or a soil file) for digging.
    """

    kind: str = eqx.field(static=True)
    quantities: tuple[Sampled, ...] = eqx.field(static=True, default=())
    moves: int = eqx.field(static=True, default=0)
    profile: str = eqx.field(static=True, default="minimum_jerk")
    axis: str = eqx.field(static=True, default="bucket")
    soil: str = eqx.field(static=True, default="medium_clay")
    note: str = eqx.field(static=True, default="")

    def __init__(
        self,
        kind: str,
        quantities=(),
        moves: int = 0,
        profile: str = "minimum_jerk",
        axis: str = "bucket",
        soil: str = "medium_clay",
        note: str = "",
    ):
        where = "task"
        if kind not in KINDS:
            raise ValueError(f"{where}.kind: unknown {kind!r}; choose from {KINDS}")
        given = {}
        for q in quantities:
            if not isinstance(q, Sampled):
                raise ValueError(f"{where}: quantities must be Sampled, got {q!r}")
            if q.quantity in given:
                raise ValueError(f"{where}.{q.quantity}: given twice")
            _check_sampled(kind, q, where)
            given[q.quantity] = q
        full = []
        for name, (default, *_rest) in KIND_QUANTITIES[kind].items():
            if name in given:
                full.append(given[name])
            elif isinstance(default, tuple):
                full.append(Sampled(name, default[0], default[1], default[2]))
            else:
                full.append(Sampled(name, "uniform", float(default), float(default)))
        self.kind = kind
        self.quantities = tuple(full)
        self.moves = moves
        self.profile = profile
        self.axis = axis
        self.soil = soil
        self.note = note

    def __check_init__(self):
        where = "task"
        if isinstance(self.moves, bool) or not isinstance(self.moves, int) or self.moves < 0:
            raise ValueError(f"{where}.moves: must be an integer >= 0, got {self.moves!r}")
        if self.profile not in PROFILES:
            raise ValueError(f"{where}.profile: unknown {self.profile!r}; choose from {PROFILES}")
        if self.axis not in DIGGING_CYCLES:
            raise ValueError(
                f"{where}.axis: unknown {self.axis!r}; choose from {tuple(DIGGING_CYCLES)}"
            )
        if not isinstance(self.soil, str):
            raise ValueError(f"{where}.soil: must be a soil name or file, got {self.soil!r}")
        if self.kind == "paper":
            c, a = self["center"], self["amplitude"]
            if c.lo - a.hi < 0 or c.hi + a.hi > 1:
                raise ValueError(
                    f"{where}.amplitude: center +- amplitude leaves [0, 1] of the stroke "
                    f"(center [{c.lo}, {c.hi}], amplitude up to {a.hi})"
                )
        if self.kind == "digging":
            cyc = DIGGING_CYCLES[self.axis]
            deepest = cyc.contact + cyc.direction * (self["depth"].hi + self["drag"].hi)
            if not 0 <= deepest <= 1:
                raise ValueError(
                    f"{where}.depth, {where}.drag: contact {cyc.contact} + depth + drag (up to "
                    f"{self['depth'].hi + self['drag'].hi}) leaves the {self.axis} stroke"
                )

    def __getitem__(self, name: str) -> Sampled:
        for q in self.quantities:
            if q.quantity == name:
                return q
        raise KeyError(name)

    def replace(self, **changes) -> TaskDistribution:
        """A copy with settings (``axis=``, ``moves=``, ...) or quantities (``depth=Sampled``
        or a number) replaced."""
        settings = dict(
            kind=self.kind,
            moves=self.moves,
            profile=self.profile,
            axis=self.axis,
            soil=self.soil,
            note=self.note,
        )
        quantities = {q.quantity: q for q in self.quantities}
        for k, v in changes.items():
            if k in settings:
                settings[k] = v
            elif k in quantities:
                quantities[k] = v if isinstance(v, Sampled) else Sampled(k, "uniform", v, v)
            else:
                raise ValueError(f"task: unknown setting or quantity {k!r}")
        return TaskDistribution(quantities=tuple(quantities.values()), **settings)

    def to_dict(self) -> dict[str, Any]:
        """The content of this distribution's TOML table."""
        out: dict[str, Any] = {"kind": self.kind}
        for name in _SETTINGS[self.kind][2:]:
            out[name] = getattr(self, name)
        if self.note:
            out["note"] = self.note
        out.update({q.quantity: q.to_dict() for q in self.quantities})
        return out


def task_distribution_from_dict(table: dict[str, Any], where: str = "task") -> TaskDistribution:
    """Build a :class:`TaskDistribution` from one TOML table (``ValueError`` names the field)."""
    if not isinstance(table, dict):
        raise ValueError(f"{where}: expected a table, got {type(table).__name__}")
    kind = table.get("kind")
    if kind is None:
        raise ValueError(f"{where}.kind: missing; choose from {KINDS}")
    if kind not in KINDS:
        raise ValueError(f"{where}.kind: unknown {kind!r}; choose from {KINDS}")
    settings: dict[str, Any] = {}
    quantities = []
    for key, value in table.items():
        w = f"{where}.{key}"
        if key in _SETTINGS[kind]:
            if key == "moves":
                if isinstance(value, bool) or not isinstance(value, int):
                    raise ValueError(f"{w}: must be an integer, got {value!r}")
            elif not isinstance(value, str):
                raise ValueError(f"{w}: must be a string, got {value!r}")
            settings[key] = value
        elif key in KIND_QUANTITIES[kind]:
            if isinstance(value, dict):
                bad = [k for k in value if k not in ("distribution", "lo", "hi", "note")]
                if bad:
                    raise ValueError(
                        f"{w}: unknown field(s) {', '.join(bad)}; allowed distribution, lo, "
                        "hi, note"
                    )
                for k in ("lo", "hi"):
                    if k not in value:
                        raise ValueError(f"{w}.{k}: missing")
                    v = value[k]
                    if isinstance(v, bool) or not isinstance(v, (int, float)):
                        raise ValueError(f"{w}.{k}: must be a number, got {v!r}")
                for k in ("distribution", "note"):
                    if k in value and not isinstance(value[k], str):
                        raise ValueError(f"{w}.{k}: must be a string, got {value[k]!r}")
                q = Sampled(
                    key,
                    value.get("distribution", "uniform"),
                    float(value["lo"]),
                    float(value["hi"]),
                    value.get("note", ""),
                )
            elif isinstance(value, (int, float)) and not isinstance(value, bool):
                q = Sampled(key, "uniform", float(value), float(value))
            else:
                raise ValueError(f"{w}: must be a number or a {{distribution, lo, hi}} table")
            quantities.append(q)
        else:
            allowed = _SETTINGS[kind] + tuple(KIND_QUANTITIES[kind])
            raise ValueError(
                f"{where}: unknown field {key!r} for kind {kind!r}; allowed {', '.join(allowed)}"
            )
    settings.pop("kind", None)
    try:
        return TaskDistribution(kind, tuple(quantities), **settings)
    except ValueError as err:
        raise ValueError(str(err).replace("task.", f"{where}.")) from None


def _read_tables(text: str, where: str) -> dict[str, Any]:
    data = parse_toml(text, where)
    if not data:
        raise ValueError(f"{where}: no task distribution table")
    for name, table in data.items():
        if not isinstance(table, dict):
            raise ValueError(f"{where}: top-level {name!r} must be a [table] of a distribution")
        if "kind" not in table and name in KINDS:
            table["kind"] = name
    return data


def _pick(data: dict[str, Any], name: str | None, where: str) -> TaskDistribution:
    name, table = pick_table(data, name, where, "distribution")
    return task_distribution_from_dict(table, f"{where}: {name}")


def load_task_distribution(
    path_or_name: str | Path, name: str | None = None, *, axis: str | None = None
) -> TaskDistribution:
    """Load a task distribution from TOML, or a shipped default by kind name (``axis``: the
    digging cycle's axis of the shipped ``"digging"`` default; ignored otherwise).

    A file holds one or more top-level tables, each a distribution (``kind`` defaults to the
    table's name when that is a kind); ``name`` picks one when there are several::

        [point_to_point]
        moves = 0                  # 0: as many moves as fill the duration
        profile = "minimum_jerk"   # or "septic"
        start_time = 0.5           # a number: fixed [s]
        [point_to_point.target]    # a table: drawn per task (per move here)
        distribution = "uniform"   # or "log_uniform"
        lo = 0.15                  # fraction of the stroke
        hi = 0.85

    A digging ``soil`` that is a file path is read relative to the task file. ``ValueError``
    names the file, table and field of anything invalid.
    """
    if isinstance(path_or_name, str) and path_or_name in KINDS and name is None:
        axis = axis if path_or_name == "digging" else None
        return default_task_distribution(path_or_name, axis=axis)
    path = Path(path_or_name)
    try:
        text = path.read_text()
    except (FileNotFoundError, IsADirectoryError):
        raise ValueError(
            f"task distribution: {str(path_or_name)!r} is neither a kind {KINDS} nor a file"
        ) from None
    except (OSError, UnicodeDecodeError) as err:
        raise ValueError(f"{path}: cannot read task distribution file: {err}") from None
    dist = _pick(_read_tables(text, str(path)), name, str(path))
    if dist.kind == "digging" and dist.soil not in soil_names():
        soil = Path(dist.soil)
        try:
            beside = not soil.is_absolute() and (path.parent / soil).is_file()
        except OSError:  # e.g. a name too long for the filesystem
            beside = False
        if beside:
            dist = dist.replace(soil=str(path.parent / soil))  # relative to the task file
        try:
            load_soil(dist.soil)
        except ValueError as err:
            raise ValueError(f"{path}: digging.soil: {err}") from None
    return dist


def default_task_distribution(kind: str = "paper", axis: str | None = None) -> TaskDistribution:
    """The shipped distribution of ``kind`` (``jaxhydro/data/tasks_default.toml``).

    ``axis`` sets the digging cycle's axis (default: the file's, "bucket").
    """
    if kind not in KINDS:
        raise ValueError(f"kind: unknown task kind {kind!r}; choose from {KINDS}")
    text = resources.files("jaxhydro").joinpath("data", "tasks_default.toml").read_text()
    dist = _pick(_read_tables(text, "tasks_default.toml"), kind, "tasks_default.toml")
    return dist if axis is None else dist.replace(axis=axis)


__all__ = [
    "DISTRIBUTIONS",
    "KINDS",
    "KIND_QUANTITIES",
    "Sampled",
    "TaskDistribution",
    "default_task_distribution",
    "load_task_distribution",
    "task_distribution_from_dict",
]

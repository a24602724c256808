"""Tasks (a reference and a load together) and seeded sampling of batches of them.

A :class:`Task` is what an axis is asked to do: follow ``reference`` y_d(t) while ``load``
F(t, y, v) acts on the piston. Builders: :func:`paper_task` (the paper's sinusoid, no load),
:func:`point_to_point_task`, :func:`digging_task` (a digging cycle against soil).

A :class:`TaskDistribution` declares, like the plant uncertainty box, how the tasks of a sweep
or of robust tuning vary; it is read from TOML (:func:`load_task_distribution`; the shipped
defaults in ``jaxhydro/data/tasks_default.toml``, :func:`default_task_distribution`).
:func:`sample_tasks` draws ``n`` tasks as ONE batched :class:`Task` pytree (every array leaf
with leading axis n, the same static structure for every sample), ready for ``jax.vmap``.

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
table; each gets its own random stream ``fold_in(key, crc32(name))`` (as in
``_uncertainty.py``), so the same key gives identical tasks, and adding a quantity leaves the
draws of the others unchanged.
"""

from __future__ import annotations

import functools
import math
from importlib import resources
from pathlib import Path
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import PRNGKeyArray

from .._util import stream_id as _stream_id
from ..io._files import parse_toml, pick_table
from ..plant._loads import AbstractLoad, NoLoad, SoilContactLoad, SoilParams, load_soil, soil_names
from ..plant._params import AXES, PlantParams, load_axis
from ._references import (
    DIGGING_CYCLES,
    PROFILES,
    AbstractReference,
    PointToPointReference,
    SinusoidReference,
    _axis_and_stroke,
    _cycle_reference,
    check_reference,
    digging_reference,
    paper_reference,
)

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


class Task(eqx.Module):
    """What an axis is asked to do: follow ``reference`` against ``load``.

    A pytree: a batch of tasks is a Task whose array leaves carry a leading axis n (from
    :func:`sample_tasks`, or ``jax.vmap`` of a builder), to ``vmap`` over with the plants.
    """

    reference: AbstractReference
    load: AbstractLoad = NoLoad()

    def __check_init__(self):
        if not isinstance(self.reference, AbstractReference):
            raise ValueError(
                f"Task.reference: must be an AbstractReference, got {self.reference!r}"
            )
        if not isinstance(self.load, AbstractLoad):
            raise ValueError(f"Task.load: must be an AbstractLoad, got {self.load!r}")

    def astype(self, dtype) -> Task:
        """The same task with every floating array leaf cast to ``dtype`` (e.g. float32)."""

        def cast(x):
            if eqx.is_array(x) and jnp.issubdtype(x.dtype, jnp.floating):
                return x.astype(dtype)
            return x

        return jax.tree.map(cast, self)

    def take(self, index) -> Task:
        """A sub-batch of a batched task (``index``: integer, slice, index array or mask)."""
        return jax.tree.map(lambda x: x[index] if eqx.is_array(x) else x, self)


def _plant_stroke(plant: PlantParams | str):
    if isinstance(plant, str):
        if plant not in AXES:
            raise ValueError(f"axis: unknown axis {plant!r}; choose from {AXES}")
        plant = load_axis(plant)
    if not isinstance(plant, PlantParams):
        raise ValueError(f"expected PlantParams or an axis name, got {type(plant)}")
    return plant.stroke


def paper_task(plant: PlantParams | str) -> Task:
    """The paper's Section V task: ``y_d = L/2 + 0.4 L sin(0.1 pi t)``, no task load."""
    return Task(paper_reference(_plant_stroke(plant)), NoLoad())


def point_to_point_task(
    waypoints,
    durations,
    dwells=0.0,
    start_time=0.0,
    *,
    profile: str = "minimum_jerk",
    load: AbstractLoad | None = None,
) -> Task:
    """Rest-to-rest moves through ``waypoints`` [m] (m + 1: the first is the initial rest).

    ``durations`` [s] of the m moves, ``dwells`` [s] of rest between them (scalar or m - 1),
    ``start_time`` [s] of rest before the first (:meth:`PointToPointReference.from_moves`);
    ``load`` default none.
    """
    ref = PointToPointReference.from_moves(waypoints, durations, dwells, start_time, profile)
    return Task(ref, NoLoad() if load is None else load)


def _as_soil(soil: str | Path | SoilParams) -> SoilParams:
    return soil if isinstance(soil, SoilParams) else load_soil(soil)


def digging_task(
    axis_or_plant: str | PlantParams,
    soil: str | Path | SoilParams = "medium_clay",
    *,
    axis: str | None = None,
    depth=0.06,
    drag=0.04,
    durations=None,
    time_scale=1.0,
    start_time=0.5,
    ramp_time=0.3,
    profile: str = "minimum_jerk",
) -> Task:
    """A digging cycle (:func:`~jaxhydro.loop.digging_reference`) against a soil contact load.

    The :class:`~jaxhydro.plant.SoilContactLoad` has its contact at the end of the approach
    (``ref.phase("penetrate").y_start``) and the axis's penetration direction; its window
    opens over ``ramp_time`` [s] from the start of the penetration (the contact builds up) and
    closes over ``ramp_time`` from the start of the lift (the other axes lift the tool out).
    ``soil``: a shipped soil name, a soil TOML file or :class:`~jaxhydro.plant.SoilParams`.
    Scalars only; build a batch with :func:`sample_tasks` or ``jax.vmap``.
    """
    name, _ = _axis_and_stroke(axis_or_plant, axis)
    ref = digging_reference(
        axis_or_plant,
        axis=axis,
        depth=depth,
        drag=drag,
        durations=durations,
        time_scale=time_scale,
        start_time=start_time,
        profile=profile,
    )
    return Task(ref, _soil_load(ref, _as_soil(soil), DIGGING_CYCLES[name].direction, ramp_time))


def _soil_load(ref: PointToPointReference, soil: SoilParams, direction: int, ramp_time):
    penetrate, lift = ref.phase("penetrate"), ref.phase("lift")
    ramp = jnp.asarray(ramp_time, penetrate.start.dtype)
    return SoilContactLoad(
        contact_position=penetrate.y_start,
        soil=soil,
        direction=direction,
        engaged_from=penetrate.start,
        engaged_until=lift.start,
        ramp_time=ramp,
    )


# --- distributions -----------------------------------------------------------------------------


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


# --- sampling -------------------------------------------------------------------------------------


def _auto_moves(dist: TaskDistribution, duration: float) -> int:
    if dist.moves:
        return dist.moves
    span = duration - dist["start_time"].lo
    per_move = dist["move_duration"].lo + dist["dwell"].lo
    return max(1, int(math.ceil(span / per_move))) if span > 0 else 1


def _draws(key, dist: TaskDistribution, dtype, n: int):
    def draw(name, shape=(n,)):
        return dist[name].sample(key, shape, dtype)

    return draw


@functools.partial(jax.jit, static_argnames=("n", "dist"))
def _draw_paper(key, stroke, *, n: int, dist: TaskDistribution) -> Task:
    draw = _draws(key, dist, stroke.dtype, n)
    reference = SinusoidReference(
        stroke * draw("center"), stroke * draw("amplitude"), 2.0 * jnp.pi / draw("period")
    )
    return Task(reference, NoLoad())


@functools.partial(jax.jit, static_argnames=("n", "m", "dist"))
def _draw_point_to_point(key, stroke, *, n: int, m: int, dist: TaskDistribution) -> Task:
    draw = _draws(key, dist, stroke.dtype, n)
    waypoints = stroke * jnp.concatenate([draw("start")[:, None], draw("target", (n, m))], axis=1)
    durations, dwells = draw("move_duration", (n, m)), draw("dwell", (n, m))[:, :-1]

    def build(w, dur, dw, t0):
        return PointToPointReference.from_moves(w, dur, dw, t0, dist.profile)

    return Task(jax.vmap(build)(waypoints, durations, dwells, draw("start_time")), NoLoad())


@functools.partial(jax.jit, static_argnames=("n", "dist", "cycle"))
def _draw_digging(key, stroke, soil: SoilParams, *, n: int, dist: TaskDistribution, cycle):
    draw = _draws(key, dist, stroke.dtype, n)

    def build(depth, drag, scale, t0, k, c, cut, ramp):
        ref = _cycle_reference(stroke, cycle, depth, drag, None, scale, t0, dist.profile)
        sampled_soil = SoilParams(
            stiffness=soil.stiffness * k,
            damping=soil.damping * c,
            cutting_linear=soil.cutting_linear * cut,
            cutting_quadratic=soil.cutting_quadratic * cut,
            cutting_velocity=soil.cutting_velocity,
        )
        return Task(ref, _soil_load(ref, sampled_soil, cycle.direction, ramp))

    names = (
        "depth", "drag", "time_scale", "start_time", "stiffness", "damping", "cutting",
        "ramp_time",
    )  # fmt: skip
    return jax.vmap(build)(*(draw(name) for name in names))


def sample_tasks(
    key: PRNGKeyArray,
    nominal_plant: PlantParams,
    n: int,
    distribution: TaskDistribution | str | Path = "paper",
    duration: float = 20.0,
    period: float = 0.002,
) -> Task:
    """Draw ``n`` tasks for ``nominal_plant`` (its stroke) as one batched :class:`Task`.

    ``distribution``: a :class:`TaskDistribution`, a kind name (its shipped default) or a
    TOML file. Seeded and reproducible (one stream per quantity, module docstring); the float
    dtype is that of ``nominal_plant.stroke``. Every array leaf has leading axis ``n`` and the
    static structure is the same for all samples (point-to-point: a fixed number of moves,
    ``moves`` or, if 0, as many as fill ``duration``), so the result vmaps. Each task is
    checked with :func:`~jaxhydro.loop.check_reference` over ``[0, duration]`` at every ``period``
    (``ValueError`` naming the sample, time and value if it leaves the stroke).
    """
    if not isinstance(distribution, TaskDistribution):
        distribution = load_task_distribution(distribution)
    if isinstance(n, bool) or not (isinstance(n, (int, np.integer)) and n >= 1):
        raise ValueError(f"sample_tasks: n must be an integer >= 1, got {n!r}")
    if not (isinstance(duration, (int, float)) and math.isfinite(duration) and duration > 0):
        raise ValueError(f"sample_tasks: duration must be a finite number > 0 s, got {duration!r}")
    n = int(n)
    if np.ndim(nominal_plant.stroke) != 0:
        raise ValueError("sample_tasks: nominal_plant must be one (unbatched) plant")
    stroke = jnp.asarray(nominal_plant.stroke)
    dtype = jnp.result_type(stroke, float)
    stroke = stroke.astype(dtype)
    d = distribution
    if d.kind == "paper":
        task = _draw_paper(key, stroke, n=n, dist=d)
    elif d.kind == "point_to_point":
        task = _draw_point_to_point(key, stroke, n=n, m=_auto_moves(d, duration), dist=d)
    else:
        soil = jax.tree.map(lambda x: jnp.asarray(x, dtype), _as_soil(d.soil))
        task = _draw_digging(key, stroke, soil, n=n, dist=d, cycle=DIGGING_CYCLES[d.axis])
    try:
        check_reference(task.reference, stroke, duration, period)
    except ValueError as err:
        raise ValueError(f"sample_tasks ({d.kind}): {err}") from None
    return task


__all__ = [
    "Task",
    "TaskDistribution",
    "Sampled",
    "KINDS",
    "paper_task",
    "point_to_point_task",
    "digging_task",
    "sample_tasks",
    "load_task_distribution",
    "default_task_distribution",
    "task_distribution_from_dict",
]

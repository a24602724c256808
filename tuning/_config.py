"""Configuration of a tuning run: defaults, TOML file (``--config``), CLI overrides.

A config file is TOML with a ``[tuning]`` table of the top-level fields of
:class:`TuningConfig` and a sub-table per group (``[tuning.budget]``, ``[tuning.optimiser]``,
``[tuning.barrier]``, ``[tuning.validation]``, ``[tuning.cmaes]``,
``[tuning.report]``: the fields of :mod:`tuning._config_groups`), plus optional sub-tables
``[tuning.loss]`` (fields of :class:`jaxhydro.LossConfig`), ``[tuning.bounds]``
(``K = [0.1, 10.0]``: ratios to the design gain) and ``[tuning.uncertainty]`` (an uncertainty
table as in ``jaxhydro/data/uncertainty_default.toml``; default: the axis's default box)::

    [tuning]
    trainable = ["K", "phi", "k_p", "k_v", "L1", "L2", "M", "gamma"]

    [tuning.budget]
    steps = 200

    [tuning.optimiser]
    learning_rate = 0.05

    [tuning.loss]
    cvar_weight = 2.0

A grouped field may also stand in ``[tuning]`` itself by its name (``steps = 200``: the names
are unique across the groups). Unknown keys raise ``ValueError`` naming them; a removed option
(:data:`tuning._config_groups.REMOVED_FIELDS`) says so.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import jaxhydro as jh
from jaxhydro.io._files import read_toml

from ._config_checks import check_config
from ._config_groups import (
    FIELD_GROUP,
    GROUPS,
    REMOVED_FIELDS,
    REMOVED_GROUPS,
    BarrierConfig,
    BudgetConfig,
    CmaesConfig,
    OptimiserConfig,
    ReportConfig,
    ValidationConfig,
)
from ._gains import DEFAULT_TRAINABLE


@dataclasses.dataclass(frozen=True)
class TuningConfig:
    """Everything that determines a tuning run's result (same config + seed = same result):
    the run's axis, task, method, precision and gains, and one group of settings per concern
    (:mod:`tuning._config_groups`).

    The defaults are sized so that ``python -m tuning.optimize --axis bucket`` finishes in a
    few minutes on a 2-core CPU. Field checks raise ``ValueError("tuning.<field>: ...")``
    (top level and across groups: :func:`tuning._config_checks.check_config`) or
    ``ValueError("tuning.<group>.<field>: ...")`` (the group's own check, on construction).
    :meth:`replace` also takes a group's fields by name (``config.replace(steps=6)``).
    """

    axis: str = "bucket"  # a shipped axis, or the path of an axis TOML (--axis-file)
    # Task of every training and validation scenario: "paper" (the Section V sinusoid, no
    # load), a kind of jaxhydro's task distributions ("point_to_point", "digging": sampled
    # per plant, jaxhydro/data/tasks_default.toml) or the path of a task-distribution TOML.
    # Validation tasks are held out too (drawn from the validation seed).
    task: str = "paper"
    method: str = "adam"  # "adam" (gradient descent) or "cmaes" (gradient-free baseline)
    # Training pool and minibatches; validation uses seed + budget.val_seed_offset (>= 0).
    seed: int = 0
    dtype: str = "float64"  # "float64" or "float32"; see docs/design.md, Gradient precision.
    gradient_mode: str = "reverse"  # "reverse" (checkpointed scan) or "forward" (jvp per gain)
    trainable: tuple[str, ...] = DEFAULT_TRAINABLE
    bounds: tuple[tuple[str, float, float], ...] = ()  # (gain, lower, upper) ratio overrides
    loss: tuple[tuple[str, float], ...] = ()  # LossConfig field overrides
    uncertainty: tuple = ()  # frozen copy of an uncertainty table; () = the axis default
    # The groups (each checks its own fields).
    budget: BudgetConfig = dataclasses.field(default_factory=BudgetConfig)
    optimiser: OptimiserConfig = dataclasses.field(default_factory=OptimiserConfig)
    barrier: BarrierConfig = dataclasses.field(default_factory=BarrierConfig)
    validation: ValidationConfig = dataclasses.field(default_factory=ValidationConfig)
    cmaes: CmaesConfig = dataclasses.field(default_factory=CmaesConfig)
    report: ReportConfig = dataclasses.field(default_factory=ReportConfig)

    def __post_init__(self):
        # Lists (as a user writes them) become tuples: the config is hashable (make_setup's
        # cache) and compares equal however it was built.
        for name in ("trainable", "bounds", "loss"):
            value = getattr(self, name)
            if isinstance(value, list):
                value = tuple(tuple(v) if isinstance(v, list) else v for v in value)
                object.__setattr__(self, name, value)
        for name, cls in GROUPS.items():
            if not isinstance(getattr(self, name), cls):
                raise ValueError(
                    f"tuning.{name}: must be a {cls.__name__}, got {getattr(self, name)!r}"
                )
        check_config(self)

    def memory_bytes(self) -> int:
        """Rough peak memory [bytes] of the run: the reverse-mode gradient of one minibatch
        (checkpointed scan: about 64 values per control step and plant kept for the backward
        pass), or a CMA-ES generation's forward runs, and the validation sweep."""
        from jaxhydro.io._cli import sweep_memory_bytes

        budget, cmaes = self.budget, self.cmaes
        itemsize = 4 if self.dtype == "float32" else 8
        period = jh.SimulationOptions().control_period
        train_steps = int(math.ceil(budget.train_duration_s / period))
        val_steps = int(math.ceil(self.validation.val_duration_s / period))
        adam_plants = max(budget.batch, budget.early_batch)
        plants = adam_plants if self.method == "adam" else cmaes.cmaes_popsize * cmaes.cmaes_batch
        gradient = plants * train_steps * 64 * itemsize if self.method == "adam" else 0
        return gradient + sweep_memory_bytes(budget.samples_val, val_steps, itemsize)

    # -- derived objects ------------------------------------------------------------------

    def loss_config(self) -> jh.LossConfig:
        fields = {f.name for f in dataclasses.fields(jh.LossConfig)}
        kwargs = {}
        for name, value in self.loss:
            if name not in fields:
                raise ValueError(
                    f"tuning.loss: unknown field {name!r}; choose from {', '.join(sorted(fields))}"
                )
            kwargs[name] = float(value)
        return jh.LossConfig(**kwargs)

    def gain_bounds(self) -> dict[str, tuple[float, float]]:
        out = {}
        for name, lo, hi in self.bounds:
            if name not in jh.control.GAIN_NAMES and not any(
                g.startswith(name + "_") for g in jh.control.GAIN_NAMES
            ):
                raise ValueError(
                    f"tuning.bounds: unknown gain {name!r}; "
                    f"choose from {', '.join(jh.control.GAIN_NAMES)}"
                )
            out[name] = (float(lo), float(hi))
        return out

    def uncertainty_model(self) -> jh.UncertaintyModel:
        if not self.uncertainty:
            # The default box is relative, the same for every axis (also for an axis file).
            return jh.default_uncertainty(self.axis if self.axis in jh.AXES else "bucket")
        return jh.batch.uncertainty_from_dict(_thaw(self.uncertainty), "tuning.uncertainty")

    def task_distribution(self):
        """The task distribution of the scenarios, or ``None`` for the paper's task."""
        if self.task == "paper":
            return None
        if self.task not in ("point_to_point", "digging") and not Path(self.task).is_file():
            raise ValueError(
                f"unknown task {self.task!r}; choose paper, point_to_point, digging or a file"
            )
        axis = self.axis if self.axis in jh.AXES else "bucket"
        return jh.load_task_distribution(self.task, axis=axis)

    def validates_at(self, step: int) -> bool:
        """Whether the Adam run takes a learning-curve point after ``step`` steps (besides
        step 0 and the last step, which are always validated on the whole set)."""
        if not 1 <= step < self.budget.steps:
            return False
        v = self.validation
        return step in v.val_steps if v.val_steps else step % v.val_every == 0

    def train_options(self) -> jh.SimulationOptions:
        # Substeps in a loop, not unrolled (same arithmetic; SimulationOptions.unroll_substeps).
        # See docs/design.md, Training substeps.
        return jh.SimulationOptions(
            duration=float(self.budget.train_duration_s),
            metric_start=float(self.budget.train_metric_start_s),
            substeps=int(self.budget.train_substeps),
            unroll_substeps=False,
        )

    def val_options(self) -> jh.SimulationOptions:
        v = self.validation
        return jh.SimulationOptions(
            duration=float(v.val_duration_s), metric_start=float(v.val_metric_start_s)
        )

    def to_dict(self) -> dict[str, Any]:
        """The config as plain JSON-able values, nested as a config file is: the top-level
        fields, then a table per group (:func:`config_from_dict` reads it back)."""
        out: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            out[f.name] = dataclasses.asdict(value) if f.name in GROUPS else value
        out["trainable"] = list(self.trainable)
        out["bounds"] = {name: [lo, hi] for name, lo, hi in self.bounds}
        out["loss"] = dict(self.loss)
        out["uncertainty"] = _thaw(self.uncertainty) if self.uncertainty else None
        out["validation"]["val_steps"] = list(self.validation.val_steps)
        return out

    def replace(self, **changes) -> TuningConfig:
        """A copy with ``changes``: top-level fields, whole groups (``budget=BudgetConfig(...)``)
        or a group's fields by their names (``steps=6``; those of one group are applied
        together, on top of that group as given here or as it is). Raises ``ValueError`` for
        an unknown or removed name, or from the checks of the result."""
        _check_removed(changes)
        top: dict[str, Any] = {}
        grouped: dict[str, dict[str, Any]] = {}
        for key, value in changes.items():
            if key in _TOP_FIELDS:
                top[key] = value
            elif key in FIELD_GROUP:
                grouped.setdefault(FIELD_GROUP[key], {})[key] = value
            else:
                raise ValueError(f"tuning: unknown field {key!r}; choose from {_choices()}")
        for group, fields in grouped.items():
            top[group] = dataclasses.replace(top.get(group, getattr(self, group)), **fields)
        return dataclasses.replace(self, **top)


_TOP_FIELDS = {f.name for f in dataclasses.fields(TuningConfig)}


def _choices() -> str:
    """The names a ``[tuning]`` table (or :meth:`TuningConfig.replace`) takes."""
    return ", ".join(sorted(_TOP_FIELDS | set(FIELD_GROUP)))


def dotted(name: str) -> str:
    """A field's full name: ``budget.steps`` for ``steps``, ``axis`` for ``axis``."""
    return f"{FIELD_GROUP[name]}.{name}" if name in FIELD_GROUP else name


def flat_fields(table: dict[str, Any]) -> dict[str, Any]:
    """A config's plain form (:meth:`TuningConfig.to_dict`, or a flat one as runs saved before
    the groups) keyed by field name: the groups' tables (and those of removed groups) merged
    into the top level."""
    out = {}
    for key, value in table.items():
        if (key in GROUPS or key in REMOVED_GROUPS) and isinstance(value, dict):
            out.update(value)
        else:
            out[key] = value
    return out


def field_defaults() -> dict[str, Any]:
    """Every field's default by name (a group's fields by theirs), read from the class
    definitions: no config is built (building one checks it, which starts JAX's backend)."""
    out = {}
    for f in dataclasses.fields(TuningConfig):
        if f.name in GROUPS:
            out.update({g.name: g.default for g in dataclasses.fields(GROUPS[f.name])})
        else:
            out[f.name] = f.default
    return out


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _freeze(value):
    if isinstance(value, dict):
        return tuple((k, _freeze(v)) for k, v in sorted(value.items()))
    if isinstance(value, list):
        return ("__list__", tuple(_freeze(v) for v in value))
    return value


def _thaw(value):
    if isinstance(value, tuple) and len(value) == 2 and value[0] == "__list__":
        return [_thaw(v) for v in value[1]]
    if isinstance(value, tuple):
        return {k: _thaw(v) for k, v in value}
    return value


def _gather(table: dict[str, Any]) -> dict[str, Any]:
    """The ``[tuning]`` table's values by field name: top-level keys, a group's table's keys
    and a group's fields given at the top level by name. Raises ``ValueError`` for an unknown
    key, a group that is not a table, or a field given twice."""
    _check_removed(table)
    unknown = [k for k in table if k not in _TOP_FIELDS and k not in FIELD_GROUP]
    if unknown:
        raise ValueError(f"tuning: unknown field(s) {', '.join(unknown)}; choose from {_choices()}")
    values: dict[str, Any] = {}
    for key, value in table.items():
        if key not in GROUPS:
            values[key] = value
            continue
        if not isinstance(value, dict):
            raise ValueError(f"tuning.{key}: must be a table of {GROUPS[key].__name__} fields")
        names = [f.name for f in dataclasses.fields(GROUPS[key])]
        unknown = [k for k in value if k not in names]
        if unknown:
            raise ValueError(
                f"tuning.{key}: unknown field(s) {', '.join(unknown)}; "
                f"choose from {', '.join(names)}"
            )
        for name, v in value.items():
            if name in table:
                raise ValueError(f"tuning.{key}.{name}: given twice ([tuning] {name} too)")
            values[name] = v
    return values


def _check_removed(table: dict[str, Any]) -> None:
    """``ValueError`` naming the first removed option (:data:`REMOVED_FIELDS`,
    :data:`REMOVED_GROUPS`) that ``table`` (a ``[tuning]`` table) gives, at the top level or in
    a group's table."""
    keys = list(table)
    for group, value in table.items():
        if isinstance(value, dict) and (group in GROUPS or group in REMOVED_GROUPS):
            keys += [f"{group}.{k}" for k in value]
    for key in keys:
        name = key.rsplit(".", 1)[-1]
        if key in REMOVED_GROUPS or name in REMOVED_FIELDS:
            raise ValueError(
                f"tuning.{key}: this option was removed (it was off by default; docs/design.md, "
                "Removed options); delete it from the config"
            )


def _converted(key: str, value, base: TuningConfig):
    """A ``[tuning]`` value as the field ``key`` holds it; ``ValueError`` naming the field
    for a value of the wrong kind."""
    name = f"tuning.{dotted(key)}"
    if key == "val_steps":
        if not isinstance(value, list):
            raise ValueError(f"{name}: must be a list of steps")
        return tuple(value)
    if key == "trainable":
        if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
            raise ValueError(f"{name}: must be a list of gain names")
        return tuple(value)
    if key == "bounds":
        if not isinstance(value, dict):
            raise ValueError(f"{name}: must be a table of gain = [lower, upper]")
        items = []
        for gain, pair in value.items():
            if not (isinstance(pair, list) and len(pair) == 2 and all(_is_number(v) for v in pair)):
                raise ValueError(
                    f"{name}.{gain}: must be [lower, upper], two numbers (ratios to "
                    f"the design gain), got {pair!r}"
                )
            items.append((gain, float(pair[0]), float(pair[1])))
        return tuple(sorted(items))
    if key == "loss":
        if not isinstance(value, dict):
            raise ValueError(f"{name}: must be a table of LossConfig fields")
        for field, v in value.items():
            if not _is_number(v):
                raise ValueError(f"{name}.{field}: must be a number, got {v!r}")
        return tuple(sorted(value.items()))
    if key == "uncertainty":
        if not isinstance(value, dict):
            raise ValueError(f"{name}: must be a table of quantities")
        return _freeze(value)
    holder = getattr(base, FIELD_GROUP[key]) if key in FIELD_GROUP else base
    expected = type(getattr(holder, key))
    if expected is float and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if not isinstance(value, expected) or isinstance(value, bool) != (expected is bool):
        raise ValueError(f"{name}: expected {expected.__name__}, got {value!r}")
    return value


def config_from_dict(table: dict[str, Any], base: TuningConfig | None = None) -> TuningConfig:
    """Apply a ``[tuning]`` table (module docstring: top-level keys, a table per group, or a
    group's fields by name) on top of ``base`` (default: defaults). Raises ``ValueError``
    naming the field (``tuning.<field>`` or ``tuning.<group>.<field>``)."""
    base = TuningConfig() if base is None else base
    if not isinstance(table, dict):
        raise ValueError("tuning: expected a table")
    values = _gather(table)
    return base.replace(**{key: _converted(key, v, base) for key, v in values.items()})


def load_config(path: str | Path, base: TuningConfig | None = None) -> TuningConfig:
    """Read a TOML config file (module docstring)."""
    path = Path(path)
    data = read_toml(path, "config file")
    if "tuning" not in data and "uncertainty" in data:
        # A plain uncertainty file (jaxhydro.load_uncertainty's format): the tuning box.
        jh.load_uncertainty(path)  # ValueError naming the file, quantity and field
        data = {"tuning": {"uncertainty": data["uncertainty"]}}
    unknown = [k for k in data if k != "tuning"]
    if unknown:
        raise ValueError(f"{path}: unknown top-level table(s) {', '.join(unknown)}")
    try:
        return config_from_dict(data.get("tuning", {}), base)
    except ValueError as err:
        raise ValueError(f"{path}: {err}") from None

"""Configuration of a tuning run: defaults, TOML file (``--config``), CLI overrides.

A config file is TOML with a ``[tuning]`` table of the fields of :class:`TuningConfig`, plus
optional sub-tables ``[tuning.loss]`` (fields of :class:`jaxhydro.LossConfig`),
``[tuning.bounds]`` (``K = [0.1, 10.0]``: ratios to the design gain) and
``[tuning.uncertainty]`` (an uncertainty table as in ``jaxhydro/data/uncertainty_default.toml``;
default: the axis's default box)::

    [tuning]
    steps = 200
    learning_rate = 0.05
    trainable = ["K", "phi", "k_p", "k_v", "L1", "L2", "M", "gamma"]

    [tuning.loss]
    cvar_weight = 2.0

Unknown keys raise ``ValueError`` naming them.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import jaxhydro as jh
from jaxhydro.io._files import read_toml

from ._config_checks import check_config
from ._gains import DEFAULT_TRAINABLE


@dataclasses.dataclass(frozen=True)
class TuningConfig:
    """Everything that determines a tuning run's result (same config + seed = same result).

    The defaults are sized so that ``python -m tuning.optimize --axis bucket`` finishes in a
    few minutes on a 2-core CPU. Field checks raise ``ValueError("tuning.<field>: ...")``
    (:func:`tuning._config_checks.check_config`).
    """

    axis: str = "bucket"  # a shipped axis, or the path of an axis TOML (--axis-file)
    # Task of every training and validation scenario: "paper" (the Section V sinusoid, no
    # load), a kind of jaxhydro's task distributions ("point_to_point", "digging": sampled
    # per plant, jaxhydro/data/tasks_default.toml) or the path of a task-distribution TOML.
    # Validation tasks are held out too (drawn from the validation seed).
    task: str = "paper"
    method: str = "adam"  # "adam" (gradient descent) or "cmaes" (gradient-free baseline)
    # Optimiser steps (early phase included) and plants per step: 30 x 8 + 105 x 16 = 1920
    # simulated trajectories (CMA-ES gets as many). See docs/design.md, Step budget.
    steps: int = 135
    batch: int = 16  # training plants per step (minibatch)
    # Early phase (Adam): the first early_steps steps take minibatches of early_batch plants
    # (0: off). See docs/design.md, Early phase.
    early_batch: int = 8
    early_steps: int = 30
    samples_train: int = 2048  # training pool the minibatches are drawn from
    samples_val: int = 4096  # held-out validation plants (another seed)
    # Edge-weighted training pool (0: off): this share of the pool's plants (chosen at random)
    # has its box coordinates z in [0, 1] of every uncertain quantity pushed towards the box's
    # faces, z' = 1/2 + sign(d) |d|^edge_exponent / 2 with d = 2 z - 1 (exponent 1:
    # unchanged); the validation plants stay as the box's own distribution
    # (tuning._setup.edge_weighted). See docs/design.md, Edge-weighted pool.
    edge_fraction: float = 0.0
    edge_exponent: float = 0.25
    seed: int = 0  # training pool and minibatches; validation uses seed + val_seed_offset
    val_seed_offset: int = 1_000_003
    dtype: str = "float64"  # "float64" or "float32"; see docs/design.md, Gradient precision.
    # Training horizon [s]: the whole 20 s task. See docs/design.md, Training horizon.
    train_duration_s: float = 20.0
    # RK4 substeps per control period of the training simulations (the library's default,
    # as in validation). See docs/design.md, Training substeps.
    train_substeps: int = 6
    train_metric_start_s: float = 1.0  # [s] metrics are scored from this time on
    val_duration_s: float = 20.0  # [s] validation runs the full task
    val_metric_start_s: float = 1.0  # [s]
    # Learning curve: every val_every steps the gains are validated on the first
    # val_curve_samples plants of the validation set (0 or more than samples_val: all of
    # them); the design gains (step 0) and the result are validated on the whole set, and
    # their curve points are taken from the same sweep. The curve is what `tuning.compare`
    # reads (trajectories to reach a loss); the headline numbers come from the whole set.
    # See docs/design.md, Learning-curve sample.
    val_every: int = 10
    # The Adam run's curve points (steps; 0 and the last step are always validated): dense
    # early, where the loss falls fastest, sparse later; () = every val_every steps. CMA-ES
    # validates every val_every x batch trajectories. With the default early phase: 80, 160,
    # 240 trajectories at steps 10, 20, 30, then every 80 to 640 and every 320.
    val_steps: tuple[int, ...] = (10, 20, 30, 35, 40, 45, 50, 55, 75, 95, 115)
    val_curve_samples: int = 512
    checkpoint_every: int = 10
    # Pool monitor (run_adam): robust loss of the whole training pool every monitor_every
    # steps; a step that raises it above reject_factor x the best is undone (lr halved), and
    # the result is the point with the best pool loss.
    monitor_every: int = 0  # 0: no pool monitor
    monitor_samples: int = 0  # plants of the pool the monitor evaluates (0: the whole pool)
    reject_factor: float = 2.0
    # Optimiser (Adam on the log-gains).
    # Peak learning rate, in log-gain units per step (0.08: 8 % relative change). See
    # docs/design.md, Learning rate.
    learning_rate: float = 0.08
    warmup_steps: int = 10  # linear warm-up steps (80 trajectories with the early phase)
    final_lr_fraction: float = 0.1  # cosine decay to this fraction of the peak
    clip_norm: float = 1.0  # global-norm gradient clipping before Adam
    # Iterate averaging (Polyak-Ruppert, exponential): the gains validated and returned are
    # the bias-corrected exponential moving average of Adam's iterates (log-gains) with this
    # decay per step, in [0, 1); 0: the last iterate. See docs/design.md, Iterate averaging.
    average_decay: float = 0.0
    # Adam's first-moment (momentum) decay, in [0, 1). See docs/design.md, Adam momentum.
    adam_b1: float = 0.7
    # Adam's second-moment decay, in [0, 1). See docs/design.md, Adam second moment.
    adam_b2: float = 0.999
    # Per-plant gradient outliers: each plant's gradient is scaled to at most this many times
    # the batch's median per-plant gradient norm (0: off); see tuning._gradients.clip_outliers.
    outlier_factor: float = 5.0
    # Trust region: the largest change of any log-gain in one step (0: no cap).
    max_step: float = 0.0
    # Paired acceptance test (0: off; reverse mode): consecutive minibatches share half their
    # plants, so each shared plant's cost is known before and after each step at no extra
    # simulation (same plant, same noise: only the gains differ). A step that raised any shared
    # plant's cost above accept_factor x its value before (costs below accept_floor count as
    # accept_floor) is undone (parameters and Adam moments), the step size is halved and
    # recovers by accept_recovery per accepted step. See docs/design.md, Paired acceptance test.
    accept_factor: float = 2.0
    accept_recovery: float = 1.1
    accept_floor: float = 0.1  # costs below this count as this in the per-plant ratio
    # Stability barrier on the design rules' margins (0: off); see StabilityBarrier.
    barrier_weight: float = 10.0
    barrier_onset: float = 0.7
    # Adam only: after each step, move the gains to the closest point where no barrier ratio
    # exceeds the onset (Objective.project_onto_barrier) instead of letting the penalty push
    # them back (False: off). See docs/design.md, Barrier projection.
    barrier_projection: bool = False
    # Adam only (0: off): the penalty's gradient is kept out of the gradient clipping and
    # Adam's moments; instead each step, after Adam's, moves the gains this fraction (0, 1] of
    # the way to the closest point where no barrier ratio exceeds the onset
    # (Objective.project_onto_barrier, reference None). The gains settle past the onset where
    # Adam's push and this pull balance (about learning_rate x (1 - barrier_step) /
    # barrier_step in log-gains); 1 is barrier_projection. See docs/design.md, Barrier step.
    barrier_step: float = 0.0
    # Position-loop damping edge of the barrier at the box's heaviest plant (0: no damping
    # margin); see StabilityBarrier.
    barrier_edge_damping: float = 0.25
    # Modal-damping margin of the barrier: the linearised loop's smallest damping ratio at the
    # box's heavy, fast-valve, soft-oil corner, onset at 0.3 x this, full weight at 0 (0: off);
    # see StabilityBarrier.
    barrier_modal_scale: float = 0.1
    # Second modal-damping margin, at the box's light, slow-valve, soft-oil corner: onset at
    # 0.3 x this (0: off); see StabilityBarrier.
    barrier_light_modal_scale: float = 0.25
    # Sliding-demand penalty (0: off): each training sample's cost gains
    # sliding_weight * relu(D/K - sliding_onset)^2, D the eq. 19 gain its own trajectory asks
    # for (jaxhydro.loop.SlidingGainDemand); see SlidingBarrier.
    sliding_weight: float = 1.0
    sliding_onset: float = 1.0
    # Adversarial training: every adversarial_every steps (0: never), a worst-case search
    # (jaxhydro.worst_case) from adversarial_starts random plants of the pool, for
    # adversarial_steps ascent steps, adds its adversarial_keep worst plants to the pool.
    adversarial_every: int = 0
    adversarial_starts: int = 8
    adversarial_steps: int = 10
    adversarial_keep: int = 4
    # Tuned gains worse than the design gains (validation CVaR90, validation max, worst-case
    # search) make the CLI exit with code 3; the worst-case check searches from this many
    # starts (0: no worst-case check).
    check_worst_case_starts: int = 8
    check_worst_case_steps: int = 10
    gradient_mode: str = "reverse"  # "reverse" (checkpointed scan) or "forward" (jvp per gain)
    trainable: tuple[str, ...] = DEFAULT_TRAINABLE
    bounds: tuple[tuple[str, float, float], ...] = ()  # (gain, lower, upper) ratio overrides
    loss: tuple[tuple[str, float], ...] = ()  # LossConfig field overrides
    uncertainty: tuple = ()  # frozen copy of an uncertainty table; () = the axis default
    # CMA-ES baseline (pycma).
    cmaes_sigma0: float = 0.5  # initial step size in log-gain units
    cmaes_popsize: int = 8
    cmaes_batch: int = 16  # plants per candidate evaluation
    # Report.
    report_sliding_samples: int = 16  # validation plants whose trajectories check eq. 19
    saturation_limit_increase: float = 0.01  # allowed rise of the mean saturated share
    chattering_limit_ratio: float = 1.25  # allowed ratio of p95 control total variation

    def __post_init__(self):
        # Lists (as a user writes them) become tuples: the config is hashable (make_setup's
        # cache) and compares equal however it was built.
        for name in ("trainable", "bounds", "loss", "val_steps"):
            value = getattr(self, name)
            if isinstance(value, list):
                value = tuple(tuple(v) if isinstance(v, list) else v for v in value)
                object.__setattr__(self, name, value)

        check_config(self)

    def memory_bytes(self) -> int:
        """Rough peak memory [bytes] of the run: the reverse-mode gradient of one minibatch
        (checkpointed scan: about 64 values per control step and plant kept for the backward
        pass), or a CMA-ES generation's forward runs, and the validation sweep."""
        from jaxhydro.io._cli import sweep_memory_bytes

        itemsize = 4 if self.dtype == "float32" else 8
        period = jh.SimulationOptions().control_period
        train_steps = int(math.ceil(self.train_duration_s / period))
        val_steps = int(math.ceil(self.val_duration_s / period))
        adam_plants = max(self.batch, self.early_batch)
        plants = adam_plants if self.method == "adam" else self.cmaes_popsize * self.cmaes_batch
        gradient = plants * train_steps * 64 * itemsize if self.method == "adam" else 0
        return gradient + sweep_memory_bytes(self.samples_val, val_steps, itemsize)

    def batch_at(self, step: int) -> int:
        """Plants in the minibatch of Adam step ``step`` (0-based)."""
        return self.early_batch if step < self.early_steps else self.batch

    @property
    def train_trajectories(self) -> int:
        """Adam's minibatch trajectories over the whole run (CMA-ES gets as many)."""
        return self.early_steps * self.early_batch + (self.steps - self.early_steps) * self.batch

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
        if not 1 <= step < self.steps:
            return False
        return step in self.val_steps if self.val_steps else step % self.val_every == 0

    def train_options(self) -> jh.SimulationOptions:
        # Substeps in a loop, not unrolled (same arithmetic; SimulationOptions.unroll_substeps).
        # See docs/design.md, Training substeps.
        return jh.SimulationOptions(
            duration=float(self.train_duration_s),
            metric_start=float(self.train_metric_start_s),
            substeps=int(self.train_substeps),
            unroll_substeps=False,
        )

    def val_options(self) -> jh.SimulationOptions:
        return jh.SimulationOptions(
            duration=float(self.val_duration_s), metric_start=float(self.val_metric_start_s)
        )

    def to_dict(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        out["trainable"] = list(self.trainable)
        out["bounds"] = {name: [lo, hi] for name, lo, hi in self.bounds}
        out["loss"] = dict(self.loss)
        out["uncertainty"] = _thaw(self.uncertainty) if self.uncertainty else None
        return out

    def replace(self, **changes) -> TuningConfig:
        return dataclasses.replace(self, **changes)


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


_FIELDS = {f.name for f in dataclasses.fields(TuningConfig)}


def config_from_dict(table: dict[str, Any], base: TuningConfig | None = None) -> TuningConfig:
    """Apply a ``[tuning]`` table (module docstring) on top of ``base`` (default: defaults)."""
    base = TuningConfig() if base is None else base
    if not isinstance(table, dict):
        raise ValueError("tuning: expected a table")
    unknown = [k for k in table if k not in _FIELDS]
    if unknown:
        raise ValueError(
            f"tuning: unknown field(s) {', '.join(unknown)}; "
            f"choose from {', '.join(sorted(_FIELDS))}"
        )
    changes: dict[str, Any] = {}
    for key, value in table.items():
        if key == "val_steps":
            if not isinstance(value, list):
                raise ValueError("tuning.val_steps: must be a list of steps")
            changes[key] = tuple(value)
        elif key == "trainable":
            if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
                raise ValueError("tuning.trainable: must be a list of gain names")
            changes[key] = tuple(value)
        elif key == "bounds":
            if not isinstance(value, dict):
                raise ValueError("tuning.bounds: must be a table of gain = [lower, upper]")
            items = []
            for name, pair in value.items():
                if not (
                    isinstance(pair, list) and len(pair) == 2 and all(_is_number(v) for v in pair)
                ):
                    raise ValueError(
                        f"tuning.bounds.{name}: must be [lower, upper], two numbers (ratios to "
                        f"the design gain), got {pair!r}"
                    )
                items.append((name, float(pair[0]), float(pair[1])))
            changes[key] = tuple(sorted(items))
        elif key == "loss":
            if not isinstance(value, dict):
                raise ValueError("tuning.loss: must be a table of LossConfig fields")
            for name, v in value.items():
                if not _is_number(v):
                    raise ValueError(f"tuning.loss.{name}: must be a number, got {v!r}")
            changes[key] = tuple(sorted(value.items()))
        elif key == "uncertainty":
            if not isinstance(value, dict):
                raise ValueError("tuning.uncertainty: must be a table of quantities")
            changes[key] = _freeze(value)
        else:
            expected = type(getattr(base, key))
            if expected is float and isinstance(value, int) and not isinstance(value, bool):
                value = float(value)
            if not isinstance(value, expected) or isinstance(value, bool) != (expected is bool):
                raise ValueError(f"tuning.{key}: expected {expected.__name__}, got {value!r}")
            changes[key] = value
    return dataclasses.replace(base, **changes)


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

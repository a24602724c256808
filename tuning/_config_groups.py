"""The groups of a :class:`~tuning.TuningConfig` (``[tuning.<group>]`` in a config file), each
checking its own fields: ``ValueError("tuning.<group>.<field>: ...")`` on construction.

Field names are unique across the groups (and the top level), so a flat name such as
``steps`` identifies its field (``budget.steps``): :func:`tuning.config_from_dict` and
:meth:`tuning.TuningConfig.replace` accept it.
"""

from __future__ import annotations

import dataclasses

from ._config_checks import (
    check_decays,
    check_integers,
    check_nonnegative,
    check_positive,
    check_start_before,
    check_unit_interval,
    fail,
    is_number,
)


@dataclasses.dataclass(frozen=True)
class BudgetConfig:
    """The training budget (``[tuning.budget]``): steps, minibatches, the training pool, the
    validation set's size and seed offset, the training simulations.

    Raises ``ValueError("tuning.budget.<field>: ...")`` for a field out of range or of the wrong
    type, and for an early phase that is half off, not shorter than the run, or a minibatch
    larger than the pool.
    """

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
    val_seed_offset: int = 1_000_003  # validation uses seed + val_seed_offset (nonzero)
    # Training horizon [s]: the whole 20 s task. See docs/design.md, Training horizon.
    train_duration_s: float = 20.0
    # RK4 substeps per control period of the training simulations (the library's default,
    # as in validation). See docs/design.md, Training substeps.
    train_substeps: int = 6
    train_metric_start_s: float = 1.0  # [s] metrics are scored from this time on

    def __post_init__(self):
        check_integers("budget", self, ("steps", "batch", "samples_train", "samples_val"), 1)
        if self.batch > self.samples_train:
            fail("budget.batch", f"({self.batch}) exceeds samples_train ({self.samples_train})")
        check_integers("budget", self, ("val_seed_offset", "early_batch", "early_steps"), 0)
        if self.val_seed_offset == 0:
            fail("budget.val_seed_offset", "must be nonzero (validation needs another seed)")
        check_integers("budget", self, ("train_substeps",), 1)
        check_positive("budget", self, ("train_duration_s",))
        if bool(self.early_batch) != bool(self.early_steps):
            fail("budget.early_steps", "early_batch and early_steps are both 0 (off) or both >= 1")
        if self.early_steps >= self.steps:
            fail(
                "budget.early_steps",
                f"({self.early_steps}) must be less than steps ({self.steps}); shorten the "
                "early phase or turn it off (early_steps = early_batch = 0; the CLI's "
                "--early-steps 0)",
            )
        if self.early_batch > self.samples_train:
            fail(
                "budget.early_batch",
                f"({self.early_batch}) exceeds samples_train ({self.samples_train})",
            )
        start, duration = self.train_metric_start_s, self.train_duration_s
        check_start_before("budget", "train_metric_start_s", start, duration)

    def batch_at(self, step: int) -> int:
        """Plants in the minibatch of Adam step ``step`` (0-based)."""
        return self.early_batch if step < self.early_steps else self.batch

    @property
    def train_trajectories(self) -> int:
        """Adam's minibatch trajectories over the whole run (CMA-ES gets as many)."""
        return self.early_steps * self.early_batch + (self.steps - self.early_steps) * self.batch


@dataclasses.dataclass(frozen=True)
class OptimiserConfig:
    """Adam on the log-gains and its safeguards (``[tuning.optimiser]``): schedule, clipping,
    moments, per-plant outlier clipping and the paired acceptance test.

    Raises ``ValueError("tuning.optimiser.<field>: ...")`` for a field out of range or of the
    wrong type.
    """

    # Peak learning rate, in log-gain units per step (0.08: 8 % relative change). See
    # docs/design.md, Learning rate.
    learning_rate: float = 0.08
    warmup_steps: int = 10  # linear warm-up steps (80 trajectories with the early phase)
    final_lr_fraction: float = 0.1  # cosine decay to this fraction of the peak, in [0, 1]
    clip_norm: float = 1.0  # global-norm gradient clipping before Adam (> 0)
    # Adam's first-moment (momentum) decay, in [0, 1). See docs/design.md, Adam momentum.
    adam_b1: float = 0.7
    # Adam's second-moment decay, in [0, 1). See docs/design.md, Adam second moment.
    adam_b2: float = 0.999
    # Per-plant gradient outliers: each plant's gradient is scaled to at most this many times
    # the batch's median per-plant gradient norm (0: off); see tuning._gradients.clip_outliers.
    outlier_factor: float = 5.0
    # Paired acceptance test (0: off; reverse mode): consecutive minibatches share half their
    # plants, so each shared plant's cost is known before and after each step at no extra
    # simulation (same plant, same noise: only the gains differ). A step that raised any shared
    # plant's cost above accept_factor x its value before (costs below accept_floor count as
    # accept_floor) is undone (parameters and Adam moments), the step size is halved and
    # recovers by accept_recovery per accepted step. See docs/design.md, Paired acceptance test.
    accept_factor: float = 2.0  # 0 (off) or >= 1
    accept_recovery: float = 1.1  # >= 1
    accept_floor: float = 0.1  # costs below this count as this in the per-plant ratio

    def __post_init__(self):
        check_integers("optimiser", self, ("warmup_steps",), 0)
        check_positive("optimiser", self, ("learning_rate", "clip_norm"))
        check_decays("optimiser", self, ("adam_b1", "adam_b2"))
        names = ("outlier_factor", "accept_factor", "accept_floor")
        check_nonnegative("optimiser", self, names)
        if self.accept_factor and not self.accept_factor >= 1:
            fail(
                "optimiser.accept_factor",
                f"must be 0 (off) or a finite number >= 1, got {self.accept_factor!r}",
            )
        if not (is_number(self.accept_recovery) and self.accept_recovery >= 1):
            fail(
                "optimiser.accept_recovery", f"must be a number >= 1, got {self.accept_recovery!r}"
            )
        check_unit_interval("optimiser", self, ("final_lr_fraction",))


@dataclasses.dataclass(frozen=True)
class BarrierConfig:
    """The stability barrier on the design rules' margins and the sliding-demand penalty
    (``[tuning.barrier]``); see :class:`tuning.StabilityBarrier`.

    Raises ``ValueError("tuning.barrier.<field>: ...")`` for a field out of range or of the
    wrong type.
    """

    barrier_weight: float = 10.0  # weight of the barrier (0: off)
    barrier_onset: float = 0.7  # the barrier is zero inside this fraction of each edge, [0, 1]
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

    def __post_init__(self):
        names = (
            "barrier_weight",
            "barrier_edge_damping",
            "barrier_modal_scale",
            "barrier_light_modal_scale",
            "sliding_weight",
            "sliding_onset",
        )
        check_nonnegative("barrier", self, names)
        check_unit_interval("barrier", self, ("barrier_onset",))


@dataclasses.dataclass(frozen=True)
class ValidationConfig:
    """Validation on the held-out plants (``[tuning.validation]``): horizon, learning curve,
    checkpoints and the final worst-case check.

    Raises ``ValueError("tuning.validation.<field>: ...")`` for a field out of range or of the
    wrong type.
    """

    val_duration_s: float = 20.0  # [s] validation runs the full task
    val_metric_start_s: float = 1.0  # [s], in [0, val_duration_s)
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
    checkpoint_every: int = 10  # steps between checkpoints
    # Tuned gains worse than the design gains (validation CVaR90, validation max, worst-case
    # search) make the CLI exit with code 3; the worst-case check searches from this many
    # starts (0: no worst-case check).
    check_worst_case_starts: int = 8
    check_worst_case_steps: int = 10

    def __post_init__(self):
        if isinstance(self.val_steps, list):  # as a user writes it: hashable, compares equal
            object.__setattr__(self, "val_steps", tuple(self.val_steps))
        check_integers("validation", self, ("val_every", "checkpoint_every"), 1)
        names = ("val_curve_samples", "check_worst_case_starts", "check_worst_case_steps")
        check_integers("validation", self, names, 0)
        vs = self.val_steps
        if not (
            isinstance(vs, tuple)
            and all(isinstance(v, int) and not isinstance(v, bool) and v >= 1 for v in vs)
            and all(a < b for a, b in zip(vs, vs[1:], strict=False))
        ):
            fail("validation.val_steps", f"must be increasing integers >= 1 (steps), got {vs!r}")
        check_positive("validation", self, ("val_duration_s",))
        start, duration = self.val_metric_start_s, self.val_duration_s
        check_start_before("validation", "val_metric_start_s", start, duration)


@dataclasses.dataclass(frozen=True)
class CmaesConfig:
    """The CMA-ES baseline (pycma, ``[tuning.cmaes]``).

    Raises ``ValueError("tuning.cmaes.<field>: ...")`` for a field out of range or of the wrong
    type.
    """

    cmaes_sigma0: float = 0.5  # initial step size in log-gain units (> 0)
    cmaes_popsize: int = 8  # candidates per generation (>= 2)
    cmaes_batch: int = 16  # plants per candidate evaluation

    def __post_init__(self):
        check_integers("cmaes", self, ("cmaes_popsize", "cmaes_batch"), 1)
        if self.cmaes_popsize < 2:
            fail("cmaes.cmaes_popsize", "must be >= 2")
        check_positive("cmaes", self, ("cmaes_sigma0",))


@dataclasses.dataclass(frozen=True)
class ReportConfig:
    """The report and the verdict's limits (``[tuning.report]``).

    Raises ``ValueError("tuning.report.<field>: ...")`` for a field out of range or of the wrong
    type.
    """

    report_sliding_samples: int = 16  # validation plants whose trajectories check eq. 19
    saturation_limit_increase: float = 0.01  # allowed rise of the mean saturated share, [0, 1]
    chattering_limit_ratio: float = 1.25  # allowed ratio of p95 control total variation (> 0)

    def __post_init__(self):
        check_integers("report", self, ("report_sliding_samples",), 0)
        check_positive("report", self, ("chattering_limit_ratio",))
        check_unit_interval("report", self, ("saturation_limit_increase",))


# The groups of TuningConfig: field name -> class (the order of the sections in docs/tuning.md).
GROUPS = {
    "budget": BudgetConfig,
    "optimiser": OptimiserConfig,
    "barrier": BarrierConfig,
    "validation": ValidationConfig,
    "cmaes": CmaesConfig,
    "report": ReportConfig,
}

# Every grouped field's name -> its group's name (the names are unique across the groups).
FIELD_GROUP = {f.name: group for group, cls in GROUPS.items() for f in dataclasses.fields(cls)}

# Options the tuner no longer has (off by default, and measured not to help or, the trust
# region, never used: docs/design.md, Removed options): field name -> the value at which a
# CMA-ES run did not use it (None: one it never read whatever its value, an Adam-only option
# or a parameter of an option its own switch turned off). A config naming one fails with a
# pointer to the note (tuning._config); a saved CMA-ES run that holds each at that value ran
# as the tuner runs now (tuning._reuse).
REMOVED_FIELDS = {
    "edge_fraction": 0.0,  # the pool CMA-ES drew from
    "edge_exponent": None,
    "monitor_every": 0,  # CMA-ES had the monitor too
    "monitor_samples": None,
    "reject_factor": None,
    "average_decay": None,  # Adam only, as the rest
    "max_step": None,
    "barrier_projection": None,
    "barrier_step": None,
    "adversarial_every": None,
    "adversarial_starts": None,
    "adversarial_steps": None,
    "adversarial_keep": None,
}
REMOVED_GROUPS = ("adversarial",)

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

from ._gains import DEFAULT_TRAINABLE, GainParametrisation

METHODS = ("adam", "cmaes")
DTYPES = ("float32", "float64")


@dataclasses.dataclass(frozen=True)
class TuningConfig:
    """Everything that determines a tuning run's result (same config + seed = same result).

    Training defaults are sized so that ``python -m tuning.optimize --axis bucket`` finishes
    in a few minutes on a 2-core CPU (see ``tuning/README.md`` for the measurements).
    """

    axis: str = "bucket"  # a shipped axis, or the path of an axis TOML (--axis-file)
    # Task of every training and validation scenario: "paper" (the Section V sinusoid, no
    # load), a kind of jaxhydro's task distributions ("point_to_point", "digging": sampled
    # per plant, jaxhydro/data/tasks_default.toml) or the path of a task-distribution TOML.
    # Validation tasks are held out too (drawn from the validation seed).
    task: str = "paper"
    method: str = "adam"  # "adam" (gradient descent) or "cmaes" (gradient-free baseline)
    # Optimiser steps x plants per step: 1920 simulated trajectories (CMA-ES gets as many).
    # 120 x 16 rather than 60 x 32: at the same budget, measured on seed 0 (1024 held-out
    # plants), the boom ended at a validation CVaR90 of 0.154 mm instead of 0.262 mm, the
    # bucket reached 0.344 mm after 640 trajectories instead of 0.575 mm (tuning/README.md);
    # with per-plant outlier clipping a 16-plant gradient has median cosine 0.85 to a
    # 512-plant one at the design gains (32 plants: 0.93).
    # 135 steps: 30 of the early phase's 8 plants, then 105 of 16 -- the 1920 trajectories
    # of 120 x 16.
    steps: int = 135
    batch: int = 16  # training plants per step (minibatch)
    # Early phase (Adam): the first early_steps steps take minibatches of early_batch plants
    # (0: off). At a fixed trajectory budget, more and noisier steps get further while the
    # loss still falls steeply. 8 plants for 30 steps since its table
    # (tuning/configs/early_batch_8_sliding.toml, benchmarks/results/tuning_5b265b2.md), with the
    # sliding-demand penalty: without it (tuning/configs/early_batch_8.toml) the later steps
    # of bucket seed 4 went on to gains with a limit-cycle plant (tuning/README.md, "Screens
    # after the learning rate", "Sliding demand").
    early_batch: int = 8
    early_steps: int = 30
    samples_train: int = 2048  # training pool the minibatches are drawn from
    samples_val: int = 4096  # held-out validation plants (another seed)
    # Edge-weighted training pool: this share of the pool's plants (chosen at random) has its
    # box coordinates z in [0, 1] of every uncertain quantity pushed towards the box's faces,
    # z' = 1/2 + sign(d) |d|^edge_exponent / 2 with d = 2 z - 1 (exponent 1: unchanged), so
    # that the corners where tuned gains lose stability are in the training draw at all; the
    # validation plants stay as the box's own distribution (tuning._run.edge_weighted).
    # Off: measured on the bucket (seed 0, 0.25 of the pool), the corner plants' limit cycles
    # stayed (7 of 4096 held-out plants, max 3.7 mm); the damping margin of the barrier
    # (barrier_edge_damping) removed them (tuning/README.md).
    edge_fraction: float = 0.0
    edge_exponent: float = 0.25
    seed: int = 0  # training pool and minibatches; validation uses seed + val_seed_offset
    val_seed_offset: int = 1_000_003
    # float64: the float32 gradient of the robust loss has cosine -0.01 to the float64 one on
    # the bucket's default box (512 plants x 4 s, design gains; runs/diag/grad_precision.py),
    # float64 forward and reverse modes agree to 1e-8. A float64 gradient costs 2.3x float32.
    dtype: str = "float64"
    # Training horizon: the whole 20 s task. A 4 s (or 6 s) window sees only the extending
    # half of the sinusoid: measured on the bucket, Adam's 4 s training loss kept falling while
    # the validation CVaR90 rose 0.54 -> 1.43 mm, the tail plants' error growing after 12 s,
    # in the retracting half the window never contained (tuning/README.md).
    train_duration_s: float = 20.0
    # RK4 substeps of the training simulations: the library's accurate default (6, stable on
    # the stiffest orifice mode of the box), as in validation. 2 costs a third and moves the
    # closed-loop RMS error of sampled plants by up to ~3 %; the validation at the default
    # integrator would then judge the result.
    train_substeps: int = 6
    train_metric_start_s: float = 1.0
    # Validation runs the full task: the paper's 20 s sinusoid.
    val_duration_s: float = 20.0
    val_metric_start_s: float = 1.0
    # Learning curve: every val_every steps the gains are validated on the first
    # val_curve_samples plants of the validation set (0 or more than samples_val: all of
    # them); the design gains (step 0) and the result are validated on the whole set, and
    # their curve points are taken from the same sweep. The curve is what `tuning.compare`
    # reads (trajectories to reach a loss); the headline numbers come from the whole set.
    # 512 plants every 10 steps cost a fifth of 4096 every 20 (tuning/README.md, "Wall time").
    val_every: int = 10
    # The Adam run's curve points (steps; 0 and the last step are always validated): dense
    # early, where the loss falls fastest, sparse later, as many as every val_every steps
    # would give; () = every val_every steps. CMA-ES validates every val_every x batch
    # trajectories.
    # (With the early phase: 80, 160, 240 trajectories at steps 10, 20, 30, then every 80 to
    # 640 and every 320: the curve points of 120 x 16 validated every 5 steps to 40, then 20.)
    val_steps: tuple[int, ...] = (10, 20, 30, 35, 40, 45, 50, 55, 75, 95, 115)
    val_curve_samples: int = 512
    checkpoint_every: int = 10
    # Pool monitor (run_adam): robust loss of the whole training pool every monitor_every
    # steps; a step that raises it above reject_factor x the best is undone (lr halved), and
    # the result is the point with the best pool loss.
    monitor_every: int = 0  # 0: no pool monitor (the default optimiser does not need it)
    monitor_samples: int = 0  # plants of the pool the monitor evaluates (0: the whole pool)
    reject_factor: float = 2.0
    # Optimiser (Adam on the log-gains).
    # Peak, in log-gain units per step (8 % relative change). 0.08 since its table
    # (tuning/configs/learning_rate_0.08.toml, benchmarks/results/tuning_272de76.md): with
    # the stability barrier's modal margins it reaches CMA-ES's final loss sooner than 0.05 did.
    learning_rate: float = 0.08
    warmup_steps: int = 10  # over the first 80 trajectories (10 early steps of 8)
    final_lr_fraction: float = 0.1  # cosine decay to this fraction of the peak
    clip_norm: float = 1.0  # global-norm gradient clipping before Adam
    # Iterate averaging (Polyak-Ruppert, exponential): the gains validated and returned are
    # the bias-corrected exponential moving average of Adam's iterates (log-gains) with this
    # decay per step, in [0, 1); 0: the last iterate. Off: measured at 0.8 on bucket seed 4,
    # the average lags the iterates while they still descend and reached CMA-ES's final loss
    # later (tuning/README.md, "Screens after the learning rate").
    average_decay: float = 0.0
    # Adam's first-moment (momentum) decay, in [0, 1). 0.7 since its table
    # (tuning/configs/adam_b1_0.7.toml, benchmarks/results/tuning.md): with 0.9 the first
    # steps' momentum carried bucket seed 3 into gains where its valve commands saturated up
    # to 29 % of the time, and its curve lost about 20 steps; the boom and the stick end a
    # little less accurate with 0.7 (tuning/README.md, "Adam momentum 0.7"). 0.8, measured on
    # the previous default, moved as many runs down as up.
    adam_b1: float = 0.7
    # Adam's second-moment decay, in [0, 1). 0.9 measured on every axis and seed: lower
    # held-out CVaR90 and max, the 5x reach of CMA-ES's loss in 9 of 15 runs instead of 10
    # (benchmarks/results/tuning_adam_b2_0.9.md): not the default yet.
    adam_b2: float = 0.999
    # Per-plant gradient outliers: each plant's gradient is scaled to at most this many times
    # the batch's median per-plant gradient norm (0: off); see tuning/_objective.py.
    outlier_factor: float = 5.0
    # Trust region: the largest change of any log-gain in one step (0: no cap).
    max_step: float = 0.0
    # Paired acceptance test (0: off; reverse mode): consecutive minibatches share half their
    # plants, so each shared plant's cost is known before and after each step at no extra
    # simulation (same plant, same noise: only the gains differ). A step that raised any shared
    # plant's cost above accept_factor x its value before (costs below accept_floor count as
    # accept_floor) is undone (parameters and Adam moments), the step size is halved and
    # recovers by accept_recovery per accepted step. It stops the walk over a stability cliff
    # that the smooth majority's gradient does not see (tuning/README.md).
    accept_factor: float = 2.0
    accept_recovery: float = 1.1
    accept_floor: float = 0.1  # costs below this count as this in the per-plant ratio
    # Stability barrier on the design rules' margins (0: off); see StabilityBarrier.
    barrier_weight: float = 10.0
    barrier_onset: float = 0.7
    # Adam only: after each step, move the gains to the closest point where no barrier ratio
    # exceeds the onset (Objective.project_onto_barrier) instead of letting the penalty push
    # them back. Off: measured on the boom (seeds 0, 3, 4) it removed the penalty's gradient
    # spike at steps 13-19, but the gains then stayed on the onset, where light, soft-oil
    # held-out plants failed at 3, 6 and 0 of the 11 curve points, and the runs ended at a
    # validation CVaR90 of 0.24-0.28 mm against 0.17-0.19 mm (tuning/README.md, "Barrier
    # projection").
    barrier_projection: bool = False
    # Adam only, screened and dropped (0: off, the default): the penalty's gradient is kept out
    # of the gradient clipping and Adam's moments; instead each step, after Adam's, moves the gains
    # this fraction (0, 1] of the way to the closest point where no barrier ratio exceeds the
    # onset (Objective.project_onto_barrier, reference None). Adam is scale-free: however
    # steep the penalty, its steps carry the momentum past the onset for several steps (the
    # bounce at steps 13-19); this step acts at once, in proportion to the excess. The gains
    # sit past the onset where Adam's push and this pull balance (about learning_rate x
    # (1 - barrier_step) / barrier_step in log-gains); 1 is barrier_projection. Screened at
    # 0.5: the reach better on the 3 runs that miss the 5x target, but boom seed 0 falls from
    # 8x to 1x, its gains deep past the onset (tuning/README.md, "Barrier step"): off.
    barrier_step: float = 0.0
    # Position-loop damping edge of the barrier at the box's heaviest plant (0: no damping
    # margin); see StabilityBarrier in tuning/_objective.py.
    barrier_edge_damping: float = 0.25
    # Modal-damping margin of the barrier: the linearised loop's smallest damping ratio at the
    # box's heavy, fast-valve, soft-oil corner, onset at 0.3 x this, full weight at 0 (0: off);
    # see StabilityBarrier. Without it 1 of 15 benchmark runs (bucket seed 3) and CMA-ES's
    # bucket seed 4 ended with held-out plants in a limit cycle; with it none of the 30
    # (tuning/README.md, "Modal damping").
    barrier_modal_scale: float = 0.1
    # Second modal-damping margin, at the box's light, slow-valve, soft-oil corner: onset at
    # 0.3 x this (0: off); see StabilityBarrier. Without it, light, soft-oil held-out plants
    # latched into the end stops in the boom's early steps (L2 raised) and 10 of 15 benchmark
    # runs reached CMA-ES's final loss with 5x fewer trajectories; with it no curve plant fails
    # and 12 of 15 do (benchmarks/results/tuning_9996cd7.md; tuning/README.md, "Light corner").
    barrier_light_modal_scale: float = 0.25
    # Sliding-demand penalty (0: off): each training sample's cost gains
    # sliding_weight * relu(D/K - sliding_onset)^2, D the eq. 19 gain its own trajectory asks
    # for (jaxhydro.loop.SlidingGainDemand); see SlidingBarrier in tuning/_objective.py. On since
    # its table (tuning/configs/early_batch_8_sliding.toml, benchmarks/results/tuning_5b265b2.md):
    # with it the early phase keeps K where the loaded heavy plants need it.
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
        def bad(name, why):
            raise ValueError(f"tuning.{name}: {why}")

        # Lists (as a user writes them) become tuples: the config is hashable (make_setup's
        # cache) and compares equal however it was built.
        for name in ("trainable", "bounds", "loss", "val_steps"):
            value = getattr(self, name)
            if isinstance(value, list):
                value = tuple(tuple(v) if isinstance(v, list) else v for v in value)
                object.__setattr__(self, name, value)

        if self.axis not in jh.AXES and not Path(self.axis).is_file():
            bad("axis", f"unknown axis {self.axis!r}; choose from {jh.AXES} or give a file")
        if self.axis not in jh.AXES:  # an axis file: jh.load_axis(path) validates it
            try:
                jh.load_axis(Path(self.axis))
            except ValueError as err:
                bad("axis", str(err))
        if self.method not in METHODS:
            bad("method", f"unknown {self.method!r}; choose from {METHODS}")
        if not isinstance(self.task, str):
            bad("task", f"must be a task kind or a file, got {self.task!r}")
        try:
            self.task_distribution()
        except ValueError as err:
            bad("task", str(err))
        if self.dtype not in DTYPES:
            bad("dtype", f"unknown {self.dtype!r}; choose from {DTYPES}")
        if self.gradient_mode not in ("forward", "reverse"):
            bad("gradient_mode", f"unknown {self.gradient_mode!r}; choose forward or reverse")
        for name in (
            "steps",
            "batch",
            "samples_train",
            "samples_val",
            "val_every",
            "checkpoint_every",
            "cmaes_popsize",
            "cmaes_batch",
        ):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                bad(name, f"must be an integer >= 1, got {v!r}")
        if self.cmaes_popsize < 2:
            bad("cmaes_popsize", "must be >= 2")
        if self.batch > self.samples_train:
            bad("batch", f"({self.batch}) exceeds samples_train ({self.samples_train})")
        for name in (
            "seed",
            "val_seed_offset",
            "warmup_steps",
            "report_sliding_samples",
            "monitor_every",
            "monitor_samples",
            "val_curve_samples",
            "adversarial_every",
            "adversarial_starts",
            "adversarial_steps",
            "adversarial_keep",
            "early_batch",
            "early_steps",
            "check_worst_case_starts",
            "check_worst_case_steps",
        ):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                bad(name, f"must be an integer >= 0, got {v!r}")
        vs = self.val_steps
        if not (
            isinstance(vs, tuple)
            and all(isinstance(v, int) and not isinstance(v, bool) and v >= 1 for v in vs)
            and all(a < b for a, b in zip(vs, vs[1:], strict=False))
        ):
            bad("val_steps", f"must be increasing integers >= 1 (steps), got {vs!r}")
        if self.val_seed_offset == 0:
            bad("val_seed_offset", "must be nonzero (validation needs another seed)")
        if isinstance(self.train_substeps, bool) or not (
            isinstance(self.train_substeps, int) and self.train_substeps >= 1
        ):
            bad("train_substeps", f"must be an integer >= 1, got {self.train_substeps!r}")
        for name in (
            "train_duration_s",
            "val_duration_s",
            "learning_rate",
            "clip_norm",
            "cmaes_sigma0",
            "chattering_limit_ratio",
            "reject_factor",
        ):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                bad(name, f"must be a finite number > 0, got {v!r}")
        if not self.reject_factor >= 1:
            bad("reject_factor", f"must be >= 1, got {self.reject_factor!r}")
        if not isinstance(self.barrier_projection, bool):
            bad("barrier_projection", f"must be true or false, got {self.barrier_projection!r}")
        b = self.barrier_step
        if isinstance(b, bool) or not (isinstance(b, (int, float)) and 0 <= b <= 1):
            bad("barrier_step", f"must be a number in [0, 1], got {b!r}")
        for name in ("adam_b1", "adam_b2", "average_decay"):
            b = getattr(self, name)
            if isinstance(b, bool) or not (isinstance(b, (int, float)) and 0 <= b < 1):
                bad(name, f"must be a number in [0, 1), got {b!r}")
        for name in (
            "outlier_factor",
            "max_step",
            "barrier_weight",
            "barrier_edge_damping",
            "barrier_modal_scale",
            "barrier_light_modal_scale",
            "sliding_weight",
            "sliding_onset",
            "accept_factor",
            "accept_floor",
        ):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                bad(name, f"must be a finite number >= 0, got {v!r}")
        if self.accept_factor and not (
            math.isfinite(self.accept_factor) and self.accept_factor >= 1
        ):
            bad(
                "accept_factor",
                f"must be 0 (off) or a finite number >= 1, got {self.accept_factor!r}",
            )
        if not (isinstance(self.accept_recovery, (int, float)) and self.accept_recovery >= 1):
            bad("accept_recovery", f"must be a number >= 1, got {self.accept_recovery!r}")
        if bool(self.early_batch) != bool(self.early_steps):
            bad("early_steps", "early_batch and early_steps are both 0 (off) or both >= 1")
        if self.early_steps >= self.steps:
            bad(
                "early_steps",
                f"({self.early_steps}) must be less than steps ({self.steps}); shorten the "
                "early phase or turn it off (early_steps = early_batch = 0; the CLI's "
                "--early-steps 0)",
            )
        if self.early_batch > self.samples_train:
            bad("early_batch", f"({self.early_batch}) exceeds samples_train ({self.samples_train})")
        for name in ("batch", "early_batch") if self.early_batch else ("batch",):
            pool_part = getattr(self, name) - (
                self.adversarial_keep if self.adversarial_every else 0
            )
            if self.accept_factor and self.method == "adam" and (pool_part < 2 or pool_part % 2):
                bad(
                    name,
                    f"the paired acceptance test needs an even number >= 2 of pool plants per "
                    f"minibatch, got {pool_part} (set accept_factor = 0 to turn it off)",
                )
            if self.adversarial_every and pool_part < 1:
                bad(name, f"must exceed adversarial_keep ({self.adversarial_keep})")
        if self.adversarial_every and self.adversarial_keep > self.adversarial_starts:
            bad("adversarial_keep", "must not exceed adversarial_starts")
        if self.monitor_samples > self.samples_train:
            bad("monitor_samples", f"exceeds samples_train ({self.samples_train})")
        if not (
            isinstance(self.edge_exponent, (int, float))
            and not isinstance(self.edge_exponent, bool)
            and 0 < self.edge_exponent <= 1
        ):
            bad("edge_exponent", f"must lie in (0, 1], got {self.edge_exponent!r}")
        for name in (
            "final_lr_fraction",
            "saturation_limit_increase",
            "barrier_onset",
            "edge_fraction",
        ):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and 0 <= v <= 1):
                bad(name, f"must lie in [0, 1], got {v!r}")
        for d, s, name in (
            (self.train_duration_s, self.train_metric_start_s, "train_metric_start_s"),
            (self.val_duration_s, self.val_metric_start_s, "val_metric_start_s"),
        ):
            if not 0 <= s < d:
                bad(name, f"must lie in [0, duration), got {s!r}")
        # Validate the nested parts now, with messages naming the field.
        self.loss_config()
        self.gain_bounds()
        # Trainable names and bounds against the axis's design gains (ValueError naming the
        # gain: an unknown name, no trainable gain, a box that excludes the design value).
        nominal = jh.load_axis(self.axis)
        if not isinstance(self.trainable, tuple) or not all(
            isinstance(k, str) for k in self.trainable
        ):
            bad("trainable", f"must be a list of gain names, got {self.trainable!r}")
        GainParametrisation(jh.design_gains(nominal), list(self.trainable), self.gain_bounds())
        # A box whose corners hold an invalid plant (mass 0, tank above supply pressure, ...)
        # is refused before any simulation, naming the quantity and the bound.
        jh.batch.check_uncertainty_bounds(nominal, self.uncertainty_model(), "tuning.uncertainty")
        from jaxhydro.io._cli import check_memory

        check_memory(self.memory_bytes(), self._size_text())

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

    def _size_text(self) -> str:
        return (
            f"tuning with batch {self.batch} x train_duration_s {self.train_duration_s:g} s "
            f"and samples_val {self.samples_val} x val_duration_s {self.val_duration_s:g} s"
        )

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
        # Substeps in a loop: the gradient program is ~10x faster to compile than with the
        # RK4 substeps unrolled (same arithmetic; SimulationOptions.unroll_substeps).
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

"""The checks of a :class:`~tuning.TuningConfig`'s fields (``ValueError`` naming the field)."""

from __future__ import annotations

import math
from pathlib import Path

import jaxhydro as jh

from ._gains import GainParametrisation

METHODS = ("adam", "cmaes")
DTYPES = ("float32", "float64")


def check_config(config) -> None:
    """Raise ``ValueError("tuning.<field>: ...")`` for the first field of ``config`` that is
    out of range, of the wrong type or inconsistent with another; also refuses an unknown axis
    or task, trainable gains or bounds that do not fit the axis's design gains, an
    uncertainty box with an invalid corner plant, and a run that needs more memory than the
    host has (:func:`jaxhydro.io._cli.check_memory`)."""

    def bad(name, why):
        raise ValueError(f"tuning.{name}: {why}")

    if config.axis not in jh.AXES and not Path(config.axis).is_file():
        bad("axis", f"unknown axis {config.axis!r}; choose from {jh.AXES} or give a file")
    if config.axis not in jh.AXES:  # an axis file: jh.load_axis(path) validates it
        try:
            jh.load_axis(Path(config.axis))
        except ValueError as err:
            bad("axis", str(err))
    if config.method not in METHODS:
        bad("method", f"unknown {config.method!r}; choose from {METHODS}")
    if not isinstance(config.task, str):
        bad("task", f"must be a task kind or a file, got {config.task!r}")
    try:
        config.task_distribution()
    except ValueError as err:
        bad("task", str(err))
    if config.dtype not in DTYPES:
        bad("dtype", f"unknown {config.dtype!r}; choose from {DTYPES}")
    if config.gradient_mode not in ("forward", "reverse"):
        bad("gradient_mode", f"unknown {config.gradient_mode!r}; choose forward or reverse")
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
        v = getattr(config, name)
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            bad(name, f"must be an integer >= 1, got {v!r}")
    if config.cmaes_popsize < 2:
        bad("cmaes_popsize", "must be >= 2")
    if config.batch > config.samples_train:
        bad("batch", f"({config.batch}) exceeds samples_train ({config.samples_train})")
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
        v = getattr(config, name)
        if isinstance(v, bool) or not isinstance(v, int) or v < 0:
            bad(name, f"must be an integer >= 0, got {v!r}")
    vs = config.val_steps
    if not (
        isinstance(vs, tuple)
        and all(isinstance(v, int) and not isinstance(v, bool) and v >= 1 for v in vs)
        and all(a < b for a, b in zip(vs, vs[1:], strict=False))
    ):
        bad("val_steps", f"must be increasing integers >= 1 (steps), got {vs!r}")
    if config.val_seed_offset == 0:
        bad("val_seed_offset", "must be nonzero (validation needs another seed)")
    if isinstance(config.train_substeps, bool) or not (
        isinstance(config.train_substeps, int) and config.train_substeps >= 1
    ):
        bad("train_substeps", f"must be an integer >= 1, got {config.train_substeps!r}")
    for name in (
        "train_duration_s",
        "val_duration_s",
        "learning_rate",
        "clip_norm",
        "cmaes_sigma0",
        "chattering_limit_ratio",
        "reject_factor",
    ):
        v = getattr(config, name)
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            bad(name, f"must be a finite number > 0, got {v!r}")
    if not config.reject_factor >= 1:
        bad("reject_factor", f"must be >= 1, got {config.reject_factor!r}")
    if not isinstance(config.barrier_projection, bool):
        bad("barrier_projection", f"must be true or false, got {config.barrier_projection!r}")
    b = config.barrier_step
    if isinstance(b, bool) or not (isinstance(b, (int, float)) and 0 <= b <= 1):
        bad("barrier_step", f"must be a number in [0, 1], got {b!r}")
    for name in ("adam_b1", "adam_b2", "average_decay"):
        b = getattr(config, name)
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
        v = getattr(config, name)
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
            bad(name, f"must be a finite number >= 0, got {v!r}")
    if config.accept_factor and not (
        math.isfinite(config.accept_factor) and config.accept_factor >= 1
    ):
        bad(
            "accept_factor",
            f"must be 0 (off) or a finite number >= 1, got {config.accept_factor!r}",
        )
    if not (isinstance(config.accept_recovery, (int, float)) and config.accept_recovery >= 1):
        bad("accept_recovery", f"must be a number >= 1, got {config.accept_recovery!r}")
    if bool(config.early_batch) != bool(config.early_steps):
        bad("early_steps", "early_batch and early_steps are both 0 (off) or both >= 1")
    if config.early_steps >= config.steps:
        bad(
            "early_steps",
            f"({config.early_steps}) must be less than steps ({config.steps}); shorten the "
            "early phase or turn it off (early_steps = early_batch = 0; the CLI's "
            "--early-steps 0)",
        )
    if config.early_batch > config.samples_train:
        bad("early_batch", f"({config.early_batch}) exceeds samples_train ({config.samples_train})")
    for name in ("batch", "early_batch") if config.early_batch else ("batch",):
        pool_part = getattr(config, name) - (
            config.adversarial_keep if config.adversarial_every else 0
        )
        if config.accept_factor and config.method == "adam" and (pool_part < 2 or pool_part % 2):
            bad(
                name,
                f"the paired acceptance test needs an even number >= 2 of pool plants per "
                f"minibatch, got {pool_part} (set accept_factor = 0 to turn it off)",
            )
        if config.adversarial_every and pool_part < 1:
            bad(name, f"must exceed adversarial_keep ({config.adversarial_keep})")
    if config.adversarial_every and config.adversarial_keep > config.adversarial_starts:
        bad("adversarial_keep", "must not exceed adversarial_starts")
    if config.monitor_samples > config.samples_train:
        bad("monitor_samples", f"exceeds samples_train ({config.samples_train})")
    if not (
        isinstance(config.edge_exponent, (int, float))
        and not isinstance(config.edge_exponent, bool)
        and 0 < config.edge_exponent <= 1
    ):
        bad("edge_exponent", f"must lie in (0, 1], got {config.edge_exponent!r}")
    for name in (
        "final_lr_fraction",
        "saturation_limit_increase",
        "barrier_onset",
        "edge_fraction",
    ):
        v = getattr(config, name)
        if not (isinstance(v, (int, float)) and 0 <= v <= 1):
            bad(name, f"must lie in [0, 1], got {v!r}")
    for d, s, name in (
        (config.train_duration_s, config.train_metric_start_s, "train_metric_start_s"),
        (config.val_duration_s, config.val_metric_start_s, "val_metric_start_s"),
    ):
        if not 0 <= s < d:
            bad(name, f"must lie in [0, duration), got {s!r}")
    # Validate the nested parts now, with messages naming the field.
    config.loss_config()
    config.gain_bounds()
    # Trainable names and bounds against the axis's design gains (ValueError naming the
    # gain: an unknown name, no trainable gain, a box that excludes the design value).
    nominal = jh.load_axis(config.axis)
    if not isinstance(config.trainable, tuple) or not all(
        isinstance(k, str) for k in config.trainable
    ):
        bad("trainable", f"must be a list of gain names, got {config.trainable!r}")
    GainParametrisation(jh.design_gains(nominal), list(config.trainable), config.gain_bounds())
    # A box whose corners hold an invalid plant (mass 0, tank above supply pressure, ...)
    # is refused before any simulation, naming the quantity and the bound.
    jh.batch.check_uncertainty_bounds(nominal, config.uncertainty_model(), "tuning.uncertainty")
    from jaxhydro.io._cli import check_memory

    check_memory(config.memory_bytes(), _size_text(config))


def _size_text(config) -> str:
    return (
        f"tuning with batch {config.batch} x train_duration_s {config.train_duration_s:g} s "
        f"and samples_val {config.samples_val} x val_duration_s {config.val_duration_s:g} s"
    )

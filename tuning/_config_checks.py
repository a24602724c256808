"""The checks of a :class:`~tuning.TuningConfig`: helpers that the groups
(:mod:`tuning._config_groups`) check their own fields with, and :func:`check_config`, the
top-level fields and the checks across groups (``ValueError`` naming the field)."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import NoReturn

import jaxhydro as jh

from ._gains import GainParametrisation

METHODS = ("adam", "cmaes")
DTYPES = ("float32", "float64")


def fail(name: str, why: str) -> NoReturn:
    """Raise ``ValueError("tuning.<name>: <why>")`` (``name``: ``<group>.<field>`` or a
    top-level field)."""
    raise ValueError(f"tuning.{name}: {why}")


def is_number(v) -> bool:
    """Whether ``v`` is an int or a float (a bool counts, as in Python's arithmetic)."""
    return isinstance(v, (int, float))


def check_integers(group: str, obj, names, low: int) -> None:
    """Each field ``names`` of ``obj`` is an integer (not a bool) >= ``low``."""
    for name in names:
        v = getattr(obj, name)
        if isinstance(v, bool) or not isinstance(v, int) or v < low:
            fail(f"{group}.{name}", f"must be an integer >= {low}, got {v!r}")


def check_positive(group: str, obj, names) -> None:
    """Each field ``names`` of ``obj`` is a finite number > 0."""
    for name in names:
        v = getattr(obj, name)
        if not (is_number(v) and math.isfinite(v) and v > 0):
            fail(f"{group}.{name}", f"must be a finite number > 0, got {v!r}")


def check_nonnegative(group: str, obj, names) -> None:
    """Each field ``names`` of ``obj`` is a finite number >= 0."""
    for name in names:
        v = getattr(obj, name)
        if not (is_number(v) and math.isfinite(v) and v >= 0):
            fail(f"{group}.{name}", f"must be a finite number >= 0, got {v!r}")


def check_unit_interval(group: str, obj, names) -> None:
    """Each field ``names`` of ``obj`` is a number in [0, 1]."""
    for name in names:
        v = getattr(obj, name)
        if not (is_number(v) and 0 <= v <= 1):
            fail(f"{group}.{name}", f"must lie in [0, 1], got {v!r}")


def check_decays(group: str, obj, names) -> None:
    """Each field ``names`` of ``obj`` is a number (not a bool) in [0, 1): a decay per step."""
    for name in names:
        v = getattr(obj, name)
        if isinstance(v, bool) or not (is_number(v) and 0 <= v < 1):
            fail(f"{group}.{name}", f"must be a number in [0, 1), got {v!r}")


def check_start_before(group: str, name: str, start, duration) -> None:
    """The metric start time ``start`` [s] lies in [0, ``duration``)."""
    if not (is_number(start) and 0 <= start < duration):
        fail(f"{group}.{name}", f"must lie in [0, duration), got {start!r}")


def check_config(config) -> None:
    """Raise ``ValueError("tuning.<field>: ...")`` for the first top-level field of ``config``
    that is out of range or of the wrong type, or a field inconsistent with one of another
    group (the groups check their own fields); also refuses an unknown axis or task,
    trainable gains or bounds that do not fit the axis's design gains, an uncertainty box
    with an invalid corner plant, and a run that needs more memory than the host has
    (:func:`jaxhydro.io._cli.check_memory`)."""
    if config.axis not in jh.AXES and not Path(config.axis).is_file():
        fail("axis", f"unknown axis {config.axis!r}; choose from {jh.AXES} or give a file")
    if config.axis not in jh.AXES:  # an axis file: jh.load_axis(path) validates it
        try:
            jh.load_axis(Path(config.axis))
        except ValueError as err:
            fail("axis", str(err))
    if config.method not in METHODS:
        fail("method", f"unknown {config.method!r}; choose from {METHODS}")
    if not isinstance(config.task, str):
        fail("task", f"must be a task kind or a file, got {config.task!r}")
    try:
        config.task_distribution()
    except ValueError as err:
        fail("task", str(err))
    if config.dtype not in DTYPES:
        fail("dtype", f"unknown {config.dtype!r}; choose from {DTYPES}")
    if config.gradient_mode not in ("forward", "reverse"):
        fail("gradient_mode", f"unknown {config.gradient_mode!r}; choose forward or reverse")
    if isinstance(config.seed, bool) or not isinstance(config.seed, int) or config.seed < 0:
        fail("seed", f"must be an integer >= 0, got {config.seed!r}")
    _check_minibatches(config)
    _check_gains_and_box(config)
    from jaxhydro.io._cli import check_memory

    check_memory(config.memory_bytes(), _size_text(config))


def _check_minibatches(config) -> None:
    """The minibatches against the paired acceptance test (an even number >= 2 of plants)."""
    budget = config.budget
    for name in ("batch", "early_batch") if budget.early_batch else ("batch",):
        size = getattr(budget, name)
        paired = config.optimiser.accept_factor and config.method == "adam"
        if paired and (size < 2 or size % 2):
            fail(
                f"budget.{name}",
                f"the paired acceptance test needs an even number >= 2 of plants per "
                f"minibatch, got {size} (set optimiser.accept_factor = 0 to turn it off)",
            )


def _check_gains_and_box(config) -> None:
    """The loss overrides, the trainable gains and their bounds (names and ratio box), and the
    uncertainty box's corner plants against the axis."""
    # Validate the nested parts now, with messages naming the field.
    config.loss_config()
    config.gain_bounds()
    # Trainable names and bounds against the axis's design gains (ValueError naming the
    # gain: an unknown name, no trainable gain, a box that excludes the design value).
    nominal = jh.load_axis(config.axis)
    if not isinstance(config.trainable, tuple) or not all(
        isinstance(k, str) for k in config.trainable
    ):
        fail("trainable", f"must be a list of gain names, got {config.trainable!r}")
    # The names and the ratio box need no design values (bounds are ratios to them): unit
    # placeholders, so that checking a config runs no simulation.
    placeholder = jh.Gains(**{f.name: 1.0 for f in dataclasses.fields(jh.Gains)})
    GainParametrisation(placeholder, list(config.trainable), config.gain_bounds())
    # A box whose corners hold an invalid plant (mass 0, tank above supply pressure, ...)
    # is refused before any simulation, naming the quantity and the bound.
    jh.batch.check_uncertainty_bounds(nominal, config.uncertainty_model(), "tuning.uncertainty")


def _size_text(config) -> str:
    budget, validation = config.budget, config.validation
    return (
        f"tuning with batch {budget.batch} x train_duration_s {budget.train_duration_s:g} s "
        f"and samples_val {budget.samples_val} x val_duration_s "
        f"{validation.val_duration_s:g} s"
    )

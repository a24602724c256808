"""The paired acceptance test of the Adam run as small functions: the test of a step on the
plants two minibatches share, and the learning-rate scale that it halves after a rejected
step (:func:`tuning._transforms.scale_by_lr_scale` applies it)."""

from __future__ import annotations

import numpy as np


def paired_ratio(head, ref, floor: float) -> float:
    """The largest per-plant cost ratio of the shared half, after / before the step; costs
    below ``floor`` count as ``floor`` (a plant whose cost grows from nearly nothing to still
    nothing is no warning). A non-finite ratio counts as ``inf``."""
    head, ref = np.asarray(head, np.float64), np.asarray(ref, np.float64)
    ratio = np.maximum(head, floor) / np.maximum(ref, floor)
    return float(np.max(np.where(np.isfinite(ratio), ratio, np.inf)))


def undo_last_step(ratio: float | None, factor: float, can_undo: bool, too_many: bool) -> bool:
    """Whether the paired test undoes the last accepted step: there is one to undo
    (``can_undo``) and either the shared plants' cost ratio (:func:`paired_ratio`; ``None``:
    no comparison this step) exceeds ``factor`` (NaN counts as exceeding) or the current
    point fails too many plants of this minibatch (``too_many``)."""
    worse = ratio is not None and not ratio <= factor
    return can_undo and (worse or too_many)


def halved(lr_scale: float) -> float:
    """The learning-rate scale after a rejected step: ``lr_scale / 2``."""
    return lr_scale * 0.5


def recovered(lr_scale: float, factor: float) -> float:
    """The learning-rate scale after a good step: ``min(1, lr_scale * factor)`` (the
    schedule's own step size is the ceiling)."""
    return min(1.0, lr_scale * factor)

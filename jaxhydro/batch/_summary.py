"""Summary statistics of a sweep (:func:`summarize`) over its successful samples."""

from __future__ import annotations

from typing import Any

import numpy as np

from ..loop._metrics import METRIC_NAMES
from ._sweep import SweepResult

SUMMARY_METRICS = ("rms_position_error_m", "rms_force_error_N", "saturation_fraction")
STATISTICS = ("mean", "p50", "p95", "p99", "max", "cvar90")


def _statistics(values: np.ndarray) -> dict[str, float | None]:
    if values.size == 0:
        return {k: None for k in STATISTICS}
    v = np.sort(values.astype(np.float64))
    worst = v[-max(1, int(np.ceil(0.1 * v.size))) :]  # the worst 10 % (at least one sample)
    p50, p95, p99 = np.percentile(v, [50, 95, 99])
    return {
        "mean": float(np.mean(v)),
        "p50": float(p50),
        "p95": float(p95),
        "p99": float(p99),
        "max": float(v[-1]),
        "cvar90": float(np.mean(worst)),
    }


def summarize(result: SweepResult, metrics: tuple[str, ...] | None = None) -> dict[str, Any]:
    """Summary of a sweep (the content of ``summary.json``).

    ``{"samples": N, "succeeded": n_ok, "failed": {"count": n, "reasons": {text: count}},
    <metric>: {"mean", "p50", "p95", "p99", "max", "cvar90"}, ...}`` for every metric in
    ``metrics`` (by default all of :data:`~jaxhydro.loop.METRIC_NAMES`, which include
    rms_position_error_m, rms_force_error_N and saturation_fraction, then the sweep's extra
    metrics). Statistics are over
    the successful samples only (status ok and finite metrics); a failed sample is never
    folded in. ``cvar90`` is the mean of the worst (largest) 10 %, at least one sample.
    Percentiles interpolate linearly (``numpy.percentile``). Statistics are ``None`` when
    no sample succeeded.
    """
    ok = result.ok
    reasons: dict[str, int] = {}
    for r in result.failure_reasons():
        if r != "ok":
            reasons[r] = reasons.get(r, 0) + 1
    out: dict[str, Any] = {
        "samples": result.size,
        "succeeded": int(ok.sum()),
        "failed": {"count": int((~ok).sum()), "reasons": reasons},
    }
    if metrics is None:
        metrics = METRIC_NAMES + tuple(result.extra_metrics)
    for name in metrics:
        if name in result.extra_metrics:
            values = result.extra_metrics[name]
        elif name in METRIC_NAMES:
            values = getattr(result.metrics, name)
        else:
            raise ValueError(f"summarize: unknown metric {name!r}")
        out[name] = _statistics(np.asarray(values)[ok])
    return out


__all__ = ["summarize"]

"""Tracking metrics, accumulated step by step so a run never has to store its trajectory."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import ArrayLike

METRIC_NAMES = (
    "rms_position_error_m",
    "max_position_error_m",
    "rms_force_error_N",
    "steady_state_error_m",
    "saturation_fraction",
    "control_total_variation_V",
)


class Metrics(eqx.Module):
    """Per-run tracking metrics (see each field for its definition and unit)."""

    rms_position_error_m: ArrayLike  # RMS of y - y_d for t >= metric_start [m]
    max_position_error_m: ArrayLike  # max |y - y_d| for t >= metric_start [m]
    rms_force_error_N: ArrayLike  # RMS of F - F_d (true hydraulic force) for t >= start [N]
    steady_state_error_m: ArrayLike  # RMS of y - y_d over the last 10 % of the horizon [m]
    saturation_fraction: ArrayLike  # fraction of steps t >= start with |u_eq20| >= u_max [-]
    control_total_variation_V: ArrayLike  # sum |u_k - u_{k-1}| for t >= start [V]

    def to_dict(self) -> dict[str, float]:
        return {k: float(getattr(self, k)) for k in METRIC_NAMES}


class MetricsAccumulator(eqx.Module):
    count: ArrayLike
    sum_sq_position: ArrayLike
    max_abs_position: ArrayLike
    sum_sq_force: ArrayLike
    saturated: ArrayLike
    total_variation: ArrayLike
    count_final: ArrayLike
    sum_sq_final: ArrayLike


def init_accumulator(dtype) -> MetricsAccumulator:
    z = jnp.zeros((), dtype)
    return MetricsAccumulator(z, z, z, z, z, z, z, z)


def accumulate(
    acc: MetricsAccumulator,
    t,
    position_error,
    force_error,
    saturated,
    du,
    metric_start,
    final_start,
) -> MetricsAccumulator:
    """Add one control step (sampled at time ``t``) to the running sums."""
    active = (t >= metric_start).astype(acc.count.dtype)
    final = (t >= final_start).astype(acc.count.dtype)
    e2 = position_error**2
    return MetricsAccumulator(
        acc.count + active,
        acc.sum_sq_position + active * e2,
        jnp.maximum(acc.max_abs_position, active * jnp.abs(position_error)),
        acc.sum_sq_force + active * force_error**2,
        acc.saturated + active * saturated.astype(acc.count.dtype),
        acc.total_variation + active * jnp.abs(du),
        acc.count_final + final,
        acc.sum_sq_final + final * e2,
    )


def _safe_rms(sum_sq, count):
    # sqrt has an infinite derivative at 0: keep the argument away from it for gradients.
    mean = sum_sq / jnp.maximum(count, 1.0)
    return jnp.sqrt(jnp.maximum(mean, 1e-30))


def finalize(acc: MetricsAccumulator) -> Metrics:
    return Metrics(
        rms_position_error_m=_safe_rms(acc.sum_sq_position, acc.count),
        max_position_error_m=acc.max_abs_position,
        rms_force_error_N=_safe_rms(acc.sum_sq_force, acc.count),
        steady_state_error_m=_safe_rms(acc.sum_sq_final, acc.count_final),
        saturation_fraction=acc.saturated / jnp.maximum(acc.count, 1.0),
        control_total_variation_V=acc.total_variation,
    )

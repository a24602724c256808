"""Metrics as streaming accumulators (init / update / finalize), so no trajectory is stored.

Every metric sees one :class:`StepSample` per control period. The tracking metrics
(:class:`Metrics`, :data:`METRIC_NAMES`) are always computed: the status checks and the robust
loss use them. Further metrics are passed to :func:`~jaxhydro.simulate` /
:func:`~jaxhydro.run_sweep` as ``metrics=(...)`` and come back by name in
``result.extra_metrics``.

Extension point: subclass :class:`AbstractMetric` (``names``, ``init``, ``update``,
``finalize``); the scan body and the sweep driver carry any accumulator pytree unchanged.
"""

from __future__ import annotations

import abc
from typing import Any

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike

from ..control._design import SlidingConditionBox, _python_floats, sliding_gain_bound
from ..control._gains import NominalModel
from ..plant._valve import valve_flows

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
    """The tracking :class:`Metrics` of a run from its accumulated sums."""
    return Metrics(
        rms_position_error_m=_safe_rms(acc.sum_sq_position, acc.count),
        max_position_error_m=acc.max_abs_position,
        rms_force_error_N=_safe_rms(acc.sum_sq_force, acc.count),
        steady_state_error_m=_safe_rms(acc.sum_sq_final, acc.count_final),
        saturation_fraction=acc.saturated / jnp.maximum(acc.count, 1.0),
        control_total_variation_V=acc.total_variation,
    )


class StepSample(eqx.Module):
    """One control period as the metrics see it (true plant values at ``t_k``)."""

    t: ArrayLike  # t_k [s]
    active: ArrayLike  # t_k >= metric_start (bool)
    final: ArrayLike  # t_k in the last 10 % of the horizon (bool)
    position: ArrayLike  # y [m]
    velocity: ArrayLike  # y' [m/s]
    p_cap: ArrayLike  # p1 [Pa]
    p_rod: ArrayLike  # p2 [Pa]
    reference: tuple  # y_d and its first three derivatives [m, m/s, m/s^2, m/s^3]
    u: ArrayLike  # valve command held over the period [V]
    u_unsaturated: ArrayLike  # command before saturation [V]
    du: ArrayLike  # u_k - u_{k-1} (0 at k = 0) [V]
    force: ArrayLike  # true hydraulic force [N]
    force_desired: ArrayLike  # F_d [N]
    load: ArrayLike  # task load F(t, y, v) [N]
    velocity_hat: ArrayLike  # observer's velocity estimate v_hat [m/s]
    force_desired_rate: ArrayLike  # F_d' used in eq. 20 [N/s] (0 without a force loop)
    period: float = eqx.field(static=True)  # T [s]


class AbstractMetric(eqx.Module):
    """A streaming metric (module docstring). Static configuration only (no gains)."""

    @property
    @abc.abstractmethod
    def names(self) -> tuple[str, ...]:
        """Names of the values :meth:`finalize` returns."""

    @abc.abstractmethod
    def init(self, dtype) -> Any:
        """Initial accumulator (a pytree of scalars of ``dtype``)."""

    @abc.abstractmethod
    def update(self, acc: Any, sample: StepSample, plant) -> Any:
        """The accumulator after one more control period."""

    @abc.abstractmethod
    def finalize(self, acc: Any) -> dict[str, Array]:
        """``{name: value}`` for every name in :attr:`names`."""


class MotionRestError(AbstractMetric):
    """RMS position error while the reference moves and while it rests [m].

    The reference rests where ``|y_d'| < rest_velocity``. Names: ``rms_error_moving_m``,
    ``rms_error_resting_m``, ``moving_fraction`` (of the scored samples). Over the scored
    window (t >= metric_start).
    """

    rest_velocity: float = eqx.field(static=True, default=1.0e-3)  # [m/s]

    @property
    def names(self):
        return ("rms_error_moving_m", "rms_error_resting_m", "moving_fraction")

    def init(self, dtype):
        z = jnp.zeros((), dtype)
        return (z, z, z, z)

    def update(self, acc, sample, plant):
        n_move, s_move, n_rest, s_rest = acc
        active = sample.active.astype(n_move.dtype)
        moving = (jnp.abs(sample.reference[1]) >= self.rest_velocity).astype(n_move.dtype)
        e2 = (sample.position - sample.reference[0]) ** 2
        return (
            n_move + active * moving,
            s_move + active * moving * e2,
            n_rest + active * (1 - moving),
            s_rest + active * (1 - moving) * e2,
        )

    def finalize(self, acc):
        n_move, s_move, n_rest, s_rest = acc
        return {
            "rms_error_moving_m": _safe_rms(s_move, n_move),
            "rms_error_resting_m": _safe_rms(s_rest, n_rest),
            "moving_fraction": n_move / jnp.maximum(n_move + n_rest, 1.0),
        }


class SettlingTime(AbstractMetric):
    """Settling after point-to-point moves [s].

    A rest phase starts when ``|y_d'|`` drops below ``rest_velocity``; the settling time of
    that phase is the time from its start until ``|y - y_d|`` last exceeds ``band`` [m] within
    it. Names: ``settling_time_s`` (the largest over the rest phases after a move) and
    ``rest_phases`` (their count). Whole horizon (a move's settling is a property of the
    move, whenever it happens).
    """

    band: float = eqx.field(static=True, default=1.0e-3)  # [m]
    rest_velocity: float = eqx.field(static=True, default=1.0e-4)  # [m/s]

    @property
    def names(self):
        return ("settling_time_s", "rest_phases")

    def init(self, dtype):
        z = jnp.zeros((), dtype)
        # (resting at the previous sample, a move has happened, phase start, worst, count)
        return (jnp.asarray(True), jnp.asarray(False), z, z, z)

    def update(self, acc, sample, plant):
        was_resting, moved, start, worst, count = acc
        resting = jnp.abs(sample.reference[1]) < self.rest_velocity
        new_phase = resting & ~was_resting
        start = jnp.where(new_phase, sample.t, start)
        count = count + new_phase.astype(count.dtype)
        moved = moved | ~resting
        outside = jnp.abs(sample.position - sample.reference[0]) > self.band
        settle = sample.t + sample.period - start
        worst = jnp.where(resting & moved & outside, jnp.maximum(worst, settle), worst)
        return (resting, moved, start, worst, count)

    def finalize(self, acc):
        return {"settling_time_s": acc[3], "rest_phases": acc[4]}


class PressureMetrics(AbstractMetric):
    """Peak chamber pressures [Pa] and the time either chamber spends near cavitation [s].

    "Near cavitation": a chamber pressure below ``cavitation_pressure`` [Pa]. Names:
    ``peak_p_cap_Pa``, ``peak_p_rod_Pa``, ``time_near_cavitation_s``. Whole horizon.
    """

    cavitation_pressure: float = eqx.field(static=True, default=1.0e5)  # [Pa]

    @property
    def names(self):
        return ("peak_p_cap_Pa", "peak_p_rod_Pa", "time_near_cavitation_s")

    def init(self, dtype):
        z = jnp.zeros((), dtype)
        return (z, z, z)

    def update(self, acc, sample, plant):
        peak1, peak2, near = acc
        low = jnp.minimum(sample.p_cap, sample.p_rod) < self.cavitation_pressure
        return (
            jnp.maximum(peak1, sample.p_cap),
            jnp.maximum(peak2, sample.p_rod),
            near + sample.period * low.astype(near.dtype),
        )

    def finalize(self, acc):
        return dict(zip(self.names, acc, strict=True))


class HydraulicEnergy(AbstractMetric):
    """Hydraulic energy drawn from the supply [J], ``int P_S Q_S dt`` over the horizon.

    The supply flow ``Q_S`` is the valve's flow from the supply port (into the cap side for
    u >= 0, into the rod side for u < 0; eq. 3 at the held command, spool lag neglected),
    evaluated at each control instant and held over the period (rectangle rule). Name:
    ``hydraulic_energy_J``.
    """

    @property
    def names(self):
        return ("hydraulic_energy_J",)

    def init(self, dtype):
        return jnp.zeros((), dtype)

    def update(self, acc, sample, plant):
        q1, q2 = valve_flows(sample.u, sample.p_cap, sample.p_rod, plant)
        supply_flow = jnp.where(sample.u >= 0, q1, -q2)
        return acc + sample.period * plant.supply_pressure * jnp.maximum(supply_flow, 0.0)

    def finalize(self, acc):
        return {"hydraulic_energy_J": acc}


class SlidingGainDemand(AbstractMetric):
    """The eq. 19 sliding gain a run's own trajectory asks for, as a streaming metric [N/s].

    At each control sample of the scored window (t >= metric_start) the bound of
    :func:`sliding_gain_bound` is evaluated at the true position and chamber pressures, the
    observer's velocity estimate and the controller's F_d' (as :func:`check_sliding_condition`
    does on a saved trajectory). Names:

    - ``sliding_gain_demand_N_s``: the power mean ``(mean(b^p))^(1/p)`` of the bound b with
      ``p = power`` (8: between the 90th and the 99th percentile on a bounded signal, a
      smooth stand-in for a high quantile that is differentiable and streams);
    - ``sliding_gain_peak_N_s``: its maximum.

    The sum of ``(b/scale)^p`` is kept (``scale`` [N/s] keeps it in range in float32).
    ``model`` is the controller's nominal model (held as Python floats: a metric is static
    configuration, hashed by :func:`~jaxhydro.run_sweep`); ``box`` the uncertainty of eqs. 9,
    17-19.
    """

    model: NominalModel = eqx.field(static=True, converter=_python_floats)
    box: SlidingConditionBox = eqx.field(static=True, default=SlidingConditionBox())
    power: float = eqx.field(static=True, default=8.0)
    scale: float = eqx.field(static=True, default=1.0e6)

    def __check_init__(self):
        if not (np.isfinite(self.power) and self.power >= 1):
            raise ValueError(
                f"SlidingGainDemand.power: must be finite and >= 1, got {self.power!r}"
            )
        if not (np.isfinite(self.scale) and self.scale > 0):
            raise ValueError(f"SlidingGainDemand.scale: must be finite and > 0, got {self.scale!r}")

    @property
    def names(self):
        return ("sliding_gain_demand_N_s", "sliding_gain_peak_N_s")

    def init(self, dtype):
        z = jnp.zeros((), dtype)
        return (z, z, z)

    def update(self, acc, sample, plant):
        count, sum_pow, peak = acc
        bound = sliding_gain_bound(
            sample.position,
            sample.velocity_hat,
            sample.p_cap,
            sample.p_rod,
            sample.force_desired_rate,
            self.model,
            self.box,
        )
        active = sample.active.astype(count.dtype)
        return (
            count + active,
            sum_pow + active * (bound / self.scale) ** self.power,
            jnp.where(sample.active, jnp.maximum(peak, bound), peak),
        )

    def finalize(self, acc):
        count, sum_pow, peak = acc
        mean = sum_pow / jnp.maximum(count, 1.0)
        # (double where: a zero mean has no finite derivative of its 1/p-th power)
        positive = mean > 0
        safe = jnp.where(positive, mean, 1.0)
        demand = jnp.where(positive, self.scale * safe ** (1.0 / self.power), 0.0)
        return {"sliding_gain_demand_N_s": demand, "sliding_gain_peak_N_s": peak}

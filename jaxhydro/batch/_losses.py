"""Robust tracking losses over a batch of uncertain plants (for tuning and notebooks).

A closed-loop run is scored by a **per-sample cost** built from its streaming
:class:`~jaxhydro.loop.Metrics` (so no trajectory has to be stored):

    c = (e_rms / e_ref)^2                          normalised integral of the squared
                                                   position error, (1/T) int e^2 dt / e_ref^2
      + w_F (F_rms / F_ref)^2                      force tracking, S = F - F_d of eq. 20
      + w_TV (TV(u) / T) / TV_ref                  chattering: total variation of the valve
                                                   command per second of the scored window
      + w_sat saturation_fraction                  share of steps with |u_eq20| >= u_max
      + w_lim max(TV(u) / (T TV_lim) - 1, 0)       chattering above a limit TV_lim [V/s]
                                                   (off when TV_lim = 0, the default)

with T the scored window (``duration - metric_start``). The batch is aggregated as

    L = mean(c) + lambda CVaR_alpha(c)

where ``CVaR_alpha`` is the mean of the worst ``1 - alpha`` share of the samples (the
"expected shortfall"; with a fractional count of samples, the boundary sample gets a fractional
weight, so the value is continuous in the costs).

Defaults (:class:`LossConfig`): e_ref = 1 mm, w_F = 0.01 with F_ref = 1 kN, w_TV = 0.25 with
TV_ref = 1000 V/s (a +-1 V oscillation at the 250 Hz Nyquist frequency of T = 2 ms), w_sat = 1,
alpha = 0.9, lambda = 1. The chattering weight w_TV sets the trade-off between tracking and the
valve command's noise (with pressure-sensor noise, a stiffer force loop passes more of it to
u); see docs/design.md, "Loss weights". The tuner's verdict checks the tuned gains'
chattering against 1.25x the design's.

The saturation fraction is piecewise constant in the gains (zero gradient); it scores
candidates (CMA-ES, validation) while the force term, which grows whenever the valve
saturates (F can not follow F_d), carries the gradient.

**Failed samples.** A sample whose status is not ok (any bit: non-finite state, solver failure,
and the simulation's validity bits -- left the stroke, implausible observer estimate, pressure
pinned at a bound, RMS error beyond a fraction of the stroke, chattering) or whose metrics are
not finite is masked: its metrics are replaced *before* any arithmetic (the "double where"
trick) so that no NaN reaches a gradient, in forward or reverse mode; it is counted; and it
takes part in the mean and the CVaR with the constant ``failure_cost`` (no derivative), so that
invalid never scores better than valid (``failure_cost = 0``: left out instead).
:func:`check_failures` raises :class:`TooManyFailuresError` when the failed share
exceeds ``LossConfig.max_failure_fraction``.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float

from ..loop._closed_loop import RESULTS
from ..loop._metrics import Metrics

COST_TERMS = ("position", "force", "chattering", "saturation")


class LossConfig(eqx.Module):
    """Weights, scales and aggregation of the robust loss (module docstring). Static.

    - ``position_scale_m``: e_ref [m].
    - ``force_weight``, ``force_scale_N``: w_F [-], F_ref [N].
    - ``chattering_weight``, ``chattering_scale_V_per_s``: w_TV [-], TV_ref [V/s].
    - ``saturation_weight``: w_sat [-] on the saturated share of steps.
    - ``chattering_limit_V_per_s``, ``chattering_limit_weight``: TV_lim [V/s] (0: off) and
      w_lim [-] of the hinge on the total variation rate above it (the tuner sets
      TV_lim from the design gains' chattering; docs/tuning.md, "Loss").
    - ``cvar_alpha``: tail level alpha in [0, 1) (0.9: the worst 10 %).
    - ``cvar_weight``: lambda >= 0 (0: the mean only).
    - ``max_failure_fraction``: the largest tolerated share of failed samples in a batch
      (0.1: at the design-rule gains 17 of the bucket's 2048 default training plants, 0.8 %,
      are invalid over 4 s -- RMS error beyond 5 % of the stroke or an implausible observer
      estimate -- so a 64-plant batch holds 2 of them in 9 % of the steps).
    - ``failure_cost``: the cost an invalid sample counts with in the mean and the CVaR
      (a constant: no derivative; 0 excludes invalid samples from the loss instead). Excluding
      them would reward gains that push a bad plant over the validity limits (its cost would
      drop from the largest of the batch to nothing); 1000 is the position cost of a 31.6 mm
      RMS error, above every valid sample of the default box at the design-rule gains.
    """

    position_scale_m: float = eqx.field(static=True, default=1.0e-3)
    force_weight: float = eqx.field(static=True, default=0.01)
    force_scale_N: float = eqx.field(static=True, default=1.0e3)
    chattering_weight: float = eqx.field(static=True, default=0.25)
    chattering_scale_V_per_s: float = eqx.field(static=True, default=1.0e3)
    saturation_weight: float = eqx.field(static=True, default=1.0)
    chattering_limit_V_per_s: float = eqx.field(static=True, default=0.0)
    chattering_limit_weight: float = eqx.field(static=True, default=1.0)
    cvar_alpha: float = eqx.field(static=True, default=0.9)
    cvar_weight: float = eqx.field(static=True, default=1.0)
    max_failure_fraction: float = eqx.field(static=True, default=0.1)
    failure_cost: float = eqx.field(static=True, default=1000.0)

    def __check_init__(self):
        for name in ("position_scale_m", "force_scale_N", "chattering_scale_V_per_s"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"LossConfig.{name}: must be finite and > 0, got {v!r}")
        names = (
            "force_weight",
            "chattering_weight",
            "saturation_weight",
            "cvar_weight",
            "chattering_limit_V_per_s",
            "chattering_limit_weight",
        )
        for name in names:
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"LossConfig.{name}: must be finite and >= 0, got {v!r}")
        if not 0 <= self.cvar_alpha < 1:
            raise ValueError(f"LossConfig.cvar_alpha: must lie in [0, 1), got {self.cvar_alpha!r}")
        if not (np.isfinite(self.failure_cost) and self.failure_cost >= 0):
            raise ValueError(
                f"LossConfig.failure_cost: must be finite and >= 0, got {self.failure_cost!r}"
            )
        if not 0 <= self.max_failure_fraction <= 1:
            raise ValueError(
                "LossConfig.max_failure_fraction: must lie in [0, 1], "
                f"got {self.max_failure_fraction!r}"
            )


class SampleCosts(eqx.Module):
    """Per-sample cost and its terms (each [N]); ``valid`` marks the samples that count."""

    total: Float[Array, " N"]
    position: Float[Array, " N"]
    force: Float[Array, " N"]
    chattering: Float[Array, " N"]
    saturation: Float[Array, " N"]
    valid: Bool[Array, " N"]


class LossInfo(eqx.Module):
    """What :func:`robust_loss` also reports (scalars): the loss's parts and failures."""

    loss: Float[Array, ""]
    mean: Float[Array, ""]
    cvar: Float[Array, ""]
    failed: Float[Array, ""]  # number of masked samples
    samples: Float[Array, ""]
    position_mean: Float[Array, ""]
    force_mean: Float[Array, ""]
    chattering_mean: Float[Array, ""]
    saturation_mean: Float[Array, ""]


class TooManyFailuresError(RuntimeError):
    """Raised when a batch has more failed samples than ``max_failure_fraction`` allows."""


def sample_valid(metrics: Metrics, status: ArrayLike) -> Bool[Array, " N"]:
    """Samples whose status is ok and whose metrics used by the loss are all finite."""
    finite = jnp.isfinite(metrics.rms_position_error_m)
    for name in ("rms_force_error_N", "control_total_variation_V", "saturation_fraction"):
        finite = finite & jnp.isfinite(getattr(metrics, name))
    return finite & (jnp.asarray(status) == RESULTS.ok)


def sample_costs(
    metrics: Metrics,
    status: ArrayLike,
    config: LossConfig = LossConfig(),
    *,
    scored_time: float,
    chattering_limit: Float[ArrayLike, ""] | None = None,
) -> SampleCosts:
    """Per-sample cost (module docstring) from batched metrics and status flags.

    ``scored_time`` is the window the metrics cover, ``duration - metric_start`` [s]. Failed
    samples get cost 0 and ``valid = False``; their metrics are replaced before use, so no
    NaN or inf propagates into values or derivatives. ``chattering_limit``: TV_lim [V/s] as
    a (traced) value in place of ``config.chattering_limit_V_per_s`` (``<= 0``: no hinge), so
    that programs that differ only in it are one program.
    """
    valid = sample_valid(metrics, status)

    def safe(x):
        # First where of the double-where trick: the arithmetic below never sees a NaN.
        return jnp.where(valid, x, jnp.ones_like(x))

    e = safe(metrics.rms_position_error_m) / config.position_scale_m
    f = safe(metrics.rms_force_error_N) / config.force_scale_N
    tv_rate = safe(metrics.control_total_variation_V) / scored_time
    position = e**2
    force = config.force_weight * f**2
    chattering = config.chattering_weight * tv_rate / config.chattering_scale_V_per_s
    if chattering_limit is None and config.chattering_limit_V_per_s > 0:
        chattering_limit = config.chattering_limit_V_per_s
    if chattering_limit is not None:  # else no term at all; a traced limit <= 0: no hinge
        limit = jnp.asarray(chattering_limit, tv_rate.dtype)
        on = limit > 0
        excess = jnp.maximum(tv_rate / jnp.where(on, limit, 1.0) - 1.0, 0.0)
        chattering = chattering + jnp.where(on, config.chattering_limit_weight * excess, 0.0)
    saturation = config.saturation_weight * safe(metrics.saturation_fraction)
    total = position + force + chattering + saturation

    def mask(x, fill=0.0):
        # Second where: failed samples contribute a constant (0, or the failure cost for the
        # total) with a zero derivative.
        return jnp.where(valid, x, jnp.full_like(x, fill))

    return SampleCosts(
        mask(total, config.failure_cost),
        mask(position),
        mask(force),
        mask(chattering),
        mask(saturation),
        valid,
    )


def cvar(
    values: Float[ArrayLike, " N"], alpha: float = 0.9, valid: Bool[ArrayLike, " N"] | None = None
) -> Float[Array, ""]:
    """Conditional value at risk: the mean of the largest ``1 - alpha`` share of ``values``.

    With ``n`` valid samples the tail holds ``k = (1 - alpha) n`` of them (at least one). When
    ``k`` is not an integer the boundary sample counts with weight ``k - floor(k)``, so the
    result is continuous in ``values`` and equals ``max`` for ``k <= 1`` and the mean for
    ``alpha = 0``. Samples with ``valid = False`` are ignored. Differentiable (a sort and a
    weighted sum; the derivative is ``1/k`` on the tail samples).
    """
    values = jnp.asarray(values)
    if valid is None:
        valid = jnp.ones(values.shape, bool)
    valid = jnp.asarray(valid)
    n_valid = jnp.sum(valid.astype(values.dtype))
    k = jnp.maximum((1.0 - alpha) * n_valid, 1.0)
    # Invalid samples sort below every valid one and fall outside the tail (weight 0).
    low = jnp.min(jnp.where(valid, values, jnp.inf))
    low = jnp.where(n_valid > 0, low, 0.0)
    ordered = -jnp.sort(-jnp.where(valid, values, low - 1.0))  # descending
    rank = jnp.arange(values.shape[0], dtype=values.dtype)
    weights = jnp.clip(k - rank, 0.0, 1.0) / k
    # No valid sample at all: 0 (the failures are counted and reported separately).
    return jnp.where(n_valid > 0, jnp.sum(weights * ordered), 0.0)


def aggregate(costs: SampleCosts, config: LossConfig = LossConfig()) -> tuple[Array, LossInfo]:
    """``mean + lambda CVaR_alpha`` of the valid samples' costs, and a :class:`LossInfo`."""
    valid = costs.valid
    w = valid.astype(costs.total.dtype)
    n_valid = jnp.maximum(jnp.sum(w), 1.0)

    def mean(x):
        return jnp.sum(w * x) / n_valid

    # With a failure cost, invalid samples count (at that constant cost) in the mean and CVaR.
    counted = valid if config.failure_cost == 0 else jnp.ones_like(valid)
    wc = counted.astype(costs.total.dtype)
    tail = cvar(costs.total, config.cvar_alpha, counted)
    mu = jnp.sum(wc * costs.total) / jnp.maximum(jnp.sum(wc), 1.0)
    loss = mu + config.cvar_weight * tail
    info = LossInfo(
        loss=loss,
        mean=mu,
        cvar=tail,
        failed=jnp.sum(1.0 - w),
        samples=jnp.asarray(valid.shape[0], costs.total.dtype),
        position_mean=mean(costs.position),
        force_mean=mean(costs.force),
        chattering_mean=mean(costs.chattering),
        saturation_mean=mean(costs.saturation),
    )
    return loss, info


def robust_loss(
    metrics: Metrics,
    status: ArrayLike,
    config: LossConfig = LossConfig(),
    *,
    scored_time: float,
    chattering_limit: Float[ArrayLike, ""] | None = None,
) -> tuple[Float[Array, ""], LossInfo]:
    """The robust loss of a batch of runs: per-sample costs, then mean + lambda CVaR.

    ``metrics`` and ``status`` are batched (leading axis N), e.g. from
    :func:`~jaxhydro.batch.simulate_scenarios`; ``scored_time = duration - metric_start`` [s].
    Returns ``(loss, info)``. Pure and differentiable with respect to anything the metrics
    depend on. ``chattering_limit``: as for :func:`sample_costs`.
    """
    costs = sample_costs(
        metrics, status, config, scored_time=scored_time, chattering_limit=chattering_limit
    )
    return aggregate(costs, config)


def check_failures(info: LossInfo, config: LossConfig = LossConfig(), where: str = "batch"):
    """Raise :class:`TooManyFailuresError` if the failed share of ``info`` exceeds the limit."""
    failed, samples = float(info.failed), float(info.samples)
    if samples > 0 and failed / samples > config.max_failure_fraction:
        raise TooManyFailuresError(
            f"{where}: {int(failed)} of {int(samples)} simulations failed (invalid: non-finite, "
            "solver failure or outside the validity limits), more than "
            f"max_failure_fraction = {config.max_failure_fraction:g}; "
            "the gains have left the region where the closed loop is well defined. Lower the "
            "learning rate, tighten the gain bounds, or raise max_failure_fraction."
        )


def scored_time(options) -> float:
    """The window the streaming metrics cover, ``duration - metric_start`` [s]."""
    return float(options.duration - options.metric_start)


__all__ = [
    "COST_TERMS",
    "LossConfig",
    "LossInfo",
    "SampleCosts",
    "TooManyFailuresError",
    "aggregate",
    "check_failures",
    "cvar",
    "robust_loss",
    "sample_costs",
    "sample_valid",
    "scored_time",
]

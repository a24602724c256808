"""4-way critically-centred servo valve: turbulent orifice flows (paper eq. 3; docs/model.md)."""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import ArrayLike


def regularised_sqrt(dp: ArrayLike, transition_pressure: ArrayLike):
    """Signed square root of a pressure drop, laminar near zero [sqrt(Pa)].

    ``dp / (dp^2 + p_tr^2)^(1/4)``: equals ``sign(dp) sqrt(|dp|)`` for ``|dp| >> p_tr``, is
    linear with slope ``p_tr^(-1/2)`` through zero, and is smooth everywhere, so the Jacobian and
    gradients stay finite at zero pressure drop (as the laminar transition region of
    fluid-power simulators does). Reverse flow (dp < 0) is allowed.

    Evaluated as ``dp r^3 / s`` with ``s = dp^2 + p_tr^2`` and ``r = sqrt(sqrt(s)) = s^(1/4)``
    (two square roots, one division; relative error within the first-order rounding bound
    of 6 eps, tested against 50-digit decimal arithmetic). The algebraically equal
    ``dp / sqrt(sqrt(s))`` or ``dp sqrt(1 / sqrt(s))`` is rewritten by XLA into a reciprocal
    square root, which is expensive on a CPU. See docs/design.md, Orifice root formulation.
    """
    numerator, s = regularised_sqrt_fraction(dp, transition_pressure)
    return numerator / s


def regularised_sqrt_fraction(dp: ArrayLike, transition_pressure: ArrayLike) -> tuple:
    """:func:`regularised_sqrt` as the fraction ``(dp r^3, s)``, ``s = dp^2 + p_tr^2 > 0``,
    ``r = s^(1/4)``: for callers that fold the division into one they make anyway
    (:func:`~jaxhydro.plant.plant_vector_field`)."""
    s = dp * dp + transition_pressure**2
    r = jnp.sqrt(jnp.sqrt(s))
    return dp * (r * r * r), s


def _orifice_drops(spool, p_cap, p_rod, plant):
    """Pressure drops across the metering edges: u >= 0 connects supply to the cap side and
    the rod side to tank; u < 0 the reverse [Pa]."""
    ps, pt = plant.supply_pressure, plant.tank_pressure
    extend = spool >= 0
    dp1 = jnp.where(extend, ps - p_cap, p_cap - pt)
    dp2 = jnp.where(extend, p_rod - pt, ps - p_rod)
    return dp1, dp2


def valve_flows(spool, p_cap, p_rod, plant):
    """Flows (Q1 into the cap chamber, Q2 out of the rod chamber) [m^3/s].

    ``spool`` is the effective spool opening in volts (after saturation and spool lag).
    u >= 0 connects supply to the cap side and the rod side to tank; u < 0 the reverse.
    """
    dp1, dp2 = _orifice_drops(spool, p_cap, p_rod, plant)
    ptr = plant.transition_pressure
    q1 = plant.valve_flow_gain * spool * regularised_sqrt(dp1, ptr)
    q2 = plant.valve_flow_gain * spool * regularised_sqrt(dp2, ptr)
    return q1, q2


def valve_flow_fractions(spool, p_cap, p_rod, plant) -> tuple:
    """The flows of :func:`valve_flows` as fractions ``(n1, s1, n2, s2)``: ``Q1 = n1 / s1``,
    ``Q2 = n2 / s2`` with ``s1, s2 > 0`` [m^3/s Pa^2, Pa^2] (equal up to rounding)."""
    dp1, dp2 = _orifice_drops(spool, p_cap, p_rod, plant)
    gain = plant.valve_flow_gain * spool
    n1, s1 = regularised_sqrt_fraction(dp1, plant.transition_pressure)
    n2, s2 = regularised_sqrt_fraction(dp2, plant.transition_pressure)
    return gain * n1, s1, gain * n2, s2


def spool_position(command, spool_start, elapsed, time_constant):
    """Exact first-order spool response to a command held since the period start [V].

    With the command held constant over a control period (zero-order hold) the lag
    ``tau s' = u - s`` has the closed form ``u + (s0 - u) exp(-elapsed/tau)``; ``tau = 0``
    means no lag. Using the closed form keeps the ODE non-stiff for any tau.
    """
    if isinstance(elapsed, (int, float)) and elapsed == 0:
        # exp(0) = 1 exactly: skip the exponential (a stage at the period start).
        decay = jnp.where(time_constant > 0, 1.0, 0.0)
    else:
        safe_tau = jnp.where(time_constant > 0, time_constant, 1.0)
        decay = jnp.where(time_constant > 0, jnp.exp(-elapsed / safe_tau), 0.0)
    return command + (spool_start - command) * decay

"""Asymmetric single-rod cylinder with a 4-way servo valve (paper eqs. 1-3, docs/model.md, "Plant").

State ``[y, v, p1, p2]``: piston displacement from full retraction [m], velocity [m/s], cap-side
pressure [Pa], rod-side pressure [Pa].
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import ArrayLike

from ._friction import total_friction
from ._params import PlantParams, chamber_volumes, fold_divisions, hydraulic_force
from ._valve import valve_flow_fractions, valve_flows


class PlantState(eqx.Module):
    """Continuous plant state."""

    position: ArrayLike  # y [m], 0 = fully retracted
    velocity: ArrayLike  # y' [m/s]
    p_cap: ArrayLike  # p1 [Pa]
    p_rod: ArrayLike  # p2 [Pa]


def end_stop_force(position, velocity, plant: PlantParams):
    """Spring-damper contact force at y = 0 and y = L, pushing back into the stroke [N].

    ``F = -k d - clip(c v, -k |d|, k |d|)`` with the penetration ``d = min(y, 0) + max(y - L,
    0)``: a Kelvin-Voigt contact whose damper force is bounded by the spring force. The
    bound makes the force continuous in time at first contact and at separation (a plain
    ``-c v`` jumps by ``c v`` there, e.g. 13 kN for the boom at 0.13 m/s) and keeps the stop
    from pulling the piston back while it separates. A jump in the force limits every
    fixed-step integrator to first order at each impact; with it continuous, RK steps keep
    their accuracy. The damper ramps in over the first ``c |v| / k`` of
    penetration (0.1 mm at 0.1 m/s with the shipped k = 1e8 N/m, c = 1e5 N s/m), the role of
    the penetration ramp of the damping in multibody contact models.
    """
    penetration = jnp.minimum(position, 0.0) + jnp.maximum(position - plant.stroke, 0.0)
    spring = plant.end_stop_stiffness * penetration
    bound = jnp.abs(spring)
    damper = jnp.clip(plant.end_stop_damping * velocity, -bound, bound)
    return -spring - damper


def _gate(dp, p, lower, upper):
    # Pressures stay physical: a chamber at the lower (cavitation) or upper (relief) bound can
    # not be driven further outward.
    return jnp.where(((p <= lower) & (dp < 0)) | ((p >= upper) & (dp > 0)), 0.0, dp)


def plant_vector_field(
    state: PlantState, spool, plant: PlantParams, task_load: ArrayLike = 0.0
) -> PlantState:
    """Time derivative of the plant state for effective spool opening ``spool`` [V].

    ``task_load``: a task force opposing extension [N] (:class:`~jaxhydro.plant.AbstractLoad`),
    on top of the plant's constant ``external_load``.

    **Divisions in float32.** A division costs many multiplications on a CPU. In float32
    the field divides once per evaluation, where eqs. 1-3 as written divide seven times:
    divisions by parameters become products with their reciprocals (``1 / m`` here,
    ``1 / v_s`` and ``1 / v_eps`` in the friction: reciprocals of loop-invariant parameters are
    computed once per run, since XLA hoists them out of the loop and the Runge-Kutta stages
    share them), and the two flows' and the two chambers' quotients come from one division
    (below). The rates differ from the quotients' by rounding only (within 32 eps of the
    scale of their terms). Float64 keeps the quotients as written (eqs. 1-3), so float64
    results keep their rounding. See docs/design.md, Divisions in float32.
    """
    y, v, p1, p2 = state.position, state.velocity, state.p_cap, state.p_rod
    # The chamber volumes and the leakage first, then the force, then the flows: in this order
    # of uses reverse mode sums each input's cotangents as it always did (bit-identical
    # gradients), so the volumes are not left to chamber_pressure_rates.
    v1, v2 = chamber_volumes(y, plant)
    leak = plant.leakage * (p1 - p2)
    force = hydraulic_force(p1, p2, plant)
    net_force = (
        force
        - total_friction(v, plant)
        - plant.external_load
        - task_load
        + end_stop_force(y, v, plant)
    )
    if not fold_divisions(p1):
        accel = net_force / plant.mass
    else:
        accel = net_force * (1.0 / plant.mass)
    dp1, dp2 = _pressure_rates(v1, v2, leak, v, p1, p2, spool, plant)
    return PlantState(v, accel, dp1, dp2)


def chamber_pressure_rates(position, velocity, p_cap, p_rod, spool, plant: PlantParams):
    """Rates of the cap- and rod-side pressures ``(p1', p2')`` [Pa/s] (eqs. 2-3) of a piston at
    ``position`` [m] moving at ``velocity`` [m/s], for effective spool opening ``spool`` [V]:

        p1' = beta / V1 (Q1 - A1 v - C_ip (p1 - p2)),
        p2' = beta / V2 (-Q2 + A2 v + C_ip (p1 - p2)),

    gated at 0 and the relief pressure (a chamber there is not driven further outward). The
    valve's supply is ``plant.supply_pressure``. The one implementation of the pressure
    equations, used by :func:`plant_vector_field` and by the arm (:mod:`jaxhydro.arm`), which
    sets the supply pressure to its supply node's. Float32 folds the divisions as
    :func:`plant_vector_field` describes.
    """
    v1, v2 = chamber_volumes(position, plant)
    leak = plant.leakage * (p_cap - p_rod)
    return _pressure_rates(v1, v2, leak, velocity, p_cap, p_rod, spool, plant)


def _pressure_rates(v1, v2, leak, v, p1, p2, spool, plant: PlantParams):
    # eqs. 2-3 from the chamber volumes and the leakage flow (chamber_pressure_rates)
    if not fold_divisions(p1):
        q1, q2 = valve_flows(spool, p1, p2, plant)
        dp1 = plant.bulk_modulus / v1 * (q1 - plant.area_cap * v - leak)
        dp2 = plant.bulk_modulus / v2 * (-q2 + plant.area_rod * v + leak)
    else:
        # Q1 = n1 / s1, Q2 = n2 / s2, so dp1 = beta / V1 (Q1 - A1 v - C_ip (p1 - p2)) =
        # beta (n1 - (A1 v + leak) s1) / (V1 s1), dp2 likewise: the four quotients from one
        # division by (V1 s1)(V2 s2), within float32's range (3.4e38) by far: below 4e32 m^6
        # Pa^4 for chambers up to 0.02 m^3 (the shipped axes': ~1e-3) and pressure drops up
        # to 1e9 Pa (relief: 2.1e7).
        n1, s1, n2, s2 = valve_flow_fractions(spool, p1, p2, plant)
        d1, d2 = v1 * s1, v2 * s2
        scale = plant.bulk_modulus / (d1 * d2)
        dp1 = (n1 - (plant.area_cap * v + leak) * s1) * (d2 * scale)
        dp2 = (-n2 + (plant.area_rod * v + leak) * s2) * (d1 * scale)
    lower, upper = jnp.zeros_like(p1), plant.relief_pressure
    return _gate(dp1, p1, lower, upper), _gate(dp2, p2, lower, upper)


def cylinder_force(position, velocity, p_cap, p_rod, plant: PlantParams):
    """Force of the cylinder on its load, extending positive [N]: the hydraulic force
    ``A1 p1 - A2 p2`` less the friction (viscous, Coulomb, Stribeck) plus the end-stop contact
    force, at piston ``position`` [m] and ``velocity`` [m/s]. The plant's ``mass`` and
    ``external_load`` do not enter (the arm supplies both through its mechanics)."""
    return (
        hydraulic_force(p_cap, p_rod, plant)
        - total_friction(velocity, plant)
        + end_stop_force(position, velocity, plant)
    )


def clip_pressures(state: PlantState, plant: PlantParams) -> PlantState:
    """Project pressures back into [0, relief] (after a step may overshoot the bound)."""
    return PlantState(
        state.position,
        state.velocity,
        jnp.clip(state.p_cap, 0.0, plant.relief_pressure),
        jnp.clip(state.p_rod, 0.0, plant.relief_pressure),
    )


def null_pressures(plant: PlantParams, load: ArrayLike | None = None):
    """Chamber pressures at rest that balance ``load`` with a centred valve [Pa].

    Besides the force balance A1 p1 - A2 p2 = load, the pressures are those a critically
    centred valve settles to with matched orifices: flow continuity A2 Q1 = A1 Q2 for a small
    opening gives A2^2 (P_S - p1) = A1^2 (p2 - P_T).
    """
    f = plant.external_load if load is None else load
    a1, a2, ps, pt = plant.area_cap, plant.area_rod, plant.supply_pressure, plant.tank_pressure
    r = (a2 / a1) ** 2
    # p2 = P_T + r (P_S - p1);  a1 p1 - a2 p2 = f
    p1 = (f + a2 * (pt + r * ps)) / (a1 + a2 * r)
    p2 = pt + r * (ps - p1)
    return p1, p2


def initial_plant_state(plant: PlantParams, position: ArrayLike, pressures=None) -> PlantState:
    """Plant at rest at ``position``; ``pressures=(p1, p2)`` or the load-balancing null ones."""
    p1, p2 = null_pressures(plant) if pressures is None else pressures
    zero = jnp.zeros_like(jnp.asarray(position))
    return PlantState(jnp.asarray(position), zero, jnp.asarray(p1) + zero, jnp.asarray(p2) + zero)

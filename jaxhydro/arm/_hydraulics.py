"""The hydraulically actuated arm: three cylinder/valve axes on the arm's linkage, fed by one
pump through a supply node (docs/arm.md, "Hydraulics").

Each cylinder is the single-axis model (:mod:`jaxhydro.plant._cylinder`, paper eqs. 1-3: the
same valve, chambers, leakage, pressure gates, friction and end stops) with its piston
position and velocity taken from the joint state,

    y_i = l_i(q) - l_retracted,i,      y_i' = (dl_i/dq_i) qd_i,

its valve supplied at the supply-node pressure ``p_s`` instead of a constant ``P_S``, and its
force ``F_i = A1 p1 - A2 p2 - F_friction(y') + F_end_stop(y, y')`` entering the joint torques
``tau_i = F_i dl_i/dq_i``; the arm's mechanics gives ``qdd`` as
:func:`~jaxhydro.arm.arm_joint_acceleration` does, ``M^-1 (tau + J_tip^T F_tip - C qd - g)``.
The supply node collects a fixed-displacement pump's flow ``Q_P`` and hands it to the valves
and the main relief valve,

    p_s' = beta_s / V_s (Q_P - sum_i Q_s,i - Q_relief(p_s)),

with ``Q_s,i`` the flow valve i draws from the supply (``Q1`` for a positive spool, ``-Q2``
for a negative one) and ``Q_relief = Q_P rho((p_s - p_relief) / dp_override)``, ``rho(x) =
softplus(k x) / k`` with ``k = 20``: a steep, smooth opening at the setting that passes the
whole pump flow at ``dp_override`` above it. The constant-supply axes are the limit of an
unlimited pump (``Q_P -> inf``, demand/``Q_P`` -> 0): the relief then passes nearly all of it
and ``p_s`` stays at :func:`relief_limit_pressure` whatever the valves draw;
``SupplyParams.constant_supply`` takes that limit (``p_s' = 0``).

The axes' ``mass``, ``external_load`` and ``supply_pressure`` are not used: the mechanics
supplies the mass and gravity, the supply node the pressure.
"""

from __future__ import annotations

import dataclasses
from importlib import resources

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from .._util import is_concrete as _is_concrete
from ..io._files import parse_toml
from ..plant._cylinder import (
    _gate,
    chamber_pressure_rates,
    cylinder_force,
    null_pressures,
)
from ..plant._params import PlantParams, load_axis
from ..plant._params import _from_toml as _axis_from_toml
from ..plant._valve import valve_flows
from ._dynamics import (
    bias_forces,
    gravity_loads,
    joint_acceleration,
    mass_matrix,
    solve3,
)
from ._kinematics import axis_cylinder_length, cylinder_moment_arms, tip_force_torques
from ._params import ARMS, AXES, ArmParams, load_arm

RELIEF_SHARPNESS = 20.0  # k of the relief opening rho(x) = softplus(k x) / k [1]


class SupplyParams(eqx.Module):
    """The supply: a fixed-displacement pump, the main relief valve and the supply node.

    ``constant_supply=True`` is the unlimited-pump limit: the supply pressure state stays at
    its initial value (``p_s' = 0``), as the single-axis model's constant ``P_S``.
    """

    pump_flow: Float[ArrayLike, ""]  # Q_P, the pump's delivery (its flow limit) [m^3/s]
    relief_pressure: Float[ArrayLike, ""]  # p_relief, main relief setting [Pa]
    relief_override: Float[ArrayLike, ""]  # rise above the setting passing all of Q_P [Pa]
    volume: Float[ArrayLike, ""]  # V_s, oil volume of pump line, hoses and galleries [m^3]
    bulk_modulus: Float[ArrayLike, ""]  # beta_s, effective bulk modulus of that volume [Pa]
    tank_pressure: Float[ArrayLike, ""]  # P_T, lower bound of the supply pressure [Pa]
    constant_supply: bool = eqx.field(static=True, default=False)  # unlimited-pump limit

    def __check_init__(self):
        values = {
            f.name: getattr(self, f.name)
            for f in dataclasses.fields(self)
            if f.name != "constant_supply"
        }
        if not all(_is_concrete(v) for v in values.values()):
            return
        for name, v in values.items():
            a = np.asarray(v, dtype=float)
            if not np.all(np.isfinite(a)):
                raise ValueError(f"supply parameters: field {name!r} is not finite: {v!r}")
        for name, unit in (
            ("relief_pressure", "Pa"),
            ("relief_override", "Pa"),
            ("volume", "m^3"),
            ("bulk_modulus", "Pa"),
        ):
            if not np.all(np.asarray(values[name]) > 0):
                raise ValueError(
                    f"supply parameters: field {name!r} must be > 0 [{unit}], got {values[name]!r}"
                )
        for name, unit in (("pump_flow", "m^3/s"), ("tank_pressure", "Pa")):
            if not np.all(np.asarray(values[name]) >= 0):
                raise ValueError(
                    f"supply parameters: field {name!r} must be >= 0 [{unit}], got {values[name]!r}"
                )
        if not np.all(np.asarray(values["tank_pressure"]) < np.asarray(values["relief_pressure"])):
            raise ValueError(
                "supply parameters: field 'relief_pressure' must exceed 'tank_pressure'"
            )


def default_supply(constant_supply: bool = False) -> SupplyParams:
    """The mini arm's supply [E]: 40 l/min (6.67e-4 m^3/s) fixed-displacement pump, main relief
    at the shipped axes' 14 MPa supply with 0.5 MPa override, 2 l of line at 1 GPa, tank 0."""
    f = jnp.result_type(float)
    return SupplyParams(
        pump_flow=jnp.asarray(40e-3 / 60, f),
        relief_pressure=jnp.asarray(14e6, f),
        relief_override=jnp.asarray(0.5e6, f),
        volume=jnp.asarray(2e-3, f),
        bulk_modulus=jnp.asarray(1e9, f),
        tank_pressure=jnp.asarray(0.0, f),
        constant_supply=constant_supply,
    )


class ArmState(eqx.Module):
    """Continuous state of the hydraulic arm (leading batch axes allowed)."""

    q: Float[ArrayLike, "3"]  # joint angles boom, stick, bucket [rad]
    qd: Float[ArrayLike, "3"]  # joint rates [rad/s]
    p_cap: Float[ArrayLike, "3"]  # cap-side pressure per cylinder [Pa]
    p_rod: Float[ArrayLike, "3"]  # rod-side pressure per cylinder [Pa]
    p_supply: Float[ArrayLike, ""]  # supply-node pressure p_s [Pa]


class ArmPlant(eqx.Module):
    """The hydraulic arm: mechanics, three axes and the supply.

    ``axes`` is one :class:`~jaxhydro.plant.PlantParams` whose every field holds the three
    axes' values (boom, stick, bucket) along its last dimension (:func:`stack_axes`);
    :meth:`axis` takes one out. ``locked`` holds joints still (``q_i' = 0``, ``qd_i' = 0``;
    the free joints move under the reduced mass matrix): ``(False, True, True)`` reduces the
    arm to its boom axis.
    """

    arm: ArmParams  # linkage, link inertia, gravity
    axes: PlantParams  # per-axis cylinder and valve, fields of shape (..., 3)
    supply: SupplyParams  # pump, relief, supply node
    locked: tuple[bool, bool, bool] = eqx.field(static=True, default=(False, False, False))

    def __check_init__(self):
        if len(self.locked) != 3:
            raise ValueError(f"arm plant: field 'locked' must have 3 flags, got {self.locked!r}")
        stroke = self.axes.stroke
        if _is_concrete(stroke) and np.shape(stroke)[-1:] != (3,):
            raise ValueError(
                "arm plant: field 'axes' must hold three axes (last dimension 3), got stroke "
                f"of shape {np.shape(stroke)}"
            )
        if _is_concrete(stroke) and _is_concrete(self.arm.geometry.stroke):
            a, b = np.asarray(stroke), np.asarray(self.arm.geometry.stroke)
            if not np.allclose(a, b, rtol=1e-9, atol=0):
                raise ValueError(
                    f"arm plant: field 'axes' strokes {a} m differ from the arm's cylinder "
                    f"strokes {b} m"
                )

    def axis(self, i: int) -> PlantParams:
        """The ``i``-th axis (0 boom, 1 stick, 2 bucket) as a single-axis ``PlantParams``."""
        return jax.tree_util.tree_map(lambda x: jnp.asarray(x)[..., i], self.axes)


def stack_axes(boom: PlantParams, stick: PlantParams, bucket: PlantParams) -> PlantParams:
    """One ``PlantParams`` with each field ``[boom, stick, bucket]`` along the last axis."""
    return jax.tree_util.tree_map(
        lambda *xs: jnp.stack([jnp.asarray(x) for x in xs], axis=-1), boom, stick, bucket
    )


def lock_joints(plant: ArmPlant, locked: tuple[bool, bool, bool]) -> ArmPlant:
    """``plant`` with the joints flagged in ``locked`` (boom, stick, bucket) held still."""
    return ArmPlant(plant.arm, plant.axes, plant.supply, tuple(bool(x) for x in locked))


SUPPLY_UNITS = {
    "pump_flow": "m^3/s",
    "relief_pressure": "Pa",
    "relief_override": "Pa",
    "volume": "m^3",
    "bulk_modulus": "Pa",
    "tank_pressure": "Pa",
}


def arm_plant_provenance(
    name: str = "mini", supply: SupplyParams | None = None, constant_supply: bool = False
) -> tuple[ArmPlant, dict[str, dict[str, str]]]:
    """Like :func:`load_arm_plant`, also returning the unit, tag and source of each axis and
    supply value (keys ``"<axis>.<field>"`` and ``"supply.<field>"``; empty for the mini arm,
    whose axes carry theirs in their own files)."""
    if name not in ARMS:
        raise ValueError(f"arm plant: unknown arm {name!r}; choose from {ARMS}")
    arm = load_arm(name)
    if name == "mini":
        axes = stack_axes(*(load_axis(a) for a in AXES))
        return ArmPlant(arm, axes, supply or default_supply(constant_supply)), {}
    where = f"arm {name!r}"
    text = resources.files("jaxhydro").joinpath("data", f"arm_{name}.toml").read_text()
    data = parse_toml(text, where)
    provenance: dict[str, dict[str, str]] = {}
    per_axis = []
    for axis in AXES:
        table = data.get("axes", {}).get(axis)
        if not isinstance(table, dict):
            raise ValueError(f"{where}: missing [axes.{axis}] table")
        params, prov = _axis_from_toml({"parameters": table}, f"{where}: axes.{axis}")
        per_axis.append(params)
        provenance.update({f"{axis}.{k}": v for k, v in prov.items()})
    if supply is None:
        table = data.get("supply")
        if not isinstance(table, dict):
            raise ValueError(f"{where}: missing [supply] table")
        values = {}
        for field, unit in SUPPLY_UNITS.items():
            entry = table.get(field)
            if not isinstance(entry, dict) or "value" not in entry:
                raise ValueError(f"{where}: supply.{field} needs a table with a 'value' key")
            if entry.get("unit") != unit:
                raise ValueError(
                    f"{where}: supply.{field} has unit {entry.get('unit')!r}, expected {unit!r}"
                )
            values[field] = jnp.asarray(float(entry["value"]), jnp.result_type(float))
            provenance[f"supply.{field}"] = {
                k: str(entry.get(k, "")) for k in ("unit", "tag", "source")
            }
        unknown = [k for k in table if k not in SUPPLY_UNITS]
        if unknown:
            raise ValueError(f"{where}: unknown supply field(s) {', '.join(unknown)}")
        supply = SupplyParams(**values, constant_supply=constant_supply)
    return ArmPlant(arm, stack_axes(*per_axis), supply), provenance


def load_arm_plant(
    name: str = "mini", supply: SupplyParams | None = None, constant_supply: bool = False
) -> ArmPlant:
    """A shipped arm on its axes and supply. ``"mini"``: the shipped boom, stick and bucket
    axes (``jaxhydro/data/{boom,stick,bucket}.toml``) on ``arm_mini.toml`` with
    :func:`default_supply`; ``"large"``: design A's cylinders and pumps, the ``[axes.<axis>]``
    and ``[supply]`` tables of ``arm_large.toml``. ``supply`` replaces the shipped supply;
    ``constant_supply`` takes the unlimited-pump limit. ``ValueError`` names the table and
    field of a missing, unknown or invalid value."""
    return arm_plant_provenance(name, supply, constant_supply)[0]


def _with_supply(axes: PlantParams, p_supply) -> PlantParams:
    p = jnp.asarray(p_supply)[..., None] + jnp.zeros_like(jnp.asarray(axes.supply_pressure))
    return eqx.tree_at(lambda a: a.supply_pressure, axes, p)


def relief_flow(p_supply: ArrayLike, supply: SupplyParams) -> Float[Array, "..."]:
    """Main relief flow ``Q_P rho((p_s - p_relief) / dp_override)`` [m^3/s] (module
    docstring): ``Q_P ln 2 / k`` at the setting, ``Q_P`` at the override above it."""
    x = (jnp.asarray(p_supply) - supply.relief_pressure) / supply.relief_override
    return supply.pump_flow * (jax.nn.softplus(RELIEF_SHARPNESS * x) / RELIEF_SHARPNESS)


def relief_limit_pressure(supply: SupplyParams) -> Float[Array, ""]:
    """Supply pressure at which the relief passes the whole pump flow [Pa]: ``p_relief +
    dp_override log(e^k - 1) / k``, the constant supply of the unlimited-pump limit."""
    k = RELIEF_SHARPNESS
    return supply.relief_pressure + supply.relief_override * float(np.log(np.expm1(k)) / k)


def supply_flows(
    spools: Float[ArrayLike, "3"],
    p_cap: Float[ArrayLike, "3"],
    p_rod: Float[ArrayLike, "3"],
    p_supply: ArrayLike,
    axes: PlantParams,
) -> Float[Array, "3"]:
    """Flow each valve draws from the supply node at pressure ``p_supply`` [m^3/s]: ``Q1``
    (into the cap side) for a spool ``>= 0``, ``-Q2`` (into the rod side) for a negative one;
    negative where a chamber above ``p_s`` pushes oil back."""
    spools = jnp.asarray(spools)
    q1, q2 = valve_flows(spools, p_cap, p_rod, _with_supply(axes, p_supply))
    return jnp.where(spools >= 0, q1, -q2)


def piston_states(
    q: Float[ArrayLike, "3"], qd: Float[ArrayLike, "3"], arm: ArmParams
) -> tuple[Float[Array, "3"], Float[Array, "3"], Float[Array, "3"]]:
    """Piston positions ``l_i(q) - l_retracted,i`` [m], velocities ``(dl_i/dq_i) qd_i`` [m/s]
    and the moment arms ``dl_i/dq_i`` [m/rad] of the three cylinders: each length and its
    slope from one forward-mode pass (``jax.jvp`` of
    :func:`~jaxhydro.arm.axis_cylinder_length`, the values of
    :func:`~jaxhydro.arm.piston_positions` and :func:`~jaxhydro.arm.cylinder_moment_arms`).
    No check of the pose: :func:`~jaxhydro.arm.within_strokes` is the run-time status."""
    g = arm.geometry
    q = jnp.asarray(q)
    pairs = [
        jax.jvp(lambda x, a=a: axis_cylinder_length(a, x, g), (q[i],), (jnp.ones_like(q[i]),))
        for i, a in enumerate(AXES)
    ]
    length = jnp.stack([p[0] for p in pairs])
    arms = jnp.stack([p[1] for p in pairs])
    return length - g.retracted_length, arms * jnp.asarray(qd), arms


def arm_vector_field(
    state: ArmState,
    spools: Float[ArrayLike, "3"],
    plant: ArmPlant,
    tip_force: Float[ArrayLike, "2"] | None = None,
) -> ArmState:
    """Time derivative of the arm's state for effective spool openings ``spools`` [V] (boom,
    stick, bucket) and a force on the bucket tip ``(F_x, F_y)`` [N] (world frame, default 0).

    Pistons from the joints, chamber pressures from the single-axis equations
    (:func:`~jaxhydro.plant._cylinder.chamber_pressure_rates`) with the valves at the supply
    pressure, cylinder forces into ``qdd`` (as :func:`~jaxhydro.arm.arm_joint_acceleration`),
    and the supply
    node ``p_s' = beta_s / V_s (Q_P - sum Q_s,i - Q_relief)``, gated at the tank pressure
    (module docstring). Locked joints (``plant.locked``) keep ``q_i' = qd_i' = 0``.
    """
    arm, axes, supply = plant.arm, plant.axes, plant.supply
    q, qd = jnp.asarray(state.q), jnp.asarray(state.qd)
    free = jnp.asarray([not x for x in plant.locked])
    any_locked = any(plant.locked)
    if any_locked:
        qd = jnp.where(free, qd, 0.0)
    if tip_force is None:
        tip_force = jnp.zeros(2, dtype=q.dtype)
    spools = jnp.asarray(spools)
    y, v, arms = piston_states(q, qd, arm)
    fed = _with_supply(axes, state.p_supply)
    dp1, dp2 = chamber_pressure_rates(y, v, state.p_cap, state.p_rod, spools, fed)
    force = cylinder_force(y, v, state.p_cap, state.p_rod, axes)
    # tau = F_i dl_i/dq_i + J_tip^T F_tip, qdd = M^-1 (tau - C qd - g): arm_joint_acceleration
    # with the moment arms computed once, above.
    tau = force * arms + tip_force_torques(q, tip_force, arm.geometry)
    if not any_locked:
        qdd = joint_acceleration(q, qd, tau, arm)
    else:
        rhs = jnp.where(free, tau - bias_forces(q, qd, arm), 0.0)
        both = free[:, None] & free[None, :]
        m = jnp.where(both, mass_matrix(q, arm), jnp.eye(3, dtype=q.dtype))
        qdd = solve3(m, rhs)
    if supply.constant_supply:
        dps = jnp.zeros_like(jnp.asarray(state.p_supply))
    else:
        demand = jnp.sum(supply_flows(spools, state.p_cap, state.p_rod, state.p_supply, axes), -1)
        net = supply.pump_flow - demand - relief_flow(state.p_supply, supply)
        dps = _gate(
            supply.bulk_modulus / supply.volume * net,
            jnp.asarray(state.p_supply),
            supply.tank_pressure,
            jnp.inf,
        )
    return ArmState(qd, qdd, dp1, dp2, dps)


def holding_state(
    q: Float[ArrayLike, "3"],
    plant: ArmPlant,
    p_supply: ArrayLike | None = None,
    tip_force: Float[ArrayLike, "2"] | None = None,
) -> ArmState:
    """The arm at rest in pose ``q`` [rad] with each cylinder at the null-balance pressures
    (:func:`~jaxhydro.plant.null_pressures` with supply ``p_s``) of its gravity load
    ``g_i(q) / (dl_i/dq_i)`` (and of the tip force's share, ``(J_tip^T F)_i / (dl_i/dq_i)``,
    opposing), so that ``qdd = 0``. ``p_supply`` defaults to :func:`relief_limit_pressure`."""
    q = jnp.asarray(q)
    arm = plant.arm
    ps = relief_limit_pressure(plant.supply) if p_supply is None else jnp.asarray(p_supply)
    load = gravity_loads(q, arm)
    if tip_force is not None:
        load = load - tip_force_torques(q, tip_force, arm.geometry) / cylinder_moment_arms(
            q, arm.geometry
        )
    p1, p2 = null_pressures(_with_supply(plant.axes, ps), load)
    return ArmState(q, jnp.zeros_like(q), p1, p2, ps + jnp.zeros((), q.dtype))


__all__ = [
    "ArmPlant",
    "ArmState",
    "RELIEF_SHARPNESS",
    "SUPPLY_UNITS",
    "SupplyParams",
    "arm_plant_provenance",
    "arm_vector_field",
    "default_supply",
    "holding_state",
    "load_arm_plant",
    "lock_joints",
    "piston_states",
    "relief_flow",
    "relief_limit_pressure",
    "stack_axes",
    "supply_flows",
]

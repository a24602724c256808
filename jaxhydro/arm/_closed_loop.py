"""The sampled-data closed loop of the arm: the paper's controller and observer on each axis,
the hydraulic arm in between (docs/arm.md, "Closed loop").

Each control period T (zero-order hold) every axis i (boom, stick, bucket) measures its piston
position ``y_i = l_i(q) - l_retracted,i`` and chamber pressures, runs its observer (eqs. 23-25)
and its controller (eqs. 20-21) against its own cylinder reference ``y_d,i(t)``, and commands its
valve; the arm (:func:`~jaxhydro.arm.arm_vector_field`: linkage, rigid-body dynamics, the three
cylinders on one supply node) is integrated over the period with fixed RK4 substeps, the
pressures projected onto their bounds after each substep as in the single-axis loop. The three
axes' control systems are one :class:`~jaxhydro.ControlSystem` whose leaves carry a leading axis
of length 3 (:func:`stack_control`): each axis its own gains and nominal model, one program.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float, Int

from ..control._gains import Gains, NominalModel
from ..control._systems import ControllerInput, ControlSystem, Measurement, as_control_system
from ..loop._closed_loop import RESULTS
from ..loop._metrics import Metrics, accumulate, finalize, init_accumulator
from ..loop._options import SimulationOptions
from ..loop._references import AbstractReference
from ..plant._params import hydraulic_force
from ..plant._period import _explicit_rk_step, _explicit_tableau
from ..plant._solvers import RK4
from ..plant._valve import spool_position
from ._dynamics import gravity_loads, reflected_masses
from ._hydraulics import (
    ArmPlant,
    ArmState,
    arm_vector_field,
    holding_state,
    relief_limit_pressure,
)
from ._kinematics import (
    joint_angles_from_lengths,
    linkage_margin,
    piston_positions,
    tip_jacobian,
    tip_position,
)
from ._tip_loads import AbstractTipLoad

_RK4_TABLEAU = _explicit_tableau(RK4())  # (a_lower, b_sol, c) as floats


class ArmLoopState(eqx.Module):
    """What the arm's loop carries from one control period to the next (per-axis leaves have
    a last dimension of 3, boom, stick, bucket)."""

    plant: ArmState
    observer: Any  # the observers' states, stacked over the axes
    controller: Any  # the controllers' states, stacked over the axes
    spool: Float[ArrayLike, "3"]  # spool openings at the period start [V]
    u: Float[ArrayLike, "3"]  # previous valve commands [V]


class ArmTrajectory(eqx.Module):
    """Sampled signals of an arm run, one row per control period (``[n]`` or ``[n, 3]``)."""

    t: Float[Array, " n"]  # sample time [s]
    q: Float[Array, "n 3"]  # joint angles [rad]
    qd: Float[Array, "n 3"]  # joint rates [rad/s]
    position: Float[Array, "n 3"]  # piston positions [m]
    reference: Float[Array, "n 3"]  # piston references y_d [m]
    p_cap: Float[Array, "n 3"]  # cap-side pressures [Pa]
    p_rod: Float[Array, "n 3"]  # rod-side pressures [Pa]
    p_supply: Float[Array, " n"]  # supply-node pressure [Pa]
    u: Float[Array, "n 3"]  # valve commands [V]
    force: Float[Array, "n 3"]  # hydraulic forces A1 p1 - A2 p2 [N]
    force_desired: Float[Array, "n 3"]  # desired forces F_d [N]
    tip: Float[Array, "n 2"]  # bucket tip position [m]
    tip_force: Float[Array, "n 2"]  # force on the bucket tip (F_x, F_y) [N], world frame


class ArmSimulationResult(eqx.Module):
    """What :func:`simulate_arm` returns."""

    metrics: Metrics  # per-axis tracking metrics (each field of shape [3])
    status: Int[Array, ""]  # RESULTS bits of any axis (0: every check passed)
    axis_status: Int[Array, "3"]  # RESULTS bits per axis
    final: ArmLoopState
    trajectory: ArmTrajectory | None


def stack_control(systems: Sequence[Gains | ControlSystem]) -> ControlSystem:
    """The three axes' control systems (boom, stick, bucket) as one :class:`ControlSystem`
    whose array leaves carry a leading axis of length 3.

    ``ValueError`` unless there are exactly three of the same controller and observer types.
    """
    systems = [as_control_system(s) for s in systems]
    if len(systems) != 3:
        raise ValueError(f"stack_control: need 3 control systems, got {len(systems)}")
    structures = {jax.tree.structure(s) for s in systems}
    if len(structures) != 1:
        raise ValueError(
            "stack_control: the three axes must use the same controller and observer types "
            f"(got {[type(s.controller).__name__ for s in systems]})"
        )
    return _stack(systems)


def _stack(trees):
    # the trees' leaves stacked along a new leading axis of length len(trees)
    return jax.tree.map(lambda *xs: jnp.stack([jnp.asarray(x) for x in xs]), *trees)


def stack_models(models: Sequence[NominalModel]) -> NominalModel:
    """Three nominal models (boom, stick, bucket) as one with leaves of leading length 3."""
    if len(models) != 3:
        raise ValueError(f"stack_models: need 3 nominal models, got {len(models)}")
    return _stack(models)


def pose_axes(
    plant: ArmPlant, q: Float[ArrayLike, "3"], mass_range: tuple[float, float] = (0.5, 2.0)
) -> list:
    """The three axes (boom, stick, bucket) as single-axis ``PlantParams`` at pose ``q``
    [rad]: each with the mass the arm reflects to its piston and the gravity load there
    (:func:`~jaxhydro.arm.reflected_masses`, :func:`~jaxhydro.arm.gravity_loads`) as its
    ``mass`` and ``external_load``, and the supply node's pressure with closed valves
    (:func:`~jaxhydro.arm.relief_limit_pressure`) as its ``supply_pressure``.

    The mass is clipped into ``mass_range`` times the axis's own ``mass`` (the default
    uncertainty box's range, inside which the design rules hold); ``(0, inf)`` keeps it."""
    mass = reflected_masses(q, plant.arm)
    load = gravity_loads(q, plant.arm)
    supply = relief_limit_pressure(plant.supply)
    lo, hi = mass_range
    out = []
    for i in range(3):
        axis = plant.axis(i)
        m = jnp.clip(mass[i], lo * axis.mass, hi * axis.mass)
        out.append(
            eqx.tree_at(
                lambda p: (p.mass, p.external_load, p.supply_pressure), axis, (m, load[i], supply)
            )
        )
    return out


def pose_models(
    plant: ArmPlant, q: Float[ArrayLike, "3"], mass_range: tuple[float, float] = (0.5, 2.0)
) -> NominalModel:
    """Nominal models of the three axes at pose ``q`` [rad] (:func:`pose_axes`,
    :meth:`~jaxhydro.NominalModel.from_plant`), stacked (:func:`stack_models`)."""
    return stack_models([NominalModel.from_plant(a) for a in pose_axes(plant, q, mass_range)])


def initial_pose(plant: ArmPlant, references: Sequence[AbstractReference]) -> Array:
    """Joint angles [rad] at which the pistons sit at the references' start ``y_d,i(0)``
    (:func:`~jaxhydro.arm.joint_angles_from_lengths`; ``ValueError`` naming the axis when a
    start lies outside its stroke)."""
    g = plant.arm.geometry
    y0 = jnp.stack([jnp.asarray(r(0.0)[0]) for r in references])
    return joint_angles_from_lengths(y0 + g.retracted_length, g)


def _tip_force(load, t, state: ArmState, g):
    # a constant force (or None) as it is; a tip load at the tip's position and velocity
    if not isinstance(load, AbstractTipLoad):
        return load
    velocity = tip_jacobian(state.q, g) @ state.qd
    return load(t, tip_position(state.q, g), velocity)


def _arm_rate(elapsed, state: ArmState, args) -> ArmState:
    # the arm's field a time ``elapsed`` [s] into the period starting at t0, the commands held
    u, spool_start, plant, tip_load, t0 = args
    spools = spool_position(u, spool_start, elapsed, plant.axes.spool_time_constant)
    force = _tip_force(tip_load, t0 + elapsed, state, plant.arm.geometry)
    return arm_vector_field(state, spools, plant, force)


def _rk4_period(
    state: ArmState, u, spool_start, plant: ArmPlant, tip_load, t0, period, substeps, unroll
):
    """RK4 over one period with the commands held (the single axis's unrolled stages,
    :func:`jaxhydro.plant._period._explicit_rk_step`), pressures projected after each
    substep; ``substeps`` equal steps, unrolled or in a ``fori_loop``."""
    h = period / substeps
    args = (u, spool_start, plant, tip_load, t0)

    def substep(i, state):
        return _clip(_explicit_rk_step(_RK4_TABLEAU, i * h, h, state, args, rate=_arm_rate), plant)

    if unroll:
        for i in range(substeps):
            state = substep(i, state)
        return state
    return jax.lax.fori_loop(0, substeps, substep, state)


def _clip(state: ArmState, plant: ArmPlant) -> ArmState:
    relief = plant.axes.relief_pressure
    return ArmState(
        state.q,
        state.qd,
        jnp.clip(state.p_cap, 0.0, relief),
        jnp.clip(state.p_rod, 0.0, relief),
        jnp.maximum(state.p_supply, plant.supply.tank_pressure),
    )


def _flag(condition, bit) -> Array:
    return jnp.where(condition, jnp.int32(int(bit)), jnp.int32(0))


def simulate_arm(
    plant: ArmPlant,
    control: ControlSystem,
    model: NominalModel,
    references: Sequence[AbstractReference],
    *,
    options: SimulationOptions = SimulationOptions(),
    tip_force: Float[ArrayLike, "2"] | AbstractTipLoad | None = None,
    initial_state: ArmState | None = None,
    save_trajectory: bool = True,
) -> ArmSimulationResult:
    """Simulate the arm's sampled-data closed loop (module docstring).

    **Arguments:**

    - ``plant``: the hydraulic arm (:class:`~jaxhydro.arm.ArmPlant`).
    - ``control``: the three axes' control systems stacked (:func:`stack_control`).
    - ``model``: the three axes' nominal models stacked (:func:`stack_models`,
      :func:`pose_models`).
    - ``references``: the boom's, stick's and bucket's piston references y_d(t) [m].
    - ``options``: duration, control period, substeps (``unroll_substeps=True`` unrolls
      them in the program: faster batched runs, longer compiles; default a loop;
      ``solver``/``integrator`` other than fixed-step RK4 are refused), scored window and
      status thresholds.
    - ``tip_force``: a constant force on the bucket tip ``(F_x, F_y)`` [N], or a tip load
      (:class:`~jaxhydro.arm.AbstractTipLoad`, e.g. the soil, :class:`TipSoilLoad`) evaluated
      at every stage at the tip's position and velocity; default none.
    - ``initial_state``: default the arm at rest at the references' start pose with the
      pressures that hold it (:func:`~jaxhydro.arm.holding_state`).
    - ``save_trajectory``: also return the sampled :class:`ArmTrajectory`.

    Pure and ``jit``/``vmap``/``grad`` compatible. Status per axis (``axis_status``) and
    combined (``status``): a non-finite state, a piston outside its stroke (beyond
    ``options.stroke_tolerance``), a bucket four-bar that cannot close (``left_stroke`` of
    the bucket), a pressure pinned at a bound longer than ``options.max_pinned_time``, an RMS
    error beyond ``options.max_rms_error_fraction`` of the stroke.

    ``ValueError`` for a solver or integrator other than fixed-step RK4, or not three
    references.
    """
    if options.solver != "rk4" or options.integrator != "steps":
        raise ValueError(
            "simulate_arm: options.solver must be 'rk4' with integrator='steps' (got "
            f"{options.solver!r}, {options.integrator!r})"
        )
    references = tuple(references)
    if len(references) != 3:
        raise ValueError(
            f"simulate_arm: need 3 references (boom, stick, bucket), got {len(references)}"
        )
    g = plant.arm.geometry
    axes = plant.axes
    dtype = jnp.result_type(
        axes.area_cap, *jax.tree.leaves(eqx.filter(control, eqx.is_inexact_array))
    )
    if initial_state is None:
        initial_state = holding_state(initial_pose(plant, references), plant)
    state0 = jax.tree.map(lambda x: jnp.asarray(x, dtype), initial_state)
    y0 = piston_positions(state0.q, g)
    observer0 = jax.vmap(lambda obs, y, m: obs.init(y, m))(control.observer, y0, model)
    controller0 = jax.vmap(lambda ctl, m: ctl.init(m, dtype))(control.controller, model)
    zero = jnp.zeros(3, dtype)
    loop0 = ArmLoopState(state0, observer0, controller0, zero, zero)
    acc0 = jax.tree.map(lambda x: x + zero, init_accumulator(dtype))
    period = options.control_period
    unroll = bool(options.unroll_substeps)  # None (default): a loop
    final_start = options.duration * 0.9
    stroke_tol = options.stroke_tolerance * g.stroke
    if tip_force is not None and not isinstance(tip_force, AbstractTipLoad):
        tip_force = jnp.asarray(tip_force, dtype)
    zero_force = jnp.zeros(2, dtype)

    def axis_control(ctrl, obs_state, ctrl_state, m, t, k, ref, meas):
        force_m = hydraulic_force(meas.p_cap, meas.p_rod, m)
        est, obs_next = ctrl.observer(obs_state, meas.position, force_m, m, period)
        out, ctrl_next = ctrl.controller(
            ControllerInput(t, k, ref, meas, force_m, est), ctrl_state, m, options
        )
        return out, obs_next, ctrl_next

    def step(carry, k):
        loop, acc, status, pinned = carry
        t = k.astype(dtype) * period
        s = loop.plant
        y = piston_positions(s.q, g)
        refs = jnp.stack([jnp.stack([jnp.asarray(r_, dtype) for r_ in r(t)]) for r in references])
        meas = Measurement(y, s.p_cap, s.p_rod)
        out, obs_next, ctrl_next = jax.vmap(axis_control, in_axes=(0, 0, 0, 0, None, None, 0, 0))(
            control, loop.observer, loop.controller, model, t, k, tuple(refs.T), meas
        )
        s_next = _rk4_period(
            s, out.u, loop.spool, plant, tip_force, t, period, options.substeps, unroll
        )
        spool_next = spool_position(out.u, loop.spool, period, axes.spool_time_constant)
        force = hydraulic_force(s.p_cap, s.p_rod, axes)
        du = jnp.where(k > 0, out.u - loop.u, 0.0)
        saturated = jnp.abs(out.u_unsaturated) >= model.max_voltage
        acc = accumulate(
            acc, t, y - refs[:, 0], force - out.force_desired, saturated, du,
            options.metric_start, final_start,
        )  # fmt: skip
        leaves = jax.tree.leaves((s_next, obs_next, ctrl_next))
        finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in leaves]))
        left = (y < -stroke_tol) | (y > g.stroke + stroke_tol)
        left = left.at[2].set(left[2] | (linkage_margin(s.q, g) < 0))
        relief = axes.relief_pressure
        at_bound = (s_next.p_cap <= 0) | (s_next.p_rod <= 0) | (s_next.p_cap >= relief)
        at_bound = at_bound | (s_next.p_rod >= relief)
        pinned = jnp.where(at_bound, pinned + period, 0.0)
        status = (
            status
            | _flag(~finite, RESULTS.nonfinite_state)
            | _flag(left, RESULTS.left_stroke)
            | _flag(pinned > options.max_pinned_time, RESULTS.pressure_pinned)
        )
        record = None
        if save_trajectory:
            record = ArmTrajectory(
                t, s.q, s.qd, y, refs[:, 0], s.p_cap, s.p_rod, s.p_supply, out.u, force,
                out.force_desired, tip_position(s.q, g),
                zero_force if tip_force is None else zero_force + _tip_force(tip_force, t, s, g),
            )  # fmt: skip
        loop_next = ArmLoopState(s_next, obs_next, ctrl_next, spool_next, out.u)
        return (loop_next, acc, status, pinned), record

    status0 = jnp.zeros(3, jnp.int32)
    carry0 = (loop0, acc0, status0, zero)
    (final, acc, status, _), traj = jax.lax.scan(
        jax.checkpoint(step, prevent_cse=False), carry0, jnp.arange(options.num_steps)
    )
    metrics = finalize(acc)
    large = metrics.rms_position_error_m > options.max_rms_error_fraction * g.stroke
    status = status | _flag(large, RESULTS.large_error)
    combined = jnp.bitwise_or(jnp.bitwise_or(status[0], status[1]), status[2])
    return ArmSimulationResult(metrics, combined, status, final, traj)


def axis_models(plant: ArmPlant) -> NominalModel:
    """Nominal models of the three axes as their own parameter sets state them (each axis's
    ``mass`` and ``external_load``, as the single-axis design sees it), with the supply node's
    pressure with closed valves (:func:`~jaxhydro.arm.relief_limit_pressure`) as the supply
    pressure; stacked (:func:`stack_models`)."""
    return stack_models([NominalModel.from_plant(a) for a in _supplied_axes(plant)])


def _supplied_axes(plant: ArmPlant) -> list:
    # the three axes' own parameter sets, fed at the supply node's closed-valve pressure
    supply = relief_limit_pressure(plant.supply)
    return [eqx.tree_at(lambda p: p.supply_pressure, plant.axis(i), supply) for i in range(3)]


def design_arm_control(
    plant: ArmPlant,
    q: Float[ArrayLike, "3"] | None = None,
    mass_range: tuple[float, float] = (0.5, 2.0),
):
    """The paper's design-rule gains of each axis (:func:`~jaxhydro.design_gains`):
    ``(control, model)`` stacked for :func:`simulate_arm`.

    ``q=None``: each axis designed on its own parameter set (:func:`axis_models`), as a
    single-axis design would; a pose ``q`` [rad]: on the mass and gravity load the arm puts on
    each piston there, the mass clipped into ``mass_range`` times the axis's own
    (:func:`pose_axes`, :func:`pose_models`). The design rules hold inside the axis's
    uncertainty box: designed for a reflected mass far below it (a light bucket link) the
    force loop chatters (docs/arm.md).
    """
    from ..control._design import design_gains

    if q is None:
        return stack_control([design_gains(a) for a in _supplied_axes(plant)]), axis_models(plant)
    axes = pose_axes(plant, q, mass_range)
    return stack_control([design_gains(a) for a in axes]), pose_models(plant, q, mass_range)


__all__ = [
    "ArmLoopState",
    "ArmSimulationResult",
    "ArmTrajectory",
    "axis_models",
    "design_arm_control",
    "initial_pose",
    "pose_axes",
    "pose_models",
    "simulate_arm",
    "stack_control",
    "stack_models",
]

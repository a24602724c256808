"""The hydraulic arm (jaxhydro/arm/_hydraulics.py): the three axes on the linkage and one pump.

Independent references: the stored energy of the chambers written out here, a hand moment sum
of gravity with finite-difference moment arms, the single-axis ``plant_vector_field`` with the
pose's reflected mass and gravity load, the pump's flow against the pistons' displacement, the
relief's setting, central differences for gradients, and a copy of the single-axis field as it
was before its pressure rates were factored out.
"""

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxhydro import arm
from jaxhydro.plant import PlantState, load_axis, plant_vector_field
from jaxhydro.plant._friction import total_friction
from jaxhydro.plant._params import chamber_volumes, fold_divisions, hydraulic_force
from jaxhydro.plant._valve import valve_flow_fractions, valve_flows

PLANT = arm.load_arm_plant("mini")
MINI = PLANT.arm
AXES = [load_axis(a) for a in arm.AXES]
LIMITS = np.asarray(arm.joint_limits(MINI))
P_SET = float(PLANT.supply.relief_pressure)


def _poses(n, seed=0, inset=0.1):
    """Random poses inside the joint ranges (``inset`` of each range off its ends) [rad]."""
    rng = np.random.default_rng(seed)
    lo, hi = LIMITS[:, 0], LIMITS[:, 1]
    width = hi - lo
    return rng.uniform(lo + inset * width, hi - inset * width, size=(n, 3))


def _replace(plant, **axis_values):
    """``plant`` with axis fields set to one value for all three axes."""
    axes = plant.axes
    for name, value in axis_values.items():
        axes = eqx.tree_at(lambda a, n=name: getattr(a, n), axes, jnp.full(3, value))
    return arm.ArmPlant(plant.arm, axes, plant.supply, plant.locked)


def _with_supply(plant, **values):
    fields = {k: getattr(plant.supply, k) for k in arm.SupplyParams.__dataclass_fields__}
    fields.update(values)
    supply = arm.SupplyParams(
        **{k: v if k == "constant_supply" else jnp.asarray(v, float) for k, v in fields.items()}
    )
    return arm.ArmPlant(plant.arm, plant.axes, supply, plant.locked)


_STEPS, _EVERY = 6000, 100  # one compiled integrator per plant structure


def _rk4(plant, state, spools, t1):
    """Classical RK4 over [0, t1] in 6000 steps; the state every 100 steps (61 samples)."""
    dt = jnp.asarray(t1 / _STEPS)
    return _rk4_steps(plant, state, spools, dt, _STEPS, _EVERY)


@eqx.filter_jit
def _rk4_steps(plant, state, spools, dt, n_steps: int, every: int):
    return _rk4_scan(lambda x: arm.arm_vector_field(x, spools, plant), state, dt, n_steps, every)


def _rk4_scan(field, state, dt, n_steps, every):
    """Classical RK4 of ``x' = field(x)``, its four stages a scan over (c_i, b_i) so that the
    field is traced once: stage i evaluates ``field(x + c_i dt k_{i-1})`` and adds ``b_i dt
    k_i``, c = (0, 1/2, 1/2, 1), b = (1, 2, 2, 1) / 6."""
    c = jnp.asarray([0.0, 0.5, 0.5, 1.0], dtype=dt.dtype)
    b = jnp.asarray([1.0, 2.0, 2.0, 1.0], dtype=dt.dtype) / 6

    def step(x, _):
        def stage(carry, cb):
            k, acc = carry
            k = field(jax.tree.map(lambda a, d: a + cb[0] * dt * d, x, k))
            acc = jax.tree.map(lambda a, d: a + cb[1] * dt * d, acc, k)
            return (k, acc), None

        zero = jax.tree.map(jnp.zeros_like, x)
        (_, new), _ = jax.lax.scan(stage, (zero, x), jnp.stack([c, b], -1))
        return new, None

    def block(x, _):
        x, _ = jax.lax.scan(step, x, None, length=every)
        return x, x

    _, xs = jax.lax.scan(block, state, None, length=n_steps // every)
    return jax.tree.map(lambda a, d: jnp.concatenate([a[None], d]), state, xs)


# -- the factored single-axis field ---------------------------------------------------------


def _gate(dp, p, lower, upper):
    return jnp.where(((p <= lower) & (dp < 0)) | ((p >= upper) & (dp > 0)), 0.0, dp)


def _end_stop(y, v, plant):
    penetration = jnp.minimum(y, 0.0) + jnp.maximum(y - plant.stroke, 0.0)
    spring = plant.end_stop_stiffness * penetration
    bound = jnp.abs(spring)
    return -spring - jnp.clip(plant.end_stop_damping * v, -bound, bound)


def _old_plant_vector_field(state, spool, plant, task_load=0.0):
    # plant_vector_field as it was before chamber_pressure_rates was factored out of it.
    y, v, p1, p2 = state.position, state.velocity, state.p_cap, state.p_rod
    v1, v2 = chamber_volumes(y, plant)
    leak = plant.leakage * (p1 - p2)
    force = hydraulic_force(p1, p2, plant)
    net_force = (
        force - total_friction(v, plant) - plant.external_load - task_load + _end_stop(y, v, plant)
    )
    if not fold_divisions(p1):
        q1, q2 = valve_flows(spool, p1, p2, plant)
        accel = net_force / plant.mass
        dp1 = plant.bulk_modulus / v1 * (q1 - plant.area_cap * v - leak)
        dp2 = plant.bulk_modulus / v2 * (-q2 + plant.area_rod * v + leak)
    else:
        accel = net_force * (1.0 / plant.mass)
        n1, s1, n2, s2 = valve_flow_fractions(spool, p1, p2, plant)
        d1, d2 = v1 * s1, v2 * s2
        scale = plant.bulk_modulus / (d1 * d2)
        dp1 = (n1 - (plant.area_cap * v + leak) * s1) * (d2 * scale)
        dp2 = (-n2 + (plant.area_rod * v + leak) * s2) * (d1 * scale)
    lower, upper = jnp.zeros_like(p1), plant.relief_pressure
    return PlantState(v, accel, _gate(dp1, p1, lower, upper), _gate(dp2, p2, lower, upper))


@pytest.mark.parametrize("dtype", [jnp.float64, jnp.float32])
def test_factored_single_axis_field_is_bit_identical(dtype):
    rng = np.random.default_rng(1)
    n = 256
    plant = jax.tree.map(lambda x: jnp.asarray(x, dtype), AXES[0])
    cast = lambda x: jnp.asarray(x, dtype)  # noqa: E731
    state = PlantState(
        cast(rng.uniform(-0.01, 0.41, n)),
        cast(rng.uniform(-0.3, 0.3, n)),
        cast(np.concatenate([rng.uniform(0, 2.1e7, n - 2), [0.0, 2.1e7]])),
        cast(np.concatenate([rng.uniform(0, 2.1e7, n - 2), [2.1e7, 0.0]])),
    )
    spool, load = cast(rng.uniform(-10, 10, n)), cast(rng.uniform(-1e4, 1e4, n))
    for f in (plant_vector_field, _old_plant_vector_field):
        assert all(x.dtype == dtype for x in jax.tree.leaves(f(state, spool, plant, load)))
    new = jax.jit(plant_vector_field)(state, spool, plant, load)
    old = jax.jit(_old_plant_vector_field)(state, spool, plant, load)
    for a, b in zip(jax.tree.leaves(new), jax.tree.leaves(old), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    new = plant_vector_field(state, spool, plant, load)
    old = _old_plant_vector_field(state, spool, plant, load)
    for a, b in zip(jax.tree.leaves(new), jax.tree.leaves(old), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


# -- energy ---------------------------------------------------------------------------------


def _stored_energy(state, plant):
    """Kinetic + gravitational + compressibility energy of the chambers [J].

    A closed chamber keeps its oil mass, so with ``dp = -beta dV / V`` its volume along the
    compression is ``V(p') = V exp((p - p') / beta)`` and the work stored in it from zero
    pressure is ``E = int_0^p V(p') p' / beta dp' = V beta (exp(p / beta) - 1 - p / beta)``
    (~ ``V p^2 / (2 beta)``); ``dE/dt = -p dV/dt``, the power the oil gives the piston."""
    axes = plant.axes
    length = jnp.stack(
        [arm.axis_cylinder_length(a, state.q[i], MINI) for i, a in enumerate(arm.AXES)]
    )
    y = length - MINI.geometry.retracted_length
    v1 = axes.dead_volume_cap + axes.area_cap * y
    v2 = axes.dead_volume_rod + axes.area_rod * (axes.stroke - y)
    beta = axes.bulk_modulus

    def chamber(volume, p):
        x = p / beta
        return volume * beta * (jnp.expm1(x) - x)

    hydraulic = jnp.sum(chamber(v1, state.p_cap) + chamber(v2, state.p_rod))
    mechanical = arm.kinetic_energy(state.q, state.qd, MINI) + arm.potential_energy(state.q, MINI)
    return mechanical + hydraulic


@eqx.filter_jit
def _dopri8(plant, state, t1, n_save: int):
    term = diffrax.ODETerm(lambda t, x, p: arm.arm_vector_field(x, jnp.zeros(3), p))
    ts = jnp.linspace(0.0, t1, n_save)
    sol = diffrax.diffeqsolve(
        term,
        diffrax.Dopri8(),
        0.0,
        t1,
        1e-4,
        state,
        args=plant,
        saveat=diffrax.SaveAt(ts=ts),
        stepsize_controller=diffrax.PIDController(rtol=1e-11, atol=1e-11),
        max_steps=200_000,
    )
    return sol.ys, jax.vmap(lambda x: _stored_energy(x, plant))(sol.ys)


def test_energy_is_conserved_with_valves_closed_and_dissipated_with_friction():
    """Valves closed, no friction, no leakage: the total energy stays constant over 10 s within
    the integrator's error (Dopri8, rtol = atol = 1e-11); with the shipped friction and
    leakage it never increases and falls."""
    q0 = jnp.asarray([0.1, -0.3, 0.2])
    start = _hold(q0, PLANT)
    start = eqx.tree_at(lambda s: s.qd, start, jnp.asarray([0.06, -0.12, 0.6]))
    ideal = _replace(PLANT, viscous_friction=0.0, coulomb_friction=0.0, leakage=0.0)
    xs, energy = (jax.tree.map(np.asarray, r) for r in _dopri8(ideal, start, 10.0, 201))
    kinetic0 = float(arm.kinetic_energy(start.q, start.qd, MINI))
    assert kinetic0 > 0.5  # J: the arm swings on its oil columns
    swing = np.ptp(xs.q, axis=0)
    assert np.all(swing > 1e-3)  # every joint moves (rad)
    assert 0 < xs.p_cap.min() and xs.p_cap.max() < 2.1e7  # no pressure gate acts
    assert 0 < xs.p_rod.min() and xs.p_rod.max() < 2.1e7
    y = np.asarray(jax.vmap(lambda q: arm.piston_positions(q, MINI))(xs.q))
    assert np.all(y > 0) and np.all(y < np.asarray(MINI.geometry.stroke))  # no end stop
    assert np.max(np.abs(energy - energy[0])) < 1e-7 * kinetic0

    _, lossy = (np.asarray(r) for r in _dopri8(PLANT, start, 10.0, 201))
    assert np.all(np.diff(lossy) <= 1e-7 * kinetic0)
    assert lossy[-1] < lossy[0] - 0.5 * kinetic0


# -- holding --------------------------------------------------------------------------------


def _rot(theta, p):
    c, s = np.cos(theta), np.sin(theta)
    return np.array([c * p[0] - s * p[1], s * p[0] + c * p[1]])


def _hand_gravity_torques(q, params):
    """Joint torques that hold the links against gravity, summed by hand: joint k carries the
    weight of every link outboard of it at the lever ``x_com - x_joint`` [N m]."""
    g = params.geometry
    th = np.cumsum(q)
    a1 = np.asarray(g.base_pin)
    b3 = a1 + _rot(th[0], np.asarray(g.stick_pin))
    c4 = b3 + _rot(th[1], np.asarray(g.bucket_pin))
    joints = [a1, b3, c4]
    com = [joints[k] + _rot(th[k], np.asarray(params.link_com[k])) for k in range(3)]
    m, grav = np.asarray(params.link_mass), float(params.gravity)
    return np.array(
        [sum(m[j] * grav * (com[j][0] - joints[k][0]) for j in range(k, 3)) for k in range(3)]
    )


@jax.jit
def _fd_moment_arms(q, params):
    """``dl_i/dq_i`` [m/rad] by central differences of the cylinder lengths (step 1e-6 rad)."""
    h = 1e-6

    def one(i, a):
        length = arm.axis_cylinder_length
        return (length(a, q[..., i] + h, params) - length(a, q[..., i] - h, params)) / (2 * h)

    return jnp.stack([one(i, a) for i, a in enumerate(arm.AXES)], -1)


_field = jax.jit(jax.vmap(arm.arm_vector_field, in_axes=(0, 0, None)))
_holding = jax.jit(jax.vmap(arm.holding_state, in_axes=(0, None)))
_hold = jax.jit(arm.holding_state)


def test_static_holding_balances_gravity_through_the_moment_arms():
    poses = _poses(12, seed=2, inset=0.0)
    states = _holding(jnp.asarray(poses), PLANT)
    rates = _field(states, jnp.zeros((12, 3)), PLANT)
    assert np.max(np.abs(np.asarray(rates.qd))) < 1e-9  # rad/s^2
    np.testing.assert_array_equal(np.asarray(rates.q), 0.0)
    areas = np.asarray(PLANT.axes.area_cap), np.asarray(PLANT.axes.area_rod)
    for k, q in enumerate(poses):
        force = areas[0] * np.asarray(states.p_cap[k]) - areas[1] * np.asarray(states.p_rod[k])
        torque = force * np.asarray(_fd_moment_arms(jnp.asarray(q), MINI))
        grav = _hand_gravity_torques(q, MINI)
        np.testing.assert_allclose(torque, grav, rtol=1e-3, atol=0)
        np.testing.assert_allclose(torque, grav, rtol=1e-7, atol=1e-6 * np.abs(grav).max())


def test_mini_arm_cylinders_hold_it_over_the_whole_joint_range_with_margin():
    """Gravity load at most 60 % of each cylinder's supply-pressure force (cap side pushing,
    rod side pulling) over a 9^3 grid of the joint ranges, corners included; with the public
    1.5-2 t set's masses (1 / 0.35 of the shipped ones) the boom cylinder could not hold it."""
    grid = np.stack(np.meshgrid(*[np.linspace(*LIMITS[i], 9) for i in range(3)], indexing="ij"), -1)
    push = np.array([float(a.area_cap) for a in AXES]) * P_SET
    pull = np.array([float(a.area_rod) for a in AXES]) * P_SET
    poses = grid.reshape(-1, 3)
    arms_fd = np.asarray(jax.vmap(_fd_moment_arms, in_axes=(0, None))(jnp.asarray(poses), MINI))
    load = np.stack([_hand_gravity_torques(q, MINI) for q in poses]) / arms_fd
    worst = np.max(np.where(load >= 0, load / push, -load / pull), axis=0)
    assert np.all(worst <= 0.6), worst
    assert worst[0] > 0.5  # the boom is the limiting axis
    assert worst[0] / 0.35 > 1.0  # the unscaled masses overload the boom cylinder


# -- reduction to one axis ------------------------------------------------------------------


@jax.jit
@jax.vmap
def _boom_terms(q):
    """Boom moment arm l', its derivative l'' (central differences), the reflected mass, its
    derivative dm_r/dq1 (central differences), the gravity load and the piston positions."""
    h = 1e-5
    dq = jnp.asarray([h, 0.0, 0.0])

    def ell(x):
        return arm.cylinder_moment_arms(x, MINI)[0]

    def m_r(x):
        return arm.reflected_masses(x, MINI)[0]

    return (
        ell(q),
        (ell(q + dq) - ell(q - dq)) / (2 * h),
        m_r(q),
        (m_r(q + dq) - m_r(q - dq)) / (2 * h),
        arm.gravity_loads(q, MINI)[0],
        arm.piston_positions(q, MINI),
    )


def test_locked_arm_reduces_to_the_boom_axis_at_random_states():
    """Stick and bucket locked: the boom piston's acceleration equals the single-axis field's
    with the pose's reflected mass and gravity load (at rest within 1e-9; moving, after the
    variable-mass term -1/2 (dm_r/dy) y'^2 / m_r of the reduced Lagrangian, within 1e-8),
    and every pressure rate is the single-axis one."""
    locked = arm.lock_joints(PLANT, (False, True, True))
    rng = np.random.default_rng(3)
    n = 8
    poses = _poses(n, seed=3)
    qd1 = np.concatenate([np.zeros(n // 2), rng.uniform(-0.3, 0.3, n - n // 2)])
    states = arm.ArmState(
        jnp.asarray(poses),
        jnp.asarray(np.stack([qd1, rng.uniform(-1, 1, n), rng.uniform(-1, 1, n)], -1)),
        jnp.asarray(rng.uniform(2e6, 1.8e7, (n, 3))),
        jnp.asarray(rng.uniform(2e6, 1.8e7, (n, 3))),
        jnp.asarray(rng.uniform(1.0e7, 1.45e7, n)),
    )
    spools = jnp.asarray(rng.uniform(-10, 10, (n, 3)))
    rates = _field(states, spools, locked)
    np.testing.assert_array_equal(np.asarray(rates.q)[:, 1:], 0.0)
    np.testing.assert_array_equal(np.asarray(rates.qd)[:, 1:], 0.0)
    terms = _boom_terms(jnp.asarray(poses))
    ell, ell_pp, m_r, dm_dq, load, y = (np.asarray(t) for t in terms)
    arm_accel = ell_pp * qd1**2 + ell * np.asarray(rates.qd[:, 0])
    v = ell * qd1
    boom = jax.tree.map(lambda x: jnp.full(n, x), AXES[0])
    boom = eqx.tree_at(
        lambda a: (a.mass, a.external_load, a.supply_pressure),
        boom,
        (jnp.asarray(m_r), jnp.asarray(load), states.p_supply),
    )
    single = jax.vmap(plant_vector_field)(
        PlantState(jnp.asarray(y[:, 0]), jnp.asarray(v), states.p_cap[:, 0], states.p_rod[:, 0]),
        spools[:, 0],
        boom,
    )
    expected = np.asarray(single.velocity) - 0.5 * (dm_dq / ell) * v**2 / m_r
    force = np.asarray(hydraulic_force(states.p_cap[:, 0], states.p_rod[:, 0], AXES[0]))
    scale = (np.abs(force) + np.abs(load)) / m_r
    tol = np.where(qd1 == 0, 1e-9, 1e-8)
    assert np.all(np.abs(arm_accel - expected) < tol * scale)
    term = 0.5 * (dm_dq / ell) * v**2 / m_r
    assert np.all(np.abs(term[qd1 != 0]) > 1e-5 * scale[qd1 != 0])  # the term matters here
    np.testing.assert_allclose(np.asarray(rates.p_cap[:, 0]), np.asarray(single.p_cap), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(rates.p_rod[:, 0]), np.asarray(single.p_rod), rtol=1e-12)
    for i in (1, 2):  # locked axes: pistons at rest, pressures from the valves alone
        axis = eqx.tree_at(
            lambda a: a.supply_pressure,
            jax.tree.map(lambda x: jnp.full(n, x), AXES[i]),
            states.p_supply,
        )
        other = jax.vmap(plant_vector_field)(
            PlantState(jnp.asarray(y[:, i]), jnp.zeros(n), states.p_cap[:, i], states.p_rod[:, i]),
            spools[:, i],
            axis,
        )
        np.testing.assert_allclose(
            np.asarray(rates.p_cap[:, i]), np.asarray(other.p_cap), rtol=1e-12
        )
        np.testing.assert_allclose(
            np.asarray(rates.p_rod[:, i]), np.asarray(other.p_rod), rtol=1e-12
        )


@eqx.filter_jit
def _rk4_axis(plant, state, spool, dt, n_steps: int, every: int):
    """RK4 of the single-axis field, as :func:`_rk4`."""
    return _rk4_scan(lambda x: plant_vector_field(x, spool, plant), state, dt, n_steps, every)


@pytest.mark.slow
def test_small_boom_motion_follows_the_single_axis_model():
    """Stick and bucket locked, constant supply: from rest at the holding pressures a 0.3 V
    spool step moves the boom piston about 1 mm in 0.2 s; it follows the single-axis model
    with the start pose's reflected mass and gravity load within 0.1 % of its motion, the
    pressures within 0.1 % of their level (and 1 % of their excursion: the gravity load
    the constant-load model misses changes by 0.1-0.3 % over 1 mm)."""
    q0 = np.array([0.0, 0.0, 0.0])
    plant = arm.lock_joints(_with_supply(PLANT, constant_supply=True), (False, True, True))
    start = _hold(jnp.asarray(q0), plant, p_supply=P_SET)
    spools = jnp.asarray([0.3, 0.0, 0.0])
    xs = _rk4(plant, start, spools, 0.2)
    y = np.asarray(jax.vmap(lambda q: arm.piston_positions(q, MINI))(xs.q))[:, 0]
    terms = [np.asarray(t)[0] for t in _boom_terms(jnp.tile(jnp.asarray(q0), (8, 1)))]
    boom = eqx.tree_at(
        lambda a: (a.mass, a.external_load, a.supply_pressure),
        AXES[0],
        (jnp.asarray(terms[2]), jnp.asarray(terms[4]), jnp.asarray(P_SET)),
    )
    axis0 = PlantState(jnp.asarray(y[0]), jnp.asarray(0.0), start.p_cap[0], start.p_rod[0])
    ref = _rk4_axis(boom, axis0, spools[0], jnp.asarray(0.2 / _STEPS), _STEPS, _EVERY)
    motion = y - y[0]
    assert 0.7e-3 < motion[-1] < 2e-3  # m
    err = np.max(np.abs(motion - (np.asarray(ref.position) - y[0])))
    assert err < 1e-3 * np.max(np.abs(motion))
    for name in ("p_cap", "p_rod"):
        mine, theirs = np.asarray(getattr(xs, name))[:, 0], np.asarray(getattr(ref, name))
        assert np.max(np.abs(mine - theirs)) < 1e-3 * np.max(np.abs(theirs))
        assert np.max(np.abs(mine - theirs)) < 1e-2 * np.ptp(theirs)


# -- the supply -----------------------------------------------------------------------------


def _pistons(xs):
    return np.asarray(jax.vmap(lambda q: arm.piston_positions(q, MINI))(xs.q))


def test_unlimited_pump_is_the_constant_supply():
    """The arm with a pump 15x and 150x the open valves' demand (relief passing the rest)
    against the constant-supply arm at the relief's full-flow pressure: the piston
    trajectories' difference falls with the pump's size and is below 0.1 % of the motion
    at the larger one."""
    q0 = jnp.asarray([0.0, -0.2, -0.3])
    spools = jnp.asarray([3.0, -3.0, 3.0])
    constant = _with_supply(PLANT, constant_supply=True)
    start = _hold(q0, PLANT)  # p_s at relief_limit_pressure
    ref = _pistons(_rk4(constant, start, spools, 0.1))
    motion = np.max(np.abs(ref - ref[0]), axis=0)
    assert np.all(motion > 2e-3)  # m: every piston moves
    errors = []
    for pump in (1e-2, 1e-1):
        plant = _with_supply(PLANT, pump_flow=pump, volume=0.02)
        ys = _pistons(_rk4(plant, start, spools, 0.1))
        errors.append(np.max(np.abs(ys - ref) / motion))
    assert errors[1] < 1e-3
    assert errors[0] > 5 * errors[1]


def test_demand_beyond_the_pump_shares_its_flow():
    """All three valves wide open on a 20 l/min pump: the supply pressure falls below the
    relief setting, the relief closes, and over the second half of 0.6 s the oil the pistons
    displace on their supply side adds up to the pump's delivery (within 2 %; the rest is
    the oil's compression)."""
    pump = 20e-3 / 60
    plant = _with_supply(PLANT, pump_flow=pump)
    start = _hold(jnp.asarray([-0.2, -0.1, 0.1]), plant)
    spools = jnp.asarray([10.0, -10.0, 10.0])  # boom up, stick in (rod side fed), bucket out
    xs = _rk4(plant, start, spools, 0.6)
    ys = _pistons(xs)
    ps = np.asarray(xs.p_supply)
    half = len(ps) // 2
    assert np.all(ps[half:] < P_SET - 1e6)
    assert np.max(np.asarray(arm.relief_flow(xs.p_supply[half:], plant.supply))) < 1e-4 * pump
    fed = np.where(
        np.asarray(spools) >= 0, np.asarray(PLANT.axes.area_cap), -np.asarray(PLANT.axes.area_rod)
    )
    displaced = np.sum(fed * (ys[-1] - ys[half]))
    assert displaced == pytest.approx(pump * 0.3, rel=0.02)
    assert np.all(np.abs(ys[-1] - ys[half]) > 1e-3)  # every axis takes a share


def test_relief_opens_at_its_setting_with_the_valves_closed():
    """Valves closed, pump running, supply node at 10 MPa: the pressure rises to the relief
    setting and settles within its override above it, with the relief passing the pump's
    whole flow; below the setting the relief passes nothing."""
    start = eqx.tree_at(lambda s: s.p_supply, _hold(jnp.zeros(3), PLANT), jnp.asarray(1e7))
    xs = _rk4(PLANT, start, jnp.zeros(3), 0.1)
    ps = np.asarray(xs.p_supply)
    override = float(PLANT.supply.relief_override)
    assert np.all(np.diff(ps) >= 0)
    assert P_SET < ps[-1] < P_SET + override
    assert ps[-1] == pytest.approx(float(arm.relief_limit_pressure(PLANT.supply)), rel=1e-6)
    pump = float(PLANT.supply.pump_flow)
    assert float(arm.relief_flow(ps[-1], PLANT.supply)) == pytest.approx(pump, rel=1e-5)
    assert float(arm.relief_flow(P_SET - 2 * override, PLANT.supply)) < 1e-10 * pump
    # the pump fills the 2 l line at 1 GPa: 4 MPa in V_s dp / (beta Q_P) = 12 ms
    early = np.asarray(xs.p_supply)[3]  # 5 ms
    expected = 1e7 + 1e9 / 2e-3 * pump * 5e-3
    assert early == pytest.approx(expected, rel=1e-3)


# -- gradients, transformations, dtypes, bad input ------------------------------------------


def _loss(spools, pump_flow, boom_mass):
    """A short tracking loss: pistons held at their start (mm^2) over 10 ms of open valves,
    and the supply pressure's departure from its start (MPa^2)."""
    plant = eqx.tree_at(lambda p: p.supply.pump_flow, PLANT, pump_flow)
    plant = eqx.tree_at(lambda p: p.arm.link_mass, plant, plant.arm.link_mass.at[0].set(boom_mass))
    start = _hold(jnp.asarray([0.1, -0.2, 0.1]), PLANT)
    xs = _rk4_scan(
        lambda x: arm.arm_vector_field(x, spools, plant), start, jnp.asarray(1e-4), 100, 10
    )
    y = jax.vmap(lambda q: arm.piston_positions(q, plant.arm))(xs.q)
    return jnp.sum(((y - y[:1]) * 1e3) ** 2) + jnp.sum(((xs.p_supply - xs.p_supply[0]) * 1e-6) ** 2)


@pytest.mark.slow
def test_gradients_of_a_trajectory_loss_match_central_differences():
    spools, pump, mass = (
        jnp.asarray([4.0, -3.0, 5.0]),
        PLANT.supply.pump_flow,
        PLANT.arm.link_mass[0],
    )
    value_and_grad = jax.jit(jax.value_and_grad(_loss, argnums=(0, 1, 2)))
    grads = value_and_grad(spools, pump, mass)[1]

    def loss(*args):  # the same compiled program: its value
        return value_and_grad(*args)[0]

    fd = []
    for i in range(3):
        h = 1e-4
        e = jnp.zeros(3).at[i].set(h)
        fd.append((loss(spools + e, pump, mass) - loss(spools - e, pump, mass)) / (2 * h))
    np.testing.assert_allclose(np.asarray(grads[0]), np.asarray(fd), rtol=1e-6)
    for k, (x, h) in enumerate(((pump, 1e-7 * pump), (mass, 1e-5 * mass)), start=1):
        args = [spools, pump, mass]
        hi, lo = list(args), list(args)
        hi[k], lo[k] = x + h, x - h
        central = (loss(*hi) - loss(*lo)) / (2 * h)
        assert float(grads[k]) == pytest.approx(float(central), rel=1e-5)
        assert abs(float(grads[k])) > 0


def test_jit_vmap_and_float32():
    rng = np.random.default_rng(5)
    n = 4
    poses = jnp.asarray(_poses(n, seed=5))
    states = _holding(poses, PLANT)
    states = eqx.tree_at(lambda s: s.qd, states, jnp.asarray(rng.uniform(-0.2, 0.2, (n, 3))))
    spools = jnp.asarray(rng.uniform(-10, 10, (n, 3)))
    pumps = jnp.asarray(rng.uniform(1e-4, 1e-3, n))
    tips = jnp.asarray(rng.uniform(-2e3, 2e3, (n, 2)))

    plants = jax.tree.map(lambda a: jnp.broadcast_to(a, (n, *jnp.shape(a))), PLANT)
    plants = eqx.tree_at(lambda p: p.supply.pump_flow, plants, pumps)
    batched = jax.jit(jax.vmap(arm.arm_vector_field))(states, spools, plants, tips)
    one = jax.jit(arm.arm_vector_field)

    def pick(tree, k):
        return jax.tree.map(lambda a: a[k], tree)

    for k in range(n):
        single = one(pick(states, k), spools[k], pick(plants, k), tips[k])
        for a, b in zip(jax.tree.leaves(batched), jax.tree.leaves(single), strict=True):
            np.testing.assert_allclose(np.asarray(a)[k], np.asarray(b), rtol=1e-12, atol=1e-12)
    # a tip force enters through the tip Jacobian: M^-1 J^T F on top
    no_tip = one(pick(states, 0), spools[0], pick(plants, 0), jnp.zeros(2))
    q = np.asarray(states.q[0])
    extra = np.linalg.solve(
        np.asarray(arm.mass_matrix(q, MINI)),
        np.asarray(arm.tip_jacobian(q, MINI)).T @ np.asarray(tips[0]),
    )
    np.testing.assert_allclose(
        np.asarray(batched.qd[0] - no_tip.qd), extra, rtol=1e-9, atol=1e-9 * np.abs(extra).max()
    )

    def f32(tree):
        return jax.tree.map(lambda a: jnp.asarray(a, jnp.float32), tree)

    # float32 in (state, spools, plant, tip force): float32 out, close to float64
    out32 = one(f32(pick(states, 0)), f32(spools[0]), f32(pick(plants, 0)), f32(tips[0]))
    for a, b in zip(jax.tree.leaves(out32), jax.tree.leaves(pick(batched, 0)), strict=True):
        assert a.dtype == jnp.float32
        b = np.asarray(b)
        np.testing.assert_allclose(np.asarray(a), b, rtol=2e-3, atol=2e-3 * np.abs(b).max())


def test_bad_supply_and_plant_name_the_field():
    good = {
        k: getattr(PLANT.supply, k)
        for k in (
            "pump_flow",
            "relief_pressure",
            "relief_override",
            "volume",
            "bulk_modulus",
            "tank_pressure",
        )
    }
    for name, value, message in (
        ("pump_flow", -1e-4, "'pump_flow' must be >= 0"),
        ("relief_pressure", 0.0, "'relief_pressure' must be > 0"),
        ("volume", 0.0, "'volume' must be > 0"),
        ("bulk_modulus", np.nan, "'bulk_modulus' is not finite"),
        ("tank_pressure", 2e7, "'relief_pressure' must exceed 'tank_pressure'"),
    ):
        with pytest.raises(ValueError, match=message):
            arm.SupplyParams(**{**good, name: jnp.asarray(value)})
    wrong = eqx.tree_at(lambda a: a.stroke, PLANT.axes, jnp.asarray([0.4, 0.36, 0.5]))
    with pytest.raises(ValueError, match="'axes' strokes"):
        arm.ArmPlant(MINI, wrong, PLANT.supply)
    with pytest.raises(ValueError, match="'locked' must have 3 flags"):
        arm.ArmPlant(MINI, PLANT.axes, PLANT.supply, (True, False))
    with pytest.raises(ValueError, match="unknown arm 'small'"):
        arm.load_arm_plant("small")


def test_large_arm_plant_has_every_value_with_provenance_and_holds_itself():
    """Design A's cylinders and pumps from arm_large.toml: every axis field and supply field
    with a unit, a tag and a source; the published bores give the areas; at rest at the
    holding pressures qdd = 0; gravity loads at most 80 % of the 35 MPa cylinder forces over
    the joint ranges (the boom at 76 %: the published machine holds itself without the 60 %
    margin the mini arm is built to)."""
    from jaxhydro.plant import PLANT_FIELDS

    plant, provenance = arm.arm_plant_provenance("large")
    expected = {f"{a}.{f}" for a in arm.AXES for f in PLANT_FIELDS}
    expected |= {f"supply.{f}" for f in arm.SUPPLY_UNITS}
    assert set(provenance) == expected
    assert all(e["tag"] in ("S", "C", "E") and len(e["source"]) > 10 for e in provenance.values())
    bore, rod = np.array([0.22, 0.25, 0.22]), np.array([0.15, 0.17, 0.16])
    count = np.array([2, 1, 1])  # two boom cylinders
    np.testing.assert_allclose(np.asarray(plant.axes.area_cap), count * np.pi / 4 * bore**2)
    np.testing.assert_allclose(
        np.asarray(plant.axes.area_rod), count * np.pi / 4 * (bore**2 - rod**2)
    )
    large = plant.arm
    limits = np.asarray(arm.joint_limits(large))
    poses = np.random.default_rng(7).uniform(limits[:, 0], limits[:, 1], (12, 3))
    states = _holding(jnp.asarray(poses), plant)
    rates = _field(states, jnp.zeros((12, 3)), plant)
    assert np.max(np.abs(np.asarray(rates.qd))) < 1e-9
    grid = np.stack(np.meshgrid(*[np.linspace(*limits[i], 9) for i in range(3)], indexing="ij"), -1)
    poses = grid.reshape(-1, 3)
    arms_fd = np.asarray(jax.vmap(_fd_moment_arms, in_axes=(0, None))(jnp.asarray(poses), large))
    load = np.stack([_hand_gravity_torques(q, large) for q in poses]) / arms_fd
    ps = float(plant.supply.relief_pressure)
    push, pull = np.asarray(plant.axes.area_cap) * ps, np.asarray(plant.axes.area_rod) * ps
    worst = np.max(np.where(load >= 0, load / push, -load / pull), axis=0)
    assert np.all(worst < 0.8), worst
    assert worst[0] > 0.6

"""Open-loop plant: valve, friction, volumes, and whole trajectories against scipy.

References are independent: ``_reference_model`` re-implements the equations of
docs/model.md in NumPy and scipy integrates them with Radau at rtol 1e-10; the steady state
under a constant valve opening is solved as an algebraic flow/force balance with brentq.
"""

from __future__ import annotations

import math

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _reference_model import (
    as_floats,
    assert_inside,
    flows,
    friction,
    rhs,
    rhs_bounded,
    rsqrt,
    stop_force,
)
from scipy.integrate import solve_ivp
from scipy.optimize import brentq

import jaxhydro as jh

REL = 1e-3  # issue 2: open-loop positions and pressures within 0.1 % of the reference


def _plant(**changes):
    """Bucket axis with Stribeck friction on (ratio 1.3 as in docs/parameters.md)."""
    plant = jh.load_axis("bucket")
    changes = {"stribeck_ratio": 1.3, **changes}
    names = tuple(changes)
    return eqx.tree_at(
        lambda p: tuple(getattr(p, n) for n in names),
        plant,
        tuple(float(changes[n]) for n in names),
    )


def _state(x):
    return jh.plant.PlantState(*(jnp.asarray(float(v), float) for v in x))


def _as_array(s: jh.plant.PlantState):
    return np.stack([np.asarray(s.position), np.asarray(s.velocity), s.p_cap, s.p_rod])


# --- components -----------------------------------------------------------------------


def test_regularised_sqrt_limits():
    ptr = 2.0e5
    dp = np.array([-1.0e8, -3.0e7, -2.0e7, 2.0e7, 3.0e7, 1.0e8])  # |dp| >= 100 p_tr
    r = np.asarray(jh.plant.regularised_sqrt(jnp.asarray(dp), ptr))
    # (1 + (p_tr/dp)^2)^(-1/4) ~ 1 - (p_tr/dp)^2/4 <= 2.5e-5 off the turbulent root.
    np.testing.assert_allclose(r, np.sign(dp) * np.sqrt(np.abs(dp)), rtol=2.6e-5)
    slope0 = jax.grad(lambda x: jh.plant.regularised_sqrt(x, ptr))(0.0)
    np.testing.assert_allclose(slope0, ptr**-0.5, rtol=1e-14)  # laminar, finite at zero
    xs = jnp.linspace(-1e6, 1e6, 101)
    np.testing.assert_allclose(
        np.asarray(jh.plant.regularised_sqrt(xs, ptr)),
        [rsqrt(float(x), ptr) for x in xs],
        rtol=1e-13,
    )


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_regularised_sqrt_within_rounding_bound_of_decimal_arithmetic(dtype):
    """The evaluation order (dp r^3 / s, no reciprocal square root) keeps rounding accuracy.

    Bound: with unit roundoff u = eps/2, s = dp^2 + p_tr^2 carries <= 2u, each square root
    halves the error it receives and adds u (r: <= 2u), r^3 <= 8u, the product 9u and the
    division by s 12u = 6 eps relative (first order). Reference: 50-digit ``decimal``
    arithmetic of dp / (dp^2 + p_tr^2)^(1/4) from the same (rounded) inputs, over 13
    decades of |dp| on both sides of zero, and zero itself.
    """
    from decimal import Decimal, localcontext

    ptr = 2.0e5
    mags = np.logspace(-3, 10, 400)
    dp = np.asarray(np.concatenate([-mags[::-1], [0.0], mags]), dtype)
    got = np.asarray(jax.jit(jh.plant.regularised_sqrt)(jnp.asarray(dp), dtype(ptr)))
    assert got.dtype == dtype
    with localcontext() as ctx:
        ctx.prec = 50
        p2 = Decimal(float(dtype(ptr))) ** 2
        want = np.array(
            [float(Decimal(float(x)) / (Decimal(float(x)) ** 2 + p2).sqrt().sqrt()) for x in dp]
        )
    nonzero = want != 0
    rel = np.abs(got.astype(np.float64) - want)[nonzero] / np.abs(want[nonzero])
    assert got[len(mags)] == 0.0
    assert np.max(rel) <= 6 * np.finfo(dtype).eps


def test_valve_flows_follow_branch_table():
    plant = _plant(tank_pressure=0.3e6)
    q = as_floats(plant)
    for u in (-7.0, -0.4, 0.0, 0.3, 9.0):
        for p1, p2 in ((4.0e6, 5.0e6), (13.9e6, 0.2e6), (0.1e6, 13.0e6), (15.0e6, 0.0)):
            got = jh.plant.valve_flows(jnp.asarray(u), jnp.asarray(p1), jnp.asarray(p2), plant)
            np.testing.assert_allclose(np.array(got, dtype=float), flows(u, p1, p2, q), rtol=1e-13)
    # Extending connects P_S to the cap side: flow in; retracting: out of the cap side.
    q1, q2 = jh.plant.valve_flows(jnp.asarray(1.0), jnp.asarray(5e6), jnp.asarray(5e6), plant)
    assert q1 > 0 and q2 > 0
    q1, q2 = jh.plant.valve_flows(jnp.asarray(-1.0), jnp.asarray(5e6), jnp.asarray(5e6), plant)
    assert q1 < 0 and q2 < 0


def test_friction_and_volumes():
    plant = _plant()
    q = as_floats(plant)
    for v in (-0.1, -0.005, -1e-4, 0.0, 2e-4, 0.008, 0.05):
        np.testing.assert_allclose(jh.plant.total_friction(jnp.asarray(v), plant), friction(v, q))
    # Stribeck peak near the Stribeck velocity exceeds the Coulomb level, sliding tends to it.
    assert jh.plant.friction_force(jnp.asarray(0.006), plant) > q["coulomb_friction"] * 1.1
    np.testing.assert_allclose(jh.plant.friction_force(jnp.asarray(0.1), plant), 200.0, rtol=1e-12)
    v1, v2 = jh.plant.chamber_volumes(jnp.asarray(0.1), plant)
    np.testing.assert_allclose(v1, 1e-4 + q["area_cap"] * 0.1, rtol=1e-15)
    np.testing.assert_allclose(v2, 1e-4 + q["area_rod"] * 0.2, rtol=1e-15)


@pytest.mark.parametrize("axis", jh.AXES)
def test_null_pressures_balance_load_and_flows(axis):
    plant = eqx.tree_at(lambda p: (p.leakage, p.tank_pressure), jh.load_axis(axis), (0.0, 0.2e6))
    a1, a2 = float(plant.area_cap), float(plant.area_rod)
    ps, pt, load = 14e6, 0.2e6, float(plant.external_load)
    p1, p2 = (float(x) for x in jh.plant.null_pressures(plant))
    np.testing.assert_allclose(a1 * p1 - a2 * p2, load, rtol=1e-12)
    # A small opening u gives Q1 = A1 v and Q2 = A2 v only if A2^2 (P_S-p1) = A1^2 (p2-P_T).
    np.testing.assert_allclose(a2**2 * (ps - p1), a1**2 * (p2 - pt), rtol=1e-12)
    # At rest with a centred valve, null pressures are an equilibrium of the plant.
    d = jh.plant.plant_vector_field(_state([0.1, 0.0, p1, p2]), jnp.asarray(0.0), plant)
    np.testing.assert_allclose(_as_array(d), 0.0, atol=1e-9)


def test_end_stops_and_pressure_bounds():
    plant = _plant()
    p1, p2 = (float(x) for x in jh.plant.null_pressures(plant))
    base = jh.plant.plant_vector_field(_state([0.1, 0.0, p1, p2]), jnp.asarray(0.0), plant)
    below = jh.plant.plant_vector_field(_state([-1e-3, 0.0, p1, p2]), jnp.asarray(0.0), plant)
    above = jh.plant.plant_vector_field(_state([0.301, 0.0, p1, p2]), jnp.asarray(0.0), plant)
    k, m = 1e8, 300.0  # end-stop stiffness [N/m], mass [kg]
    np.testing.assert_allclose(below.velocity - base.velocity, k * 1e-3 / m, rtol=1e-9)
    np.testing.assert_allclose(above.velocity - base.velocity, -k * 1e-3 / m, rtol=1e-6)
    # A chamber at 0 Pa cannot be drained further; one at the relief pressure not filled.
    d = jh.plant.plant_vector_field(_state([0.1, 0.05, 0.0, 21e6]), jnp.asarray(0.0), plant)
    assert d.p_cap == 0.0 and d.p_rod == 0.0
    d = jh.plant.plant_vector_field(_state([0.1, -0.05, 0.0, 21e6]), jnp.asarray(0.0), plant)
    assert d.p_cap > 0 and d.p_rod < 0


def _hard_states(q, n, rng):
    """Random states over the stroke (and 2 mm into each end stop), both flow directions and
    every pressure in [0, relief], then the hard cases: chambers at 0 Pa and at the relief
    pressure (the gates), a zero valve opening, pressure drops near zero across either
    orifice, and pressures 50x the relief setting (stage values far off the physical range)."""
    length, relief, ps = q["stroke"], q["relief_pressure"], q["supply_pressure"]
    y = rng.uniform(-2e-3, length + 2e-3, n)
    v = rng.uniform(-0.3, 0.3, n)
    p1, p2 = rng.uniform(0.0, relief, n), rng.uniform(0.0, relief, n)
    u = rng.uniform(-10.0, 10.0, n)
    k = n // 8
    p1[:k], p2[k : 2 * k] = 0.0, 0.0
    p1[2 * k : 3 * k], p2[3 * k : 4 * k] = relief, relief
    u[4 * k : 5 * k] = 0.0
    p1[5 * k : 6 * k] = ps + rng.uniform(-1.0, 1.0, k)  # dp1 ~ 0 when extending
    p2[5 * k : 6 * k] = q["tank_pressure"] + rng.uniform(-1.0, 1.0, k)  # dp2 ~ 0 likewise
    p1[6 * k : 7 * k] = 50 * relief * rng.uniform(0.0, 1.0, k)
    p2[6 * k : 7 * k] = 50 * relief * rng.uniform(0.0, 1.0, k)
    return np.stack([y, v, p1, p2]), u


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_vector_field_matches_the_reference_equations_to_rounding(dtype):
    """``plant_vector_field`` divides once per evaluation (reciprocals of parameters, one
    division for both flows and both chambers): against eqs. 1-3 with their quotients as
    written (``_reference_model.rhs_bounded``, float64 from the same rounded inputs) it may
    differ by rounding only. Each rate is compared on the scale of its terms (the sum of
    their magnitudes, where cancellation between them leaves the rounding of the terms):
    within 32 eps of that scale, in float32 as in float64, over 4000 states including the
    gates at 0 Pa and at relief, end-stop contact, a closed valve, zero pressure drops and
    pressures of 1e9 Pa (finite in float32: the one division's denominator stays in range).
    """
    plant = jax.tree.map(lambda x: jnp.asarray(x, dtype), _plant(spool_time_constant=0.0))
    q = as_floats(plant)  # the rounded parameters, as Python floats
    x, u = _hard_states(q, 4000, np.random.default_rng(3))
    x, u = x.astype(dtype), u.astype(dtype)
    state = jh.plant.PlantState(*(jnp.asarray(c) for c in x))
    field = jax.jit(jax.vmap(jh.plant.plant_vector_field, in_axes=(0, 0, None)))
    got = _as_array(field(state, jnp.asarray(u), plant)).astype(np.float64)
    assert got.dtype == np.float64 and np.all(np.isfinite(got))

    xs, us = x.astype(np.float64), u.astype(np.float64)
    want = np.stack([rhs_bounded(0.0, xs[:, i], q, lambda t, i=i: us[i]) for i in range(len(us))]).T
    scale = np.empty_like(want)
    for i in range(len(us)):
        y, v, p1, p2 = xs[:, i]
        q1, q2 = flows(us[i], p1, p2, q)
        leak = abs(q["leakage"] * (p1 - p2))
        forces = abs(q["area_cap"] * p1) + abs(q["area_rod"] * p2) + abs(friction(v, q))
        forces += abs(q["external_load"]) + abs(stop_force(y, v, q))
        vol1 = q["dead_volume_cap"] + q["area_cap"] * y
        vol2 = q["dead_volume_rod"] + q["area_rod"] * (q["stroke"] - y)
        beta = q["bulk_modulus"]
        scale[:, i] = [
            abs(v),
            forces / q["mass"],
            beta / vol1 * (abs(q1) + abs(q["area_cap"] * v) + leak),
            beta / vol2 * (abs(q2) + abs(q["area_rod"] * v) + leak),
        ]
    err = np.abs(got - want) / np.where(scale > 0, scale, 1.0)
    assert np.max(err) <= 32 * np.finfo(dtype).eps, np.max(err, axis=1) / np.finfo(dtype).eps
    # The gates hold exactly: a chamber at a bound is never driven outward.
    for i, p in ((2, xs[2]), (3, xs[3])):
        assert not np.any((p <= 0) & (got[i] < 0))
        assert not np.any((p >= q["relief_pressure"]) & (got[i] > 0))


# --- open-loop trajectories against scipy Radau ----------------------------------------

# Valve voltage: a smooth sine with offset, two sign changes within the horizon, no
# saturation (|u| <= 2.5 V of 10 V).
HORIZON = 0.5


def _voltage_np(t):
    return 2.0 * math.sin(2 * math.pi * 2.0 * t) + 0.5


def _radau(q, x0, t_span, voltage, t_eval=None):
    atol = np.array([1e-12, 1e-12, 1e-3, 1e-3, 1e-12][: len(x0)])
    sol = solve_ivp(
        rhs, t_span, x0, method="Radau", rtol=1e-10, atol=atol, t_eval=t_eval, args=(q, voltage)
    )
    assert sol.status == 0, sol.message
    return sol


def _assert_close(got, want, y0):
    """Positions relative to the excursion, velocities to their peak, pressures pointwise."""
    excursion = np.max(np.abs(want[0] - y0))
    assert np.max(np.abs(got[0] - want[0])) <= REL * excursion
    assert np.max(np.abs(got[1] - want[1])) <= REL * np.max(np.abs(want[1]))
    for i in (2, 3):
        assert np.max(np.abs(got[i] - want[i]) / np.abs(want[i])) <= REL
    return {
        "position": np.max(np.abs(got[0] - want[0])) / excursion,
        "p_cap": np.max(np.abs(got[2] - want[2]) / want[2]),
        "p_rod": np.max(np.abs(got[3] - want[3]) / want[3]),
    }


def _voltage_field(t, s, args):
    plant, offset, amplitude, frequency = args
    u = offset + amplitude * jnp.sin(2 * jnp.pi * frequency * t)
    return jh.plant.plant_vector_field(s, u, plant)


@eqx.filter_jit
def _tight_solve(plant, x0, ts, offset, amplitude, frequency):
    """jaxhydro's vector field under u(t) = offset + amplitude sin(2 pi f t), Tsit5 at 1e-10.

    One compiled function serves the sine and the steady-state tests (same shapes).
    """
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(_voltage_field),
        diffrax.Tsit5(),
        ts[0],
        ts[-1],
        1e-4,
        x0,
        (plant, offset, amplitude, frequency),
        saveat=diffrax.SaveAt(ts=ts),
        stepsize_controller=diffrax.PIDController(rtol=1e-10, atol=1e-10),
        max_steps=100_000,
    )
    return sol.ys, sol.result == diffrax.RESULTS.successful


def _run_tight(plant, x0, horizon, offset, amplitude=0.0, frequency=0.0):
    ts = jnp.linspace(0.0, horizon, 101)

    def c(x):  # float64 arrays: filter_jit would treat Python floats as static (recompile)
        return jnp.asarray(x, float)

    plant = jax.tree.map(c, plant)
    ys, ok = _tight_solve(plant, _state(x0), ts, c(offset), c(amplitude), c(frequency))
    assert ok
    return np.asarray(ts), _as_array(ys)


def test_open_loop_sine_matches_radau():
    # Friction (viscous + Coulomb + Stribeck), 2.5x nominal leakage and a 800 N load.
    plant = _plant(leakage=5e-13, external_load=800.0)
    q = as_floats(plant)
    p10, p20 = (float(x) for x in jh.plant.null_pressures(plant))
    x0 = np.array([0.15, 0.0, p10, p20])
    ts, got = _run_tight(plant, x0, HORIZON, 0.5, 2.0, 2.0)
    want = _radau(q, x0, (0.0, HORIZON), _voltage_np, ts).y
    assert_inside(want, q)
    assert np.ptp(want[1]) > 0.05 and want[1].min() < -0.01  # moves both ways
    errors = _assert_close(got, want, 0.15)
    # Both integrators run at ~1e-10: a larger gap would be a modelling difference.
    assert max(errors.values()) < 1e-7, errors


def test_held_commands_with_spool_lag_match_radau():
    """integrate_period (the closed loop's integrator) over held commands, 5 ms spool lag."""
    plant = _plant(spool_time_constant=0.005, external_load=300.0)
    q = as_floats(plant)
    period = 0.02
    commands = np.array([2.0, -1.5, -1.5, 0.0, 3.0, -2.5])
    p10, p20 = (float(x) for x in jh.plant.null_pressures(plant))
    x0 = np.array([0.12, 0.0, p10, p20])
    options = jh.SimulationOptions(
        control_period=period,
        duration=period * len(commands),
        integrator="adaptive",
        solver="tsit5",
        rtol=1e-10,
        atol=1e-10,
        metric_start=0.0,
    )

    @jax.jit
    def run(us):
        def body(carry, xs):
            state, spool = carry
            k, u = xs
            t0 = k.astype(float) * period
            args = jh.plant.PeriodArgs(u, spool, t0, plant)
            state, failed = jh.plant.integrate_period(state, t0, period, args, options)
            spool = jh.plant.spool_position(u, spool, period, plant.spool_time_constant)
            return (state, spool), (state, spool, failed)

        xs = (jnp.arange(us.shape[0]), us)
        return jax.lax.scan(body, (_state(x0), jnp.asarray(0.0)), xs)[1]

    states, spools, failed = run(jnp.asarray(commands))
    assert not np.any(failed)

    # Reference: one Radau solve per held segment, spool lag as a fifth state.
    want, x = [], np.append(x0, 0.0)
    for k, u in enumerate(commands):
        sol = _radau(q, x, (k * period, (k + 1) * period), lambda t, u=u: u)
        x = sol.y[:, -1]
        want.append(x)
    want = np.array(want).T
    assert_inside(want, q)
    np.testing.assert_allclose(np.asarray(spools), want[4], rtol=1e-8, atol=1e-12)
    errors = _assert_close(_as_array(states), want[:4], 0.12)
    assert max(errors.values()) < 1e-7, errors


# --- steady piston velocity under a constant opening -----------------------------------


def _inverse_rsqrt(target, p_tr):
    """dp with rsqrt(dp) = target (rsqrt is strictly increasing)."""
    lim = 4.0 * max(target * target, p_tr) + 1.0
    return brentq(lambda dp: rsqrt(dp, p_tr) - target, -lim, lim, xtol=1e-9, rtol=1e-15)


def _steady_state(u, q):
    """Solve Q1 = A1 v, Q2 = A2 v, A1 p1 - A2 p2 = w v + F_f(v) + F_ext (no leakage)."""
    a1, a2, kv = q["area_cap"], q["area_rod"], q["valve_flow_gain"]
    ps, pt, ptr = q["supply_pressure"], q["tank_pressure"], q["transition_pressure"]

    def pressures(v):
        r1, r2 = _inverse_rsqrt(a1 * v / (kv * u), ptr), _inverse_rsqrt(a2 * v / (kv * u), ptr)
        # u > 0: P_S - p1 and p2 - P_T are the drops; u < 0: p1 - P_T and P_S - p2.
        return (ps - r1, pt + r2) if u > 0 else (pt + r1, ps - r2)

    def force_residual(v):
        p1, p2 = pressures(v)
        return a1 * p1 - a2 * p2 - friction(v, q) - q["external_load"]

    v_max = kv * abs(u) * math.sqrt(ps) / a2 * 2.0  # any v beyond this needs p < 0
    lo, hi = (1e-12, v_max) if u > 0 else (-v_max, -1e-12)
    v = brentq(force_residual, lo, hi, xtol=1e-16, rtol=1e-15)
    return (v, *pressures(v))


def _slowest_decay_rate(u, x, q):
    # Linearisation of (v, p1, p2) around the equilibrium (central differences).
    jac = np.zeros((3, 3))
    for j in range(3):
        h = 1e-6 * max(abs(x[j + 1]), 1e-2)
        xp, xm = x.copy(), x.copy()
        xp[j + 1] += h
        xm[j + 1] -= h
        jac[:, j] = (rhs(0.0, xp, q, lambda t: u)[1:] - rhs(0.0, xm, q, lambda t: u)[1:]) / (2 * h)
    return -np.max(np.linalg.eigvals(jac).real)


@pytest.mark.parametrize(("u", "y0"), [(3.0, 0.03), (-3.0, 0.27)])
def test_steady_velocity_matches_flow_balance(u, y0):
    plant = _plant(leakage=0.0)
    q = as_floats(plant)
    v, p1, p2 = _steady_state(u, q)
    assert v * u > 0
    # The equilibrium does not depend on y (dp/dt = beta/V * 0), so it is exact for a moving
    # piston; the transient decays at the slowest rate of the linearisation, which does
    # depend on y (chamber volumes): take its minimum over the stroke. After 20 such time
    # constants it has shrunk by e^-20 ~ 2e-9 of the initial (100 %) velocity error, so
    # 1e-6 relative leaves room only for the integrator (rtol 1e-10).
    stroke = np.linspace(0.01, q["stroke"] - 0.01, 15)
    rate = min(_slowest_decay_rate(u, np.array([y, v, p1, p2]), q) for y in stroke)
    assert rate > 5.0
    horizon = 20.0 / rate
    p10, p20 = (float(x) for x in jh.plant.null_pressures(plant))
    _, traj = _run_tight(plant, [y0, 0.0, p10, p20], horizon, u)
    final = traj[:, -1]
    assert 0.0 < final[0] < q["stroke"]  # still inside the stroke: no end-stop force
    np.testing.assert_allclose(final[1:], [v, p1, p2], rtol=1e-6)

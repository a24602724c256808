"""Design rules and the sliding condition (paper eqs. 9, 17-19).

The sliding-gain bound is checked three ways: a hand computation at one point, a brute-force
evaluation of the sliding condition S S' <= -eta |S| over a grid of the uncertainty box, and
monotonicity in the box. The design gains are checked against the stability properties they
claim, derived here independently (characteristic polynomials, Routh/eigenvalues).
"""

from __future__ import annotations

import itertools
import math
from types import SimpleNamespace

import numpy as np
import pytest

import jaxhydro as jh

T = 0.002


def _hand_model():
    """A round-number nominal model for hand computation (SI units)."""
    return jh.NominalModel(
        area_cap=1e-3,
        area_rod=5e-4,
        stroke=0.2,
        dead_volume_cap=1e-4,
        dead_volume_rod=1e-4,
        mass=100.0,
        viscous_friction=1000.0,
        external_load=0.0,
        bulk_modulus=1e9,
        leakage=1e-12,
        c_gain=1e-8 * 1e9,
        supply_pressure=1e7,
        tank_pressure=0.0,
        transition_pressure=2e5,
        max_voltage=10.0,
    )


# Hand point: y = 0.1 m -> V1 = 2e-4, V2 = 1.5e-4 m^3; v = 0.05 m/s, p1 = 6 MPa, p2 = 2 MPa.
POINT = {"position": 0.1, "velocity": 0.05, "p_cap": 6e6, "p_rod": 2e6, "rate": 2e5}


def test_sliding_gain_bound_hand_computed():
    model = _hand_model()
    # Damping part of A: beta (A1^2/V1 + A2^2/V2) v = 1e9 (1e-6/2e-4 + 2.5e-7/1.5e-4) 0.05
    #   = 1e9 (1/150) 0.05 = 1e6/3 N/s.
    # Leakage part: beta C_ip (p1 - p2)(A1/V1 + A2/V2) = 1e9 1e-12 4e6 (5 + 10/3) = 1e5/3.
    # A_hat = -(1e6 + 1e5)/3 = -11e5/3. A(rb, rl) - A_hat = -(rb - 1) 1e6/3 - (rb rl - 1) 1e5/3;
    # over rb in [0.5, 1.2], rl in [0, 10] the largest magnitude is at (1.2, 10):
    #   alpha = 0.2e6/3 + 11e5/3 = 13e5/3.
    # K >= (1/0.6)(alpha + eta) + max(1/0.6 - 1, 1 - 1/1.4) |F_d' - A_hat|
    #   = (5/3)(13e5/3 + 1e4) + (2/3)(2e5 + 11e5/3) = 11e5 + 5e4/3.
    expected = 11e5 + 5e4 / 3
    state = (POINT["position"], POINT["velocity"], POINT["p_cap"], POINT["p_rod"])
    alpha = jh.control.drift_uncertainty_bound(*state, model, jh.control.SlidingConditionBox())
    np.testing.assert_allclose(float(alpha), 13e5 / 3, rtol=1e-12)
    bound = _bound(model, jh.control.SlidingConditionBox())
    np.testing.assert_allclose(bound, expected, rtol=1e-12)


def _bound(model, box, point=POINT):
    return float(
        jh.control.sliding_gain_bound(
            point["position"],
            point["velocity"],
            point["p_cap"],
            point["p_rod"],
            point["rate"],
            model,
            box,
        )
    )


def _drift(point, model, rb, rl):
    """A(x) written out from the notes, with beta and C_ip scaled by rb, rl."""
    y, v, p1, p2 = point["position"], point["velocity"], point["p_cap"], point["p_rod"]
    a1, a2 = model.area_cap, model.area_rod
    v1 = model.dead_volume_cap + a1 * y
    v2 = model.dead_volume_rod + a2 * (model.stroke - y)
    beta, leak = rb * model.bulk_modulus, rl * model.leakage
    return -beta * (a1**2 / v1 + a2**2 / v2) * v - beta * leak * (p1 - p2) * (a1 / v1 + a2 / v2)


def _worst_sliding_rate(k, point, model, box, n=21):
    """max over a grid of the box and both signs of S of sign(S) S' + eta (must be <= 0).

    Outside the boundary layer tanh(S/phi) = sign(S) = s, and with eq. 20
    F' = A + (C/C_hat)(F_d' - A_hat - K s), so S' = F' - F_d'.
    """
    a_hat = _drift(point, model, 1.0, 1.0)
    worst = -math.inf
    grid = itertools.product(
        np.linspace(box.c_gain_min, box.c_gain_max, n),
        np.linspace(box.bulk_modulus_min, box.bulk_modulus_max, n),
        np.linspace(box.leakage_min, box.leakage_max, n),
        (-1.0, 1.0),
    )
    for r, rb, rl, s in grid:
        a = _drift(point, model, rb, rl)
        s_dot = a + r * (point["rate"] - a_hat - k * s) - point["rate"]
        worst = max(worst, s * s_dot + box.eta)
    return worst


@pytest.mark.parametrize(
    "box",
    [
        jh.control.SlidingConditionBox(),
        jh.control.SlidingConditionBox(c_gain_min=0.9, c_gain_max=3.0, eta=0.0),
        jh.control.SlidingConditionBox(bulk_modulus_min=1.0, bulk_modulus_max=1.0, leakage_max=1.0),
    ],
)
def test_bound_keeps_sliding_condition_over_box(box):
    model = _hand_model()
    for point in (POINT, {**POINT, "velocity": -0.2, "rate": -1e6}):
        k = _bound(model, box, point)
        assert _worst_sliding_rate(k, point, model, box) <= 1e-9 * k
    # Tight for the default box (both maxima at C = 0.6 C_hat): 1 % less K violates it.
    box = jh.control.SlidingConditionBox()
    k = _bound(model, box)
    assert _worst_sliding_rate(0.99 * k, POINT, model, box) > 0


def test_bound_is_monotone_in_the_box():
    plant = jh.load_axis("stick")
    model = jh.NominalModel.from_plant(plant)
    rng = np.random.default_rng(1)
    n = 200
    y = rng.uniform(0.05, 0.3, n)
    v = rng.uniform(-0.1, 0.1, n)
    p1, p2 = rng.uniform(1e6, 13e6, n), rng.uniform(1e6, 13e6, n)
    rate = rng.uniform(-2e6, 2e6, n)

    def bound(**box):
        return np.asarray(
            jh.control.sliding_gain_bound(
                y, v, p1, p2, rate, model, jh.control.SlidingConditionBox(**box)
            )
        )

    narrow = dict(
        c_gain_min=0.8,
        c_gain_max=1.2,
        bulk_modulus_min=0.8,
        bulk_modulus_max=1.1,
        leakage_min=0.5,
        leakage_max=2.0,
        eta=1e3,
    )
    base = bound(**narrow)
    assert np.all(np.isfinite(base)) and np.all(base > 0)
    for key, wider in [
        ("c_gain_min", 0.6),
        ("c_gain_max", 1.4),
        ("bulk_modulus_min", 0.5),
        ("bulk_modulus_max", 1.2),
        ("leakage_min", 0.0),
        ("leakage_max", 10.0),
        ("eta", 1e4),
    ]:
        wide = bound(**{**narrow, key: wider})
        assert np.all(wide >= base * (1 - 1e-14)), key
        # And it does grow where the widened side holds the worst corner (which side that
        # is depends on the signs of v and p1 - p2).
        assert np.mean(wide > base * (1 + 1e-9)) > 0.1, key
    # Wider in every direction at once: strictly larger everywhere.
    assert np.all(bound() > base)


@pytest.mark.parametrize("axis", jh.AXES)
def test_design_gains_positive_and_meet_their_rules(axis):
    plant = jh.load_axis(axis)
    model = jh.NominalModel.from_plant(plant)
    gains = jh.design_gains(plant)
    d = jh.control.gains_to_dict(gains)
    for name, value in d.items():
        assert math.isfinite(value) and value > 0, (name, value)
    m, w = float(plant.mass), float(plant.viscous_friction)
    lam_f = d["K"] / d["phi"]
    # Force-loop slope at the sampling limit: lambda_F T C_max/C_hat = 0.5 (< 1-2: no chatter).
    np.testing.assert_allclose(lam_f * T * 1.4, 0.5, rtol=1e-12)
    # Observer: double sliding-surface pole at -omega_o; boundary layer 4x faster.
    omega_o = d["L1"] / 2 + w / (2 * m)
    np.testing.assert_allclose(d["L2"], omega_o**2, rtol=1e-12)
    np.testing.assert_allclose(d["M"] / (m * d["gamma"]), 4 * omega_o, rtol=1e-12)
    # Position loop m e'' + k_v e' + k_p e = 0 at least critically damped.
    assert d["k_v"] >= 2 * math.sqrt(m * d["k_p"]) * (1 - 1e-12)
    # K above the eq. 19 bound along the reference (the design takes 1.5x its maximum; it
    # samples the reference more finely than here, so it can only find a larger maximum).
    y, v, p1, p2, rate = _reference_states(plant)
    k_needed = float(np.max(jh.control.sliding_gain_bound(y, v, p1, p2, rate, model)))
    assert 1.5 * k_needed <= d["K"] <= 1.5 * k_needed * (1 + 1e-4)


def _reference_states(plant, n=401):
    """States that follow y_d exactly, pressures that hold the force this needs."""
    big_l = float(plant.stroke)
    t = np.linspace(0.0, 20.0, n)
    om = 0.1 * math.pi
    y = big_l / 2 + 0.4 * big_l * np.sin(om * t)
    v = 0.4 * big_l * om * np.cos(om * t)
    a = -0.4 * big_l * om**2 * np.sin(om * t)
    jerk = -0.4 * big_l * om**3 * np.cos(om * t)
    veps, fc = float(plant.friction_smoothing_velocity), float(plant.coulomb_friction)
    m, w = float(plant.mass), float(plant.viscous_friction)
    force = m * a + w * v + fc * np.tanh(v / veps) + float(plant.external_load)
    rate = m * jerk + w * a + fc * a / veps / np.cosh(v / veps) ** 2
    a1, a2, ps = float(plant.area_cap), float(plant.area_rod), float(plant.supply_pressure)
    r = (a2 / a1) ** 2  # null-pressure relation A2^2 (P_S - p1) = A1^2 p2 (P_T = 0)
    p1 = (force + a2 * r * ps) / (a1 + a2 * r)
    p2 = r * (ps - p1)
    return y, v, p1, p2, rate


@pytest.mark.parametrize("axis", jh.AXES)
@pytest.mark.parametrize("ratio", [0.6, 1.0, 1.4])
def test_design_position_force_loop_is_stable_over_c_gain_box(axis, ratio):
    """Linearised M v' = F, F' = -r lambda_F (F - F_d) + (r - 1) k_h v, F_d = -k_v v - k_p y.

    r = C/C_hat; with r > 1 eq. 20 over-cancels the hydraulic damping k_h (notes). The design
    claims stability over the whole C_gain box: check the eigenvalues directly.
    """
    plant = jh.load_axis(axis)
    d = jh.control.gains_to_dict(jh.design_gains(plant))
    m, lam_f = float(plant.mass), d["K"] / d["phi"]
    y = _reference_states(plant)[0]
    a1, a2, big_l = float(plant.area_cap), float(plant.area_rod), float(plant.stroke)
    v1 = float(plant.dead_volume_cap) + a1 * y
    v2 = float(plant.dead_volume_rod) + a2 * (big_l - y)
    k_h = float(np.max(float(plant.bulk_modulus) * (a1**2 / v1 + a2**2 / v2)))
    r = ratio
    jac = np.array(
        [
            [0.0, 1.0, 0.0],
            [0.0, 0.0, 1.0 / m],
            [-r * lam_f * d["k_p"], -r * lam_f * d["k_v"] + (r - 1) * k_h, -r * lam_f],
        ]
    )
    assert np.max(np.linalg.eigvals(jac).real) < 0


def test_check_sliding_condition_large_and_tiny_gain():
    plant = jh.load_axis("bucket")
    model = jh.NominalModel.from_plant(plant)
    y, v, p1, p2, rate = _reference_states(plant)
    traj = SimpleNamespace(position=y, velocity_hat=v, p_cap=p1, p_rod=p2, force_desired_rate=rate)
    design = jh.design_gains(plant)
    d = jh.control.gains_to_dict(design)
    big = jh.control.check_sliding_condition(jh.Gains(**{**d, "K": 1e9}), traj, model)
    assert big["satisfied"] and big["satisfied_fraction"] == 1.0
    # Any K below eta / c_gain_min = 1.67e4 N/s fails everywhere.
    tiny = jh.control.check_sliding_condition(jh.Gains(**{**d, "K": 1e3}), traj, model)
    assert not tiny["satisfied"] and tiny["satisfied_fraction"] == 0.0
    assert tiny["K_required_max"] > jh.control.SlidingConditionBox().eta / 0.6
    # The design K holds along its own reference; the bound's median K only half the time.
    assert jh.control.check_sliding_condition(design, traj, model)["satisfied"]
    required = np.asarray(jh.control.sliding_gain_bound(y, v, p1, p2, rate, model))
    half = jh.control.check_sliding_condition(
        jh.Gains(**{**d, "K": float(np.median(required))}), traj, model
    )
    assert 0.4 < half["satisfied_fraction"] < 0.6 and not half["satisfied"]


# -- the sliding demand along a run (streaming metric) -------------------------------------


def test_sliding_gain_demand_is_the_power_mean_of_the_bound_along_the_saved_trajectory():
    import equinox as eqx
    import jax.numpy as jnp

    plant = jh.load_axis("bucket")
    model = jh.NominalModel.from_plant(plant)
    gains = jh.design_gains(plant)
    metric = jh.loop.SlidingGainDemand(model, power=8.0)
    # A heavier plant started with a pressure imbalance: the demand moves off the reference's.
    heavy = eqx.tree_at(lambda p: p.mass, plant, 1.8 * float(plant.mass))
    p0 = (jnp.asarray(0.6 * float(plant.supply_pressure)), jnp.asarray(0.2e6))
    options = jh.SimulationOptions(duration=1.0, metric_start=0.2)
    run = jh.simulate(heavy, gains, model, options=options, metrics=(metric,), initial_pressures=p0)
    tr = run.trajectory
    bound = np.asarray(
        jh.control.sliding_gain_bound(
            tr.position, tr.velocity_hat, tr.p_cap, tr.p_rod, tr.force_desired_rate, model
        )
    )
    scored = np.asarray(tr.t) >= 0.2
    expected = np.mean(bound[scored] ** 8) ** (1 / 8)  # numpy, unscaled, from the trajectory
    assert float(run.extra_metrics["sliding_gain_demand_N_s"]) == pytest.approx(expected, rel=1e-12)
    assert float(run.extra_metrics["sliding_gain_peak_N_s"]) == pytest.approx(
        bound[scored].max(), rel=1e-14
    )
    # Between the mean and the peak, and the scale only keeps it in range.
    assert bound[scored].mean() < expected < bound[scored].max()
    other = jh.loop.SlidingGainDemand(model, power=8.0, scale=3.0e4)
    again = jh.simulate(
        heavy, gains, model, options=options, metrics=(other,), initial_pressures=p0
    )
    assert float(again.extra_metrics["sliding_gain_demand_N_s"]) == pytest.approx(
        expected, rel=1e-12
    )


def test_sliding_gain_demand_gradient_matches_finite_differences():
    # d D / d log k_p through the closed loop (the demand's F_d' carries k_p), reverse mode
    # against a central difference.
    import equinox as eqx
    import jax
    import jax.numpy as jnp

    plant = jh.load_axis("bucket")
    model = jh.NominalModel.from_plant(plant)
    design = jh.design_gains(plant)
    metric = jh.loop.SlidingGainDemand(model)
    options = jh.SimulationOptions(duration=0.6, metric_start=0.1)

    def demand(log_kp):
        gains = eqx.tree_at(lambda g: g.k_p, design, design.k_p * jnp.exp(log_kp))
        run = jh.simulate(
            plant, gains, model, options=options, metrics=(metric,), save_trajectory=False
        )
        return run.extra_metrics["sliding_gain_demand_N_s"]

    g = float(jax.jit(jax.grad(demand))(jnp.asarray(0.0)))
    f = jax.jit(demand)
    h = 1e-4
    fd = (float(f(jnp.asarray(h))) - float(f(jnp.asarray(-h)))) / (2 * h)
    assert abs(g) > 0
    assert g == pytest.approx(fd, rel=1e-5)


def test_sliding_gain_demand_configuration_errors_name_the_field():
    model = jh.NominalModel.from_plant(jh.load_axis("bucket"))
    with pytest.raises(ValueError, match="SlidingGainDemand.power"):
        jh.loop.SlidingGainDemand(model, power=0.5)
    with pytest.raises(ValueError, match="SlidingGainDemand.scale"):
        jh.loop.SlidingGainDemand(model, scale=0.0)
    # Static configuration: hashable, so run_sweep can cache its compiled function on it.
    assert hash(jh.loop.SlidingGainDemand(model)) == hash(jh.loop.SlidingGainDemand(model))

"""The public API: the namespaces' invariants, and a fast check of each public name that is a
building block, a result type or an extension point.

Every layer (``jaxhydro.plant``, ``.control``, ``.loop``, ``.batch``, ``.estimation``, ``.io``,
``.arm``) and ``tuning`` lists its public names in a sorted ``__all__`` and is documented on its
page ``docs/api/<layer>.md``; the top level is a short list of shortcuts into the layers. The
equations (paper eqs. 4-7, 20-21, docs/model.md) are checked against hand computations from
their docstrings, the design rules against the relations they state, the solvers against each
other, the result types against what the public functions return. One 0.02 s closed-loop run
(a few seconds of compilation) is shared by the tests that need a simulation.
"""

import dataclasses
import importlib.metadata
import inspect
import math
import pathlib
import types
import typing

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxhydro as jh
import tuning

ROOT = pathlib.Path(__file__).resolve().parents[1]
LAYERS = ("io", "plant", "control", "loop", "batch", "estimation", "arm")
NAMESPACES = {"jaxhydro": jh, **{f"jaxhydro.{n}": getattr(jh, n) for n in LAYERS}, "tuning": tuning}
# Imported by jaxhydro/__init__.py for __version__, not part of the API.
_VERSION_HELPERS = {"PackageNotFoundError", "version"}

PLANT = jh.load_axis("bucket")
# Non-zero viscous friction and load, so every term of eqs. 21 and 5-6 counts.
MODEL = eqx.tree_at(
    lambda m: (m.viscous_friction, m.external_load, m.tank_pressure),
    jh.NominalModel.from_plant(PLANT),
    (800.0, 500.0, 2.0e5),
)
GAINS = jh.Gains(K=2.0e6, phi=2.0e4, k_p=3.0e5, k_v=2.0e4, L1=60.0, L2=1.0e4, M=20.0, gamma=1e-3)
SHORT = jh.SimulationOptions(duration=0.02, metric_start=0.0)


# -- namespaces -----------------------------------------------------------------------------


def test_top_level_is_small():
    assert len(jh.__all__) <= 40


@pytest.mark.parametrize("name", NAMESPACES)
def test_all_is_sorted_and_resolves(name):
    module = NAMESPACES[name]
    names = list(module.__all__)
    assert names == sorted(names, key=str.lower), "sorted case-insensitively, as the files are"
    assert len(set(names)) == len(names)
    for n in names:
        assert not n.startswith("_"), n
        assert hasattr(module, n), n


@pytest.mark.parametrize("name", NAMESPACES)
def test_all_lists_every_reexport(name):
    # A name dropped from __all__ must also lose its import line (and the other way round).
    module = NAMESPACES[name]
    public = {
        n
        for n, v in vars(module).items()
        if not n.startswith("_") and not isinstance(v, types.ModuleType)
    }
    if module is jh:
        public -= _VERSION_HELPERS
    listed = {n for n in module.__all__ if not isinstance(getattr(module, n), types.ModuleType)}
    assert public == listed


def test_top_level_names_are_layer_names():
    layers = [getattr(jh, n) for n in LAYERS]
    assert {n for n in jh.__all__ if isinstance(getattr(jh, n), types.ModuleType)} == set(LAYERS)
    for n in jh.__all__:
        if n in LAYERS:
            continue
        homes = [layer for layer in layers if n in layer.__all__]
        assert homes, f"jaxhydro.{n} is in no layer's __all__"
        assert all(getattr(layer, n) is getattr(jh, n) for layer in homes), n


def test_version_is_the_installed_one():
    assert jh.__version__ == importlib.metadata.version("jaxhydro")


# -- plant ----------------------------------------------------------------------------------


def _volumes(y, g):
    # V1 = V_L1 + A1 y, V2 = V_L2 + A2 (L - y) (docs/model.md, "Plant").
    return g.dead_volume_cap + g.area_cap * y, g.dead_volume_rod + g.area_rod * (g.stroke - y)


def test_hydraulic_force_eq4():
    p1, p2 = 7.0e6, 3.0e6
    for geometry in (PLANT, MODEL):
        want = geometry.area_cap * p1 - geometry.area_rod * p2
        assert float(jh.plant.hydraulic_force(p1, p2, geometry)) == pytest.approx(want, rel=1e-14)


def test_initial_plant_state_at_rest_balances_the_load():
    state = jh.plant.initial_plant_state(PLANT, 0.1)
    assert isinstance(state, jh.plant.PlantState)
    assert float(state.position) == 0.1 and float(state.velocity) == 0.0
    p1, p2 = float(state.p_cap), float(state.p_rod)
    a1, a2 = PLANT.area_cap, PLANT.area_rod
    force = float(jh.plant.hydraulic_force(p1, p2, PLANT))
    assert force == pytest.approx(PLANT.external_load, rel=1e-9, abs=1e-6)
    # Matched orifices of a centred valve: A2^2 (P_S - p1) = A1^2 (p2 - P_T).
    ps, pt = PLANT.supply_pressure, PLANT.tank_pressure
    assert a2**2 * (ps - p1) == pytest.approx(a1**2 * (p2 - pt), rel=1e-9)
    given = jh.plant.initial_plant_state(PLANT, jnp.array([0.1, 0.2]), (5.0e6, 4.0e6))
    np.testing.assert_array_equal(given.p_cap, [5.0e6, 5.0e6])
    np.testing.assert_array_equal(given.p_rod, [4.0e6, 4.0e6])
    np.testing.assert_array_equal(given.velocity, [0.0, 0.0])


def test_solvers_are_the_simulation_options_choices():
    assert jh.plant.SOLVERS["etdrk4"] is jh.plant.ETDRK4
    assert jh.plant.SOLVERS["rk4"] is jh.plant.RK4
    for name, solver in jh.plant.SOLVERS.items():
        assert jh.SimulationOptions(solver=name).solver == name
        if solver is not jh.plant.ETDRK4:
            assert issubclass(solver, diffrax.AbstractSolver), name
    with pytest.raises(ValueError, match="SimulationOptions.solver: unknown solver 'rk5'"):
        jh.SimulationOptions(solver="rk5")
    with pytest.raises(ValueError, match="fixed-step"):
        jh.SimulationOptions(solver="etdrk4", integrator="diffeqsolve")


@pytest.mark.parametrize("u", [2.0, -3.0])
def test_etdrk4_period_matches_fine_rk4(u):
    # One control period from rest with the spool open: ETDRK4 at the default 6 substeps
    # against RK4 at 48 (both eager). Explicit Euler at 6 substeps is off by 12 % in velocity
    # and 3.5 kPa in pressure, far outside these tolerances.
    state = jh.plant.initial_plant_state(PLANT, 0.5 * PLANT.stroke)
    args = jh.plant.PeriodArgs(u, u, 0.0, PLANT)
    etd, failed = jh.plant.integrate_period(
        state, 0.0, 0.002, args, jh.SimulationOptions(solver="etdrk4")
    )
    fine, _ = jh.plant.integrate_period(
        state, 0.0, 0.002, args, jh.SimulationOptions(substeps=48, unroll_substeps=True)
    )
    assert not bool(failed)
    assert abs(float(fine.velocity)) > 1e-3  # the period moved the piston
    assert float(etd.position) == pytest.approx(float(fine.position), abs=1e-9)
    assert float(etd.velocity) == pytest.approx(float(fine.velocity), rel=1e-4)
    for p in ("p_cap", "p_rod"):
        assert float(getattr(etd, p)) == pytest.approx(
            float(getattr(fine, p)), abs=1e-5 * PLANT.supply_pressure
        )


# -- control: equations ---------------------------------------------------------------------


def _drift(y, v, p1, p2, beta, leak, g):
    # A(x) of eqs. 5-6 (docs/model.md, "Force dynamics").
    v1, v2 = _volumes(y, g)
    a1, a2 = g.area_cap, g.area_rod
    return -beta * (a1**2 / v1 + a2**2 / v2) * v - beta * leak * (p1 - p2) * (a1 / v1 + a2 / v2)


def _rsqrt(dp, p_tr):
    return dp / (dp**2 + p_tr**2) ** 0.25


def _z(y, p1, p2, extend, g):
    # Z(x, sign u) of eq. 7.
    v1, v2 = _volumes(y, g)
    ps, pt, ptr = g.supply_pressure, g.tank_pressure, g.transition_pressure
    dp1, dp2 = (ps - p1, p2 - pt) if extend else (p1 - pt, ps - p2)
    return g.area_cap * _rsqrt(dp1, ptr) / v1 + g.area_rod * _rsqrt(dp2, ptr) / v2


def test_force_drift_eqs5_6():
    y, v, p1, p2 = 0.12, 0.05, 8.0e6, 3.0e6
    beta, leak = 1.2e9, 3.0e-12
    got = float(jh.control.force_drift(y, v, p1, p2, beta, leak, MODEL))
    assert got == pytest.approx(_drift(y, v, p1, p2, beta, leak, MODEL), rel=1e-12)
    # Without leakage the drift is the oil-column damping -k_h v.
    k_h = float(jh.plant.hydraulic_stiffness(MODEL, y, beta))
    assert float(jh.control.force_drift(y, v, p1, p2, beta, 0.0, MODEL)) == pytest.approx(
        -k_h * v, rel=1e-12
    )


@pytest.mark.parametrize("extend", [True, False])
def test_valve_gain_factor_eq7(extend):
    y, p1, p2 = 0.2, 6.0e6, 4.0e6
    got = float(jh.control.valve_gain_factor(y, p1, p2, extend, MODEL))
    assert got == pytest.approx(_z(y, p1, p2, extend, MODEL), rel=1e-12)
    # No pressure drop across either edge: Z sits at its positive floor.
    floor = (
        1e-3
        * MODEL.area_cap
        * math.sqrt(MODEL.supply_pressure)
        / (MODEL.dead_volume_cap + MODEL.dead_volume_rod)
    )
    p_cap, p_rod = (MODEL.supply_pressure, MODEL.tank_pressure)
    if not extend:
        p_cap, p_rod = p_rod, p_cap
    z0 = float(jh.control.valve_gain_factor(y, p_cap, p_rod, extend, MODEL))
    assert z0 == pytest.approx(floor, rel=1e-12) and z0 > 0


@pytest.mark.parametrize("f_rate", [3.0e5, -2.0e8])
def test_sliding_mode_control_eq20(f_rate):
    y, v, p1, p2, f_d = 0.15, 0.02, 6.0e6, 5.0e6, 3.0e3
    out = jh.control.sliding_mode_control(y, v, p1, p2, f_d, f_rate, GAINS, MODEL)
    assert isinstance(out, jh.control.SlidingModeOutput)
    force = MODEL.area_cap * p1 - MODEL.area_rod * p2
    s = force - f_d
    drift = _drift(y, v, p1, p2, MODEL.bulk_modulus, MODEL.leakage, MODEL)
    numerator = f_rate - drift - GAINS.K * math.tanh(s / GAINS.phi)
    z = _z(y, p1, p2, numerator >= 0, MODEL)
    u_raw = numerator / (MODEL.c_gain * z)
    assert float(out.sliding) == pytest.approx(s, rel=1e-12)
    assert float(out.drift_hat) == pytest.approx(drift, rel=1e-12)
    assert float(out.z) == pytest.approx(z, rel=1e-12)
    assert float(out.u_unsaturated) == pytest.approx(u_raw, rel=1e-10)
    u_max = MODEL.max_voltage
    assert float(out.u) == pytest.approx(min(max(u_raw, -u_max), u_max), rel=1e-10)
    # One case inside the valve's range, one saturated.
    assert (abs(u_raw) < u_max) == (f_rate > 0)


@pytest.mark.parametrize("compensation", [True, False])
def test_desired_force_eq21(compensation):
    ref, y, v_hat, ff_hat = (0.2, 0.05, 0.3, -1.0), 0.19, 0.04, 150.0
    got = float(jh.control.desired_force(ref, y, v_hat, ff_hat, GAINS, MODEL, compensation))
    g_hat = MODEL.viscous_friction * v_hat + (ff_hat if compensation else MODEL.external_load)
    want = MODEL.mass * 0.3 - GAINS.k_v * (v_hat - 0.05) - GAINS.k_p * (y - 0.2) + g_hat
    assert got == pytest.approx(want, rel=1e-12)


@pytest.mark.parametrize("compensation", [True, False])
def test_desired_force_rate_model_is_the_time_derivative_of_eq21(compensation):
    # Along smooth signals with y' = v_hat, v_hat' = a_hat, Ff_hat' = rate, the model-based
    # rate equals d/dt of eq. 21 (central difference, float64).
    w = 2.0

    def signals(t):
        ref = (
            0.15 + 0.05 * jnp.sin(w * t),
            0.05 * w * jnp.cos(w * t),
            -0.05 * w**2 * jnp.sin(w * t),
            -0.05 * w**3 * jnp.cos(w * t),
        )
        y = 0.14 + 0.04 * jnp.sin(1.5 * t)
        v_hat, a_hat = 0.06 * jnp.cos(1.5 * t), -0.09 * jnp.sin(1.5 * t)
        return ref, y, v_hat, a_hat, 100.0 * t**2, 200.0 * t

    def f_d(t):
        ref, y, v_hat, _, ff, _ = signals(t)
        return jh.control.desired_force(ref, y, v_hat, ff, GAINS, MODEL, compensation)

    t0, h = 0.3, 1e-4
    numeric = float((f_d(t0 + h) - f_d(t0 - h)) / (2 * h))
    ref, _, v_hat, a_hat, _, ff_rate = signals(t0)
    rate = jh.control.desired_force_rate_model(
        ref, v_hat, a_hat, ff_rate, GAINS, MODEL, compensation
    )
    assert float(rate) == pytest.approx(numeric, rel=1e-6)


# -- control: design rules --------------------------------------------------------------------


@pytest.fixture(scope="module")
def design_gains():
    return jh.design_gains(PLANT)


def test_design_rules_relations(design_gains):
    g, rules, box = design_gains, jh.control.DesignRules(), jh.control.SlidingConditionBox()
    period = 0.002  # design_gains' default, the paper's control period
    m = PLANT.mass
    lam_f = rules.force_loop_gain_margin / (period * box.c_gain_max)
    assert g.phi == pytest.approx(g.K / lam_f, rel=1e-12)
    omega_p = math.sqrt(g.k_p / m)
    omega_h = float(jh.plant.hydraulic_natural_frequency(PLANT))
    assert omega_p == pytest.approx(
        min(
            rules.position_to_force_bandwidth * lam_f,
            rules.position_to_hydraulic_bandwidth * omega_h,
        ),
        rel=1e-12,
    )
    assert g.k_v >= 2 * rules.damping * m * omega_p * (1 - 1e-12)
    omega_o = rules.observer_to_position_bandwidth * omega_p
    assert g.L1 == pytest.approx(2 * omega_o - PLANT.viscous_friction / m, rel=1e-12)
    assert g.L2 == pytest.approx(omega_o**2, rel=1e-12)
    assert g.gamma == rules.observer_boundary_layer
    assert g.M == pytest.approx(
        rules.observer_boundary_bandwidth * omega_o * m * g.gamma, rel=1e-12
    )


def test_design_rules_change_only_their_gains(design_gains):
    rules = jh.control.DesignRules(observer_to_position_bandwidth=3.0, observer_boundary_layer=2e-3)
    g = jh.design_gains(PLANT, rules=rules)
    base = design_gains
    for k in ("K", "phi", "k_p", "k_v"):
        assert getattr(g, k) == getattr(base, k), k
    assert g.L2 == pytest.approx(base.L2 * (3.0 / 2.0) ** 2, rel=1e-12)
    assert g.gamma == 2e-3
    assert g.M == pytest.approx(base.M * 1.5 * 2.0, rel=1e-12)


@pytest.mark.parametrize("derivative_fraction", [0.0, 0.2])
def test_design_pid_rules(derivative_fraction):
    rules = jh.control.PIDRules(derivative_fraction=derivative_fraction)
    pid = jh.control.design_pid(PLANT, rules=rules)
    assert isinstance(pid, jh.control.PIDController)
    a1, a2, ps = PLANT.area_cap, PLANT.area_rod, PLANT.supply_pressure
    p1 = ps / (1 + a2 / a1)  # unloaded cylinder at constant speed
    velocity_gain = PLANT.valve_flow_gain * math.sqrt(ps - p1) / a1
    omega_c = rules.position_to_hydraulic_bandwidth * float(
        jh.plant.hydraulic_natural_frequency(PLANT)
    )
    assert pid.k_ff == pytest.approx(1 / velocity_gain, rel=1e-12)
    assert pid.k_p == pytest.approx(omega_c / velocity_gain, rel=1e-12)
    assert pid.k_i == pytest.approx(
        pid.k_p * rules.integral_to_position_bandwidth * omega_c, rel=1e-12
    )
    assert pid.k_d == pytest.approx(derivative_fraction * pid.k_ff, rel=1e-12, abs=0.0)


def test_controllers_name_the_designable_kinds():
    kinds = {
        "sliding_mode": jh.control.SlidingModeController,
        "directional": jh.control.DirectionalSlidingModeController,
        "pid": jh.control.PIDController,
    }
    assert set(jh.control.CONTROLLERS) == set(kinds)
    for name in jh.control.CONTROLLERS:
        system = jh.control.design_control_system(PLANT, name)
        assert isinstance(system, jh.ControlSystem)
        assert type(system.controller) is kinds[name]
    with pytest.raises(ValueError, match="choose from"):
        jh.control.design_control_system(PLANT, "lqr")


# -- loop -----------------------------------------------------------------------------------


class ExactSensor(jh.loop.AbstractSensor):
    """A user-written sensor: the true position and pressures, no noise."""

    def __call__(self, state, plant, key, step):
        return jh.control.Measurement(state.position, state.p_cap, state.p_rod)


def test_abstract_sensor_is_the_extension_point():
    assert issubclass(jh.loop.PressureNoiseSensor, jh.loop.AbstractSensor)
    with pytest.raises(TypeError):
        jh.loop.AbstractSensor()
    state = jh.plant.initial_plant_state(PLANT, 0.1)
    mine = ExactSensor()(state, PLANT, None, 0)
    shipped = jh.loop.PressureNoiseSensor()(state, PLANT, None, 0)  # no key: no noise
    for field in ("position", "p_cap", "p_rod"):
        assert float(getattr(mine, field)) == float(getattr(shipped, field))


@pytest.fixture(scope="module")
def short_run(design_gains):
    """The file's one closed-loop run: 10 control periods, a user-written sensor."""
    return jh.simulate(PLANT, design_gains, options=SHORT, sensor=ExactSensor())


def test_simulate_returns_a_simulation_result(short_run):
    assert jh.SimulationResult is jh.loop.SimulationResult
    assert isinstance(short_run, jh.SimulationResult)
    assert isinstance(short_run.metrics, jh.loop.Metrics)
    assert isinstance(short_run.trajectory, jh.Trajectory)
    assert short_run.trajectory.t.shape == (SHORT.num_steps,)
    assert int(short_run.status) == jh.RESULTS.ok


def test_final_loop_state(short_run):
    final = short_run.final
    assert isinstance(final, jh.loop.LoopState)
    assert isinstance(final.plant, jh.plant.PlantState)
    # The loop carries the previous valve command: after the run, the last one.
    assert float(final.u) == float(short_run.trajectory.u[-1])


def test_simulate_scenario_is_simulate_of_one_scenario(short_run, design_gains):
    scenario = jh.batch.nominal_scenario(PLANT).take(0)
    model = jh.NominalModel.from_plant(PLANT)
    out = jax.eval_shape(
        lambda s: jh.batch.simulate_scenario(
            s, design_gains, model, options=SHORT, save_trajectory=True
        ),
        scenario,
    )
    assert isinstance(out, jh.SimulationResult)
    assert jax.tree.structure(out) == jax.tree.structure(short_run)
    for a, b in zip(jax.tree.leaves(out), jax.tree.leaves(short_run), strict=True):
        assert a.shape == jnp.shape(b) and a.dtype == jnp.result_type(b)


def test_step_sample_feeds_a_metric():
    zero = jnp.zeros(())
    unused = ("velocity", "p_cap", "p_rod", "u", "u_unsaturated", "du", "force")
    unused += ("force_desired", "load", "velocity_hat", "force_desired_rate")
    quiet = dict.fromkeys(unused, zero)  # fields MotionRestError does not read

    def sample(t, position, y_d, v_d):
        return jh.loop.StepSample(
            t=jnp.asarray(t),
            active=jnp.asarray(True),
            final=jnp.asarray(False),
            position=jnp.asarray(position),
            reference=(jnp.asarray(y_d), jnp.asarray(v_d), zero, zero),
            period=0.002,
            **quiet,
        )

    metric = jh.loop.MotionRestError(rest_velocity=1e-3)
    acc = metric.init(jnp.float64)
    # Two moving samples (errors 1 mm, 3 mm), one resting (error 2 mm).
    samples = [(0.0, 0.101, 0.1, 0.01), (0.002, 0.097, 0.1, -0.02), (0.004, 0.102, 0.1, 0.0)]
    for values in samples:
        acc = metric.update(acc, sample(*values), PLANT)
    out = metric.finalize(acc)
    assert float(out["rms_error_moving_m"]) == pytest.approx(math.sqrt((1e-6 + 9e-6) / 2))
    assert float(out["rms_error_resting_m"]) == pytest.approx(2e-3)
    assert float(out["moving_fraction"]) == pytest.approx(2 / 3)


def test_sampled_task_quantity():
    key = jax.random.key(3)
    uniform = jh.loop.Sampled("period", "uniform", 10.0, 30.0)
    x = np.asarray(uniform.sample(key, (2000,), jnp.float64))
    assert x.min() >= 10.0 and x.max() <= 30.0 and abs(x.mean() - 20.0) < 0.5
    logu = np.asarray(
        jh.loop.Sampled("period", "log_uniform", 1.0, 100.0).sample(key, (2000,), jnp.float64)
    )
    assert logu.min() >= 1.0 and logu.max() <= 100.0
    assert abs(np.log(logu).mean() - np.log(10.0)) < 0.1  # uniform in log space
    np.testing.assert_array_equal(
        jh.loop.Sampled("period", lo=5.0, hi=5.0).sample(key, (3,), jnp.float64), 5.0
    )
    tasks = jh.loop.TaskDistribution("paper", (uniform,))
    assert uniform in tasks.quantities
    with pytest.raises(ValueError, match="lo = 3.0 exceeds hi = 2.0"):
        jh.loop.TaskDistribution("paper", (jh.loop.Sampled("period", "uniform", 3.0, 2.0),))


# -- batch ----------------------------------------------------------------------------------


def _metrics(rms, tv, sat, rms_force):
    rms = jnp.asarray(rms)
    return jh.loop.Metrics(
        rms_position_error_m=rms,
        max_position_error_m=2 * rms,
        rms_force_error_N=jnp.asarray(rms_force),
        steady_state_error_m=rms,
        saturation_fraction=jnp.asarray(sat),
        control_total_variation_V=jnp.asarray(tv),
    )


def test_sample_costs_and_loss_info():
    config = jh.LossConfig()
    metrics = _metrics([1e-3, 2e-3, 5e-4], [40.0, 10.0, 0.0], [0.0, 0.1, 0.0], [500.0, 0.0, 0.0])
    status = jnp.array([0, 0, int(jh.RESULTS.left_stroke)])
    scored = 4.0
    costs = jh.batch.sample_costs(metrics, status, config, scored_time=scored)
    assert isinstance(costs, jh.batch.SampleCosts)
    np.testing.assert_array_equal(costs.valid, [True, True, False])
    position = np.array([1.0, 4.0, 0.0])  # (rms / 1 mm)^2
    force = np.array([config.force_weight * 0.25, 0.0, 0.0])  # w_F (500 N / 1 kN)^2
    chattering = config.chattering_weight * np.array([10.0, 2.5, 0.0]) / 1e3  # w_TV TV/t/TV_ref
    saturation = np.array([0.0, 0.1, 0.0])
    np.testing.assert_allclose(costs.position, position, rtol=1e-12)
    np.testing.assert_allclose(costs.force, force, rtol=1e-12)
    np.testing.assert_allclose(costs.chattering, chattering, rtol=1e-12)
    np.testing.assert_allclose(costs.saturation, saturation, rtol=1e-12)
    total = position + force + chattering + saturation
    total[2] = config.failure_cost  # an invalid sample counts at the failure cost
    np.testing.assert_allclose(costs.total, total, rtol=1e-12)

    loss, info = jh.robust_loss(metrics, status, config, scored_time=scored)
    assert isinstance(info, jh.batch.LossInfo)
    # Three samples, alpha = 0.9: the CVaR tail is the single worst sample.
    assert float(info.mean) == pytest.approx(total.mean(), rel=1e-12)
    assert float(info.cvar) == pytest.approx(total.max(), rel=1e-12)
    assert float(loss) == float(info.loss) == pytest.approx(total.mean() + total.max(), rel=1e-12)
    assert float(info.failed) == 1.0 and float(info.samples) == 3.0
    assert float(info.position_mean) == pytest.approx(2.5, rel=1e-12)  # valid samples only


def test_sweep_dtype_and_nominal_model():
    scenarios = jh.batch.nominal_scenario(PLANT, 2)
    assert jh.batch.sweep_dtype(scenarios) == jnp.float64
    single = scenarios.astype(jnp.float32)
    assert jh.batch.sweep_dtype(single) == jnp.float32
    model = jh.batch.nominal_model(single)
    want = jh.NominalModel.from_plant(PLANT)
    for field in dataclasses.fields(model):
        value = getattr(model, field.name)
        assert value.dtype == jnp.float32, field.name
        assert float(value) == pytest.approx(float(getattr(want, field.name)), rel=1e-6)
    given = jh.batch.nominal_model(scenarios, MODEL)
    assert float(given.viscous_friction) == 800.0
    with pytest.raises(ValueError, match="no nominal plant"):
        jh.batch.nominal_model(jh.Scenarios(*scenarios._batch()[:3], None))


def test_worst_case_result():
    hints = typing.get_type_hints(jh.worst_case)
    assert hints["return"] is jh.batch.WorstCaseResult
    scenarios = jh.batch.nominal_scenario(PLANT, 2)
    masses = scenarios.plant.mass * jnp.array([1.2, 0.9])
    scenarios = eqx.tree_at(lambda s: s.plant.mass, scenarios, masses)
    result = jh.batch.WorstCaseResult(
        value=np.array([3e-3, 1e-3]),
        z=np.zeros((2, 1)),
        scenarios=scenarios,
        quantities=("mass",),
        start_value=np.array([1e-3, 1e-3]),
        history=np.zeros((3, 2)),
        invalid_found=0,
        evaluations=6,
    )
    assert result.worst == 3e-3
    assert result.parameters() == {"mass": pytest.approx(1.2 * PLANT.mass)}
    assert result.parameters(1) == {"mass": pytest.approx(0.9 * PLANT.mass)}


# -- estimation -----------------------------------------------------------------------------


def test_estimable_fields():
    fields = set(jh.plant.PLANT_FIELDS)
    assert set(jh.estimation.ESTIMABLE) <= fields
    assert len(set(jh.estimation.ESTIMABLE)) == len(jh.estimation.ESTIMABLE)
    assert typing.get_type_hints(jh.estimate_parameters)["return"] is jh.estimation.EstimationResult
    free = inspect.signature(jh.estimate_parameters).parameters["free"].default
    assert set(free) <= set(jh.estimation.ESTIMABLE)


def test_estimation_result_summary():
    names = ("mass", "bulk_modulus")
    result = jh.estimation.EstimationResult(
        names=names,
        estimate={"mass": 310.0, "bulk_modulus": 9.0e8},
        start={"mass": 300.0, "bulk_modulus": 1.0e9},
        stderr={"mass": 3.1, "bulk_modulus": 4.5e8},
        relative_stderr={"mass": 0.01, "bulk_modulus": 0.5},
        correlation=np.eye(2),
        identifiable={"mass": True, "bulk_modulus": False},
        condition_number=12.0,
        near_null=[],
        residual_variance={"all": 1.1, "y": 1.0, "p1": 1.2, "p2": 1.1},
        correlation_factor={"y": 1.0, "p1": 1.5, "p2": 1.4},
        plant=PLANT,
        fitted_plant=PLANT,
        simulated=[],
        converged=True,
        iterations=7,
        wall_s=1.5,
        n_residuals=300,
        n_segments=2,
        segment_duration=1.0,
        max_relative_se=0.25,
        noise=jh.estimation.SensorNoise(),
        sources=("log.csv",),
    )
    assert result.unidentifiable == ("bulk_modulus",)
    rows = result.summary().splitlines()
    assert rows[1].split()[0] == "mass" and rows[1].endswith("yes")
    assert rows[2].split()[0] == "bulk_modulus" and rows[2].endswith("NO")
    assert "50.000%" in rows[2] and "7 iterations" in rows[-1]


# -- tuning ---------------------------------------------------------------------------------


def test_tuning_result_types():
    for runner in (tuning.run_adam, tuning.run_cmaes):
        assert typing.get_type_hints(runner)["return"] == (tuning.RunResult | None)
    assert typing.get_type_hints(tuning.make_setup)["return"] is tuning.Setup


def test_stability_barrier_of_the_default_box():
    box = jh.default_uncertainty()
    barrier = tuning.make_barrier(PLANT, box, SHORT)
    assert isinstance(barrier, tuning.StabilityBarrier)
    assert barrier.period == SHORT.control_period

    def hi(name):
        q = box[name]
        return q.hi if q.mode == "relative" else 1.0

    # The largest true/nominal C_gain = k_v beta (eq. 8) over the box.
    assert barrier.c_gain_ratio_max == pytest.approx(
        max(hi("valve_flow_gain") * hi("bulk_modulus"), 1.0), rel=1e-12
    )
    v1, v2 = _volumes(0.5 * PLANT.stroke, PLANT)
    k_h = PLANT.bulk_modulus * (PLANT.area_cap**2 / v1 + PLANT.area_rod**2 / v2)
    assert barrier.hydraulic_stiffness == pytest.approx(k_h, rel=1e-12)

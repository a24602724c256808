"""Closed loop: jit/vmap consistency, integrator accuracy, status flags, tracking quality.

The accuracy reference for the default fixed-step integration is diffrax's adaptive Tsit5
at rtol 1e-10 on the same sampled-data loop; tracking quality is judged against the issue's
requirement (1 mm RMS) and a control-effort bound derived from the flow balance.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxhydro as jh

SHORT = jh.SimulationOptions(duration=0.5, metric_start=0.2)


def _arrays(tree):
    # float64 arrays throughout, so that every call hits the same compiled function (Python
    # floats are weakly typed and would trigger a recompile).
    return jax.tree.map(lambda x: jnp.asarray(x, float), tree)


@pytest.fixture(scope="module")
def bucket():
    plant = jh.load_axis("bucket")
    return _arrays(plant), jh.NominalModel.from_plant(plant), _arrays(jh.design_gains(plant))


def _scaled(plant, **factors):
    names = tuple(factors)
    return eqx.tree_at(
        lambda p: tuple(getattr(p, n) for n in names),
        plant,
        tuple(jnp.asarray(getattr(plant, n) * f, float) for n, f in factors.items()),
    )


# Rounding (operation order differs between eager, jit, vmap and integrator code paths)
# leaves trajectories equal to ~1e-13 of their scale. Force-error and control-variation
# metrics are ~1e-6 of the forces/commands they are differences of (F - F_d with
# |F| ~ 6 kN, |F - F_d| ~ 10 mN), so their rounding is amplified by ~1e6.
SAME_TRAJECTORY = 1e-11
SAME_METRIC = {"rms_force_error_N": 1e-6, "control_total_variation_V": 1e-6}


def _assert_same_trajectory(got, want, rel=SAME_TRAJECTORY):
    for name in ("position", "velocity", "p_cap", "p_rod", "u", "friction_hat"):
        a, b = np.asarray(getattr(got.trajectory, name)), np.asarray(getattr(want.trajectory, name))
        assert np.max(np.abs(a - b)) <= rel * np.max(np.abs(b)), name


def _assert_same_metrics(got, want, rel=1e-10):
    for k in jh.loop.METRIC_NAMES:
        a, b = np.asarray(getattr(got.metrics, k)), np.asarray(getattr(want.metrics, k))
        np.testing.assert_allclose(a, b, rtol=max(rel, SAME_METRIC.get(k, 0.0)), err_msg=k)


def _run(plant, gains, model, options=SHORT):
    return jh.simulate(plant, gains, model, options=options)


@pytest.fixture(scope="module")
def short_runs(bucket):
    """Compiled once per module: a single jitted short run, and its vmap over 64 samples."""
    _, model, _ = bucket
    single = jax.jit(lambda p, g: _run(p, g, model))
    batched = jax.jit(jax.vmap(lambda p, g: _run(p, g, model)))
    return single, batched


def test_jit_matches_eager(bucket, short_runs):
    plant, model, gains = bucket
    eager = _run(plant, gains, model)
    jitted = short_runs[0](plant, gains)
    assert int(eager.status) == int(jitted.status) == jh.RESULTS.ok
    _assert_same_trajectory(jitted, eager)
    _assert_same_metrics(jitted, eager)
    # Samples at the control instants t_k = k T.
    np.testing.assert_allclose(np.asarray(eager.trajectory.t), np.arange(250) * 0.002)


def _batch(trees):
    return jax.tree.map(lambda *xs: jnp.stack([jnp.asarray(x, float) for x in xs]), *trees)


N_BATCH = 64


def _sample_plants(plant):
    rng = np.random.default_rng(2)
    return [
        _scaled(
            plant,
            mass=rng.uniform(0.5, 2.0),
            valve_flow_gain=rng.uniform(0.6, 1.4),
            bulk_modulus=rng.uniform(0.5, 1.2),
            external_load=rng.uniform(0.0, 2.0),
            coulomb_friction=rng.uniform(0.5, 1.5),
        )
        for _ in range(N_BATCH)
    ]


def _item(tree, i):
    return jax.tree.map(lambda x: x[i], tree)


def test_vmap_matches_python_loop(bucket, short_runs):
    plant, model, gains = bucket
    single, batched_run = short_runs
    plants = _sample_plants(plant)
    batched = batched_run(_batch(plants), _batch([gains] * N_BATCH))
    loop = [single(p, gains) for p in plants]
    np.testing.assert_array_equal(np.asarray(batched.status), [int(r.status) for r in loop])
    assert np.all(np.asarray(batched.status) == jh.RESULTS.ok)
    for i, r in enumerate(loop):
        _assert_same_metrics(_item(batched, i), r)
        _assert_same_trajectory(_item(batched, i), r)
    # The samples do differ (a broadcasting slip would make them all alike).
    assert np.ptp(np.asarray(batched.metrics.rms_position_error_m)) > 1e-5


def test_nonfinite_input_flags_only_its_sample(bucket, short_runs):
    plant, model, gains = bucket
    single, batched_run = short_runs
    # Built with tree_at on batched arrays, not PlantParams(...): batched values skip the
    # constructor's validation, as traced ones do.
    plants = _batch(_sample_plants(plant))
    gain_batch = _batch([gains] * N_BATCH)
    bad_plant = {1: ("bulk_modulus", math.nan), 3: ("mass", math.inf)}
    bad_plant |= {4: ("external_load", -math.inf), 6: ("spool_time_constant", math.inf)}
    for i, (field, value) in bad_plant.items():
        column = getattr(plants, field).at[i].set(value)
        plants = eqx.tree_at(lambda p, f=field: getattr(p, f), plants, column)
    # inf boundary layer: the observer is then open loop, its state stays finite.
    gain_batch = eqx.tree_at(lambda g: g.gamma, gain_batch, gain_batch.gamma.at[5].set(math.inf))
    bad = {1, 3, 4, 5, 6}
    result = batched_run(plants, gain_batch)
    status = np.asarray(result.status)
    for i in range(N_BATCH):
        assert (status[i] != jh.RESULTS.ok) == (i in bad), (i, status[i])
    assert "non-finite" in jh.loop.status_message(int(status[3]))
    assert jh.loop.status_message(0) == "ok"
    # The good samples are untouched by their neighbours' NaNs.
    for i in (0, 2, 7, 63):
        _assert_same_metrics(_item(result, i), single(_item(plants, i), gains))


def test_chattering_is_flagged_from_the_valve_command(bucket, short_runs):
    plant, model, gains = bucket
    single, _ = short_runs
    threshold = SHORT.max_valve_variation_fraction * 2 * float(plant.max_voltage)  # [V]

    def mean_step(result):  # from the saved command, not from the streaming metric
        t, u = np.asarray(result.trajectory.t), np.asarray(result.trajectory.u)
        return np.mean(np.abs(np.diff(u))[t[1:] >= SHORT.metric_start])

    design = single(plant, gains)
    # phi -> 0: eq. 20's boundary layer vanishes and the command switches sign every sample.
    bang_bang = single(plant, eqx.tree_at(lambda g: g.phi, gains, jnp.asarray(1e-9)))
    assert mean_step(design) < 0.75 * threshold
    assert not int(design.status) & jh.RESULTS.chattering
    assert mean_step(bang_bang) > 1.1 * threshold
    assert int(bang_bang.status) & jh.RESULTS.chattering
    assert "chatters" in jh.loop.status_message(int(bang_bang.status))


@pytest.mark.slow
def test_steps_and_diffeqsolve_agree(bucket, short_runs):
    plant, model, gains = bucket
    steps = short_runs[0](plant, gains)
    solve_options = jh.SimulationOptions(duration=0.5, metric_start=0.2, integrator="diffeqsolve")
    solve = jax.jit(lambda p, g: _run(p, g, model, solve_options))(plant, gains)
    assert int(steps.status) == int(solve.status) == jh.RESULTS.ok
    # Same fixed-step method and step grid, two code paths: only rounding may differ.
    _assert_same_trajectory(steps, solve, rel=1e-10)
    _assert_same_metrics(steps, solve)


_CORNERS = {
    "nominal": {},
    # The brief's corner: C_gain (valve factor) 1.4x, bulk modulus 0.5x, mass 0.5x.
    "corner": {"valve_flow_gain": 1.4, "bulk_modulus": 0.5, "mass": 0.5},
    # Stiffest corner of the box: true C_gain 1.68x nominal, omega_h up by sqrt(2.4).
    "stiff": {"valve_flow_gain": 1.4, "bulk_modulus": 1.2, "mass": 0.5},
}
_ACCURACY = 3.0  # horizon [s]


@pytest.fixture(scope="module")
def accuracy_runners(bucket):
    _, model, gains = bucket
    default = jh.SimulationOptions(duration=_ACCURACY)
    reference = jh.SimulationOptions(
        duration=_ACCURACY, integrator="adaptive", solver="tsit5", rtol=1e-10, atol=1e-10
    )

    def runner(options):
        return jax.jit(lambda p: jh.simulate(p, gains, model, options=options))

    return runner(default), runner(reference)


@pytest.mark.parametrize("case", list(_CORNERS))
def test_default_integration_matches_adaptive_reference(bucket, accuracy_runners, case):
    """The tested-accurate default: the default solver/substeps against Tsit5 at 1e-10.

    Tolerances (chosen from what the metrics must resolve, not from the observed gap):
    - position: 1 % of the run's own RMS tracking error, and at most 1 um, so that no
      tracking metric moves by more than ~1 % through integration error;
    - pressures: 1 kPa (7e-5 of P_S; a force error of at most 2.7 N on a 1.6e-3 m^2 piston);
    - the RMS position error metric: 1e-3 relative.
    """
    plant = _scaled(bucket[0], **_CORNERS[case])
    default_run, reference_run = accuracy_runners
    got, want = default_run(plant), reference_run(plant)
    assert int(got.status) == int(want.status) == jh.RESULTS.ok
    rms = float(want.metrics.rms_position_error_m)
    dy = np.max(np.abs(np.asarray(got.trajectory.position - want.trajectory.position)))
    dp = max(
        np.max(np.abs(np.asarray(got.trajectory.p_cap - want.trajectory.p_cap))),
        np.max(np.abs(np.asarray(got.trajectory.p_rod - want.trajectory.p_rod))),
    )
    assert dy <= min(0.01 * rms, 1e-6), (dy, rms)
    assert dp <= 1e3, dp
    np.testing.assert_allclose(float(got.metrics.rms_position_error_m), rms, rtol=1e-3)


@pytest.fixture(scope="module")
def paper_runs(bucket):
    """The Section V experiment, 20 s, with and without friction compensation."""
    plant, model, gains = bucket
    out = {}
    for comp in (True, False):
        options = jh.SimulationOptions(friction_compensation=comp)
        out[comp] = jax.jit(
            lambda p, o=options: jh.simulate(p, gains, model, options=o, save_trajectory=False)
        )(plant)
    return out


def _smooth_control_variation(plant, periods):
    """Total variation [V] of a valve command that just follows the sinusoid's velocity.

    Steady flow balance at the peak speeds (Q1 = A1 v extending, Q2 = A2 v retracting) with
    the pressure drops of the null pressures gives the command amplitudes; a smooth command
    swinging between them varies by 2 (u_ext + u_ret) per reference period.
    """
    q = {k: float(getattr(plant, k)) for k in jh.plant.PLANT_FIELDS}
    v_peak = 0.4 * q["stroke"] * 0.1 * math.pi
    p1, p2 = (float(x) for x in jh.plant.null_pressures(plant))
    u_ext = q["area_cap"] * v_peak / (q["valve_flow_gain"] * math.sqrt(q["supply_pressure"] - p1))
    u_ret = q["area_rod"] * v_peak / (q["valve_flow_gain"] * math.sqrt(q["supply_pressure"] - p2))
    return 2.0 * (u_ext + u_ret) * periods


def test_nominal_tracking_meets_requirements(bucket, paper_runs):
    plant = bucket[0]
    result = paper_runs[True]
    m = result.metrics.to_dict()
    assert int(result.status) == jh.RESULTS.ok
    assert m["rms_position_error_m"] <= 1e-3  # issue 2: 1 mm RMS after 1 s
    assert m["saturation_fraction"] == 0.0
    # 19 s of a 20 s period sinusoid: ~7 V for a smooth command. Allow 3x for friction
    # reversals and the force loop; chattering at 250 Hz with even 0.1 V amplitude would
    # add 2 * 0.1 V * 250/s * 19 s = 950 V.
    smooth = _smooth_control_variation(plant, 19.0 / 20.0)
    assert 3.0 < smooth < 15.0  # the estimate itself is sane for this axis
    assert m["control_total_variation_V"] <= 3.0 * smooth, (m, smooth)


def test_friction_compensation_reduces_error(paper_runs):
    on = float(paper_runs[True].metrics.rms_position_error_m)
    off = float(paper_runs[False].metrics.rms_position_error_m)
    assert int(paper_runs[False].status) == jh.RESULTS.ok
    assert off > 2.0 * on, (on, off)


def test_substeps_in_a_loop_equal_the_unrolled_substeps():
    plant = jh.load_axis("boom")
    gains = jh.design_gains(plant)
    # 2 RK4 substeps (not the default 6): the same looped-vs-unrolled arithmetic, a third of
    # the unrolled program to compile.
    common = dict(duration=0.5, metric_start=0.2, substeps=2)
    looped = jh.SimulationOptions(**common, unroll_substeps=False)
    unrolled = jh.SimulationOptions(**common, unroll_substeps=True)
    a = jax.jit(lambda g: jh.simulate(plant, g, options=looped))(gains)
    b = jax.jit(lambda g: jh.simulate(plant, g, options=unrolled))(gains)
    for name in ("position", "p_cap", "p_rod", "u"):
        np.testing.assert_allclose(
            getattr(a.trajectory, name), getattr(b.trajectory, name), rtol=1e-9, atol=1e-9
        )

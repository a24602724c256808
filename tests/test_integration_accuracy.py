"""Integration accuracy where the physics is hardest (issue 8): gate, end stops, valve steps.

The reference is independent of jaxhydro's model code: ``_reference_model.rhs_bounded``
(NumPy, from docs/model.md, with the end stops and the pressure bounds) integrated by scipy
DOP853 at rtol 1e-11, one solve per held control period. Plants: each axis at its nominal
values and at the "stiff" and "soft" corners of the default uncertainty box
(``_integrator_cases.CORNERS``, the cases ``python -m benchmarks.bench_integrators`` times),
without and with a 5 ms spool lag.

Tolerances (issue 8): positions within 0.1 % of the stroke and pressures within 0.1 % of P_S
over every period of every case with the default options; the end-stop resting pressures
within 1 % of their own values (the drained chamber rests at 5-120 kPa; values below 1 kPa
would be compared to 1 kPa).
"""

from __future__ import annotations

import functools
import math

import _integrator_cases as bi
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _reference_model import as_floats, held_run, stop_force

import jaxhydro as jh

TOL = 1e-3  # of stroke / of P_S
REST_TOL = 1e-2  # relative, end-stop resting pressures
VARIANTS = [(a, c, lag) for a in jh.AXES for c in bi.CORNERS for lag in (0.0, bi.LAG)]


@functools.cache
def _plants():
    return [bi.make_plant(jh, *v) for v in VARIANTS]


def _references(plants, case: str):
    """(x0 [n, 4], commands [k], scipy reference states [n, k, 4]) of ``plants``."""
    cmds = bi.case_commands(case)
    x0s, refs = [], []
    for p in plants:
        q = as_floats(p)
        x0 = bi.case_start(case, q, tuple(float(x) for x in jh.plant.null_pressures(p)))
        x0s.append(x0)
        refs.append(held_run(q, x0, cmds, bi.PERIOD))
    return np.array(x0s), cmds, np.stack(refs)


@functools.cache
def _case(case: str):
    """(x0 [n, 4], commands [k], scipy reference states [n, k, 4]) over all VARIANTS."""
    return _references(_plants(), case)


def _run(case: str, index=None, **option_changes):
    """jaxhydro's states over the case for VARIANTS (or the subset ``index``)."""
    x0s, cmds, _ = _case(case)
    index = list(range(len(VARIANTS))) if index is None else index
    options = jh.SimulationOptions(
        control_period=bi.PERIOD,
        duration=len(cmds) * bi.PERIOD,
        metric_start=0.0,
        **option_changes,
    )
    run = bi.open_loop_runner(jh, options)
    plants = bi.stack_plants([_plants()[i] for i in index])
    got, failed = run(plants, jnp.asarray(x0s[index]), jnp.asarray(cmds))
    return np.asarray(got), np.asarray(failed)


def _errors(case: str, got, index=None):
    """Per plant: largest position error / stroke, pressure error / P_S, rest error."""
    _, _, ref = _case(case)
    index = list(range(len(VARIANTS))) if index is None else index
    ref = ref[index]
    qs = [as_floats(_plants()[i]) for i in index]
    stroke = np.array([q["stroke"] for q in qs])[:, None]
    ps = np.array([q["supply_pressure"] for q in qs])[:, None, None]
    e_y = np.max(np.abs(got[..., 0] - ref[..., 0]) / stroke, axis=1)
    e_p = np.max(np.abs(got[..., 2:] - ref[..., 2:]) / ps, axis=(1, 2))
    want = np.maximum(np.abs(ref[:, -1, 2:]), bi.REST_FLOOR)
    e_rest = np.max(np.abs(got[:, -1, 2:] - ref[:, -1, 2:]) / want, axis=1)
    return e_y, e_p, e_rest


@pytest.mark.parametrize("case", bi.CASES)
def test_default_matches_independent_reference(case):
    got, failed = _run(case)
    assert not failed.any()
    e_y, e_p, e_rest = _errors(case, got)
    worst = {"y": e_y.max(), "p": e_p.max(), "rest": e_rest.max()}
    assert np.all(e_y <= TOL), (case, worst, VARIANTS[int(np.argmax(e_y))])
    assert np.all(e_p <= TOL), (case, worst, VARIANTS[int(np.argmax(e_p))])
    if case.endswith("_stop"):
        assert np.all(e_rest <= REST_TOL), (case, worst, VARIANTS[int(np.argmax(e_rest))])


@pytest.mark.parametrize("case", ["extend_to_stop", "retract_to_stop"])
def test_end_stop_cases_rest_against_the_stop(case):
    """The stop cases do what they claim: the reference ends at rest in contact."""
    _, _, ref = _case(case)
    for p, final in zip(_plants(), ref[:, -1], strict=True):
        q = as_floats(p)
        assert (final[0] > q["stroke"]) if case == "extend_to_stop" else (final[0] < 0.0)
        assert abs(final[1]) < 1e-5  # m/s: resting
        # one chamber near the supply pressure, the other drained to a few kPa (laminar)
        low = final[3] if case == "extend_to_stop" else final[2]
        assert 0.0 < low < 0.05 * q["supply_pressure"]


def test_old_default_fails_end_stop_rest():
    """RK4 x 2 substeps (the pre-issue-8 default) exceeds the tolerances: the test can fail."""
    got, _ = _run("extend_to_stop", solver="rk4", substeps=2)
    e_y, e_p, e_rest = _errors("extend_to_stop", got)
    assert e_p.max() > 5 * TOL and e_rest.max() > 1.0  # h lambda ~ 4-7 > 2.785: spurious rest


# The reference mode on the plants where the default's errors peak (benchmark table).
HARD = [VARIANTS.index(v) for v in (("boom", "stiff", 0.0), ("bucket", "stiff", bi.LAG))]


@pytest.mark.parametrize("case", bi.CASES)
def test_reference_mode_matches_scipy(case):
    """integrator="reference" (Tsit5, scaled rtol = atol = 1e-10) finishes and is exact."""
    got, failed = _run(case, HARD, integrator="reference", substeps=1)
    assert not failed.any()
    e_y, e_p, e_rest = _errors(case, got, HARD)
    assert e_y.max() < 1e-6 and e_p.max() < 1e-5, (e_y.max(), e_p.max())
    if case.endswith("_stop"):
        assert e_rest.max() < 1e-3


def test_pressure_stiffness_is_the_jacobian_diagonal():
    from jaxhydro.plant._period import pressure_stiffness

    plant = jax.tree.map(lambda x: jnp.asarray(x, float), jh.load_axis("boom"))
    for u in (-7.0, 0.3, 10.0):
        for p1, p2 in ((13.99e6, 1e3), (5e6, 6e6), (2e4, 13.9e6)):
            state = jh.plant.PlantState(*(jnp.asarray(x) for x in (0.1, 0.02, p1, p2)))

            def field(p, state=state, u=u):
                s = jh.plant.PlantState(state.position, state.velocity, p[0], p[1])
                d = jh.plant.plant_vector_field(s, jnp.asarray(u), plant)
                return jnp.stack([d.p_cap, d.p_rod])

            jac = jax.jacfwd(field)(jnp.array([p1, p2]))
            got = pressure_stiffness(state, jnp.asarray(u), plant)
            np.testing.assert_allclose(np.array(got), np.diag(jac), rtol=1e-10)
    # the laminar orifice mode at a vanishing drop: beta k_v u_max / (V_L sqrt(p_tr))
    state = jh.plant.PlantState(*(jnp.asarray(x) for x in (0.0, 0.0, 14e6, 0.0)))
    l1, _ = pressure_stiffness(state, jnp.asarray(10.0), plant)
    lam = 1e9 * float(plant.valve_flow_gain) * 10 / (1e-4 * 2e5**0.5)
    np.testing.assert_allclose(-float(l1), lam, rtol=1e-3)  # + leakage


def _phi_reference(z: float) -> list[float]:
    """phi_1..3 of z in extended precision: the series for |z| < 1, closed forms beyond."""
    zl = np.longdouble(z)
    if abs(z) >= 1:
        e = np.exp(zl)
        return [(e - 1) / zl, (e - 1 - zl) / zl**2, (e - 1 - zl - zl**2 / 2) / zl**3]
    out = []
    for k in (1, 2, 3):
        term = 1 / np.longdouble(math.factorial(k))
        acc = np.longdouble(0)
        for j in range(40):
            acc += term
            term *= zl / (j + k + 1)
        out.append(acc)
    return out


@pytest.mark.parametrize("dtype, rtol", [(np.float64, 1e-13), (np.float32, 2e-6)])
def test_etd_weights(dtype, rtol):
    """The ETDRK4 weights against phi_1..3 in extended precision, on both sides of |z| = 1.

    Relative to the weights, or to 10 eps of the phi functions (<= 1) where a weight is a
    difference of them that cancels (w_mid = phi_2 - 2 phi_3 ~ 1/z^2 for large |z|)."""
    from jaxhydro.plant._period import _etd_weights

    z = np.array([-300.0, -30.0, -3.0, -2.0000001, -1.0000001, -0.9999999, -0.5, -1e-3, -1e-9, 0.0])
    got = np.array([np.asarray(x, float) for x in _etd_weights(jnp.asarray(z, dtype))])
    want = np.zeros_like(got)
    for i, zi in enumerate(z):
        p1, p2, p3 = _phi_reference(zi)
        h1 = _phi_reference(zi / 2)[0]
        want[:, i] = [
            float(np.exp(np.longdouble(zi) / 2)),
            float(h1),
            float(np.exp(np.longdouble(zi))),
            float(p1 - 3 * p2 + 4 * p3),
            float(p2 - 2 * p3),
            float(4 * p3 - p2),
        ]
    np.testing.assert_allclose(got, want, rtol=rtol, atol=10 * np.finfo(dtype).eps)
    g = jax.grad(lambda x: sum(_etd_weights(x)))(0.0)
    assert np.isfinite(g)
    g = jax.grad(lambda x: sum(_etd_weights(x)))(-1.0)
    assert np.isfinite(g)


@pytest.mark.slow
def test_etdrk4_without_stiff_part_is_rk4():
    """With no orifice flow and no leakage L = 0: the exponential step is the RK4 step."""
    import equinox as eqx

    plant = eqx.tree_at(lambda p: p.leakage, jh.load_axis("stick"), 0.0)
    plant = jax.tree.map(lambda x: jnp.asarray(x, float), plant)
    state = jh.plant.PlantState(*(jnp.asarray(x) for x in (0.1, 0.05, 4e6, 3e6)))
    args = jh.plant.PeriodArgs(jnp.asarray(0.0), jnp.asarray(0.0), jnp.asarray(0.0), plant)
    outs = []
    for solver in ("etdrk4", "rk4"):
        opts = jh.SimulationOptions(solver=solver, substeps=2)
        outs.append(jh.plant.integrate_period(state, 0.0, 0.002, args, opts)[0])
    for a, b in zip(jax.tree.leaves(outs[0]), jax.tree.leaves(outs[1]), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-13)


def test_end_stop_force_is_continuous_and_never_pulls():
    plant = jh.load_axis("bucket")
    q = as_floats(plant)
    for y in (-1e-3, -1e-7, 0.0, 0.1, q["stroke"], q["stroke"] + 1e-7, q["stroke"] + 2e-3):
        for v in (-0.3, -1e-3, 0.0, 2e-3, 0.3):
            got = float(jh.plant.end_stop_force(jnp.asarray(y), jnp.asarray(v), plant))
            np.testing.assert_allclose(got, stop_force(y, v, q), rtol=1e-13, atol=1e-12)
            if y < 0:
                assert got >= 0.0  # pushes (never pulls) into the stroke
            if y > q["stroke"]:
                assert got <= 0.0
    # continuous at first contact: 1e-7 m of penetration at 0.3 m/s gives at most 2 k d
    f = float(jh.plant.end_stop_force(jnp.asarray(-1e-7), jnp.asarray(-0.3), plant))
    assert 0 < f <= 2 * q["end_stop_stiffness"] * 1e-7


# Fixed-step methods of issue 40 and the factor on TOL they meet on every open-loop case
# (benchmarks/results/integrators.md): RK4 and ETDRK4 with projected stage pressures. The
# errors that remain are those of events inside a step (end-stop impact, p = 0 gate,
# friction reversal), not of the stiff orifice modes.
@pytest.mark.slow
@pytest.mark.parametrize("case", bi.CASES)
def test_projected_rk4_matches_independent_reference(case):
    """RK4 with projected stages at the default's 6 substeps: within every tolerance (the
    other candidates' rows are the integrator benchmark's, benchmarks/bench_integrators.py)."""
    got, failed = _run(case, solver="rk4p", substeps=6)
    assert not failed.any()
    e_y, e_p, e_rest = _errors(case, got)
    assert e_y.max() <= TOL, (case, e_y.max(), VARIANTS[int(np.argmax(e_y))])
    assert e_p.max() <= TOL, (case, e_p.max(), VARIANTS[int(np.argmax(e_p))])
    if case.endswith("_stop"):
        assert e_rest.max() <= REST_TOL, (case, e_rest.max())


@pytest.mark.slow
def test_projected_stages_halve_the_valve_step_error():
    """Projection matters where a stage overshoots the p = 0 gate (valve steps), and only
    there: the end-stop drive is the same with and without it."""
    worst = {}
    for solver in ("rk4", "rk4p"):
        got, _ = _run("valve_steps", solver=solver, substeps=6)
        worst[solver] = _errors("valve_steps", got)[1].max()
    assert worst["rk4p"] < 0.6 * worst["rk4"], worst


def _stiffest(axis: str):
    """The stiff corner (``bi.CORNERS``: k_v x1.4, beta x1.2, ...) with half the dead
    volumes: laminar orifice modes up to 1.3e4 1/s (boom; h lambda = 13 at 1 ms, 4.5 at the
    default's 1/3 ms, beyond RK4's real stability limit of 2.785)."""
    plant = bi.make_plant(jh, axis, "stiff", 0.0)
    return eqx.tree_at(
        lambda p: (p.dead_volume_cap, p.dead_volume_rod),
        plant,
        (plant.dead_volume_cap * 0.5, plant.dead_volume_rod * 0.5),
    )


@functools.cache
def _stiffest_case(case: str):
    plants = [_stiffest(a) for a in jh.AXES]
    return (plants, *_references(plants, case))


@pytest.mark.slow
@pytest.mark.parametrize("case", ["extend_to_stop", "retract_to_stop", "zero_pressure_start"])
def test_exponential_step_is_stable_at_the_stiffest_corner(case):
    """ETDRK4 with 2 steps per period stays stable and rests correctly where the laminar
    mode reaches 13/h (RK4 x 2 is unstable there: its real stability limit is 2.785/h).

    A stability check, not the accuracy tolerance: the end-stop impacts of these plants
    leave pressure errors up to 1e-2 P_S at 2 steps per period (RK4 x 2: 0.24 P_S and a
    spurious resting state)."""
    plants, x0s, cmds, ref = _stiffest_case(case)
    qs = [as_floats(p) for p in plants]
    stroke = np.array([q["stroke"] for q in qs])
    ps = np.array([q["supply_pressure"] for q in qs])
    errs = {}
    for solver in ("etdrk4p", "rk4"):
        options = jh.SimulationOptions(
            control_period=bi.PERIOD,
            duration=len(cmds) * bi.PERIOD,
            metric_start=0.0,
            solver=solver,
            substeps=2,
        )
        run = bi.open_loop_runner(jh, options)
        got, _ = run(bi.stack_plants(plants), jnp.asarray(x0s), jnp.asarray(cmds))
        got = np.asarray(got)
        assert np.all(np.isfinite(got))
        e_y = np.max(np.abs(got[..., 0] - ref[..., 0]), axis=1) / stroke
        e_p = np.max(np.abs(got[..., 2:] - ref[..., 2:]), axis=(1, 2)) / ps
        want = np.maximum(np.abs(ref[:, -1, 2:]), bi.REST_FLOOR)
        e_rest = np.max(np.abs(got[:, -1, 2:] - ref[:, -1, 2:]) / want, axis=1)
        errs[solver] = (e_y.max(), e_p.max(), e_rest.max())
    e_y, e_p, e_rest = errs["etdrk4p"]
    assert e_y <= TOL and e_p <= 15 * TOL, errs
    if case.endswith("_stop"):
        assert e_rest <= REST_TOL, errs
        assert errs["rk4"][2] > 1.0, errs  # the explicit step at the same h: spurious rest


@pytest.mark.parametrize("solver", ["rk4", pytest.param("etdrk4p", marks=pytest.mark.slow)])
def test_differentiable_through_an_impact(solver):
    """grad across an end-stop impact: finite, non-zero, matches FD.

    One step per period keeps the compile of the reverse pass small. ``"rk4"``: the default's
    code path (unrolled RK4 steps, pressure projection per step, the bounded end-stop damper);
    ``"etdrk4p"``: the exponential weights, the stage projection and the frozen stiffness.
    """
    plant = _plants()[VARIANTS.index(("bucket", "stiff", 0.0))]
    q = as_floats(plant)
    options = jh.SimulationOptions(
        control_period=bi.PERIOD, duration=0.02, metric_start=0.0, solver=solver, substeps=1
    )
    p1, p2 = (float(x) for x in jh.plant.null_pressures(plant))

    @jax.jit
    def final_cap_pressure(gain_factor):
        p = eqx.tree_at(lambda p: p.valve_flow_gain, plant, plant.valve_flow_gain * gain_factor)

        def period(state, k):
            t0 = k * bi.PERIOD
            args = jh.plant.PeriodArgs(jnp.asarray(10.0), jnp.asarray(10.0), t0, p)
            return jh.plant.integrate_period(state, t0, bi.PERIOD, args, options)[0], None

        # 1 mm from the stop at 0.1 m/s: the impact falls inside the 10 periods
        state = jh.plant.PlantState(*(jnp.asarray(x) for x in (q["stroke"] - 1e-3, 0.1, p1, p2)))
        state = jax.lax.scan(period, state, jnp.arange(10.0))[0]
        return state.p_cap / 1e5, state.position

    # The cap side: fed from the supply, moving (the rod side drains to the 0 Pa gate, where
    # its derivative is zero).
    (_, y_end), g = final_cap_pressure(1.0), jax.grad(lambda f: final_cap_pressure(f)[0])(1.0)
    assert float(y_end) > q["stroke"]  # in contact at the end
    eps = 1e-6
    fd = (final_cap_pressure(1.0 + eps)[0] - final_cap_pressure(1.0 - eps)[0]) / (2 * eps)
    assert np.isfinite(float(g)) and abs(float(g)) > 1e-3
    np.testing.assert_allclose(float(g), float(fd), rtol=1e-4)

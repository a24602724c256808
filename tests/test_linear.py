"""Linearised closed loop (jaxhydro/_linear.py) and the barrier's modal-damping margin.

Checked against: the analytic spectrum at the nominal plant (separation of the observer
error), finite differences for its gradient, and the nonlinear simulation of the loop at the
uncertainty box's heavy, fast-valve, soft-oil corner (a linear mode with negative damping is
a sustained oscillation at that mode's frequency; a damped one is not).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxhydro
import jaxhydro as jh

# Bucket gains of a tuning run (Adam, seed 3, before the modal margin) whose held-out plants
# at this corner went into a 3-4 mm limit cycle; input data here, not an output under test.
CYCLING = dict(
    K=1566522.4348281638,
    phi=4346.674634683646,
    k_p=2319413.9052634463,
    k_v=25084.87402964339,
    L1=182.9725382121616,
    L2=9830.688692065285,
    M=107.14285714285715,
    gamma=0.001,
)
CORNER = dict(mass_ratio=2.0, valve_ratio=1.4, bulk_ratio=0.5, viscous_ratio=0.5)


def _bucket():
    plant = jh.load_axis("bucket")
    nominal = dict(
        mass=float(plant.mass),
        viscous_friction=float(plant.viscous_friction),
        hydraulic_stiffness=float(jaxhydro.plant.hydraulic_stiffness(plant, 0.5 * plant.stroke)),
    )
    return plant, nominal


def _gains(**kw):
    return jh.control.gains_from_dict({**CYCLING, **kw})


@pytest.mark.parametrize("axis", ["bucket", "boom", "stick"])
def test_nominal_spectrum_is_position_force_and_observer_poles(axis):
    plant = jh.load_axis(axis)
    g = jh.design_gains(plant)
    m, w = float(plant.mass), float(plant.viscous_friction)
    kh = float(jaxhydro.plant.hydraulic_stiffness(plant, 0.5 * plant.stroke))
    J = jaxhydro.control.linearised_loop_matrix(
        g, mass=m, viscous_friction=w, hydraulic_stiffness=kh
    )
    got = np.sort_complex(np.linalg.eigvals(np.asarray(J)))
    kp, kv, K, phi, L1, L2, M, gamma = (
        float(getattr(g, n)) for n in ("k_p", "k_v", "K", "phi", "L1", "L2", "M", "gamma")
    )
    lam = M / (m * gamma)
    expected = np.concatenate(
        [
            np.roots([m, kv, kp]),  # m e'' + k_v e' + k_p e = 0 (eq. 22 with F = F_d)
            [-K / phi],  # S' = -(K/phi) S
            np.roots([1.0, lam + w / m, lam * (w / m + L1), lam * L2]),  # observer error
        ]
    )
    np.testing.assert_allclose(got, np.sort_complex(expected), rtol=1e-7)


def test_modal_damping_gradient_matches_finite_differences():
    _, nominal = _bucket()

    base = _gains()

    def zeta(log_l2, log_kp):
        g = eqx.tree_at(lambda g: (g.L2, g.k_p), base, (jnp.exp(log_l2), jnp.exp(log_kp)))
        return jaxhydro.control.modal_damping(
            jaxhydro.control.linearised_loop_matrix(g, **nominal, **CORNER)
        )

    x = (jnp.log(7000.0), jnp.log(2.2e6))
    grad = jax.grad(zeta, argnums=(0, 1))(*x)
    h = 1e-6
    fd = (
        (zeta(x[0] + h, x[1]) - zeta(x[0] - h, x[1])) / (2 * h),
        (zeta(x[0], x[1] + h) - zeta(x[0], x[1] - h)) / (2 * h),
    )
    np.testing.assert_allclose(np.asarray(grad), np.asarray(fd), rtol=1e-5)
    assert float(grad[0]) < 0  # a faster friction estimate damps the corner's mode less


def test_negative_modal_damping_is_the_nonlinear_loops_limit_cycle():
    """The corner plant with the cycling gains, and with their L2 halved."""
    plant, nominal = _bucket()
    corner = eqx.tree_at(
        lambda p: (p.mass, p.valve_flow_gain, p.bulk_modulus, p.viscous_friction),
        plant,
        (
            2.0 * plant.mass,
            1.4 * plant.valve_flow_gain,
            0.5 * plant.bulk_modulus,
            0.5 * plant.viscous_friction,
        ),
    )
    model = jh.NominalModel.from_plant(plant)
    out = {}
    for name, gains in (("cycling", _gains()), ("halved L2", _gains(L2=4711.0))):
        J = np.asarray(jaxhydro.control.linearised_loop_matrix(gains, **nominal, **CORNER))
        s = np.linalg.eigvals(J)
        i = np.argmin(-s.real / np.abs(s))
        r = jh.simulate(corner, gains, model)
        assert int(r.status) == 0
        t = np.asarray(r.trajectory.t)
        e = np.asarray(r.trajectory.position) - np.asarray(r.trajectory.reference)
        late = t > 10.0  # after the start-up transient
        spectrum = np.abs(np.fft.rfft(e[late] - e[late].mean()))
        freq = np.fft.rfftfreq(int(late.sum()), float(t[1] - t[0]))
        out[name] = dict(
            zeta=float(-s[i].real / abs(s[i])),
            f_linear=float(abs(s[i]) / (2 * np.pi)),
            f_peak=float(freq[np.argmax(spectrum)]),
            rms=float(np.sqrt(np.mean(e[late] ** 2))),
        )
    cyc, ok = out["cycling"], out["halved L2"]
    assert cyc["zeta"] < 0 < 0.03 < ok["zeta"]
    # negative linear damping: a sustained oscillation at the linear mode's frequency
    assert cyc["f_peak"] == pytest.approx(cyc["f_linear"], rel=0.1)
    assert cyc["rms"] > 1e-3
    # damped: the error follows the 0.1 Hz reference, 10x smaller
    assert ok["f_peak"] < 1.0
    assert ok["rms"] < 0.1 * cyc["rms"]


def test_barrier_modal_margin():
    from tuning._barriers import make_barrier

    plant, nominal = _bucket()
    unc = jh.default_uncertainty()
    off = make_barrier(plant, unc, jh.SimulationOptions())
    barrier = make_barrier(plant, unc, jh.SimulationOptions(), modal_scale=0.1)
    assert "modal" not in off.ratios(_gains())
    # the corner comes from the box: heaviest mass, largest valve gain, softest oil, least w
    assert barrier.mass_max == pytest.approx(unc["mass"].hi * float(plant.mass))
    assert barrier.valve_max == pytest.approx(unc["valve_flow_gain"].hi)
    assert barrier.bulk_min == pytest.approx(unc["bulk_modulus"].lo)
    assert barrier.viscous_min == pytest.approx(unc["viscous_friction"].lo)
    assert barrier.hydraulic_stiffness == pytest.approx(nominal["hydraulic_stiffness"])
    design = jh.design_gains(plant)
    assert float(barrier(design)) == 0.0  # the design rules are far inside
    # q_M = 1 - zeta_M / 0.1, zeta_M from the linearised loop at the box corner
    for gains in (design, _gains()):
        zeta = float(
            jaxhydro.control.modal_damping(
                jaxhydro.control.linearised_loop_matrix(gains, **nominal, **CORNER)
            )
        )
        assert float(barrier.ratios(gains)["modal"]) == pytest.approx(1 - zeta / 0.1, rel=1e-9)
    # the cycling gains are past the edge (zeta_M < 0) and the barrier's gradient lowers L2
    assert float(barrier.ratios(_gains())["modal"]) > 1.0
    assert float(barrier(_gains())) > float(off(_gains()))
    cycling = _gains()
    grad = jax.grad(lambda l2: barrier(eqx.tree_at(lambda g: g.L2, cycling, l2)))(cycling.L2)
    assert float(grad) > 0


# Boom gains of a default tuning run (seed 0) at steps 11 and 12 and at its end: at step 12 two
# light (0.55x mass), soft-oil (0.54x bulk modulus) held-out plants latched into the end stops
# (see docs/design.md, Light-corner margin); the same plants were fine at steps 11 and 120.
BOOM_STEP_11 = dict(K=2901520.0, phi=7351.89, k_p=2685050.0, k_v=106646.0, L1=64.951, L2=3472.95)
BOOM_STEP_12 = dict(K=3014170.0, phi=7076.45, k_p=2792770.0, k_v=101780.0, L1=61.7184, L2=3560.42)
BOOM_STEP_120 = dict(K=2934380.0, phi=7217.33, k_p=5875120.0, k_v=130969.0, L1=98.0044, L2=2630.1)


def test_barrier_light_corner_margin():
    from tuning._barriers import make_barrier

    plant = jh.load_axis("boom")
    unc = jh.default_uncertainty()
    opts = jh.SimulationOptions()
    off = make_barrier(plant, unc, opts, modal_scale=0.1)
    barrier = make_barrier(plant, unc, opts, modal_scale=0.1, light_modal_scale=0.25)
    design = jh.design_gains(plant)
    assert "modal_light" not in off.ratios(design)  # off unless asked for
    with pytest.raises(ValueError, match="corner: 'middle'"):
        barrier.corner_matrix(design, "middle")
    # the corner comes from the box: lightest mass, smallest valve gain, softest oil, least w
    assert barrier.lightest_mass == pytest.approx(unc["mass"].lo * float(plant.mass))
    assert barrier.valve_min == pytest.approx(unc["valve_flow_gain"].lo)
    light = dict(
        mass_ratio=unc["mass"].lo,
        valve_ratio=unc["valve_flow_gain"].lo,
        bulk_ratio=unc["bulk_modulus"].lo,
        viscous_ratio=unc["viscous_friction"].lo,
    )
    nominal = dict(
        mass=float(plant.mass),
        viscous_friction=float(plant.viscous_friction),
        hydraulic_stiffness=float(jaxhydro.plant.hydraulic_stiffness(plant, 0.5 * plant.stroke)),
    )

    def gains(values):
        return eqx.tree_at(
            lambda g: [getattr(g, k) for k in values],
            design,
            [jnp.asarray(v, jnp.float64) for v in values.values()],
        )

    ratios = {}
    for name, values in (("11", BOOM_STEP_11), ("12", BOOM_STEP_12), ("120", BOOM_STEP_120)):
        g = gains(values)
        zeta = float(
            jaxhydro.control.modal_damping(
                jaxhydro.control.linearised_loop_matrix(g, **nominal, **light)
            )
        )
        q = barrier.ratios(g)
        assert float(q["modal_light"]) == pytest.approx(1 - zeta / 0.25, rel=1e-9)
        # the heavy corner's margin is the same with and without the light one
        assert float(q["modal"]) == pytest.approx(float(off.ratios(g)["modal"]), rel=1e-12)
        ratios[name] = float(q["modal_light"])
    assert float(barrier.ratios(design)["modal_light"]) < 0.7  # the design rules are inside
    # The margin is past its onset (0.7) at the gains where the light plants latched up, and
    # more so than a step before, where they did not; the end of the run is far inside.
    assert ratios["120"] < 0.7 < ratios["11"] < ratios["12"]
    assert float(barrier(gains(BOOM_STEP_12))) > float(off(gains(BOOM_STEP_12)))
    # raising L2 (the measured cause: restoring L2 alone restored the plants) raises it
    g12 = gains(BOOM_STEP_12)
    grad = jax.grad(lambda l2: barrier(eqx.tree_at(lambda g: g.L2, g12, l2)))(g12.L2)
    assert float(grad) > 0

"""Forces on the bucket tip (jaxhydro/arm/_tip_loads.py): the soil at the cutting edge against
the single axis's soil law, its limits, and the arm's closed loop under a tip load."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxhydro as jh
from jaxhydro import arm
from jaxhydro.loop import PointToPointReference
from jaxhydro.plant import SoilContactLoad, load_soil

R = arm.SOIL_LEVER_RATIO


@pytest.mark.parametrize("name", ["loose_sand", "medium_clay", "dense_clay"])
def test_tool_soil_is_the_cylinder_soil_through_the_lever_ratio(name):
    """A cylinder travel d (rate d') is a tool travel r d (rate r d') and a cylinder force F a
    tool force F / r: the tip's normal plus cutting force, with the edge cutting along the
    surface as fast as it penetrates, is the single axis's resistance R(d, d') / r."""
    cylinder = SoilContactLoad(0.0, load_soil(name), 1)
    tip = arm.TipSoilLoad(0.0, arm.tip_soil(name))
    for depth, rate in ((0.0, 0.05), (0.004, 0.0), (0.01, 0.02), (0.03, -0.001), (0.05, 0.2)):
        expected = float(cylinder.resistance(depth, rate)) / R
        f = tip(0.0, jnp.array([1.0, -R * depth]), jnp.array([R * rate, -R * rate]))
        assert float(f[1] - f[0]) == pytest.approx(expected, rel=1e-12, abs=1e-9)


def test_soil_acts_only_below_the_surface_pushes_up_and_resists_the_cut():
    soil = arm.tip_soil("medium_clay")
    load = arm.TipSoilLoad(-0.2, soil)
    above = load(0.0, jnp.array([2.0, -0.15]), jnp.array([0.3, -0.3]))
    np.testing.assert_array_equal(above, [0.0, 0.0])
    at = load(0.0, jnp.array([2.0, -0.2]), jnp.array([0.3, -0.3]))
    np.testing.assert_array_equal(at, [0.0, 0.0])  # continuous at first contact
    below = load(0.0, jnp.array([2.0, -0.23]), jnp.array([0.3, -0.1]))
    assert float(below[1]) > 0 and float(below[0]) < 0  # pushes up, resists forward motion
    back = load(0.0, jnp.array([2.0, -0.23]), jnp.array([-0.3, 0.0]))
    assert float(back[0]) == pytest.approx(-float(below[0]), rel=1e-12)  # odd in x_tip'
    # Withdrawn faster than the contact law's spring can push: no pull into the soil.
    out = load(0.0, jnp.array([2.0, -0.23]), jnp.array([0.0, 50.0]))
    assert float(out[1]) == 0.0
    # Static depth: k d (no rate), the cutting term idle.
    rest = load(0.0, jnp.array([2.0, -0.21]), jnp.zeros(2))
    assert float(rest[1]) == pytest.approx(float(soil.stiffness) * 0.01, rel=1e-12)
    assert float(rest[0]) == 0.0


def test_soil_window_opens_and_closes_smoothly():
    load = arm.TipSoilLoad(0.0, arm.tip_soil(), engaged_from=1.0, engaged_until=3.0, ramp_time=0.5)
    tip, velocity = jnp.array([1.0, -0.02]), jnp.array([0.1, 0.0])
    full = float(load(2.0, tip, velocity)[1])
    values = [float(load(t, tip, velocity)[1]) for t in (0.9, 1.25, 1.5, 2.0, 3.25, 3.6)]
    assert values[0] == 0.0 and values[-1] == 0.0
    assert values[1] == pytest.approx(0.5 * full, rel=1e-12)  # the quintic step's midpoint
    assert values[2] == values[3] == full
    assert 0 < values[4] < full


def test_tip_loads_refuse_bad_configuration():
    with pytest.raises(ValueError, match="TipSoilLoad.surface"):
        arm.TipSoilLoad(float("nan"), arm.tip_soil())
    with pytest.raises(ValueError, match="TipSoilLoad.ramp_time"):
        arm.TipSoilLoad(0.0, arm.tip_soil(), ramp_time=-1.0)
    with pytest.raises(ValueError, match="TipSoilLoad.soil"):
        arm.TipSoilLoad(0.0, {"stiffness": 1.0})
    with pytest.raises(ValueError, match="ConstantTipForce.force"):
        arm.ConstantTipForce([1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="lever_ratio"):
        arm.tip_soil(lever_ratio=0.0)


def test_tip_loads_are_differentiable_and_vmap():
    load = arm.TipSoilLoad(0.0, arm.tip_soil())

    def normal(y):
        return load(0.0, jnp.stack([1.0, y]), jnp.zeros(2))[1]

    # d N / d y = -k below the surface (static), 0 above.
    assert float(jax.grad(normal)(-0.01)) == pytest.approx(-float(load.soil.stiffness), rel=1e-12)
    assert float(jax.grad(normal)(0.01)) == 0.0
    tips = jnp.stack([jnp.ones(4), jnp.linspace(-0.03, 0.0, 4)], axis=1)
    forces = jax.vmap(lambda p: load(0.0, p, jnp.zeros(2)))(tips)
    np.testing.assert_allclose(
        forces[:, 1], float(load.soil.stiffness) * np.array([0.03, 0.02, 0.01, 0.0]), rtol=1e-12
    )


# -- in the arm's closed loop (slow tier: each run compiles its own arm program) -------------

Q0 = jnp.array([0.1, -0.2, 0.1])
OPTIONS = jh.SimulationOptions(duration=0.4, metric_start=0.0, substeps=2)


def _down_move(plant):
    """The boom's piston retracts 4 mm over 0.2 s (the tip goes down), the others hold."""
    y0 = np.asarray(arm.piston_positions(Q0, plant.arm.geometry))
    return [
        PointToPointReference([y0[i], y0[i] + d], [0.05], [0.2])
        for i, d in enumerate((-4e-3, 0.0, 0.0))
    ]


@pytest.mark.slow
def test_a_constant_tip_load_is_the_constant_tip_force():
    plant = arm.load_arm_plant("mini")
    refs = _down_move(plant)
    control, model = arm.design_arm_control(plant, Q0)
    force = jnp.array([-300.0, 200.0])
    a = arm.simulate_arm(plant, control, model, refs, options=OPTIONS, tip_force=force)
    b = arm.simulate_arm(
        plant, control, model, refs, options=OPTIONS, tip_force=arm.ConstantTipForce(force)
    )
    for name in ("q", "qd", "p_cap", "p_rod", "u"):
        np.testing.assert_allclose(
            getattr(a.trajectory, name), getattr(b.trajectory, name), rtol=1e-12, atol=1e-12
        )
    np.testing.assert_array_equal(a.trajectory.tip_force, np.tile(force, (200, 1)))


@pytest.mark.slow
def test_the_soil_pushes_the_descending_tip_back_and_its_force_is_recorded():
    plant = arm.load_arm_plant("mini")
    refs = _down_move(plant)
    control, model = arm.design_arm_control(plant, Q0)
    free = arm.simulate_arm(plant, control, model, refs, options=OPTIONS)
    tip_y = np.asarray(free.trajectory.tip[:, 1])
    assert tip_y[-1] < tip_y[0] - 1e-3  # the move lowers the tip
    surface = tip_y[0] - 0.4 * (tip_y[0] - tip_y[-1])  # the tip ends 60 % of its drop below
    load = arm.TipSoilLoad(surface, arm.tip_soil("dense_clay"))
    dug = arm.simulate_arm(plant, control, model, refs, options=OPTIONS, tip_force=load)
    assert int(dug.status) == 0
    traj = dug.trajectory
    f = np.asarray(traj.tip_force)
    assert np.all(f[:, 1] >= 0) and np.max(f[:, 1]) > 50.0  # the soil pushed, never pulled
    below = np.asarray(traj.tip[:, 1]) < surface
    assert below.any() and np.all(f[~below] == 0.0)
    # The recorded force is the load at the recorded tip state (J_tip qd from the joint rates).
    g = plant.arm.geometry
    for k in np.flatnonzero(below)[:: max(1, below.sum() // 5)]:
        velocity = arm.tip_jacobian(traj.q[k], g) @ traj.qd[k]
        expected = load(traj.t[k], traj.tip[k], velocity)
        np.testing.assert_allclose(f[k], expected, rtol=1e-12, atol=1e-9)
    # The soil holds the tip up against the controller's push: the boom tracks worse.
    assert float(dug.metrics.rms_position_error_m[0]) > float(free.metrics.rms_position_error_m[0])
    assert np.min(traj.tip[:, 1]) > np.min(free.trajectory.tip[:, 1])


def test_tip_soil_takes_soil_params():
    s = load_soil("loose_sand")
    t = arm.tip_soil(s, lever_ratio=2.0)
    assert float(t.stiffness) == pytest.approx(float(s.stiffness) / 4)
    assert float(t.cutting_velocity) == pytest.approx(float(s.cutting_velocity) * 2)
    assert eqx.tree_equal(arm.tip_soil("medium_clay"), arm.tip_soil(load_soil("medium_clay")))

"""Uncertain arms and sweeps over them (jaxhydro/arm/_uncertainty.py, jaxhydro/arm/_sweep.py):
sampling inside the boxes and reproducible, the payload against the tip Jacobian, the refused
boxes, and the chunked sweep against a loop of simulate_arm."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxhydro as jh
from jaxhydro import arm
from jaxhydro.arm import _sweep as arm_sweep
from jaxhydro.arm._sweep import run_arm_sweep
from jaxhydro.arm._uncertainty import (
    NOT_ON_ARM,
    ArmUncertainty,
    add_tip_payload,
    sample_arms,
)
from jaxhydro.batch import Uncertain, UncertaintyModel
from jaxhydro.loop import PointToPointReference
from jaxhydro.loop._closed_loop import RESULTS
from jaxhydro.loop._metrics import METRIC_NAMES

PLANT = arm.load_arm_plant("mini")
Q0 = jnp.array([0.1, -0.2, 0.1])  # a pose inside every stroke of the mini arm [rad]
AXES = ("boom", "stick", "bucket")


def _leaves(tree):
    return [np.asarray(x) for x in jax.tree.leaves(tree)]


def _payload_and_factor(arms):
    """Recover the bucket's payload [kg] and mass factor from a sampled bucket link: its centre
    of mass moved from c to c' = c + m_p / m' (t - c) towards the tip t."""
    c = np.asarray(PLANT.arm.link_com[2])
    t = np.asarray(PLANT.arm.geometry.bucket_tip)
    moved = np.asarray(arms.arm.link_com[:, 2]) - c
    d = t - c
    cross = moved[:, 0] * d[1] - moved[:, 1] * d[0]
    np.testing.assert_allclose(cross, 0.0, atol=1e-12)  # along the line to the tip
    total = np.asarray(arms.arm.link_mass[:, 2])
    payload = moved @ d / (d @ d) * total
    return payload, (total - payload) / float(PLANT.arm.link_mass[2])


def test_sampled_arms_are_reproducible_and_inside_the_boxes():
    n = 400
    arms = sample_arms(jax.random.key(3), PLANT, n)
    again = sample_arms(jax.random.key(3), PLANT, n)
    for a, b in zip(_leaves(arms), _leaves(again), strict=True):
        np.testing.assert_array_equal(a, b)
        assert a.shape[0] == n  # every leaf batched
    other = sample_arms(jax.random.key(4), PLANT, n)
    assert not np.array_equal(np.asarray(arms.supply.pump_flow), np.asarray(other.supply.pump_flow))

    def inside(x, lo, hi, spread=0.8):
        x = np.asarray(x)
        assert np.all((x >= lo) & (x <= hi)), (x.min(), x.max(), lo, hi)
        assert np.ptp(x) > spread * (hi - lo)  # it varies over the box

    nominal = PLANT.arm
    factor = np.asarray(arms.arm.link_mass[:, :2]) / np.asarray(nominal.link_mass[:2])
    inside(factor, 0.9, 1.1)
    # Inertia scales with the mass; the boom's and stick's centres of mass stay.
    np.testing.assert_allclose(
        np.asarray(arms.arm.link_inertia[:, :2]) / np.asarray(nominal.link_inertia[:2]),
        factor,
        rtol=1e-14,
    )
    np.testing.assert_array_equal(
        np.asarray(arms.arm.link_com[:, :2]), np.broadcast_to(nominal.link_com[:2], (n, 2, 2))
    )
    payload, bucket_factor = _payload_and_factor(arms)
    inside(payload, 0.0 - 1e-9, 20.0 + 1e-9)
    inside(bucket_factor, 0.9 - 1e-12, 1.1 + 1e-12)
    inside(np.asarray(arms.supply.pump_flow) / float(PLANT.supply.pump_flow), 0.8, 1.2)
    # The per-axis boxes: relative and absolute quantities, each axis drawn on its own.
    gain = np.asarray(arms.axes.valve_flow_gain) / np.asarray(PLANT.axes.valve_flow_gain)
    for i in range(3):
        inside(gain[:, i], 0.6, 1.4)
        inside(arms.axes.spool_time_constant[:, i], 0.0, 0.01)
    assert np.max(np.abs(np.corrcoef(gain.T) - np.eye(3))) < 0.2
    # The single-axis mass, load and supply pressure are not sampled; nor is the geometry.
    for name in ("mass", "external_load", "supply_pressure", "area_cap", "stroke"):
        np.testing.assert_array_equal(
            np.asarray(getattr(arms.axes, name)),
            np.broadcast_to(getattr(PLANT.axes, name), (n, 3)),
            err_msg=name,
        )
    for a, b in zip(_leaves(arms.arm.geometry), _leaves(nominal.geometry), strict=True):
        np.testing.assert_array_equal(a, np.broadcast_to(b, a.shape))


def test_each_quantity_has_its_own_stream_and_zero_width_boxes_give_the_nominal_arm():
    key = jax.random.key(7)
    full = sample_arms(key, PLANT, 8)
    axes = ArmUncertainty().axes
    fewer = ArmUncertainty(axes=(axes[0].without("leakage"), axes[1], axes[2]), payload=(0.0, 0.0))
    part = sample_arms(key, PLANT, 8, fewer)
    np.testing.assert_array_equal(np.asarray(part.axes.leakage[:, 0]), float(PLANT.axes.leakage[0]))
    np.testing.assert_array_equal(np.asarray(part.axes.leakage[:, 1:]), full.axes.leakage[:, 1:])
    np.testing.assert_array_equal(
        np.asarray(part.axes.valve_flow_gain), np.asarray(full.axes.valve_flow_gain)
    )
    np.testing.assert_array_equal(np.asarray(part.supply.pump_flow), full.supply.pump_flow)
    np.testing.assert_array_equal(
        np.asarray(part.arm.link_mass[:, :2]), np.asarray(full.arm.link_mass[:, :2])
    )
    none = ArmUncertainty(
        axes=(UncertaintyModel(),) * 3, link_mass=(1.0, 1.0), payload=(0.0, 0.0),
        pump_flow=(1.0, 1.0),
    )  # fmt: skip
    same = sample_arms(key, PLANT, 2, none)
    for a, b in zip(_leaves(same), _leaves(PLANT), strict=True):
        np.testing.assert_array_equal(a, np.broadcast_to(b, a.shape))


def test_payload_adds_a_point_mass_at_the_tip():
    """A point mass m_p at the tip adds m_p J_tip^T J_tip to the mass matrix and
    m_p g J_tip^T (0, 1) to the gravity torques (J_tip from the kinematics, not the link)."""
    m_p = 17.0
    loaded = add_tip_payload(PLANT.arm, jnp.asarray(m_p))
    for q in (Q0, jnp.array([-0.5, 0.4, -0.9]), jnp.zeros(3)):
        jac = np.asarray(arm.tip_jacobian(q, PLANT.arm.geometry))
        mm = np.asarray(arm.mass_matrix(q, loaded)) - np.asarray(arm.mass_matrix(q, PLANT.arm))
        np.testing.assert_allclose(mm, m_p * jac.T @ jac, rtol=1e-10, atol=1e-10)
        gt = np.asarray(arm.gravity_torques(q, loaded) - arm.gravity_torques(q, PLANT.arm))
        np.testing.assert_allclose(gt, m_p * float(PLANT.arm.gravity) * jac[1], rtol=1e-10)
    assert float(loaded.link_mass[2]) == float(PLANT.arm.link_mass[2]) + m_p


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"link_mass": (1.1, 0.9)}, r"ArmUncertainty\.link_mass\.lo: lo = 1\.1 exceeds"),
        ({"link_mass": (0.0, 1.1)}, r"ArmUncertainty\.link_mass\.lo: must be > 0"),
        ({"payload": (-1.0, 10.0)}, r"ArmUncertainty\.payload\.lo: can not be negative"),
        ({"payload": (0.0, float("nan"))}, r"ArmUncertainty\.payload\.hi: must be a finite"),
        ({"pump_flow": (0.8,)}, r"ArmUncertainty\.pump_flow: must be a pair"),
        ({"pump_flow": (1.3, 1.2)}, r"ArmUncertainty\.pump_flow\.lo"),
        ({"axes": (UncertaintyModel(),) * 2}, r"ArmUncertainty\.axes: need a tuple of 3"),
        (
            {"axes": (UncertaintyModel(),) * 2 + (UncertaintyModel((Uncertain("mass"),)),)},
            r"ArmUncertainty\.axes\[bucket\]\.mass: does not apply to the arm",
        ),
    ],
)
def test_bad_boxes_are_refused_naming_the_field(kwargs, match):
    with pytest.raises(ValueError, match=match):
        ArmUncertainty(**kwargs)


def test_sample_arms_refuses_bad_configuration():
    for name in NOT_ON_ARM:  # the default drops every quantity the arm does not use
        assert all(name not in model.names for model in ArmUncertainty().axes)
    bad = UncertaintyModel((Uncertain("valve_flow_gain", lo=0.0, hi=1.2),))
    axes = ArmUncertainty().axes
    uncertainty = ArmUncertainty(axes=(axes[0], bad, axes[2]))
    with pytest.raises(ValueError, match=r"ArmUncertainty\.axes\[stick\]\.valve_flow_gain\.lo"):
        sample_arms(jax.random.key(0), PLANT, 4, uncertainty)
    with pytest.raises(ValueError, match="n must be an integer >= 1"):
        sample_arms(jax.random.key(0), PLANT, 0)
    arms = sample_arms(jax.random.key(0), PLANT, 2)
    with pytest.raises(ValueError, match="plant must be one arm"):
        sample_arms(jax.random.key(0), arms, 2)


# The sweep: four arms over 0.1 s (50 control periods, RK4 x 2) through small moves of all
# three cylinders, the design at the start pose shared.
N_ARMS = 4
# Substeps in a loop (the default; test_default_keeps_the_substep_loop).
OPTIONS = jh.SimulationOptions(duration=0.1, metric_start=0.0, substeps=2, unroll_substeps=False)


def _references():
    y0 = np.asarray(arm.piston_positions(Q0, PLANT.arm.geometry))
    return [
        PointToPointReference([y0[i], y0[i] + d], [0.02], [0.05])
        for i, d in enumerate((2e-3, -2e-3, 1e-3))
    ]


@pytest.fixture(scope="module")
def arm_case():
    arms = sample_arms(jax.random.key(11), PLANT, N_ARMS)
    refs = _references()
    control, model = arm.design_arm_control(PLANT, Q0)
    return arms, refs, control, model


@pytest.fixture(scope="module")
def sweep_case(arm_case):
    arms, refs, control, model = arm_case
    # 4 arms in chunks of 3, the last one padded.
    result = run_arm_sweep(arms, control, model, refs, options=OPTIONS, chunk_size=3)
    return arms, refs, control, model, result


@pytest.mark.slow
def test_chunked_sweep_equals_a_loop_of_simulate_arm(sweep_case):
    arms, refs, control, model, result = sweep_case
    assert result.size == N_ARMS and result.metrics.rms_position_error_m.shape == (N_ARMS, 3)
    assert result.axis_status.shape == (N_ARMS, 3)
    np.testing.assert_array_equal(result.status, 0)
    assert np.all(result.ok)

    # The reference: each arm on its own through simulate_arm.
    @jax.jit
    def one(plant):
        return arm.simulate_arm(plant, control, model, refs, options=OPTIONS, save_trajectory=False)

    loop = [one(jax.tree.map(lambda x, i=i: x[i], arms)) for i in range(N_ARMS)]
    single = run_arm_sweep(arms, control, model, refs, options=OPTIONS, chunk_size=1)
    for name in METRIC_NAMES:
        expected = np.stack([np.asarray(getattr(r.metrics, name)) for r in loop])
        for got in (result, single):
            np.testing.assert_allclose(getattr(got.metrics, name), expected, rtol=1e-9, atol=0)
    np.testing.assert_array_equal(single.status, [int(r.status) for r in loop])
    np.testing.assert_array_equal(single.axis_status, np.stack([r.axis_status for r in loop]))
    # The arms differ, and so do their errors.
    assert np.ptp(result.metrics.rms_position_error_m[:, 0]) > 1e-2 * np.max(
        result.metrics.rms_position_error_m[:, 0]
    )


@pytest.mark.slow
def test_a_nan_arm_is_flagged_and_leaves_the_others_alone(sweep_case):
    arms, refs, control, model, result = sweep_case
    mass = arms.arm.link_mass.at[1, 2].set(jnp.nan)
    broken = eqx.tree_at(lambda p: p.arm.link_mass, arms, mass)  # no check: the run's status
    got = run_arm_sweep(broken, control, model, refs, options=OPTIONS, chunk_size=3)
    assert got.status[1] & RESULTS.nonfinite_state
    assert np.all(got.axis_status[1] & RESULTS.nonfinite_state)
    assert not got.ok[1] and got.failure_reasons()[1] != "ok"
    keep = [0, 2, 3]
    np.testing.assert_array_equal(got.status[keep], 0)
    for name in METRIC_NAMES:
        np.testing.assert_array_equal(
            getattr(got.metrics, name)[keep], getattr(result.metrics, name)[keep]
        )


def test_run_arm_sweep_refuses_bad_input(arm_case):
    arms, refs, control, model = arm_case
    with pytest.raises(ValueError, match="plants must be a batch of arms"):
        run_arm_sweep(PLANT, control, model, refs, options=OPTIONS)
    part = eqx.tree_at(lambda p: p.supply.pump_flow, arms, arms.supply.pump_flow[:2])
    with pytest.raises(ValueError, match=r"plants\.supply\.pump_flow must have leading axis 4"):
        run_arm_sweep(part, control, model, refs, options=OPTIONS)
    with pytest.raises(ValueError, match=r"tip_force must have shape \(2,\) or \(4, 2\)"):
        run_arm_sweep(arms, control, model, refs, options=OPTIONS, tip_force=np.zeros((3, 2)))
    with pytest.raises(ValueError, match="chunk_size must be an integer >= 1"):
        run_arm_sweep(arms, control, model, refs, options=OPTIONS, chunk_size=0)


def test_default_keeps_the_substep_loop(arm_case, monkeypatch):
    """``unroll_substeps`` reaches the sweep's program as given: ``None`` (the loop) by default,
    ``True`` unrolled (the unrolled substeps equal the loop: tests/test_arm_loop.py)."""
    arms, refs, control, model = arm_case
    seen = []

    def record(options, tip):
        seen.append((options.unroll_substeps, tip))
        raise RuntimeError("recorded")

    monkeypatch.setattr(arm_sweep, "_chunk_function", record)
    for unroll, expected in ((None, None), (True, True)):
        options = jh.SimulationOptions(
            duration=0.1, metric_start=0.0, substeps=2, unroll_substeps=unroll
        )
        with pytest.raises(RuntimeError, match="recorded"):
            run_arm_sweep(arms, control, model, refs, options=options, tip_force=[0.0, -100.0])
        assert seen[-1] == (expected, "shared")


@pytest.mark.slow
def test_progress_reports_the_arms(sweep_case, capsys):
    arms, refs, control, model, result = sweep_case
    got = run_arm_sweep(arms, control, model, refs, options=OPTIONS, chunk_size=3, progress=True)
    err = capsys.readouterr().err
    assert "arm sweep: compiling" in err and "arm sweep: compiled" in err
    np.testing.assert_array_equal(
        got.metrics.rms_position_error_m, result.metrics.rms_position_error_m
    )

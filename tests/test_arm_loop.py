"""The arm's closed loop (jaxhydro/arm/_closed_loop.py): reduction to the single-axis loop,
gradients against finite differences, the shared pump, and its errors."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxhydro as jh
from jaxhydro.arm import _closed_loop as arm_loop
from jaxhydro.loop import PointToPointReference

Q0 = jnp.array([0.1, -0.2, 0.1])  # a pose inside every stroke of the mini arm [rad]


def _moves(plant, q, distances, start=0.1, duration=0.3):
    """Minimum-jerk piston moves of ``distances`` [m] from the pistons at pose ``q``."""
    y0 = np.asarray(jh.arm.piston_positions(q, plant.arm.geometry))
    return [
        PointToPointReference([y0[i], y0[i] + d], [start], [duration])
        for i, d in enumerate(distances)
    ]


@pytest.mark.slow
def test_unrolled_substeps_equal_the_substep_loop():
    """``unroll_substeps=True`` (the benchmark's batched runs) is the loop's arithmetic."""
    plant = jh.arm.load_arm_plant("mini")
    refs = _moves(plant, Q0, (2e-3, -2e-3, 1e-3), start=0.02, duration=0.05)
    control, model = arm_loop.design_arm_control(plant, Q0)
    runs = []
    for unroll in (False, True):
        options = jh.SimulationOptions(
            duration=0.08, metric_start=0.0, substeps=2, unroll_substeps=unroll
        )
        runs.append(arm_loop.simulate_arm(plant, control, model, refs, options=options))
    a, b = (r.trajectory for r in runs)
    assert int(runs[0].status) == int(runs[1].status) == 0
    for name in ("q", "qd", "p_cap", "p_rod", "p_supply", "u"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=1e-9, atol=1e-9)
    assert np.ptp(np.asarray(a.q[:, 0])) > 0  # the arm moved


@pytest.mark.slow
def test_locked_arm_boom_loop_is_the_single_axis_loop():
    """Stick and bucket locked, no gravity (so that the load does not change along the move),
    constant supply: the boom's closed loop on the arm, over a 1 mm move, follows the
    single-axis loop of the plant with that pose's reflected mass, same gains and the same
    start pressures within 0.1 % of the move. (With gravity the boom's gravity load changes by
    0.14 % over the move, which the single-axis model holds constant.)"""
    plant = jh.arm.load_arm_plant("mini", constant_supply=True)
    plant = eqx.tree_at(lambda p: p.arm.gravity, plant, 0.0)
    plant = jh.arm.lock_joints(plant, (False, True, True))
    refs = _moves(plant, Q0, (1e-3, 0.0, 0.0))
    control, model = arm_loop.design_arm_control(plant, Q0)
    options = jh.SimulationOptions(duration=0.5, metric_start=0.0)
    arm = jax.jit(lambda c: arm_loop.simulate_arm(plant, c, model, refs, options=options))(control)
    assert int(arm.status) == 0
    axis = arm_loop.pose_axes(plant, Q0)[0]
    gains = jh.design_gains(axis)
    for a, b in zip(jax.tree.leaves(gains), jax.tree.leaves(control), strict=True):
        assert float(a) == float(b[0])  # the boom's gains are the single axis's
    hold = jh.arm.holding_state(Q0, plant)
    single = jh.simulate(
        axis,
        gains,
        options=options,
        reference=refs[0],
        initial_pressures=(hold.p_cap[0], hold.p_rod[0]),
    )
    y_arm = np.asarray(arm.trajectory.position[:, 0])
    y_axis = np.asarray(single.trajectory.position)
    move = y_axis.max() - y_axis.min()
    assert move > 0.9e-3
    assert np.max(np.abs(y_arm - y_axis)) <= 1e-3 * move
    # The locked joints stayed where they were.
    np.testing.assert_allclose(
        np.asarray(arm.trajectory.q[:, 1:]), np.tile(Q0[1:], (250, 1)), atol=1e-12
    )


def _k_p_loss():
    """The sum of the three axes' RMS errors [m] of a short arm run as a function of the
    factors on each axis's k_p."""
    plant = jh.arm.load_arm_plant("mini")
    refs = _moves(plant, Q0, (2e-3, -2e-3, 0.0), start=0.02, duration=0.1)
    control, model = arm_loop.design_arm_control(plant, Q0)
    options = jh.SimulationOptions(duration=0.15, metric_start=0.0)

    def loss(scale):
        c = eqx.tree_at(lambda s: s.controller.k_p, control, control.controller.k_p * scale)
        r = arm_loop.simulate_arm(plant, c, model, refs, options=options, save_trajectory=False)
        return jnp.sum(r.metrics.rms_position_error_m)

    return loss


@pytest.mark.slow
def test_gradient_through_the_arm_loop_matches_finite_differences():
    """d loss / d(boom's k_p factor) by forward mode through the arm's loop against a
    central difference (h = 1e-4: the loss's largest partial; the boom's move dominates)."""
    loss = _k_p_loss()
    one = jnp.ones(3)
    e = jnp.array([1.0, 0.0, 0.0])
    _, tangent = jax.jit(lambda s: jax.jvp(loss, (s,), (e,)))(one)
    f = jax.jit(loss)
    h = 1e-4
    fd = (float(f(one + h * e)) - float(f(one - h * e))) / (2 * h)
    assert abs(fd) > 0
    assert float(tangent) == pytest.approx(fd, rel=1e-4)


@pytest.mark.slow
def test_reverse_mode_through_the_arm_loop_equals_forward_mode():
    """Reverse mode (through the checkpointed scan and the substep loop, as the tuner uses it)
    gives forward mode's gradient of every axis's k_p factor."""
    loss = _k_p_loss()
    one = jnp.ones(3)
    rev = jax.jit(jax.grad(loss))(one)
    fwd = jax.jit(jax.jacfwd(loss))(one)
    np.testing.assert_allclose(np.asarray(rev), np.asarray(fwd), rtol=1e-8)
    assert np.all(np.abs(np.asarray(fwd)) > 0)


def test_simulate_arm_refuses_bad_configuration():
    plant = jh.arm.load_arm_plant("mini")
    control, model = arm_loop.design_arm_control(plant, Q0)
    refs = _moves(plant, Q0, (0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="need 3 references"):
        arm_loop.simulate_arm(plant, control, model, refs[:2])
    with pytest.raises(ValueError, match="options.solver must be 'rk4'"):
        arm_loop.simulate_arm(
            plant, control, model, refs, options=jh.SimulationOptions(solver="etdrk4")
        )
    with pytest.raises(ValueError, match="need 3 control systems"):
        arm_loop.stack_control([jh.design_gains(plant.axis(0))] * 2)
    pid = jh.control.design_control_system(plant.axis(2), "pid")
    gains = [jh.design_gains(plant.axis(i)) for i in range(2)]
    with pytest.raises(ValueError, match="same controller and observer types"):
        arm_loop.stack_control([*gains, pid])
    stroke = float(plant.arm.geometry.stroke[1])
    outside = [
        *refs[:1],
        PointToPointReference([stroke + 0.01, stroke + 0.01], [0.1], [0.1]),
        refs[2],
    ]
    with pytest.raises(ValueError, match="stick"):
        arm_loop.simulate_arm(plant, control, model, outside)


def test_arm_experiment_refuses_a_short_duration_an_unknown_soil_and_a_taken_directory(
    tmp_path, capsys
):
    from experiments import arm as experiment

    for task, shortest in (("move", "2.4"), ("dig_cycle", "15.3")):
        with pytest.raises(SystemExit) as err:
            experiment.main(["--task", task, "--duration", "1.0", "--out", str(tmp_path / "a")])
        message = capsys.readouterr().err
        assert err.value.code == 2 and f"--duration: must be at least {shortest} s" in message
    with pytest.raises(SystemExit) as err:
        experiment.main(["--soil", "loose_sand,peat", "--out", str(tmp_path / "b")])
    message = capsys.readouterr().err
    assert err.value.code == 2 and "--soil" in message and "'peat'" in message
    assert "medium_clay" in message  # the shipped soils are named
    with pytest.raises(SystemExit) as err:
        experiment.main(["--surface", "nan", "--out", str(tmp_path / "c")])
    assert err.value.code == 2 and "--surface: must be a finite height" in capsys.readouterr().err
    taken = tmp_path / "taken"
    taken.mkdir()
    (taken / "other.txt").write_text("another run's output")
    with pytest.raises(SystemExit) as err:
        experiment.main(["--out", str(taken)])
    assert err.value.code == 2 and "--overwrite" in capsys.readouterr().err


@pytest.mark.slow
def test_arm_experiment_writes_its_outputs_and_the_shared_pump_sags(tmp_path):
    import json

    from experiments import arm as experiment

    out = tmp_path / "arm"
    assert experiment.main(["--task", "move", "--out", str(out)]) == 0
    for name in ("summary.json", "report.md", "strobe.png", "trajectories.png"):
        assert (out / name).is_file(), name
    summary = json.loads((out / "summary.json").read_text())
    shared, unlimited = summary["shared pump"], summary["unlimited pump"]
    assert shared["supply_pressure_min_Pa"] < unlimited["supply_pressure_min_Pa"]
    for row in (shared, unlimited):
        assert row["tip_force_max_N"] == [0.0, 0.0]
        for axis in ("boom", "stick", "bucket"):
            assert row[axis]["status"] == jh.RESULTS(0).message
            assert row[axis]["max_position_error_m"] < 1e-3  # within 1 mm on every axis


@pytest.mark.slow
def test_arm_experiment_digs_in_the_air_and_in_soils(tmp_path):
    """The dig cycle: the air run tracks and feels no tip force; in loose sand the soil pushes
    on the tip and every axis still tracks; in medium clay the drag needs more force than the
    stick has (its valve saturates) and the stick's error is an order of magnitude larger."""
    import json

    from PIL import Image

    from experiments import arm as experiment
    from experiments._arm_figures import FRAMES

    out = tmp_path / "dig"
    assert experiment.main(["--out", str(out)]) == 0
    for name in ("summary.json", "report.md", "strobe.png", "trajectories.png"):
        assert (out / name).is_file(), name
    with Image.open(out / "dig_cycle.gif") as gif:
        assert gif.n_frames == FRAMES
    s = json.loads((out / "summary.json").read_text())
    assert list(s) == ["air", "loose_sand", "medium_clay"]
    air, sand, clay = s["air"], s["loose_sand"], s["medium_clay"]
    assert air["tip_force_max_N"] == [0.0, 0.0]
    assert min(sand["tip_force_max_N"]) > 500.0 and min(clay["tip_force_max_N"]) > 500.0
    for row in (air, sand):
        for axis in ("boom", "stick", "bucket"):
            assert row[axis]["status"] == jh.RESULTS(0).message, (axis, row[axis])
            assert row[axis]["max_position_error_m"] < 5e-3
    assert air["tip_error_max_m"] < 0.01 < clay["tip_error_max_m"]
    assert sand["stick"]["rms_position_error_m"] > air["stick"]["rms_position_error_m"]
    assert clay["stick"]["rms_position_error_m"] > 10 * sand["stick"]["rms_position_error_m"]

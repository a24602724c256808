"""Bucket-tip paths (jaxhydro/arm/_tip_path.py): the inverse kinematics against the forward
kinematics, the exact time derivatives against finite differences, the workspace checks, and
one closed loop of the mini arm following a tip move."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxhydro as jh
from jaxhydro import arm

Q0 = jnp.array([0.1, -0.2, 0.1])  # a pose inside every stroke of the mini arm [rad]

# Compiled once for every arm and path of the same shapes (arms and paths are arguments).
_IK = jax.jit(jax.vmap(arm.tip_inverse_kinematics, in_axes=(0, 0, None)))
_JOINTS = jax.jit(jax.vmap(arm.tip_path_joint_angles, in_axes=(None, None, 0)))
_PISTONS = jax.jit(  # (n, 3 axes, 4 derivatives)
    jax.vmap(lambda refs, t: jnp.stack([jnp.stack(r(t)) for r in refs]), in_axes=(None, 0))
)


def _fk_angle(q, g):
    """The tip angle from the forward kinematics alone: the direction of C4 -> D2 (poses
    ``q`` of shape (3,) or (n, 3))."""
    points = np.asarray(jax.vmap(lambda p: arm.joint_positions(p, g))(jnp.atleast_2d(q)))
    v = points[:, 3] - points[:, 2]
    angle = np.arctan2(v[:, 1], v[:, 0])
    return angle if np.ndim(q) == 2 else angle[0]


def _pose(q, g):
    """(x, y, angle) of the tip at pose q [m, m, rad], from the forward kinematics."""
    return np.r_[np.asarray(arm.tip_position(jnp.asarray(q), g)), _fk_angle(jnp.asarray(q), g)]


def _wrapped(x):
    return np.abs(np.angle(np.exp(1j * np.asarray(x))))


def _move(g):
    """A short two-segment tip path from the tip at Q0 (forward 6 cm, down 4 cm, the tip angle
    -0.05 rad, a dwell, back), minimum jerk."""
    x0, y0, a0 = _pose(Q0, g)
    times = [0.2, 1.0, 1.2, 1.9]
    return arm.TipPath(
        times,
        [x0, x0 + 0.06, x0 + 0.06, x0],
        [y0, y0 - 0.04, y0 - 0.04, y0],
        [a0, a0 - 0.05, a0 - 0.05, a0],
    )


@pytest.mark.parametrize("name", jh.arm.ARMS)
def test_inverse_kinematics_round_trips_the_forward_kinematics(name):
    """At 300 random poses inside the joint limits: the inverse kinematics of the tip pose is
    the pose again (the elbow branch is the joint limits' one), and the forward kinematics of
    its result is the tip pose within 1e-10 m and 1e-10 rad."""
    g = arm.load_arm(name).geometry
    limits = np.asarray(arm.joint_limits(g))
    q = np.random.default_rng(39).uniform(limits[:, 0], limits[:, 1], size=(300, 3))
    tips = np.asarray(jax.vmap(lambda p: arm.tip_position(p, g))(jnp.asarray(q)))
    angles = _fk_angle(jnp.asarray(q), g)
    # tip_angle is the direction of C4 -> D2 (to 2 pi)
    ta = np.asarray(jax.vmap(lambda p: arm.tip_angle(p, g))(jnp.asarray(q)))
    assert np.max(_wrapped(ta - angles)) < 1e-12
    q_ik = np.asarray(_IK(jnp.asarray(tips), jnp.asarray(angles), g))
    np.testing.assert_allclose(q_ik, q, rtol=0, atol=1e-10)
    back = np.asarray(jax.vmap(lambda p: arm.tip_position(p, g))(jnp.asarray(q_ik)))
    assert np.max(np.abs(back - tips)) < 1e-10
    assert np.max(_wrapped(_fk_angle(jnp.asarray(q_ik), g) - angles)) < 1e-10
    # The wrist is the bucket pin C4.
    c4 = np.asarray(arm.joint_positions(jnp.asarray(q[0]), g))[2]
    w = np.asarray(arm.wrist_position(tips[0], angles[0], g))
    assert np.max(np.abs(w - c4)) < 1e-12


@pytest.mark.parametrize("profile", ["minimum_jerk", "septic"])
def test_path_is_a_point_to_point_move_per_coordinate(profile):
    """Each coordinate of the path and its derivatives is the loop's PointToPointReference
    through that coordinate's waypoints, moves back to back."""
    g = arm.load_arm("mini").geometry
    m = _move(g)
    path = arm.TipPath(m.times, m.x, m.y, m.angle, profile=profile)
    t = np.asarray(m.times)
    refs = [
        jh.loop.PointToPointReference(w, t[:-1], np.diff(t), profile=profile)
        for w in (m.x, m.y, m.angle)
    ]
    for time in (0.0, 0.2, 0.45, 1.0, 1.1, 1.5, 1.9, 3.0):
        got = np.asarray(jnp.stack(path(time)))  # (4 derivatives, 3 coordinates)
        want = np.array([[float(v) for v in r(time)] for r in refs]).T
        np.testing.assert_allclose(got, want, rtol=1e-13, atol=1e-13)


def test_joint_rates_along_the_path_match_central_differences():
    """q', q'', q''' of the path's inverse kinematics (nested jvp) against central differences
    of q, q', q'' in time (h = 1e-5 s: truncation ~1e-10 relative), and J_tip q' against the
    path's own velocity (the chain rule, independent of the jvp)."""
    g = arm.load_arm("mini").geometry
    path = _move(g)
    ts = jnp.array([0.31, 0.55, 0.83, 1.37, 1.61])
    h = 1e-5
    q, q1, q2, q3 = (np.asarray(v) for v in _JOINTS(path, g, ts))
    plus = [np.asarray(v) for v in _JOINTS(path, g, ts + h)]
    minus = [np.asarray(v) for v in _JOINTS(path, g, ts - h)]
    for k, want in ((1, q1), (2, q2), (3, q3)):
        fd = (plus[k - 1] - minus[k - 1]) / (2 * h)
        scale = np.max(np.abs(want))
        assert scale > 0
        np.testing.assert_allclose(fd, want, rtol=0, atol=1e-7 * scale)
    # chain rule: the tip's velocity is J_tip q', the tip angle's rate is q1' + q2' + q3'.
    for i, t in enumerate(ts):
        _, v, _, _ = path(t)
        jac = np.asarray(arm.tip_jacobian(jnp.asarray(q[i]), g))
        np.testing.assert_allclose(jac @ q1[i], np.asarray(v)[:2], rtol=0, atol=1e-12)
        assert abs(np.sum(q1[i]) - float(v[2])) < 1e-12


def test_piston_references_are_the_cylinders_along_the_path_with_exact_derivatives():
    """y_d = piston_positions(ik(path(t)))[axis], and y_d', y_d'', y_d''' against central
    differences of y_d, y_d', y_d'' (h = 1e-5 s); at rest before and after the path."""
    g = arm.load_arm("mini").geometry
    path = _move(g)
    refs = arm.tip_path_references(path, g)
    assert [r.axis for r in refs] == [0, 1, 2]
    assert arm.TipPathReference(path, g, "stick").axis == 1
    ts = jnp.array([0.31, 0.55, 0.83, 1.37, 1.61])
    h = 1e-5
    y, yp, ym = (np.asarray(_PISTONS(refs, ts + d)) for d in (0.0, h, -h))
    pose = jax.vmap(lambda t: path(t)[0])(ts)
    q = _IK(pose[:, :2], pose[:, 2], g)
    pistons = np.asarray(jax.vmap(lambda p: arm.piston_positions(p, g))(q))
    np.testing.assert_allclose(y[:, :, 0], pistons, rtol=0, atol=1e-14)
    for k in (1, 2, 3):
        fd = (yp[:, :, k - 1] - ym[:, :, k - 1]) / (2 * h)
        scale = np.max(np.abs(y[:, :, k]), axis=0)
        assert np.all(scale > 0)
        assert np.all(np.abs(fd - y[:, :, k]) <= 1e-7 * scale)
    rest = np.asarray(_PISTONS(refs, jnp.array([0.0, 0.1, 0.2, 1.9, 2.5])))  # ts's shape
    np.testing.assert_array_equal(rest[:, :, 1:], 0.0)
    np.testing.assert_allclose(rest[0, :, 0], np.asarray(arm.piston_positions(Q0, g)), atol=1e-12)


def test_bad_tip_paths_raise_naming_the_point():
    g = arm.load_arm("mini").geometry
    limits = np.asarray(arm.joint_limits(g))

    def one(q):
        x, y, a = _pose(q, g)
        return arm.TipPath([0.0], [x], [y], [a])

    with pytest.raises(ValueError, match=r"waypoint 0 at \(x=10 m, y=0 m.*out of reach.*9\.4"):
        arm.check_tip_path(arm.TipPath([0.0], [10.0], [0.0], [0.0]), g)
    # reachable by the boom/stick triangle, but the stick past its stroke
    with pytest.raises(ValueError, match=r"waypoint 0 at \(x=3\.46.*beyond the stick's stroke"):
        arm.tip_path_references(one([0.0, limits[1, 1] + 0.15, 0.0]), g)
    with pytest.raises(ValueError, match="waypoint 0 .*beyond the boom's stroke"):
        arm.TipPathReference(one([limits[0, 0] - 0.1, 0.0, 0.0]), g, "boom")
    with pytest.raises(ValueError, match="waypoint 0 .*bucket four-bar cannot close"):
        arm.check_tip_path(one([0.0, 0.0, 1.4]), g)
    # the second waypoint out of reach
    ok = _pose(Q0, g)
    far = arm.TipPath([0.0, 1.0], [ok[0], 4.0], [ok[1], ok[1]], [ok[2], ok[2]])
    with pytest.raises(ValueError, match=r"waypoint 1 at \(x=4 m.*out of reach"):
        arm.check_tip_path(far, g)
    # Two waypoints with the stick folded to near its limit, the boom apart, the same tip angle:
    # the straight segment between them runs closer to the boom pin than the stick can fold.
    stick = limits[1, 0] + 0.01
    a, b = _pose([-0.7, stick, 0.3], g), _pose([0.5, stick, -0.9], g)
    assert abs(a[2] - b[2]) < 1e-12
    arm.check_tip_path(arm.TipPath([0.0], [a[0]], [a[1]], [a[2]]), g)
    arm.check_tip_path(arm.TipPath([1.0], [b[0]], [b[1]], [b[2]]), g)
    chord = arm.TipPath([0.0, 1.0], [a[0], b[0]], [a[1], b[1]], [a[2], b[2]])
    with pytest.raises(
        ValueError,
        match=r"tip path: t = 0\.\d+ s \(between waypoints 0 and 1\) at \(x=.*stick's stroke",
    ):
        arm.tip_path_references(chord, g)
    # the path itself
    with pytest.raises(ValueError, match=r"TipPath.times: must increase strictly.*times\[2\] = 1"):
        arm.TipPath([0.0, 1.0, 1.0], [1.0] * 3, [0.0] * 3, [0.0] * 3)
    with pytest.raises(ValueError, match=r"TipPath.times: must increase strictly"):
        arm.TipPath([1.0, 0.5], [1.0] * 2, [0.0] * 2, [0.0] * 2)
    with pytest.raises(ValueError, match="TipPath.y: must have the shape of times"):
        arm.TipPath([0.0, 1.0], [1.0] * 2, [0.0] * 3, [0.0] * 2)
    with pytest.raises(ValueError, match="TipPath.x: must be finite, got nan at waypoint 1"):
        arm.TipPath([0.0, 1.0], [1.0, np.nan], [0.0] * 2, [0.0] * 2)
    with pytest.raises(ValueError, match="TipPath.profile: unknown 'cubic'"):
        arm.TipPath([0.0], [1.0], [0.0], [0.0], profile="cubic")
    path = _move(g)
    with pytest.raises(ValueError, match="TipPathReference.axis: unknown axis 'arm'"):
        arm.TipPathReference(path, g, "arm")
    with pytest.raises(ValueError, match="TipPathReference.axis: must be 0, 1, 2"):
        arm.TipPathReference(path, g, 3)
    with pytest.raises(ValueError, match="needs concrete values"):
        jax.jit(lambda p: arm.check_tip_path(p, g))(path)


@pytest.mark.slow
def test_mini_arm_follows_a_tip_move_in_the_closed_loop():
    """The mini arm (design at the start pose) follows a 7 cm tip move and back (2 s).

    Bound: to first order the tip's error is ``J_tip diag(1 / (dl_i/dq_i)) e_y`` (e_y: the
    pistons' errors), so at every sample ``|e_tip| <= G |e_y|`` with ``G`` the largest
    singular value of that lever, 10.6-10.8 along this path; the RMS tip error is then at most
    ``max G`` times the RMS of ``|e_y|``, whatever the controller does, if the references are
    the path's cylinder lengths (a wrong inverse kinematics would leave a tip error the
    pistons' tracking does not explain). The pistons track to below 0.1 mm RMS (docs/arm.md:
    0.02-0.08 mm), so the tip is within about 1 mm RMS; asserted: the first-order bound
    (+2 %), and 1 mm."""
    plant = arm.load_arm_plant("mini")
    g = plant.arm.geometry
    path = _move(g)
    refs = arm.tip_path_references(path, plant.arm)
    control, model = arm.design_arm_control(plant, Q0)
    options = jh.SimulationOptions(duration=2.0, metric_start=0.0)
    result = jax.jit(lambda c: arm.simulate_arm(plant, c, model, refs, options=options))(control)
    assert int(result.status) == 0
    tr = result.trajectory
    np.testing.assert_allclose(np.asarray(tr.q[0]), np.asarray(Q0), atol=1e-9)
    tip = np.asarray(jax.vmap(lambda q: arm.tip_position(q, g))(tr.q))
    want = np.asarray(jax.vmap(lambda t: path(t)[0][:2])(tr.t))
    assert np.ptp(want[:, 0]) > 0.059 and np.ptp(want[:, 1]) > 0.039  # the tip moved
    rms_tip = float(np.sqrt(np.mean(np.sum((tip - want) ** 2, axis=1))))
    e_y = np.asarray(tr.position - tr.reference)
    rms_y = float(np.sqrt(np.mean(np.sum(e_y**2, axis=1))))
    assert np.all(np.sqrt(np.mean(e_y**2, axis=0)) < 1e-4)

    def lever(q):
        jac = arm.tip_jacobian(q, g) / arm.cylinder_moment_arms(q, g)[None, :]
        return jnp.linalg.norm(jac, 2)

    gain = float(jnp.max(jax.vmap(lever)(tr.q)))
    assert 10.0 < gain < 11.0
    assert rms_tip <= 1.02 * gain * rms_y
    assert rms_tip < 1e-3


def _along_one(path, g, t):
    """The path's pose, the tip pose of its inverse kinematics, the stroke status and the
    piston speeds [m/s] at time t."""
    q, qd, _, _ = arm.tip_path_joint_angles(path, g, t)
    return (
        path(t)[0],
        arm.tip_position(q, g),
        arm.tip_angle(q, g),
        arm.within_strokes(q, g),
        arm.cylinder_moment_arms(q, g) * qd,
    )


_along = jax.jit(jax.vmap(_along_one, in_axes=(None, None, 0)))


def test_dig_cycle_path_lies_inside_the_workspace():
    """The dig cycle on both shipped arms: at 3001 times the inverse kinematics reproduces the
    tip pose (so the wrist is within reach) and every cylinder is within its stroke with a
    closing four-bar (``within_strokes``, the kinematics' own status); on the mini arm the cut
    is below the ground, the rest above it, and the pistons' peak speeds are those stated."""
    for name in jh.arm.ARMS:
        g = arm.load_arm(name).geometry
        path = arm.dig_cycle_path(g)
        assert path.labels == arm.DIG_CYCLE_PHASES
        np.testing.assert_allclose(
            np.diff(np.asarray(path.times)), arm.DIG_CYCLE_DURATIONS, rtol=1e-15
        )
        ts = jnp.linspace(path.times[0], path.times[-1], 3001)
        pose, tip, angle, ok, speed = (np.asarray(v) for v in _along(path, g, ts))
        assert np.all(ok), f"{name}: a cylinder leaves its stroke at t = {ts[~ok.all(1)][0]}"
        assert np.max(np.abs(tip - pose[:, :2])) < 1e-10
        assert np.max(_wrapped(angle - pose[:, 2])) < 1e-10
        if name == "mini":
            y = np.asarray(path.y)
            assert y[1] == 0.0 and np.all(y[2:4] < -0.2)  # the cut: 0.25-0.3 m deep
            assert np.all(y[[0, 5, 6, 7]] > 0.5)
            peak = np.max(np.abs(speed), axis=0)
            assert np.all(peak < [0.11, 0.10, 0.09]) and np.all(peak > 0.05), peak
    g = arm.load_arm("mini").geometry
    with pytest.raises(ValueError, match=r"waypoint 4 \(end of 'curl'\) at .*bucket's stroke"):
        arm.dig_cycle_path(g, ground=0.5)
    with pytest.raises(ValueError, match="durations must hold one per phase"):
        arm.dig_cycle_path(g, durations=(1.0, 2.0))

"""The arm's mechanics (jaxhydro.arm): kinematic closure against the public model's matched
pairs, the four-bar, moment arms, and M(q), C, g against a second formulation written here in
numpy (recursive Newton-Euler and composite-rigid-body), energy conservation of the free
swing, jit/vmap/grad/float32, and the errors of bad input.

The numpy formulation works on the reference-pose pins of the TOML files directly: a point of
link k is rotated about the reference positions of the joints k, ..., 1 in turn, so it shares
no code and no link frames with the package.
"""

import json
import tomllib
from importlib import resources

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.optimize import least_squares

from jaxhydro import arm

LARGE = arm.load_arm("large")
MINI = arm.load_arm("mini")
RNG = np.random.default_rng(39)

# Excavator_Test_Scenario_Define.m (MathWorks Excavator-Simscape), docs/arm.md: matched
# (piston extension mm, relative joint angle deg) pairs of the complete model.
MATCHED = {
    "boom": ([300, 500, 900, 1100, 1200], [27.945, 41.38, 66.313, 79.2, 85.994]),
    "stick": ([0, 500, 1000, 1400], [-1, -32.539, -60.542, -85.662]),
    "bucket": ([0, 50, 100, 500, 750, 900], [-1.5, -6.9, -12.591, -50, -75.335, -94.05]),
}
TIP_FORCE = jnp.array([-2.0e4, 1.5e4])  # N, on the cutting edge
CLOSURE_TOL = {"boom": 2e-3, "stick": 2e-3, "bucket": 10e-3}  # m (issue 39)


def _toml(name):
    text = resources.files("jaxhydro").joinpath("data", f"arm_{name}.toml").read_text()
    return tomllib.loads(text)


def _reference(name):
    """Pins and centres of mass in the world frame at the reference pose, as numpy arrays."""
    data = _toml(name)
    pins = {k: np.array(v["value"], float) for k, v in data["pins"].items()}
    par = {k: v["value"] for k, v in data["parameters"].items()}
    return pins, par


def _rot_about(centre, angle, p):
    c, s = np.cos(angle), np.sin(angle)
    d = p - centre
    return centre + np.array([c * d[0] - s * d[1], s * d[0] + c * d[1]])


class NumpyArm:
    """The open chain from the reference-pose data, written independently of the package."""

    links = ("boom", "stick", "bucket")

    def __init__(self, name):
        self.pins, par = _reference(name)
        self.joints = [self.pins["A1"], self.pins["B3"], self.pins["C4"]]
        self.m = np.array([par[f"{k}_mass"] for k in self.links])
        self.inertia = np.array([par[f"{k}_inertia"] for k in self.links])
        self.com = [np.array(par[f"{k}_com"], float) for k in self.links]
        self.g = par["gravity"]

    def world(self, q, point, link):
        """World position of a point of link ``link`` (0, 1, 2) given at the reference pose."""
        p = np.array(point, float)
        for j in range(link, -1, -1):  # innermost joint first
            p = _rot_about(self.joints[j], q[j], p)
        return p

    def frames(self, q):
        joints = [self.world(q, self.joints[k], max(k - 1, 0)) for k in range(3)]
        coms = [self.world(q, self.com[k], k) for k in range(3)]
        return joints, coms

    def rnea(self, q, qd, qdd, gravity=True):
        """Joint torques of the planar chain by recursive Newton-Euler [N m]."""
        joints, coms = self.frames(q)
        ends = [joints[1], joints[2], None]

        def cross_z(w, r):  # w e_z x r
            return w * np.array([-r[1], r[0]])

        def cross(a, b):
            return a[0] * b[1] - a[1] * b[0]

        w = np.cumsum(qd)
        alpha = np.cumsum(qdd)
        a_joint = np.array([0.0, self.g if gravity else 0.0])  # base accelerates up: gravity
        a_com = []
        for k in range(3):
            rc = coms[k] - joints[k]
            a_com.append(a_joint + cross_z(alpha[k], rc) - w[k] ** 2 * rc)
            if ends[k] is not None:
                re = ends[k] - joints[k]
                a_joint = a_joint + cross_z(alpha[k], re) - w[k] ** 2 * re
        tau = np.zeros(3)
        f_out, n_out = np.zeros(2), 0.0
        for k in (2, 1, 0):
            f = self.m[k] * a_com[k] + f_out
            n = (
                self.inertia[k] * alpha[k]
                + cross(coms[k] - joints[k], self.m[k] * a_com[k])
                + n_out
            )
            if ends[k] is not None:
                n = n + cross(ends[k] - joints[k], f_out)
            tau[k] = n
            f_out, n_out = f, n
        return tau

    def crba(self, q):
        """M_ij = sum_{k >= max(i, j)} I_k + m_k (r_k - p_i) . (r_k - p_j)."""
        joints, coms = self.frames(q)
        M = np.zeros((3, 3))
        for i in range(3):
            for j in range(3):
                for k in range(max(i, j), 3):
                    M[i, j] += self.inertia[k] + self.m[k] * (coms[k] - joints[i]) @ (
                        coms[k] - joints[j]
                    )
        return M

    def gravity_moments(self, q):
        """Hand moment sum: g_i = sum_{k >= i} m_k g (x_k - x_i), lever arm about joint i."""
        joints, coms = self.frames(q)
        return np.array(
            [
                sum(self.m[k] * self.g * (coms[k][0] - joints[i][0]) for k in range(i, 3))
                for i in range(3)
            ]
        )


def _random_poses(params, n):
    lim = np.asarray(arm.joint_limits(params))
    return lim[:, 0] + (lim[:, 1] - lim[:, 0]) * RNG.uniform(0.02, 0.98, size=(n, 3))


@jax.jit
def _kinematics_batch(qs, params):
    return {
        "lengths": jax.vmap(arm.cylinder_lengths, in_axes=(0, None))(qs, params),
        "arms": jax.vmap(arm.cylinder_moment_arms, in_axes=(0, None))(qs, params),
        "jacobian": jax.vmap(jax.jacfwd(arm.cylinder_lengths), in_axes=(0, None))(qs, params),
        "points": jax.vmap(arm.arm_points, in_axes=(0, None))(qs, params),
    }


def _kinematics(qs, params):
    """The kinematics at a batch of poses, as numpy (one compiled program: padded to 32)."""
    qs = np.atleast_2d(np.asarray(qs, float))
    n = len(qs)
    assert n <= 32
    out = _kinematics_batch(jnp.asarray(np.pad(qs, ((0, 32 - n), (0, 0)))), params)
    return jax.tree.map(lambda x: np.asarray(x)[:n], out)


@jax.jit
def _dynamics(q, qd, params):
    M = arm.mass_matrix(q, params)
    _, dM = jax.jvp(lambda x: arm.mass_matrix(x, params), (q,), (qd,))
    return {
        "M": M,
        "N": dM - 2 * arm.coriolis_matrix(q, qd, params),
        "bias": arm.bias_forces(q, qd, params),
        "gravity": arm.gravity_torques(q, params),
        "free_qdd": arm.joint_acceleration(q, qd, jnp.zeros(3), params),
        "energy": arm.kinetic_energy(q, qd, params) + arm.potential_energy(q, params),
        "kinetic": arm.kinetic_energy(q, qd, params),
        "tip_torques": arm.tip_force_torques(q, TIP_FORCE, params),
    }


# -- kinematic closure ----------------------------------------------------------------------


@pytest.mark.parametrize("axis", arm.AXES)
def test_extension_vs_angle_matches_the_public_model(axis):
    """Fit only a retracted length and an angle offset to the public pairs; the residual is
    within 2 / 2 / 10 mm, and the fit's retracted length is the one shipped."""
    i = arm.AXES.index(axis)
    ext, deg = (np.asarray(x, float) for x in MATCHED[axis])
    ext, ang = ext / 1e3, np.radians(deg)

    def residual(p):
        q = np.zeros((len(ang), 3))
        q[:, i] = ang - p[1]  # our q = 0 at the design pose; the model's angle = q + offset
        return _kinematics(q, LARGE)["lengths"][:, i] - p[0] - ext

    fits = [least_squares(residual, [2.0, off]) for off in np.linspace(-1.5, 1.5, 7)]
    fit = min(fits, key=lambda f: f.cost)
    assert np.max(np.abs(fit.fun)) < CLOSURE_TOL[axis], (axis, fit.fun)
    assert abs(fit.x[0] - float(LARGE.geometry.retracted_length[i])) < 1e-5
    # The design pose in the model's convention: 56.14, -42.49, -32.77 deg (docs/arm.md).
    assert np.degrees(fit.x[1]) == pytest.approx([56.14, -42.49, -32.77][i], abs=0.01)


def test_four_bar_closes_and_reproduces_the_reference_pins():
    pins, _ = _reference("large")
    rocker = np.hypot(*(pins["E1"] - pins["C3"]))
    coupler = np.hypot(*(pins["E1"] - pins["D1"]))
    points = arm.arm_points(jnp.zeros(3), LARGE)
    for k, p in pins.items():  # the reference pose is q = 0; E1 on the assembly branch
        np.testing.assert_allclose(np.asarray(points[k]), p, atol=1e-12, err_msg=k)
    qs = _random_poses(LARGE, 32)
    kin = _kinematics(qs, LARGE)
    pts = kin["points"]
    e1, c3, d1 = (pts[k] for k in ("E1", "C3", "D1"))
    assert np.max(np.abs(np.hypot(*(e1 - c3).T) - rocker)) < 1e-10
    assert np.max(np.abs(np.hypot(*(e1 - d1).T) - coupler)) < 1e-10
    # Bucket cylinder length from the closed points, against the package's l3.
    l3 = np.hypot(*(e1 - pts["C2"]).T)
    np.testing.assert_allclose(kin["lengths"][:, 2], l3, rtol=1e-13)


def test_boom_and_stick_lengths_are_the_triangles_about_their_joints():
    """l(q) = sqrt(a^2 + b^2 - 2ab cos(psi0 + q)) with a, b, psi0 from the pins."""
    pins, _ = _reference("large")
    qs = _random_poses(LARGE, 16)
    lengths = _kinematics(qs, LARGE)["lengths"]
    for i, (joint, base, rod) in enumerate((("A1", "A2", "B1"), ("B3", "B2", "C1"))):
        u, v = pins[base] - pins[joint], pins[rod] - pins[joint]
        a, b = np.hypot(*u), np.hypot(*v)
        psi0 = np.arctan2(u[0] * v[1] - u[1] * v[0], u @ v)
        expect = np.sqrt(a * a + b * b - 2 * a * b * np.cos(psi0 + qs[:, i]))
        np.testing.assert_allclose(lengths[:, i], expect, rtol=1e-13)


def test_moment_arms_are_the_gradient_and_finite_differences():
    qs = _random_poses(LARGE, 8)
    kin = _kinematics(qs, LARGE)
    arms, jac = kin["arms"], kin["jacobian"]
    np.testing.assert_allclose(arms, np.diagonal(jac, axis1=1, axis2=2))
    assert np.max(np.abs(jac * (1 - np.eye(3)))) == 0.0  # each cylinder spans one joint
    h = 1e-6
    for i in range(3):
        e = np.eye(3)[i] * h
        plus = _kinematics(qs + e, LARGE)["lengths"][:, i]
        minus = _kinematics(qs - e, LARGE)["lengths"][:, i]
        np.testing.assert_allclose(arms[:, i], (plus - minus) / (2 * h), rtol=1e-7)


def test_joint_limits_put_the_pistons_at_their_ends():
    lim = arm.joint_limits(LARGE)
    g = LARGE.geometry
    ends = np.stack([np.asarray(arm.piston_positions(lim[:, c], g)) for c in (0, 1)], 1)
    stroke = np.asarray(g.stroke)
    # boom extends with q, stick and bucket retract with q (counter-clockwise positive)
    expect = np.array([[0.0, stroke[0]], [stroke[1], 0.0], [stroke[2], 0.0]])
    np.testing.assert_allclose(ends, expect, atol=1e-12)
    # Boom and stick in closed form: cos(psi0 + q) = (a^2 + b^2 - l^2) / (2ab).
    pins, _ = _reference("large")
    for i, (joint, base, rod) in enumerate((("A1", "A2", "B1"), ("B3", "B2", "C1"))):
        u, v = pins[base] - pins[joint], pins[rod] - pins[joint]
        a, b = np.hypot(*u), np.hypot(*v)
        psi0 = np.arctan2(u[0] * v[1] - u[1] * v[0], u @ v)
        ls = float(g.retracted_length[i]) + np.array([0.0, stroke[i]])
        q = np.sign(psi0) * np.arccos((a * a + b * b - ls**2) / (2 * a * b)) - psi0
        np.testing.assert_allclose(np.sort(q), np.asarray(lim[i]), atol=1e-12)
    # Inverse map: q -> l -> q.
    qs = _random_poses(LARGE, 4)
    for q in qs:
        back = arm.joint_angles_from_lengths(arm.cylinder_lengths(q, LARGE), LARGE)
        np.testing.assert_allclose(np.asarray(back), q, atol=1e-12)


def test_mini_arm_is_design_a_scaled_to_the_shipped_strokes():
    """docs/arm.md: each cylinder's mounting triangle (the bucket's four-bar) is design A's
    scaled by the stroke ratio, so the joint ranges are design A's; the links have the public
    1.5-2 t lengths and the strokes are the shipped axes'."""
    from jaxhydro.plant import load_axis

    np.testing.assert_allclose(
        np.asarray(arm.joint_limits(MINI)), np.asarray(arm.joint_limits(LARGE)), atol=1e-9
    )
    pins, _ = _reference("mini")
    for (a, b), length in zip(
        (("A1", "B3"), ("B3", "C4"), ("C4", "D2")), (2.050, 1.050, 0.567), strict=True
    ):
        assert np.hypot(*(pins[a] - pins[b])) == pytest.approx(length, abs=1e-9)
    for i, axis in enumerate(arm.AXES):
        assert float(MINI.geometry.stroke[i]) == load_axis(axis).stroke


# -- dynamics -------------------------------------------------------------------------------


def test_mass_matrix_is_symmetric_positive_definite_and_dm_minus_2c_skew():
    qs = _random_poses(LARGE, 16)
    qds = RNG.normal(size=(16, 3))
    for q, qd in zip(qs, qds, strict=True):
        out = _dynamics(jnp.asarray(q), jnp.asarray(qd), LARGE)
        M, N = np.asarray(out["M"]), np.asarray(out["N"])
        scale = np.abs(M).max()
        assert np.max(np.abs(M - M.T)) < 1e-12 * scale
        assert np.linalg.eigvalsh(M).min() > 0
        assert np.max(np.abs(N + N.T)) < 1e-10 * scale * np.abs(qd).max()
        assert np.max(np.abs(N)) > 1e-3 * scale * np.abs(qd).max()  # not trivially zero


@pytest.mark.parametrize("name", ["large", "mini"])
def test_mass_matrix_bias_and_gravity_against_newton_euler(name):
    params = {"large": LARGE, "mini": MINI}[name]
    ref = NumpyArm(name)
    qs = _random_poses(params, 8)
    qds = RNG.normal(size=(8, 3))
    for q, qd in zip(qs, qds, strict=True):
        out = jax.tree.map(np.asarray, _dynamics(jnp.asarray(q), jnp.asarray(qd), params))
        M_rnea = np.stack([ref.rnea(q, np.zeros(3), e, gravity=False) for e in np.eye(3)], 1)
        M_crb = ref.crba(q)
        M = out["M"]
        np.testing.assert_allclose(M, M_rnea, rtol=0, atol=1e-9 * np.abs(M_rnea).max())
        np.testing.assert_allclose(M, M_crb, rtol=0, atol=1e-9 * np.abs(M_crb).max())
        b_ref = ref.rnea(q, qd, np.zeros(3))
        np.testing.assert_allclose(out["bias"], b_ref, rtol=0, atol=1e-9 * np.abs(b_ref).max())
        g_ref = ref.gravity_moments(q)
        np.testing.assert_allclose(out["gravity"], g_ref, rtol=0, atol=1e-9 * np.abs(g_ref).max())
        # A tip force through J^T F: the joint torques of its moments about each joint.
        joints, _ = ref.frames(q)
        tip = ref.world(q, ref.pins["D2"], 2)
        F = np.asarray(TIP_FORCE)
        expect = [(tip - p)[0] * F[1] - (tip - p)[1] * F[0] for p in joints]
        np.testing.assert_allclose(out["tip_torques"], expect, rtol=1e-12)


def test_free_swing_conserves_energy():
    """No actuator: M qdd = -C qd - g for 2 s (DOP853, rtol = atol = 1e-11); kinetic plus
    potential energy stays within 1e-9 of the largest kinetic energy reached."""

    def rhs(t, x):
        out = _dynamics(jnp.asarray(x[:3]), jnp.asarray(x[3:]), LARGE)
        return np.concatenate([x[3:], np.asarray(out["free_qdd"])])

    x0 = np.array([0.3, -0.4, 0.5, 0.0, 0.5, -1.0])
    t_eval = np.linspace(0, 2, 41)
    sol = solve_ivp(rhs, (0.0, 2.0), x0, method="DOP853", rtol=1e-11, atol=1e-11, t_eval=t_eval)
    assert sol.success
    outs = [_dynamics(jnp.asarray(x[:3]), jnp.asarray(x[3:]), LARGE) for x in sol.y.T]
    E = np.array([float(o["energy"]) for o in outs])
    T = np.array([float(o["kinetic"]) for o in outs])
    assert T.max() > 1e5  # the arm does swing (J)
    assert np.max(np.abs(E - E[0])) < 1e-9 * T.max()


def test_static_holding_and_the_single_axis_reduction():
    """Cylinder forces balancing gravity through the moment arms hold the arm (qdd = 0); with
    stick and bucket locked, the boom piston accelerates as (F - F_g)/m_r with m_r =
    M_11/(dl/dq)^2 and F_g = g_1/(dl/dq) (the single-axis model's mass and load)."""

    @jax.jit
    def pose_terms(q, forces):
        acc = jax.vmap(lambda F: arm.arm_joint_acceleration(q, jnp.zeros(3), F, jnp.zeros(2), MINI))
        return (
            arm.gravity_torques(q, MINI),
            arm.cylinder_moment_arms(q, MINI.geometry),
            arm.reflected_masses(q, MINI),
            arm.gravity_loads(q, MINI),
            arm.mass_matrix(q, MINI)[0, 0],
            acc(forces),
        )

    for q in _random_poses(MINI, 4):
        q = jnp.asarray(q)
        # qdd is affine in F: its values at F = e_1, e_2, e_3 and 0.
        grav, arms, m_r, load, M11, acc = (np.asarray(x) for x in pose_terms(q, np.eye(4, 3)))
        unit, zero = acc[:3] - acc[3], acc[3]
        hold = grav / arms
        # Lock stick and bucket: the two forces that keep qdd_2 = qdd_3 = 0.
        F1 = 1.3 * hold[0]
        F23 = np.linalg.solve(unit[1:, 1:].T, -(zero + F1 * unit[0])[1:])
        forces = np.array([hold, [F1, *F23], [0, 0, 0], [0, 0, 0]])
        acc = np.asarray(pose_terms(q, forces)[-1])
        assert np.max(np.abs(acc[0])) < 1e-12  # holding
        qdd = acc[1]
        assert np.max(np.abs(qdd[1:])) < 1e-9 * abs(qdd[0])
        piston = arms[0] * qdd[0]  # at rest the piston acceleration is l' qdd_1
        assert m_r[0] == pytest.approx(M11 / arms[0] ** 2, rel=1e-14)
        assert load[0] == pytest.approx(grav[0] / arms[0], rel=1e-14)
        assert piston == pytest.approx((F1 - load[0]) / m_r[0], rel=1e-9)


# -- transformations ------------------------------------------------------------------------


@jax.jit
def _float64_transformations(q, batch, params, ell):
    # vmap over a batch of arms, grad of the potential, grad through the root solve
    def boom_angle(length, geometry):
        return arm.joint_angle_from_length("boom", length, geometry)[0]

    q1, grads = jax.value_and_grad(boom_angle, argnums=(0, 1))(ell, params.geometry)
    return {
        "Ms": jax.vmap(arm.mass_matrix, in_axes=(None, 0))(q, batch),
        "dV": jax.grad(lambda p: arm.potential_energy(q, p))(params).link_mass,
        "com_y": arm.link_com_positions(q, params)[:, 1],
        "q1": q1,
        "dq_dl": grads[0],
        "dq_dg": grads[1],
        "slope": arm.cylinder_moment_arms(jnp.stack([q1, q1, q1]) * jnp.eye(3)[0], params)[0],
    }


@jax.jit
def _float32_outputs(q, qd, p):
    return {
        "mass_matrix": arm.mass_matrix(q, p),
        "bias_forces": arm.bias_forces(q, qd, p),
        "cylinder_lengths": arm.cylinder_lengths(q, p),
        "moment_arms": arm.cylinder_moment_arms(q, p),
        "tip_jacobian": arm.tip_jacobian(q, p),
        "acceleration": arm.arm_joint_acceleration(
            q, qd, jnp.ones(3, q.dtype), jnp.ones(2, q.dtype), p
        ),
        "inverse": arm.joint_angle_from_length("boom", arm.cylinder_lengths(q, p)[0], p)[0],
    }


def test_jit_vmap_grad_and_float32():
    qs = jnp.asarray(_random_poses(MINI, 2))
    batch = jax.tree.map(lambda a, b: jnp.stack([a, b]), LARGE, MINI)
    ell = MINI.geometry.retracted_length[0] + 0.1
    out = _float64_transformations(qs[0], batch, MINI, ell)
    for k, params in enumerate((LARGE, MINI)):
        M = _dynamics(qs[0], jnp.zeros(3), params)["M"]
        np.testing.assert_allclose(np.asarray(out["Ms"][k]), np.asarray(M), rtol=1e-14)
    # dV/dm_k = g y_k (the potential is linear in the masses).
    np.testing.assert_allclose(np.asarray(out["dV"]), 9.80665 * np.asarray(out["com_y"]))
    # The inverse map through the root solve (implicit function theorem): dq/dl = 1/l'(q),
    # and dq/dl_retracted = 0 (the length is absolute).
    assert float(out["dq_dl"]) == pytest.approx(1 / float(out["slope"]), rel=1e-10)
    assert float(out["dq_dg"].retracted_length[0]) == 0.0
    # Moving the rod pin B1 outward by a factor 1 + h: the finite difference of the angle.
    h = 1e-6
    rod = MINI.geometry.boom_cylinder_rod
    bumped = eqx.tree_at(lambda p: p.geometry.boom_cylinder_rod, MINI, rod * (1 + h))
    fd = (float(_float64_transformations(qs[0], batch, bumped, ell)["q1"]) - float(out["q1"])) / h
    ad = float(out["dq_dg"].boom_cylinder_rod @ rod)
    assert ad == pytest.approx(fd, rel=1e-5)
    # float32 in, float32 out
    p32 = jax.tree.map(lambda x: x.astype(jnp.float32), MINI)
    outs = _float32_outputs(qs[1].astype(jnp.float32), jnp.ones(3, jnp.float32), p32)
    for name, value in outs.items():
        assert value.dtype == jnp.float32, name
    assert float(outs["inverse"]) == pytest.approx(float(qs[1][0]), abs=2e-4)
    M = _dynamics(qs[1], jnp.zeros(3), MINI)["M"]
    np.testing.assert_allclose(np.asarray(outs["mass_matrix"]), np.asarray(M), rtol=1e-4)


# -- bad input ------------------------------------------------------------------------------


def _write(tmp_path, data):
    lines = []  # JSON numbers, strings and arrays are TOML values
    for table in ("pins", "parameters"):
        for name, entry in data[table].items():
            lines.append(f"[{table}.{name}]")
            lines += [f"{k} = {json.dumps(v)}" for k, v in entry.items()]
    path = tmp_path / "arm_test.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


def _edited(edit):
    data = _toml("mini")
    edit(data)
    return data


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda d: d["pins"].pop("E1"), "missing pin(s) E1"),
        (lambda d: d["parameters"].pop("stick_stroke"), "missing parameter(s) stick_stroke"),
        (lambda d: d["parameters"]["boom_mass"].update(value=-1.0), "'boom_mass' must be > 0"),
        (
            lambda d: d["parameters"]["bucket_inertia"].update(unit="kg m2"),
            "bucket_inertia has unit",
        ),
        (lambda d: d["parameters"].update(payload={"value": 1.0}), "unknown parameter(s) payload"),
        (lambda d: d["pins"]["B1"].update(value=[0.5, "x"]), "pin 'B1': must be a number"),
        (lambda d: d["pins"]["D1"].update(value=[1.0]), "pin 'D1': must be a list of 2"),
        (lambda d: d["pins"]["E1"].update(value=d["pins"]["C3"]["value"]), "pins C3 and E1"),
        (lambda d: d["parameters"]["bucket_stroke"].update(value=0.9), "bucket: the stroke"),
        (lambda d: d["parameters"]["boom_stroke"].update(value=0.1), "piston at 0.2265"),
    ],
)
def test_bad_arm_files_name_the_field(tmp_path, edit, message):
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")) as err:
        arm.load_arm(_write(tmp_path, _edited(edit)))
    assert "arm_test.toml" in str(err.value)


@pytest.mark.parametrize("name", arm.ARMS)
def test_every_shipped_value_has_unit_tag_and_source(name):
    params, provenance = arm.arm_provenance(name)
    assert set(provenance) == set(arm.PIN_NAMES) | set(arm.PARAMETER_UNITS)
    for field, entry in provenance.items():
        assert entry["tag"] in ("S", "C", "E"), field
        assert len(entry["source"]) > 10, field
        expected = "m" if field in arm.PIN_NAMES else arm.PARAMETER_UNITS[field][0]
        assert entry["unit"] == expected, field
    if name == "large":  # the published values (docs/arm.md)
        np.testing.assert_array_equal(np.asarray(params.link_mass), [7226.51, 3327.88, 5119.51])
        np.testing.assert_array_equal(np.asarray(params.link_inertia), [22079.0, 3745.7, 3257.0])
        np.testing.assert_array_equal(np.asarray(params.geometry.stroke), [1.3, 1.5, 1.0])


def test_bad_poses_and_lengths_name_the_axis_and_value():
    with pytest.raises(ValueError, match=r"bucket four-bar cannot close at q3 = 1\.39626"):
        arm.cylinder_lengths(jnp.array([0.0, 0.0, np.radians(80.0)]), LARGE)
    assert float(arm.linkage_margin(jnp.array([0.0, 0.0, np.radians(80.0)]), LARGE)) < 0
    with pytest.raises(ValueError, match=r"stick joint angle 0\.9 rad .* outside its stroke"):
        arm.check_pose(jnp.array([0.0, 0.9, 0.0]), MINI)
    flags = arm.within_strokes(jnp.array([0.0, 0.9, np.radians(80.0)]), LARGE)
    assert np.asarray(flags).tolist() == [True, False, False]
    long = MINI.geometry.retracted_length + jnp.array([0.1, 0.5, 0.1])
    with pytest.raises(ValueError, match=r"stick cylinder length 1\.26389 m is outside its stroke"):
        arm.joint_angles_from_lengths(long, MINI)
    q, ok = jax.jit(lambda x: arm.joint_angle_from_length("stick", x, MINI))(long[1] + 1.0)
    assert not bool(ok) and np.isfinite(float(q))
    with pytest.raises(ValueError, match="unknown axis 'swing'"):
        arm.axis_cylinder_length("swing", 0.0, MINI)
    with pytest.raises(ValueError, match=r"'link_mass' must be > 0 .*\(stick\)"):
        arm.ArmParams(
            geometry=MINI.geometry,
            link_mass=jnp.array([1.0, -2.0, 3.0]),
            link_com=MINI.link_com,
            link_inertia=MINI.link_inertia,
            gravity=MINI.gravity,
        )
    with pytest.raises(ValueError, match=r"'link_com' must have trailing shape \(3, 2\)"):
        arm.ArmParams(
            geometry=MINI.geometry,
            link_mass=MINI.link_mass,
            link_com=MINI.link_com[:, 0],
            link_inertia=MINI.link_inertia,
            gravity=MINI.gravity,
        )
    with pytest.raises(ValueError, match="neither a shipped arm"):
        arm.load_arm("huge")

"""Bucket-tip paths: the arm's inverse kinematics in closed form, smooth tip paths through
waypoints, and the three piston references that make the arm follow one (docs/arm.md, "Tip
paths").

A tip pose is the position ``(x, y)`` [m] of the bucket's cutting edge D2 in the world frame
(x forward, y up) and the *tip angle* ``phi`` [rad]: the angle of the bucket's pin-to-tip line
C4 -> D2 from the world x-axis, counter-clockwise positive (``phi = -pi/2``: the tip straight
below the bucket pin). The bucket frame's absolute angle is ``q1 + q2 + q3 = phi - beta_t``,
``beta_t`` the angle of D2 in the bucket frame, so that ``phi`` does not depend on the
reference pose in which the parameter file gives its pins.

Inverse kinematics (:func:`tip_inverse_kinematics`): the wrist point (the bucket pin C4) is
``C4 = D2 - |C4 D2| (cos phi, sin phi)``; with ``a`` = A1 -> B3 in the boom frame, ``b`` =
B3 -> C4 in the stick frame and ``d = C4 - A1``, the law of cosines gives the angle between
the boom's and the stick's link vectors, ``cos gamma = (|d|^2 - |a|^2 - |b|^2) / (2 |a| |b|)``,
on the elbow branch ``sign(sin gamma)`` of the reference pose (the one the stick's joint
limits allow: :func:`check_tip_path` refuses an arm whose stick range leaves it), and

    q2 = gamma - beta_b + beta_a,    q1 = atan2(d) - atan2(a + R(q2) b),
    q3 = phi - beta_t - q1 - q2

(``beta_a``, ``beta_b``: the angles of ``a`` and ``b`` in their frames; every angle wrapped to
``(-pi, pi]``). A :class:`TipPath` moves rest-to-rest between timed waypoints ``(t_i, x_i,
y_i, phi_i)`` along straight lines in ``(x, y, phi)``, with the profiles of
:class:`~jaxhydro.loop.PointToPointReference`; a :class:`TipPathReference` is one cylinder's
piston position along it, ``y_d(t) = l_i(q_i(t)) - l_retracted,i`` with ``q(t)`` the inverse
kinematics of the path, and its derivatives up to the third, exact (nested ``jax.jvp`` and the
chain rule). :func:`check_tip_path` refuses a path the arm cannot follow.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from .._util import all_concrete as _all_concrete
from .._util import float_array as _float_array
from ..loop._references import PROFILES, AbstractReference, _profile
from ._kinematics import _geometry, axis_cylinder_length, joint_limits, linkage_margin, rotate
from ._params import AXES, ArmGeometry, ArmParams

_SAMPLES = 200  # times inside each segment at which check_tip_path checks a path


def _angle(v):
    return jnp.arctan2(v[1], v[0])


def _wrap(x):
    # x wrapped to (-pi, pi]; derivative 1
    return jnp.arctan2(jnp.sin(x), jnp.cos(x))


def _norm(v):
    return jnp.sqrt(v[0] * v[0] + v[1] * v[1])


def _elbow_cosine(wrist, g: ArmGeometry):
    # cos gamma of the boom/stick triangle whose third side is A1 -> wrist (module docstring)
    d = wrist - g.base_pin
    la, lb = _norm(g.stick_pin), _norm(g.bucket_pin)
    return (d[0] * d[0] + d[1] * d[1] - la * la - lb * lb) / (2 * la * lb)


def _branch(g: ArmGeometry):
    # +1 or -1: the sign of sin(gamma) in the reference pose, gamma = beta_b - beta_a
    s = jnp.sin(_angle(g.bucket_pin) - _angle(g.stick_pin))
    return jnp.where(s >= 0, 1.0, -1.0).astype(s.dtype)


def wrist_position(
    tip: Float[ArrayLike, "2"], angle: ArrayLike, geometry: ArmGeometry | ArmParams
) -> Float[Array, "2"]:
    """The bucket pin C4 [m] of the tip pose ``tip = (x, y)`` [m], tip angle ``angle`` [rad]
    (module docstring): ``C4 = tip - |C4 D2| (cos angle, sin angle)``."""
    g = _geometry(geometry)
    tip, angle = jnp.asarray(tip), jnp.asarray(angle)
    r = _norm(g.bucket_tip)
    return tip - r * jnp.stack([jnp.cos(angle), jnp.sin(angle)])


def tip_angle(q: Float[ArrayLike, "3"], geometry: ArmGeometry | ArmParams) -> Float[Array, ""]:
    """The tip angle [rad] at pose ``q``: the angle of the bucket's pin-to-tip line C4 -> D2
    from the world x-axis, ``q1 + q2 + q3 + beta_t`` (``beta_t``: the angle of D2 in the
    bucket frame), not wrapped."""
    g = _geometry(geometry)
    return jnp.sum(jnp.asarray(q)) + _angle(g.bucket_tip)


def tip_inverse_kinematics(
    tip: Float[ArrayLike, "2"], angle: ArrayLike, geometry: ArmGeometry | ArmParams
) -> Float[Array, "3"]:
    """Joint angles ``q`` [rad] that put the bucket tip at ``tip = (x, y)`` [m] with tip angle
    ``angle`` [rad] (module docstring: wrist point, law of cosines on the boom/stick
    triangle, elbow branch of the reference pose; each angle in ``(-pi, pi]``).

    Closed form, pure JAX and differentiable: ``jax.jvp`` gives the joint rates of a tip
    motion. No check: a wrist point out of the boom/stick triangle's reach gives the arm
    stretched or folded towards it (``|cos gamma|`` clipped to 1), and the joint limits are not
    looked at; :func:`check_tip_path` raises for both.
    """
    g = _geometry(geometry)
    wrist = wrist_position(tip, angle, g)
    c = _elbow_cosine(wrist, g)
    s2 = 1.0 - c * c
    inside = s2 > 0
    s = jnp.where(inside, jnp.sqrt(jnp.where(inside, s2, 1.0)), 0.0)
    gamma = jnp.arctan2(_branch(g) * s, jnp.clip(c, -1.0, 1.0))
    q2 = _wrap(gamma - _angle(g.bucket_pin) + _angle(g.stick_pin))
    elbow = g.stick_pin + rotate(q2, g.bucket_pin)  # A1 -> C4 in the boom frame
    q1 = _wrap(_angle(wrist - g.base_pin) - _angle(elbow))
    q3 = _wrap(jnp.asarray(angle) - _angle(g.bucket_tip) - q1 - q2)
    return jnp.stack([q1, q2, q3])


class TipPath(eqx.Module):
    """A bucket-tip path: rest-to-rest moves between timed waypoints of the tip pose.

    Waypoint ``i`` is the tip at ``(x[i], y[i])`` [m] with tip angle ``angle[i]`` [rad]
    (module docstring) at time ``times[i]`` [s]. Between ``times[k]`` and ``times[k+1]`` the
    pose ``p = (x, y, angle)`` moves along the straight line from waypoint k to k+1 with the
    rest-to-rest shape s(tau) of :class:`~jaxhydro.loop.PointToPointReference`
    (``"minimum_jerk"``, C2, or ``"septic"``, C3), tau = (t - t_k) / (t_{k+1} - t_k):

        p(t) = p_0 + sum_k (p_{k+1} - p_k) s((t - t_k) / (t_{k+1} - t_k)),

    at rest at every waypoint, at waypoint 0 before ``times[0]`` and at the last one after
    ``times[-1]``; a waypoint repeated at a later time is a dwell. One waypoint: the tip
    rests there. ``labels`` optionally names the n - 1 segments (the phases of a dig cycle,
    :func:`dig_cycle_path`); :func:`check_tip_path` quotes them.

    ``ValueError`` naming the field for fields of different shapes or not of shape (n,),
    non-finite values, times that do not increase strictly, an unknown profile, or labels not
    one per segment. Whether the
    arm can follow the path: :func:`check_tip_path` (:class:`TipPathReference` calls it).
    """

    times: Float[Array, " n"]  # waypoint times, strictly increasing [s]
    x: Float[Array, " n"]  # tip positions, forward [m]
    y: Float[Array, " n"]  # tip positions, up [m]
    angle: Float[Array, " n"]  # tip angles of the pin-to-tip line C4 -> D2 [rad]
    profile: str = eqx.field(static=True, default="minimum_jerk")
    labels: tuple[str, ...] = eqx.field(static=True, default=())  # segment names (or none)

    def __init__(self, times, x, y, angle, profile: str = "minimum_jerk", labels=()):
        self.times = _float_array(times)
        self.x = _float_array(x)
        self.y = _float_array(y)
        self.angle = _float_array(angle)
        self.profile = profile
        self.labels = tuple(labels)

    def __check_init__(self):
        if self.profile not in PROFILES:
            raise ValueError(f"TipPath.profile: unknown {self.profile!r}; choose from {PROFILES}")
        shape = np.shape(self.times)
        if len(shape) != 1 or shape[0] < 1:
            raise ValueError(f"TipPath.times: must have shape (n,) with n >= 1, got {shape}")
        for name in ("x", "y", "angle"):
            if np.shape(getattr(self, name)) != shape:
                raise ValueError(
                    f"TipPath.{name}: must have the shape of times {shape}, got "
                    f"{np.shape(getattr(self, name))}"
                )
        if self.labels and len(self.labels) != shape[0] - 1:
            raise ValueError(
                f"TipPath.labels: {len(self.labels)} labels for {shape[0] - 1} segments"
            )
        if not _all_concrete(self.times, self.x, self.y, self.angle):
            return
        for name in ("times", "x", "y", "angle"):
            v = np.asarray(getattr(self, name), dtype=float)
            if not np.all(np.isfinite(v)):
                i = int(np.argmin(np.isfinite(v)))
                raise ValueError(f"TipPath.{name}: must be finite, got {v[i]} at waypoint {i}")
        t = np.asarray(self.times, dtype=float)
        step = np.diff(t)
        if np.any(step <= 0):
            k = int(np.argmax(step <= 0))
            raise ValueError(
                f"TipPath.times: must increase strictly, got times[{k + 1}] = {t[k + 1]:g} s "
                f"after times[{k}] = {t[k]:g} s"
            )

    @property
    def waypoints(self) -> Float[Array, "n 3"]:
        """The waypoints' poses ``(x, y, angle)`` [m, m, rad], one row each."""
        return jnp.stack([self.x, self.y, self.angle], axis=-1)

    def __call__(self, t: ArrayLike) -> tuple[Array, Array, Array, Array]:
        """``(p, p', p'', p''')`` at time ``t`` [s]: the pose ``p = (x, y, angle)`` [m, m,
        rad] and its first three time derivatives (per second, s^2, s^3), each of shape (3,),
        analytic (at a waypoint the minimum-jerk profile's jerk is 0, as
        :class:`~jaxhydro.loop.PointToPointReference` has it)."""
        t = jnp.asarray(t, self.times.dtype)
        w = self.waypoints
        dur = self.times[1:] - self.times[:-1]
        s, s1, s2, s3 = _profile((t - self.times[:-1]) / dur, self.profile)
        dw = w[1:] - w[:-1]  # (m, 3)
        p = w[0] + jnp.sum(dw * s[:, None], axis=0)
        v = jnp.sum(dw * (s1 / dur)[:, None], axis=0)
        a = jnp.sum(dw * (s2 / dur**2)[:, None], axis=0)
        j = jnp.sum(dw * (s3 / dur**3)[:, None], axis=0)
        return p, v, a, j


def _joint_angles(pose, g):
    return tip_inverse_kinematics(pose[:2], pose[2], g)


def _derivatives3(f, x):
    """``(f, f', f'', f''')`` at the scalar ``x`` (``f`` may return an array): nested
    ``jax.jvp``, exact."""
    one = jnp.ones((), x.dtype)

    def f1(h):  # (f, f')
        return jax.jvp(f, (h,), (one,))

    def f2(h):  # ((f, f'), (f', f''))
        return jax.jvp(f1, (h,), (one,))

    ((y0, y1), (_, y2)), (_, (_, y3)) = jax.jvp(f2, (x,), (one,))
    return y0, y1, y2, y3


def tip_path_joint_angles(
    path: TipPath, geometry: ArmGeometry | ArmParams, t: ArrayLike
) -> tuple[Array, Array, Array, Array]:
    """``(q, q', q'', q''')`` [rad, rad/s, rad/s^2, rad/s^3] at time ``t`` [s]: the joint
    angles of the path (:func:`tip_inverse_kinematics`) and their time derivatives, each of
    shape (3,). No check (:func:`check_tip_path`).

    Exact: nested ``jax.jvp`` in ``h`` of ``q(P(h))`` at ``h = 0``, ``P(h) = p + p' h +
    p'' h^2/2 + p''' h^3/6`` the path's cubic Taylor polynomial at ``t`` (its derivatives up
    to the third are the path's, so those of the composite are ``q``'s)."""
    g = _geometry(geometry)
    p, v, a, j = path(t)

    def along(h):
        return _joint_angles(p + h * (v + h * (0.5 * a + h * (j / 6.0))), g)

    return _derivatives3(along, jnp.zeros((), p.dtype))


def _axis_index(axis: int | str) -> int:
    if isinstance(axis, str):
        if axis not in AXES:
            raise ValueError(f"TipPathReference.axis: unknown axis {axis!r}; choose from {AXES}")
        return AXES.index(axis)
    if isinstance(axis, bool) or not isinstance(axis, (int, np.integer)) or not 0 <= axis < 3:
        raise ValueError(f"TipPathReference.axis: must be 0, 1, 2 or one of {AXES}, got {axis!r}")
    return int(axis)


class TipPathReference(AbstractReference):
    """One cylinder's piston reference along a bucket-tip path.

    ``y_d(t) = l_i(q_i(t)) - l_retracted,i`` [m], ``q(t)`` the inverse kinematics
    (:func:`tip_inverse_kinematics`) of the path's pose at ``t``, ``l_i`` the cylinder's
    length (:func:`~jaxhydro.arm.axis_cylinder_length`, a function of its own joint only),
    and its first three time derivatives [m/s, m/s^2, m/s^3], exact: those of ``q_i``
    (:func:`tip_path_joint_angles`) and of ``l_i`` by nested ``jax.jvp``, composed by the chain
    rule (Faa di Bruno) ``y' = l' q'``, ``y'' = l'' q'^2 + l' q''``, ``y''' = l''' q'^3 +
    3 l'' q' q'' + l' q'''``. What :func:`~jaxhydro.arm.simulate_arm` takes for one axis.
    :func:`tip_path_references` gives all three.

    ``axis``: 0, 1, 2 or ``"boom"``, ``"stick"``, ``"bucket"``. For concrete values the path
    is checked against the arm (:func:`check_tip_path`): ``ValueError`` naming the waypoint or
    the time, the pose and the condition that fails.
    """

    path: TipPath  # the tip path
    geometry: ArmGeometry  # the arm it drives
    axis: int = eqx.field(static=True)  # 0: boom, 1: stick, 2: bucket

    def __init__(self, path: TipPath, arm: ArmGeometry | ArmParams, axis: int | str):
        self.path = path
        self.geometry = _geometry(arm)
        self.axis = _axis_index(axis)

    def __check_init__(self):
        leaves = [x for x in jax.tree.leaves((self.path, self.geometry)) if eqx.is_array(x)]
        if _all_concrete(*leaves):
            check_tip_path(self.path, self.geometry)

    def __call__(self, t):
        g, i = self.geometry, self.axis
        name = AXES[i]
        q, q1, q2, q3 = (x[i] for x in tip_path_joint_angles(self.path, g, t))
        # each cylinder depends on its own joint only: Faa di Bruno on y = l_i(q_i(t))
        length, l1, l2, l3 = _derivatives3(lambda x: axis_cylinder_length(name, x, g), q)
        return (
            length - g.retracted_length[i],
            l1 * q1,
            l2 * q1 * q1 + l1 * q2,
            l3 * q1 * q1 * q1 + 3.0 * l2 * q1 * q2 + l1 * q3,
        )


def tip_path_references(
    path: TipPath, arm: ArmGeometry | ArmParams
) -> tuple[TipPathReference, TipPathReference, TipPathReference]:
    """The boom's, stick's and bucket's piston references along ``path``
    (:class:`TipPathReference`), for :func:`~jaxhydro.arm.simulate_arm`'s ``references``.

    For concrete values ``ValueError`` as :func:`check_tip_path` (each reference checks the
    path when it is built); inside ``jit`` nothing is checked."""
    return tuple(TipPathReference(path, arm, i) for i in range(3))


@eqx.filter_jit
def _poses_status(poses, g: ArmGeometry):
    # per pose (rows (x, y, angle)): wrist distance from A1, q, piston positions, four-bar margin
    def one(pose):
        q = _joint_angles(pose, g)
        wrist = wrist_position(pose[:2], pose[2], g)
        y = jnp.stack([axis_cylinder_length(a, q[i], g) for i, a in enumerate(AXES)])
        return _norm(wrist - g.base_pin), q, y - g.retracted_length, linkage_margin(q, g)

    return jax.vmap(one)(poses)


@eqx.filter_jit
def _stick_range_branches(g: ArmGeometry, limits):
    q2 = jnp.linspace(limits[1, 0], limits[1, 1], 257)
    return jnp.sin(q2 + _angle(g.bucket_pin) - _angle(g.stick_pin)) * _branch(g)


def _fmt_pose(p) -> str:
    return f"(x={p[0]:.6g} m, y={p[1]:.6g} m, angle={p[2]:.6g} rad)"


def _failure(reach, q, y, margin, lo, hi, limits, stroke, tol):
    """What fails at one pose (None: nothing), in the order reach, boom, stick, four-bar,
    bucket."""
    if not lo - tol <= reach <= hi + tol:
        return (
            f"out of reach: its bucket pin C4 lies {reach:.6g} m from the boom pin A1, the boom "
            f"and stick reach [{lo:.6g}, {hi:.6g}] m"
        )
    for i, axis in enumerate(AXES):
        if axis == "bucket" and not margin > 0:
            return f"the bucket four-bar cannot close (margin {margin:.3g})"
        if not limits[i, 0] - tol <= q[i] <= limits[i, 1] + tol:
            return (
                f"beyond the {axis}'s stroke: joint angle {q[i]:.6g} rad outside its limits "
                f"[{limits[i, 0]:.6g}, {limits[i, 1]:.6g}] rad (piston at {y[i]:.6g} m, stroke "
                f"[0, {stroke[i]:.6g}] m)"
            )
    return None


def check_tip_path(
    path: TipPath,
    arm: ArmGeometry | ArmParams,
    samples: int = _SAMPLES,
    tol: float = 1e-9,
) -> None:
    """``ValueError`` unless the arm can follow ``path`` (concrete values only).

    Checked at every waypoint and at ``samples`` times inside each segment (equally spaced,
    so that a straight segment through a region the arm cannot reach is refused): the wrist
    point C4 within the boom/stick triangle's reach ``[| |a| - |b| |, |a| + |b|]`` [m], each
    joint angle of :func:`tip_inverse_kinematics` within :func:`~jaxhydro.arm.joint_limits`
    (the strokes), the bucket four-bar closing (:func:`~jaxhydro.arm.linkage_margin` > 0);
    tolerance ``tol`` [m, rad]. The message names the waypoint (or the time and the two
    waypoints around it) with the segment's label if the path has labels, the pose and the
    condition that fails. Also ``ValueError`` naming
    the arm when its stick's joint range passes a stretched or folded boom/stick (the elbow
    branch would not be one), and for a traced path or arm.
    """
    g = _geometry(arm)
    leaves = [x for x in jax.tree.leaves((path, g)) if eqx.is_array(x)]
    if not _all_concrete(*leaves):
        raise ValueError("check_tip_path: needs concrete values (call it outside jit)")
    if not isinstance(samples, (int, np.integer)) or samples < 0:
        raise ValueError(f"check_tip_path: samples must be an integer >= 0, got {samples!r}")
    limits = np.asarray(joint_limits(g))
    if not np.all(np.asarray(_stick_range_branches(g, jnp.asarray(limits))) > 0):
        raise ValueError(
            "tip path: the arm's stick joint range "
            f"[{limits[1, 0]:.6g}, {limits[1, 1]:.6g}] rad passes a stretched or folded "
            "boom/stick, so its elbow branch is not one; tip paths need a single branch"
        )
    la, lb = float(_norm(g.stick_pin)), float(_norm(g.bucket_pin))
    lo, hi = abs(la - lb), la + lb
    stroke = np.asarray(g.stroke)
    times = np.asarray(path.times, dtype=float)
    poses = [np.asarray(path.waypoints)]
    names = [f", {label!r}" for label in path.labels] or [""] * (times.shape[0] - 1)
    where = [f"waypoint {i}" for i in range(times.shape[0])]
    if path.labels:  # waypoint i ends segment i - 1
        where = [f"waypoint 0 (start of {path.labels[0]!r})"] + [
            f"waypoint {i + 1} (end of {label!r})" for i, label in enumerate(path.labels)
        ]
    if samples and times.shape[0] > 1:
        tau = (np.arange(samples) + 1.0) / (samples + 1.0)
        ts = (times[:-1, None] + np.diff(times)[:, None] * tau[None, :]).reshape(-1)
        ts_j = jnp.asarray(ts, path.times.dtype)
        poses.append(np.asarray(jax.vmap(lambda t: path(t)[0])(ts_j)))
        where += [
            f"t = {t:.6g} s (between waypoints {k} and {k + 1}{names[k]})"
            for k, t in zip(np.repeat(np.arange(times.shape[0] - 1), samples), ts, strict=True)
        ]
    pose = np.concatenate(poses)
    reach, q, y, margin = (
        np.asarray(v) for v in _poses_status(jnp.asarray(pose, path.times.dtype), g)
    )
    for n in range(pose.shape[0]):
        why = _failure(reach[n], q[n], y[n], margin[n], lo, hi, limits, stroke, tol)
        if why is not None:
            raise ValueError(f"tip path: {where[n]} at {_fmt_pose(pose[n])}: {why}")


DIG_CYCLE_PHASES = ("approach", "penetrate", "drag", "curl", "lift", "dump", "return")

# The dig cycle's rest poses on the mini arm (E): (x [m], y [m], tip angle [rad]), ground at
# y = 0 (the shipped arms' frame). Start above the ground in front, meet it, penetrate 0.25 m
# and drag 0.7 m towards the machine with the teeth pointing down and back, curl the bucket
# closed, lift it, open it over the dump point and return. Every pose and every segment lies
# inside the mini arm's workspace with at least 0.09 rad to each joint limit.
_DIG_CYCLE_POSES = (
    (2.6, 0.6, -1.2),  # start (and end)
    (2.7, 0.0, -1.4),  # on the ground (end of approach)
    (2.55, -0.25, -1.6),  # bottom of the cut (end of penetrate)
    (1.85, -0.3, -2.0),  # end of drag
    (1.8, -0.15, -2.6),  # bucket curled
    (1.9, 0.7, -2.2),  # lifted
    (2.6, 0.9, -1.0),  # bucket opened (dumped)
    (2.6, 0.6, -1.2),  # back at the start
)
_MINI_REACH = 3.1  # |A1 B3| + |B3 C4| of the mini arm [m]: the poses' length scale
# Phase durations [s] (E): on the mini arm no piston's peak speed exceeds 0.11 m/s (boom), 0.10
# m/s (stick), 0.09 m/s (bucket), about 55 % of the shipped axes' no-load speeds at +-10 V as
# for the single-axis digging cycle (DIGGING_CYCLES in jaxhydro/loop/_digging.py).
DIG_CYCLE_DURATIONS = (1.5, 1.0, 2.5, 2.5, 2.0, 3.5, 2.0)


def dig_cycle_path(
    arm: ArmGeometry | ArmParams,
    *,
    ground: float = 0.0,
    durations=DIG_CYCLE_DURATIONS,
    start_time: float = 0.0,
    profile: str = "minimum_jerk",
) -> TipPath:
    """A digging cycle of the bucket tip: the phases :data:`DIG_CYCLE_PHASES` (approach,
    penetrate, drag, curl, lift, dump, return), rest-to-rest between eight poses (E) laid out
    for the mini arm (ground at ``y = 0``: above the ground in front, 0.25 m into it, a 0.7 m
    drag towards the machine, the bucket curled, lifted, opened over the dump point, back),
    their x and y scaled by the arm's boom-and-stick reach ``|A1 B3| + |B3 C4|`` over the mini
    arm's 3.1 m, y shifted by ``ground`` [m].

    ``durations`` [s]: one per phase (default :data:`DIG_CYCLE_DURATIONS`), the first move
    starting at ``start_time`` [s]; ``profile`` as :class:`TipPath`. The path is checked
    against the arm (:func:`check_tip_path`): ``ValueError`` naming the phase and the pose that
    the arm cannot reach (e.g. another arm of another shape), or ``durations`` of the wrong
    length.
    """
    g = _geometry(arm)
    durations = np.asarray(durations, dtype=float)
    if durations.shape != (len(DIG_CYCLE_PHASES),):
        raise ValueError(
            f"dig_cycle_path: durations must hold one per phase {DIG_CYCLE_PHASES}, got "
            f"shape {durations.shape}"
        )
    dtype = jnp.result_type(g.stroke)
    scale = (_norm(g.stick_pin) + _norm(g.bucket_pin)) / _MINI_REACH
    poses = jnp.asarray(_DIG_CYCLE_POSES, dtype)
    times = start_time + np.concatenate([[0.0], np.cumsum(durations)])
    path = TipPath(
        jnp.asarray(times, dtype),
        scale * poses[:, 0],
        scale * poses[:, 1] + ground,
        poses[:, 2],
        profile=profile,
        labels=DIG_CYCLE_PHASES,
    )
    if _all_concrete(*(x for x in jax.tree.leaves(g) if eqx.is_array(x))):
        check_tip_path(path, g)
    return path


__all__ = [
    "DIG_CYCLE_DURATIONS",
    "DIG_CYCLE_PHASES",
    "TipPath",
    "TipPathReference",
    "check_tip_path",
    "dig_cycle_path",
    "tip_angle",
    "tip_inverse_kinematics",
    "tip_path_joint_angles",
    "tip_path_references",
    "wrist_position",
]

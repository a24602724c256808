"""Kinematics of the arm: pin positions, the bucket four-bar, cylinder lengths and moment arms,
joint limits from the strokes and the inverse map from cylinder length to joint angle.

All functions take one pose ``q = (q1, q2, q3)`` [rad] (relative joint angles, zero in the
reference pose; :mod:`jaxhydro.arm._params`) and one arm; ``jax.vmap`` maps them over poses or
arms. They are pure JAX, differentiable, and keep the dtype of their inputs.

Cylinder lengths (docs/arm.md, "Cylinders"):

- boom: ``l1 = |A1 + R(q1) B1 - A2|`` (A2 on the chassis, B1 on the boom);
- stick: ``l2 = |B3 + R(q2) C1 - B2|`` in the boom frame (B2 on the boom, C1 on the stick);
- bucket: ``l3 = |E1(q3) - C2|`` in the stick frame, with the rod end E1 of the four-bar
  C3-E1-D1-C4 in closed form, the intersection of the circle of radius ``|C3 E1|`` about C3
  with the circle of radius ``|E1 D1|`` about ``D1(q3) = C4 + R(q3) D1``, on the assembly
  branch of the reference pose.

Each length depends on its own joint only, so the Jacobian ``dl/dq`` is diagonal: its
diagonal, the moment arms ``dl_i/dq_i`` [m/rad], is :func:`cylinder_moment_arms`.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float

from .._util import all_concrete as _all_concrete
from ._params import AXES, ArmGeometry, ArmParams

_GRID = 721  # samples of [-pi, pi] (0.5 deg) that bracket the inverse map's root
_CENTRE = _GRID // 2  # the grid's sample at q = 0


def _dtype(*xs):
    return jnp.result_type(*(jnp.asarray(x) for x in xs))


def _geometry(arm: ArmGeometry | ArmParams) -> ArmGeometry:
    return arm.geometry if isinstance(arm, ArmParams) else arm


def rotate(theta: ArrayLike, p: Float[ArrayLike, "2"]) -> Float[Array, "2"]:
    """``R(theta) p``: the point ``p`` [m] rotated counter-clockwise by ``theta`` [rad]."""
    c, s = jnp.cos(theta), jnp.sin(theta)
    return jnp.stack([c * p[0] - s * p[1], s * p[0] + c * p[1]])


def link_angles(q: Float[ArrayLike, "3"]) -> Float[Array, "3"]:
    """Absolute angles of the boom, stick and bucket frames [rad]: ``cumsum(q)``."""
    return jnp.cumsum(jnp.asarray(q))


def four_bar(
    q3: ArrayLike, geometry: ArmGeometry | ArmParams
) -> tuple[Float[Array, "2"], Float[Array, "2"], Float[Array, ""]]:
    """The bucket linkage at bucket angle ``q3`` [rad], in the stick frame.

    Returns ``(E1, D1, margin)``: the rocker/coupler/cylinder pin E1 and the coupler pin D1
    [m], and the closure margin ``h^2 / r^2`` [1], where ``h`` is the distance of E1 from the
    line C3-D1 and ``r = |C3 E1|``: the circles about C3 (radius r) and about D1 (radius
    c = |E1 D1|) at distance d intersect iff ``|r - c| <= d <= r + c``, i.e. margin >= 0.
    With ``a = (r^2 - c^2 + d^2) / (2 d)`` along the unit vector u from C3 to D1,
    ``E1 = C3 + a u + branch h n`` (n: u turned by +90 deg, ``h = sqrt(r^2 - a^2)``).

    A pose whose linkage cannot close (margin < 0) returns E1 at ``h = 0`` (finite, with
    finite gradients) and a negative margin: the run-time flag. :func:`cylinder_lengths`
    raises for such a concrete pose.
    """
    g = _geometry(geometry)
    d1 = g.bucket_pin + rotate(q3, g.coupler_pin)
    v = d1 - g.rocker_pin
    d2 = v[0] * v[0] + v[1] * v[1]
    d = jnp.sqrt(d2)
    r, c = g.rocker_length, g.coupler_length
    a = (r * r - c * c + d2) / (2 * d)
    h2 = r * r - a * a
    closes = h2 > 0
    h = jnp.where(closes, jnp.sqrt(jnp.where(closes, h2, 1.0)), 0.0)
    n = jnp.stack([-v[1], v[0]])
    e1 = g.rocker_pin + (a / d) * v + (g.linkage_branch * h / d) * n
    return e1, d1, h2 / (r * r)


def arm_points(
    q: Float[ArrayLike, "3"], geometry: ArmGeometry | ArmParams
) -> dict[str, Float[Array, "2"]]:
    """Every pin of the arm (``A1`` ... ``E1``, :data:`~jaxhydro.arm.PIN_NAMES`) in the world
    frame at pose ``q`` [m]. Point P of link k: ``J_k + R(theta_k) P_k`` (``J_k`` its joint pin,
    ``theta_k = q1 + ... + qk``)."""
    g = _geometry(geometry)
    th = link_angles(q)
    a1 = g.base_pin
    b3 = a1 + rotate(th[0], g.stick_pin)
    c4 = b3 + rotate(th[1], g.bucket_pin)
    e1_stick, _, _ = four_bar(jnp.asarray(q)[2], g)
    return {
        "A1": a1,
        "A2": g.boom_cylinder_base,
        "B1": a1 + rotate(th[0], g.boom_cylinder_rod),
        "B2": a1 + rotate(th[0], g.stick_cylinder_base),
        "B3": b3,
        "C1": b3 + rotate(th[1], g.stick_cylinder_rod),
        "C2": b3 + rotate(th[1], g.bucket_cylinder_base),
        "C3": b3 + rotate(th[1], g.rocker_pin),
        "C4": c4,
        "E1": b3 + rotate(th[1], e1_stick),
        "D1": c4 + rotate(th[2], g.coupler_pin),
        "D2": c4 + rotate(th[2], g.bucket_tip),
    }


def joint_positions(
    q: Float[ArrayLike, "3"], geometry: ArmGeometry | ArmParams
) -> Float[Array, "4 2"]:
    """World positions of the joints A1, B3, C4 and of the bucket tip D2 at pose ``q`` [m]."""
    g = _geometry(geometry)
    th = link_angles(q)
    b3 = g.base_pin + rotate(th[0], g.stick_pin)
    c4 = b3 + rotate(th[1], g.bucket_pin)
    d2 = c4 + rotate(th[2], g.bucket_tip)
    return jnp.stack([g.base_pin, b3, c4, d2])


def tip_position(q: Float[ArrayLike, "3"], geometry: ArmGeometry | ArmParams) -> Float[Array, "2"]:
    """World position of the bucket's cutting edge D2 at pose ``q`` [m]."""
    return joint_positions(q, geometry)[3]


def tip_jacobian(
    q: Float[ArrayLike, "3"], geometry: ArmGeometry | ArmParams
) -> Float[Array, "2 3"]:
    """``d(tip)/dq`` [m/rad] at pose ``q`` (``jax.jacfwd`` of :func:`tip_position`)."""
    return jax.jacfwd(tip_position)(jnp.asarray(q), geometry)


def tip_force_torques(
    q: Float[ArrayLike, "3"], force: Float[ArrayLike, "2"], geometry: ArmGeometry | ArmParams
) -> Float[Array, "3"]:
    """Joint torques ``J_tip^T F`` [N m] of a force ``F = (F_x, F_y)`` [N] acting on the bucket
    at its cutting edge (e.g. the soil's reaction), world frame."""
    return tip_jacobian(q, geometry).T @ jnp.asarray(force)


def _norm(v):
    return jnp.sqrt(v[0] * v[0] + v[1] * v[1])


def axis_cylinder_length(
    axis: str, q_axis: ArrayLike, geometry: ArmGeometry | ArmParams
) -> Float[Array, ""]:
    """Pin-to-pin length [m] of the ``axis`` cylinder (``"boom"``, ``"stick"``, ``"bucket"``)
    at that axis's joint angle ``q_axis`` [rad] (module docstring). No check: see
    :func:`cylinder_lengths`."""
    g = _geometry(geometry)
    if axis == "boom":
        return _norm(g.base_pin + rotate(q_axis, g.boom_cylinder_rod) - g.boom_cylinder_base)
    if axis == "stick":
        return _norm(g.stick_pin + rotate(q_axis, g.stick_cylinder_rod) - g.stick_cylinder_base)
    if axis == "bucket":
        e1, _, _ = four_bar(q_axis, g)
        return _norm(e1 - g.bucket_cylinder_base)
    raise ValueError(f"axis: unknown axis {axis!r}; choose from {AXES}")


def linkage_margin(q: Float[ArrayLike, "3"], geometry: ArmGeometry | ArmParams) -> Float[Array, ""]:
    """Closure margin of the bucket four-bar at pose ``q`` [1] (:func:`four_bar`): >= 0 where it
    closes. The run-time status of a traced pose."""
    return four_bar(jnp.asarray(q)[2], geometry)[2]


def _check_closes(q, g, where="pose"):
    if _all_concrete(q, g.rocker_length):
        margin = np.asarray(linkage_margin(q, g))
        if not np.all(margin >= 0):
            raise ValueError(
                f"{where}: the bucket four-bar cannot close at q3 = {float(np.asarray(q)[2]):.6g}"
                f" rad (circles about C3 and D1 do not intersect, margin {float(margin):.3g})"
            )


def cylinder_lengths(
    q: Float[ArrayLike, "3"], geometry: ArmGeometry | ArmParams
) -> Float[Array, "3"]:
    """Pin-to-pin lengths of the boom, stick and bucket cylinders at pose ``q`` [m].

    ``ValueError`` for a concrete pose at which the bucket four-bar cannot close; inside
    ``jit``/``vmap`` the status is :func:`linkage_margin` instead.
    """
    g = _geometry(geometry)
    q = jnp.asarray(q)
    _check_closes(q, g)
    return jnp.stack([axis_cylinder_length(a, q[i], g) for i, a in enumerate(AXES)])


def cylinder_moment_arms(
    q: Float[ArrayLike, "3"], geometry: ArmGeometry | ArmParams
) -> Float[Array, "3"]:
    """Moment arms ``dl_i/dq_i`` [m/rad] of the three cylinders at pose ``q`` (``jax.grad`` of
    each :func:`axis_cylinder_length`), the diagonal of ``dl/dq``. A cylinder force ``F_i``
    (extending, N) gives the joint torque ``F_i dl_i/dq_i`` [N m]."""
    g = _geometry(geometry)
    q = jnp.asarray(q)
    return jnp.stack(
        [jax.grad(axis_cylinder_length, argnums=1)(a, q[i], g) for i, a in enumerate(AXES)]
    )


def piston_positions(
    q: Float[ArrayLike, "3"], geometry: ArmGeometry | ArmParams
) -> Float[Array, "3"]:
    """Piston positions ``y_i = l_i(q) - l_retracted,i`` [m] (0 = fully retracted, as the axis
    model's ``PlantState.position``). No stroke check: :func:`check_pose` does it."""
    g = _geometry(geometry)
    return cylinder_lengths(q, g) - g.retracted_length


def within_strokes(
    q: Float[ArrayLike, "3"], geometry: ArmGeometry | ArmParams, tol: float = 1e-9
) -> Bool[Array, "3"]:
    """Per axis, whether pose ``q`` lies within the cylinder's stroke (``-tol <= y <= L +
    tol``, m) and, for the bucket, whether its four-bar closes: the run-time status."""
    g = _geometry(geometry)
    q = jnp.asarray(q)
    y = jnp.stack([axis_cylinder_length(a, q[i], g) for i, a in enumerate(AXES)])
    y = y - g.retracted_length
    ok = (y >= -tol) & (y <= g.stroke + tol)
    return ok.at[2].set(ok[2] & (linkage_margin(q, g) >= 0))


def check_pose(q: Float[ArrayLike, "3"], geometry: ArmGeometry | ArmParams, tol: float = 1e-9):
    """``ValueError`` naming the axis and the values when the concrete pose ``q`` [rad] puts a
    cylinder outside its stroke (tolerance ``tol`` [m]) or the bucket four-bar cannot close."""
    g = _geometry(geometry)
    q = jnp.asarray(q)
    _check_closes(q, g)
    y = np.asarray(piston_positions(q, g))
    stroke = np.asarray(g.stroke)
    for i, axis in enumerate(AXES):
        if not -tol <= y[i] <= stroke[i] + tol:
            raise ValueError(
                f"pose: {axis} joint angle {float(q[i]):.6g} rad puts the {axis} piston at "
                f"{y[i]:.6g} m, outside its stroke [0, {stroke[i]:.6g}] m"
            )


_BISECTIONS = 56  # halvings of a 0.5 deg bracket: below float64 resolution of q


class _Segment(eqx.Module):
    q: Array  # grid of joint angles [rad]
    f: Array  # sign * length on the grid [m]
    lo: Array  # first grid index of the monotone segment through q = 0
    hi: Array  # last grid index
    sign: Array  # sign of dl/dq on the segment


def _length_and_margin(axis, x, g):
    if axis == "bucket":
        e1, _, margin = four_bar(x, g)
        return _norm(e1 - g.bucket_cylinder_base), margin
    return axis_cylinder_length(axis, x, g), jnp.ones_like(x)


def _segment(axis: str, g: ArmGeometry) -> _Segment:
    # The monotone branch of l(q) through the reference pose: the grid samples around q = 0
    # where dl/dq keeps the sign it has at q = 0 and (bucket) the four-bar closes.
    qg = jnp.linspace(-jnp.pi, jnp.pi, _GRID, dtype=_dtype(g.stroke))

    def value_and_slope(x):  # forward mode: dl/dq along the grid
        (length, margin), (slope, _) = jax.jvp(
            lambda y: _length_and_margin(axis, y, g), (x,), (jnp.ones_like(x),)
        )
        return length, margin, slope

    length, margin, slope = jax.vmap(value_and_slope)(qg)
    sign = jnp.sign(slope[_CENTRE])
    ok = (slope * sign > 0) & (margin > 0)
    idx = jnp.arange(_GRID)
    lo = jnp.max(jnp.where(~ok & (idx < _CENTRE), idx, -1)) + 1
    hi = jnp.min(jnp.where(~ok & (idx > _CENTRE), idx, _GRID)) - 1
    return _Segment(q=qg, f=sign * length, lo=lo, hi=hi, sign=sign)


def _solve(axis: str, length, g: ArmGeometry, seg: _Segment):
    # Bisection in the grid cell that brackets the target on the monotone branch, then one
    # Newton step through which the gradient flows: at the root it is the implicit-function
    # derivative dq/dtheta = -(dl/dtheta - dL/dtheta) / (dl/dq).
    target = jax.lax.stop_gradient(seg.sign * length)
    f = jax.lax.stop_gradient(seg.f)
    idx = jnp.arange(_GRID)
    inside = (idx >= seg.lo) & (idx <= seg.hi)
    reachable = (f[seg.lo] <= target) & (target <= f[seg.hi]) & (seg.hi > seg.lo)
    j = jnp.clip(
        jnp.sum(inside & (f <= target)) + seg.lo - 1, seg.lo, jnp.maximum(seg.hi - 1, seg.lo)
    )
    g0 = jax.lax.stop_gradient(g)

    def halve(_, bracket):
        lower, upper = bracket
        mid = 0.5 * (lower + upper)
        below = seg.sign * axis_cylinder_length(axis, mid, g0) < target
        return jnp.where(below, mid, lower), jnp.where(below, upper, mid)

    lower, upper = jax.lax.fori_loop(0, _BISECTIONS, halve, (seg.q[j], seg.q[j + 1]))
    q = jax.lax.stop_gradient(0.5 * (lower + upper))
    value, slope = jax.jvp(lambda x: axis_cylinder_length(axis, x, g), (q,), (jnp.ones_like(q),))
    step = (value - length) / jax.lax.stop_gradient(slope)
    return q - jnp.where(reachable, step, step - jax.lax.stop_gradient(step)), reachable


def joint_angle_from_length(
    axis: str, length: ArrayLike, geometry: ArmGeometry | ArmParams
) -> tuple[Float[Array, ""], Bool[Array, ""]]:
    """Inverse of :func:`axis_cylinder_length` on the branch of the reference pose.

    Returns ``(q_axis, reachable)``: the joint angle [rad] at which the ``axis`` cylinder is
    ``length`` [m] long, found by bisection in a 0.5 deg bracket of the monotone branch of
    ``l(q)`` through ``q = 0``, and whether that branch reaches ``length`` (if not,
    ``q_axis`` is the nearest end of the branch). Differentiable: a last Newton step carries
    the gradient of the implicit function theorem, ``dq/dtheta = -(dl/dtheta - dL/dtheta) /
    (dl/dq)``. The run-time status; :func:`joint_angles_from_lengths` raises.
    """
    if axis not in AXES:
        raise ValueError(f"axis: unknown axis {axis!r}; choose from {AXES}")
    g = _geometry(geometry)
    length = jnp.asarray(length, dtype=_dtype(g.stroke))
    return _solve(axis, length, g, _segment(axis, g))


def joint_angles_from_lengths(
    lengths: Float[ArrayLike, "3"], geometry: ArmGeometry | ArmParams, tol: float = 1e-9
) -> Float[Array, "3"]:
    """Joint angles [rad] at which the three cylinders have ``lengths`` [m] (per axis,
    :func:`joint_angle_from_length`).

    ``ValueError`` naming the axis and the value for a concrete length outside the stroke
    ``[l_retracted, l_retracted + L]`` (tolerance ``tol`` [m]) or out of the linkage's reach.
    """
    g = _geometry(geometry)
    lengths = jnp.asarray(lengths, dtype=_dtype(g.stroke))
    if _all_concrete(lengths, g.stroke):
        lo = np.asarray(g.retracted_length)
        hi = lo + np.asarray(g.stroke)
        ls = np.asarray(lengths)
        for i, axis in enumerate(AXES):
            if not lo[i] - tol <= ls[i] <= hi[i] + tol:
                raise ValueError(
                    f"lengths: {axis} cylinder length {ls[i]:.6g} m is outside its stroke "
                    f"[{lo[i]:.6g}, {hi[i]:.6g}] m"
                )
    q, ok = _inverse(lengths, g)
    if _all_concrete(lengths, g.stroke):
        for i, axis in enumerate(AXES):
            if not bool(ok[i]):
                raise ValueError(
                    f"lengths: {axis} cylinder length {float(lengths[i]):.6g} m is out of the "
                    "linkage's reach"
                )
    return q


@eqx.filter_jit
def _inverse(lengths, g: ArmGeometry):
    out = [joint_angle_from_length(a, lengths[i], g) for i, a in enumerate(AXES)]
    return jnp.stack([x for x, _ in out]), jnp.stack([ok for _, ok in out])


@eqx.filter_jit
def _limits(g: ArmGeometry):
    rows, oks = [], []
    for i, axis in enumerate(AXES):
        seg = _segment(axis, g)
        ends = jnp.stack([g.retracted_length[i], g.retracted_length[i] + g.stroke[i]])
        q, ok = jax.vmap(lambda ell, axis=axis, seg=seg: _solve(axis, ell, g, seg))(ends)
        rows.append(jnp.sort(q))
        oks.append(jnp.all(ok))
    return jnp.stack(rows), jnp.stack(oks)


def joint_limits(geometry: ArmGeometry | ArmParams) -> Float[Array, "3 2"]:
    """``[[q_min, q_max], ...]`` [rad] per axis: the joint angles at which each cylinder is
    fully retracted or fully extended (:func:`joint_angle_from_length`), sorted.

    ``ValueError`` (concrete arms) naming the axis when the stroke runs past a dead point of
    its linkage or the bucket four-bar cannot close within it.
    """
    g = _geometry(geometry)
    limits, ok = _limits(g)
    if _all_concrete(g.stroke, g.retracted_length):
        for i, axis in enumerate(AXES):
            if not bool(ok[i]):
                lo = float(g.retracted_length[i])
                raise ValueError(
                    f"{axis}: the stroke [{lo:.6g}, {lo + float(g.stroke[i]):.6g}] m is not "
                    f"reachable on the monotone branch of the {axis} linkage through the "
                    "reference pose (a dead point or, for the bucket, a four-bar that cannot "
                    "close lies within it)"
                )
    return limits


def check_arm(arm: ArmParams | ArmGeometry, where: str = "arm") -> None:
    """``ValueError`` naming ``where`` and the axis for a concrete arm whose bucket four-bar
    does not close at the reference pose, whose strokes pass a dead point of their linkage
    (:func:`joint_limits`), or whose reference pose lies outside a stroke."""
    g = _geometry(arm)
    zero = jnp.zeros(3, dtype=_dtype(g.stroke))
    try:
        _check_closes(zero, g, "reference pose")
        joint_limits(g)
        check_pose(zero, g, tol=1e-6)
    except ValueError as err:
        raise ValueError(f"{where}: {err}") from None


__all__ = [
    "arm_points",
    "axis_cylinder_length",
    "check_arm",
    "check_pose",
    "cylinder_lengths",
    "cylinder_moment_arms",
    "four_bar",
    "joint_angle_from_length",
    "joint_angles_from_lengths",
    "joint_limits",
    "joint_positions",
    "link_angles",
    "linkage_margin",
    "piston_positions",
    "rotate",
    "tip_force_torques",
    "tip_jacobian",
    "tip_position",
    "within_strokes",
]

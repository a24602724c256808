"""Rigid-body dynamics of the arm, from its energies (docs/arm.md, "Dynamics").

Lagrangian of the open chain of three links (boom, stick, bucket) with massless cylinders and
bucket linkage:

    T = 1/2 qd^T M(q) qd,   M(q) = sum_k m_k J_vk^T J_vk + I_k J_wk^T J_wk,
    V(q) = g sum_k m_k y_k(q),
    M(q) qdd + C(q, qd) qd + g(q) = tau,

with ``J_vk = d(r_k)/dq`` the Jacobian of link k's centre of mass and ``J_wk = d(theta_k)/dq``
of its angle (both ``jax.jacfwd``), the Coriolis/centrifugal matrix from the Christoffel
symbols of M, ``C_ij = sum_k 1/2 (dM_ij/dq_k + dM_ik/dq_j - dM_jk/dq_i) qd_k`` (``jax.jacfwd``
of M), and ``g(q) = dV/dq`` (``jax.grad``). No term is expanded by hand. The joint torques
``tau`` come from the cylinders (``F_i dl_i/dq_i``) and from a force at the bucket tip
(``J_tip^T F``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from ._kinematics import (
    cylinder_moment_arms,
    link_angles,
    rotate,
    tip_force_torques,
)
from ._params import ArmParams


def link_com_positions(q: Float[ArrayLike, "3"], params: ArmParams) -> Float[Array, "3 2"]:
    """World positions of the boom's, stick's and bucket's centres of mass at pose ``q`` [m]."""
    g = params.geometry
    th = link_angles(q)
    b3 = g.base_pin + rotate(th[0], g.stick_pin)
    c4 = b3 + rotate(th[1], g.bucket_pin)
    origins = (g.base_pin, b3, c4)
    return jnp.stack([origins[k] + rotate(th[k], params.link_com[k]) for k in range(3)])


def mass_matrix(q: Float[ArrayLike, "3"], params: ArmParams) -> Float[Array, "3 3"]:
    """Joint-space mass matrix ``M(q) = sum_k m_k J_vk^T J_vk + I_k J_wk^T J_wk`` [kg m^2]
    (module docstring), from ``jax.jacfwd`` of the centres of mass and the link angles."""
    q = jnp.asarray(q)
    jv = jax.jacfwd(link_com_positions)(q, params)  # (link, xy, joint)
    jw = jax.jacfwd(link_angles)(q)  # (link, joint)
    translation = jnp.einsum("k,kai,kaj->ij", params.link_mass, jv, jv)
    rotation = jnp.einsum("k,ki,kj->ij", params.link_inertia, jw, jw)
    return translation + rotation


def coriolis_matrix(
    q: Float[ArrayLike, "3"], qd: Float[ArrayLike, "3"], params: ArmParams
) -> Float[Array, "3 3"]:
    """``C(q, qd)`` [kg m^2/s] from the Christoffel symbols of ``M`` (module docstring), so
    that ``dM/dt - 2 C`` is skew-symmetric."""
    dm = jax.jacfwd(mass_matrix)(jnp.asarray(q), params)  # dm[i, j, k] = dM_ij / dq_k
    christoffel = 0.5 * (dm + jnp.swapaxes(dm, 1, 2) - jnp.transpose(dm, (2, 0, 1)))
    return christoffel @ jnp.asarray(qd)


def potential_energy(q: Float[ArrayLike, "3"], params: ArmParams) -> Float[Array, ""]:
    """Gravitational potential ``V = g sum_k m_k y_k(q)`` [J] (zero at y = 0)."""
    return params.gravity * jnp.sum(params.link_mass * link_com_positions(q, params)[:, 1])


def kinetic_energy(
    q: Float[ArrayLike, "3"], qd: Float[ArrayLike, "3"], params: ArmParams
) -> Float[Array, ""]:
    """``T = 1/2 qd^T M(q) qd`` [J]."""
    qd = jnp.asarray(qd)
    return 0.5 * qd @ mass_matrix(q, params) @ qd


def gravity_torques(q: Float[ArrayLike, "3"], params: ArmParams) -> Float[Array, "3"]:
    """``g(q) = dV/dq`` [N m] (``jax.grad`` of :func:`potential_energy`): the joint torques
    that hold the arm still against gravity."""
    return jax.grad(potential_energy)(jnp.asarray(q), params)


def bias_forces(
    q: Float[ArrayLike, "3"], qd: Float[ArrayLike, "3"], params: ArmParams
) -> Float[Array, "3"]:
    """``C(q, qd) qd + g(q)`` [N m]: the joint torques at zero acceleration.

    ``C qd = sum_k m_k J_vk^T (J_vk' qd) + I_k J_wk^T (J_wk' qd)``, the centres of mass' and
    the link angles' accelerations at ``qdd = 0`` (second directional derivatives along
    ``qd``, a nested ``jax.jvp``) through the Jacobians: the same vector as the Christoffel
    form of :func:`coriolis_matrix`, without the derivative of the whole mass matrix.
    """
    q, qd = jnp.asarray(q), jnp.asarray(qd)

    def along(f):
        # f(q) and its Jacobian, and f's second derivative along qd (its acceleration at qdd = 0)
        jac = jax.jacfwd(f)(q)
        second = jax.jvp(lambda x: jax.jvp(f, (x,), (qd,))[1], (q,), (qd,))[1]
        return jac, second

    jv, av = along(lambda x: link_com_positions(x, params))  # (link, xy, joint), (link, xy)
    jw, aw = along(link_angles)  # (link, joint), (link,)
    coriolis = jnp.einsum("k,kai,ka->i", params.link_mass, jv, av)
    coriolis = coriolis + jnp.einsum("k,ki,k->i", params.link_inertia, jw, aw)
    return coriolis + gravity_torques(q, params)


def solve3(m: Float[ArrayLike, "3 3"], b: Float[ArrayLike, "3"]) -> Float[Array, "3"]:
    """``m^-1 b`` for a 3 x 3 matrix by its cofactors (Cramer's rule): elementwise arithmetic,
    which vectorises over a batch where a batched LU factorisation does not."""
    a, b = jnp.asarray(m), jnp.asarray(b)
    c00 = a[1, 1] * a[2, 2] - a[1, 2] * a[2, 1]
    c01 = a[1, 2] * a[2, 0] - a[1, 0] * a[2, 2]
    c02 = a[1, 0] * a[2, 1] - a[1, 1] * a[2, 0]
    c10 = a[0, 2] * a[2, 1] - a[0, 1] * a[2, 2]
    c11 = a[0, 0] * a[2, 2] - a[0, 2] * a[2, 0]
    c12 = a[0, 1] * a[2, 0] - a[0, 0] * a[2, 1]
    c20 = a[0, 1] * a[1, 2] - a[0, 2] * a[1, 1]
    c21 = a[0, 2] * a[1, 0] - a[0, 0] * a[1, 2]
    c22 = a[0, 0] * a[1, 1] - a[0, 1] * a[1, 0]
    det = a[0, 0] * c00 + a[0, 1] * c01 + a[0, 2] * c02
    return jnp.stack(
        [
            (c00 * b[0] + c10 * b[1] + c20 * b[2]) / det,
            (c01 * b[0] + c11 * b[1] + c21 * b[2]) / det,
            (c02 * b[0] + c12 * b[1] + c22 * b[2]) / det,
        ]
    )


def joint_acceleration(
    q: Float[ArrayLike, "3"],
    qd: Float[ArrayLike, "3"],
    tau: Float[ArrayLike, "3"],
    params: ArmParams,
) -> Float[Array, "3"]:
    """``qdd = M(q)^-1 (tau - C qd - g)`` [rad/s^2] for joint torques ``tau`` [N m]."""
    return solve3(mass_matrix(q, params), jnp.asarray(tau) - bias_forces(q, qd, params))


def arm_joint_acceleration(
    q: Float[ArrayLike, "3"],
    qd: Float[ArrayLike, "3"],
    cylinder_forces: Float[ArrayLike, "3"],
    tip_force: Float[ArrayLike, "2"],
    params: ArmParams,
) -> Float[Array, "3"]:
    """Joint accelerations [rad/s^2] under the cylinder forces ``F_i`` [N] (extending
    positive) and a force on the bucket tip ``(F_x, F_y)`` [N], world frame:
    ``tau = F_i dl_i/dq_i + J_tip^T F_tip``, ``qdd = M^-1 (tau - C qd - g)``."""
    tau = jnp.asarray(cylinder_forces) * cylinder_moment_arms(q, params.geometry)
    tau = tau + tip_force_torques(q, tip_force, params.geometry)
    return joint_acceleration(q, qd, tau, params)


def reflected_masses(q: Float[ArrayLike, "3"], params: ArmParams) -> Float[Array, "3"]:
    """Mass reflected to each piston with the other two joints locked, ``M_ii / (dl_i/dq_i)^2``
    [kg]: the single-axis model's ``mass`` at this pose."""
    arms = cylinder_moment_arms(q, params.geometry)
    return jnp.diagonal(mass_matrix(q, params)) / arms**2


def gravity_loads(q: Float[ArrayLike, "3"], params: ArmParams) -> Float[Array, "3"]:
    """Gravity force opposing extension at each piston, ``g_i(q) / (dl_i/dq_i)`` [N]: the
    single-axis model's ``external_load`` at this pose."""
    return gravity_torques(q, params) / cylinder_moment_arms(q, params.geometry)


__all__ = [
    "arm_joint_acceleration",
    "bias_forces",
    "coriolis_matrix",
    "gravity_loads",
    "gravity_torques",
    "joint_acceleration",
    "kinetic_energy",
    "link_com_positions",
    "mass_matrix",
    "potential_energy",
    "reflected_masses",
]

"""Linearised closed loop of one axis at an off-nominal plant, and its modal damping.

The loop of :func:`jaxhydro.simulate` linearised about rest at a position ``y0`` (regulation,
``y_d = 0``), with the controller's nominal model and a true plant that differs from it by
ratios of mass, valve flow gain, bulk modulus and viscous friction. State
``[y, v, F, e, v_hat, Ff_hat]`` with ``e = y - y_hat`` (units m, m/s, N, m, m/s, N):

- plant (eqs. 1-4): ``y' = v``, ``r_m m v' = F - r_w w v``;
- force (eqs. 5-20, tanh linear inside the boundary layer, no spool lag, continuous time):
  ``F' = A + rho (F_d' - A_hat - (K/phi) S)``, ``S = F - F_d``, ``A = -r_b k_h v`` (the true
  oil column), ``A_hat = -k_h v_hat`` (eq. 20's nominal drift, at the estimated speed),
  ``rho = r_valve r_b`` the true-to-nominal C_gain ratio (eq. 8);
- desired force (eq. 21 with the observer's estimates): ``F_d = -k_v v_hat - k_p y + w v_hat
  + Ff_hat`` and its model-based rate ``F_d' = (w - k_v) a_hat - k_p v_hat + Ff_hat'``;
- observer (eqs. 23-25, boundary layer ``sigma = (M/gamma) e``): ``e' = v - v_hat - sigma/m``,
  ``v_hat' = a_hat = (F - w v_hat - Ff_hat + L1 sigma)/m``, ``Ff_hat' = -L2 sigma``.

Here ``m``, ``w`` and ``k_h = beta (A1^2/V1 + A2^2/V2)`` are the nominal mass, viscous
friction and oil-column stiffness. At the nominal plant (all ratios 1) the observer error is
autonomous, so the spectrum is the position loop's ``m s^2 + k_v s + k_p``, the force loop's
``-K/phi`` and the observer's error polynomial (:func:`observer_error_polynomial`).

Off nominal, eq. 21's friction estimate closes a second loop: with a heavier true mass the
observer reads the missing acceleration as friction (``Ff_hat ~ (1 - m/m_true) F``), which
eq. 21 feeds back, and with a stiff, fast force loop over soft oil (rho > 1, r_b < 1) the
over-cancelled hydraulic damping adds to it. The smallest damping ratio of the linear
spectrum at the box's heavy, fast-valve, soft-oil, low-friction corner is what
:class:`tuning._barriers.StabilityBarrier` bounds (docs/tuning.md).
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float


def linearised_loop_matrix(
    gains,
    *,
    mass: float,
    viscous_friction: float,
    hydraulic_stiffness: float,
    mass_ratio: ArrayLike = 1.0,
    valve_ratio: ArrayLike = 1.0,
    bulk_ratio: ArrayLike = 1.0,
    viscous_ratio: ArrayLike = 1.0,
) -> Float[Array, "6 6"]:
    """The 6x6 matrix ``J`` of ``d/dt [y, v, F, e, v_hat, Ff_hat] = J [...]`` (module docstring).

    ``gains``: a :class:`~jaxhydro.Gains` (K [N/s], phi [N], k_p [N/m], k_v [N s/m], L1 [1/s],
    L2 [1/s^2], M [kg m/s], gamma [m]). ``mass`` [kg], ``viscous_friction`` [N s/m] and
    ``hydraulic_stiffness`` [N/m] are the controller's nominal values; the ratios give the true
    plant (true = ratio x nominal; the valve ratio scales the flow gain only).
    """
    m, w, kh = mass, viscous_friction, hydraulic_stiffness
    m_true = mass_ratio * m
    w_true = viscous_ratio * w
    rho = valve_ratio * bulk_ratio
    lam = gains.M / gains.gamma  # sigma = lam e [kg/s]
    kp, kv, L1, L2 = gains.k_p, gains.k_v, gains.L1, gains.L2
    lam_f = gains.K / gains.phi
    dt = jnp.result_type(kp, kv, L1, L2, lam, lam_f, m_true, w_true, rho, float)
    zero = jnp.zeros((), dt)

    def row(y=zero, v=zero, f=zero, e=zero, vh=zero, ff=zero):
        return jnp.stack(jnp.broadcast_arrays(*(jnp.asarray(x, dt) for x in (y, v, f, e, vh, ff))))

    # Rows as linear forms of the state.
    sigma = row(e=lam)
    a_hat = (row(f=1.0) - w * row(vh=1.0) - row(ff=1.0) + L1 * sigma) / m
    ff_dot = -L2 * sigma
    f_d = row(y=-kp, vh=w - kv, ff=1.0)
    f_d_dot = (w - kv) * a_hat + row(vh=-kp) + ff_dot
    s = row(f=1.0) - f_d
    drift_true = row(v=-bulk_ratio * kh)
    drift_hat = row(vh=-kh)
    force_dot = drift_true + rho * (f_d_dot - drift_hat - lam_f * s)
    return jnp.stack(
        [
            row(v=1.0),
            (row(f=1.0) - w_true * row(v=1.0)) / m_true,
            force_dot,
            row(v=1.0, vh=-1.0) - sigma / m,
            a_hat,
            ff_dot,
        ]
    )


def modal_damping(matrix: Float[Array, "n n"]) -> Float[Array, ""]:
    """Smallest damping ratio ``-Re(s)/|s|`` over the eigenvalues ``s`` of ``matrix``.

    1 for real stable poles only, 0 at the stability boundary, negative when unstable.
    Differentiable (through :func:`jax.numpy.linalg.eigvals`; CPU).
    """
    s = jnp.linalg.eigvals(matrix)
    tiny = jnp.finfo(jnp.real(s).dtype).tiny
    return jnp.min(-jnp.real(s) / (jnp.abs(s) + tiny))

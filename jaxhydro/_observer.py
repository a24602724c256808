"""Friction and velocity sliding observer (paper eqs. 23-25, notes "Friction observer").

The printed signs of eq. 23 do not give a stable observer; this is the consistent reading:

    e      = y - y_hat,      sigma = M tanh(e / gamma)                    (eq. 25)
    y_hat' = v_hat + sigma/m
    v_hat' = (F - w v_hat - Ff_hat + L1 sigma)/m
    Ff_hat'= -L2 sigma

On the sliding surface e = 0 the velocity and friction errors obey
``s^2 + (w/m + L1) s + L2 = 0``; inside the tanh boundary layer (sigma ~ (M/gamma) e) the full
error dynamics are ``s^3 + (lam + w/m) s^2 + lam (w/m + L1) s + lam L2 = 0`` with
``lam = M/(m gamma)``. The first is Hurwitz for ``L1 > -w/m`` and ``L2 > 0``; the second
also needs the Routh condition ``(lam + w/m)(w/m + L1) > L2`` (a slow boundary layer with a
large L2 is unstable; tested) (:func:`observer_error_polynomial`). ``Ff_hat`` estimates
everything except ``w v`` and the hydraulic force: Coulomb/Stribeck friction plus the
external load.

The closed loop runs the observer digitally (forward Euler at the control period T); its
linearised error dynamics are then ``x+ = (I + T A) x``, stable when
:func:`observer_spectral_radius` is below 1.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import ArrayLike


class ObserverState(eqx.Module):
    position_hat: ArrayLike  # [m]
    velocity_hat: ArrayLike  # [m/s]
    friction_hat: ArrayLike  # lumped friction + load estimate [N]


def observer_injection(position_measured, state: ObserverState, gains) -> ArrayLike:
    """sigma = M tanh((y - y_hat)/gamma), eq. 25 [kg m/s]."""
    return gains.M * jnp.tanh((position_measured - state.position_hat) / gains.gamma)


def observer_vector_field(
    state: ObserverState, position_measured, force_measured, gains, model
) -> ObserverState:
    """Time derivative of the observer state given held measurements y [m] and F [N]."""
    sigma = observer_injection(position_measured, state, gains)
    m, w = model.mass, model.viscous_friction
    return ObserverState(
        state.velocity_hat + sigma / m,
        (force_measured - w * state.velocity_hat - state.friction_hat + gains.L1 * sigma) / m,
        -gains.L2 * sigma,
    )


def observer_error_polynomial(gains, model):
    """Coefficients (highest power first) of the boundary-layer error dynamics.

    Linearising sigma ~ lam m e with lam = M/(m gamma) gives
    ``s^3 + (lam + w/m) s^2 + lam (w/m + L1) s + lam L2``.
    """
    m, w = model.mass, model.viscous_friction
    lam = gains.M / (m * gains.gamma)
    return jnp.stack([jnp.ones_like(lam), lam + w / m, lam * (w / m + gains.L1), lam * gains.L2])


def observer_error_matrix(gains, model):
    """Boundary-layer error dynamics d/dt [e_y, e_v, e_F] = A [e_y, e_v, e_F] (continuous)."""
    m, w = model.mass, model.viscous_friction
    lam = gains.M / (m * gains.gamma)
    zero, one = jnp.zeros_like(lam), jnp.ones_like(lam)
    return jnp.stack(
        [
            jnp.stack([-lam, one, zero]),
            jnp.stack([-gains.L1 * lam, -w / m * one, -one / m]),
            jnp.stack([gains.L2 * lam * m, zero, zero]),
        ]
    )


def observer_spectral_radius(gains, model, period):
    """Spectral radius of the forward-Euler observer's linearised error map I + T A.

    Below 1 means the digital observer converges (inside the tanh boundary layer).
    """
    a = observer_error_matrix(gains, model)
    return jnp.max(jnp.abs(jnp.linalg.eigvals(jnp.eye(3) + period * a)))

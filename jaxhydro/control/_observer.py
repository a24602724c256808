"""Friction and velocity sliding observer (paper eqs. 23-25; docs/model.md, observer).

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

import abc
from typing import Any

import equinox as eqx
import jax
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


class ObserverEstimate(eqx.Module):
    """What an observer reports at a sample (the controller's view of the unmeasured state)."""

    position_hat: ArrayLike  # [m]
    velocity_hat: ArrayLike  # [m/s]
    friction_hat: ArrayLike  # lumped friction + load estimate [N]
    acceleration_hat: ArrayLike  # v_hat' [m/s^2]
    friction_rate_hat: ArrayLike  # Ff_hat' [N/s]


class AbstractObserver(eqx.Module):
    """A digital state observer (extension point). Array fields are its gains.

    ``init`` gives the state at t = 0 from the first measured position; ``__call__`` returns
    the estimate at the current sample and the state at the next one.
    """

    @abc.abstractmethod
    def init(self, position: ArrayLike, model) -> Any:
        raise NotImplementedError

    @abc.abstractmethod
    def __call__(
        self, state: Any, position_measured: ArrayLike, force_measured: ArrayLike, model, period
    ) -> tuple[ObserverEstimate, Any]:
        raise NotImplementedError


class SlidingObserver(AbstractObserver):
    """The paper's friction and velocity sliding observer (eqs. 23-25, module docstring),
    run digitally: one forward-Euler update per control period ``T``."""

    L1: ArrayLike  # velocity-injection gain, eq. 23 [1/s]
    L2: ArrayLike  # friction-injection gain, eq. 23 [1/s^2]
    M: ArrayLike  # switching gain, eq. 25 [kg m/s]
    gamma: ArrayLike  # boundary layer on the position error, eq. 25 [m]

    def init(self, position, model):
        """At the measured position, at rest, with the nominal load as friction estimate."""
        zero = jnp.zeros_like(position)
        return ObserverState(position, zero, model.external_load + zero)

    def __call__(self, state, position_measured, force_measured, model, period):
        rate = observer_vector_field(state, position_measured, force_measured, self, model)
        estimate = ObserverEstimate(
            state.position_hat,
            state.velocity_hat,
            state.friction_hat,
            rate.velocity_hat,
            rate.friction_hat,
        )
        return estimate, jax.tree.map(lambda x, dx: x + period * dx, state, rate)

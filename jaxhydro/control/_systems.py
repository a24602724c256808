"""Controllers of the composable closed loop: the paper's and alternatives (extension point).

A controller maps what the digital controller knows at sample ``t_k`` (the reference, the
measurements and the observer's estimates, :class:`ControllerInput`) to the valve command held
over ``[t_k, t_k + T)``. Its **gains are its array fields** (what the tuner adjusts); it may
carry state between samples (``init`` / the second return value of ``__call__``).

- :class:`SlidingModeController`: the paper's sliding-mode force law (eq. 20) tracking the
  desired force of the position loop (eq. 21).
- :class:`DirectionalSlidingModeController`: the same with direction-dependent position-loop
  gains (extending vs retracting), blended smoothly by the sign of the reference velocity
  (the paper's experiments found good k_p, k_v depend on the direction of motion).
- :class:`PIDController`: PID on the position error with velocity feedforward and the same
  valve saturation, anti-windup by conditional integration: the baseline a user compares the
  sliding-mode design with.

A controller and an observer together form a :class:`ControlSystem`, the pytree the closed
loop runs and the tuner trains. :func:`as_control_system` turns the paper's flat
:class:`~jaxhydro.Gains` (8 values) into the default ``ControlSystem``.

Extension: subclass :class:`AbstractController`, declare the gains as fields, implement
``__call__`` (and ``init`` if it carries state). Nothing in the scan body, the sweep driver or
the tuner changes.
"""

from __future__ import annotations

import abc
from typing import Any

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import ArrayLike

from ._gains import (
    Gains,
    NominalModel,
    desired_force,
    desired_force_rate_model,
    sliding_mode_control,
)
from ._observer import AbstractObserver, ObserverEstimate, SlidingObserver


class Measurement(eqx.Module):
    """Sampled sensor readings."""

    position: ArrayLike  # y_m [m]
    p_cap: ArrayLike  # p1_m [Pa]
    p_rod: ArrayLike  # p2_m [Pa]


class ControllerInput(eqx.Module):
    """What the digital controller knows at sample ``t_k``."""

    t: ArrayLike  # sample time t_k [s]
    step: ArrayLike  # sample index k (int)
    reference: tuple  # (y_d, y_d', y_d'', y_d''') [m, m/s, m/s^2, m/s^3]
    measurement: Measurement  # sampled position [m] and chamber pressures [Pa]
    force: ArrayLike  # measured hydraulic force A1_hat p1_m - A2_hat p2_m [N]
    estimate: ObserverEstimate  # the observer's estimates at t_k


class ControlOutput(eqx.Module):
    """A controller's command and the quantities recorded with it."""

    u: ArrayLike  # saturated valve command [V]
    u_unsaturated: ArrayLike  # command before the +-max_voltage clip [V]
    force_desired: ArrayLike  # desired force F_d [N] (controllers without a force loop: F)
    force_desired_rate: ArrayLike  # F_d' [N/s] (0 without a force loop)


class AbstractController(eqx.Module):
    """A digital controller (module docstring). Array fields are its gains."""

    def init(self, model: NominalModel, dtype) -> Any:
        """Initial controller state (default: none)."""
        del model, dtype
        return None

    @abc.abstractmethod
    def __call__(
        self, inputs: ControllerInput, state: Any, model: NominalModel, options
    ) -> tuple[ControlOutput, Any]:
        """``(output, next_state)`` at one sample; ``options``: the SimulationOptions."""
        raise NotImplementedError


def _sliding_mode(inputs, state, model, options, k_p, k_v, K, phi):
    """Eqs. 20-21 with the given position-loop gains; state = previous F_d."""
    est, meas, ref = inputs.estimate, inputs.measurement, inputs.reference
    gains = Gains(K, phi, k_p, k_v, 0.0, 1.0, 1.0, 1.0)  # observer gains unused by eqs. 20-21
    f_d = desired_force(
        ref,
        meas.position,
        est.velocity_hat,
        est.friction_hat,
        gains,
        model,
        options.friction_compensation,
    )
    f_d_rate = desired_force_rate_model(
        ref,
        est.velocity_hat,
        est.acceleration_hat,
        est.friction_rate_hat,
        gains,
        model,
        options.friction_compensation,
    )
    if options.force_rate == "difference":
        period = options.control_period
        f_d_rate = jnp.where(inputs.step > 0, (f_d - state) / period, f_d_rate)
    ctrl = sliding_mode_control(
        meas.position, est.velocity_hat, meas.p_cap, meas.p_rod, f_d, f_d_rate, gains, model
    )
    return ControlOutput(ctrl.u, ctrl.u_unsaturated, f_d, f_d_rate), f_d


class SlidingModeController(AbstractController):
    """The paper's controller: eq. 20 force law on the eq. 21 desired force.

    ``u = (F_d' - A_hat - K tanh(S/phi)) / (C_hat Z)``, ``S = F - F_d``,
    ``F_d = m y_d'' - k_v (v_hat - y_d') - k_p (y - y_d) + g_hat``. F_d' comes from the model
    (``SimulationOptions.force_rate = "model"``) or a backward difference (``"difference"``,
    the controller's state holds the previous F_d).
    """

    K: ArrayLike  # sliding gain, eq. 20 [N/s]
    phi: ArrayLike  # boundary-layer width of tanh(S/phi), eq. 20 [N]
    k_p: ArrayLike  # position gain, eq. 21 [N/m]
    k_v: ArrayLike  # velocity gain, eq. 21 [N s/m]

    def init(self, model, dtype):
        return jnp.zeros((), dtype)

    def __call__(self, inputs, state, model, options):
        return _sliding_mode(inputs, state, model, options, self.k_p, self.k_v, self.K, self.phi)


class DirectionalSlidingModeController(AbstractController):
    """Eq. 20-21 with direction-dependent position-loop gains.

    ``k = k_retract + w (k_extend - k_retract)``, ``w = (1 + tanh(y_d' / v_blend)) / 2``: the
    extending set while the reference extends, the retracting set while it retracts, blended
    smoothly (differentiably) around rest. With equal sets, ``k_extend - k_retract = 0``
    exactly and the trajectory is the :class:`SlidingModeController`'s, bit for bit.
    """

    K: ArrayLike  # sliding gain, eq. 20 [N/s]
    phi: ArrayLike  # boundary-layer width, eq. 20 [N]
    k_p_extend: ArrayLike  # position gain while extending [N/m]
    k_v_extend: ArrayLike  # velocity gain while extending [N s/m]
    k_p_retract: ArrayLike  # position gain while retracting [N/m]
    k_v_retract: ArrayLike  # velocity gain while retracting [N s/m]
    blend_velocity: float = eqx.field(static=True, default=0.005)  # v_blend [m/s]

    def __check_init__(self):
        if not self.blend_velocity > 0:
            raise ValueError(
                "DirectionalSlidingModeController.blend_velocity: must be > 0 m/s, "
                f"got {self.blend_velocity!r}"
            )

    @classmethod
    def from_gains(cls, gains: Gains, blend_velocity: float = 0.005):
        """Both directions with the paper controller's k_p, k_v (the design-rule start)."""
        return cls(gains.K, gains.phi, gains.k_p, gains.k_v, gains.k_p, gains.k_v, blend_velocity)

    def init(self, model, dtype):
        return jnp.zeros((), dtype)

    def __call__(self, inputs, state, model, options):
        w = 0.5 * (1.0 + jnp.tanh(inputs.reference[1] / self.blend_velocity))
        k_p = self.k_p_retract + w * (self.k_p_extend - self.k_p_retract)
        k_v = self.k_v_retract + w * (self.k_v_extend - self.k_v_retract)
        return _sliding_mode(inputs, state, model, options, k_p, k_v, self.K, self.phi)


class PIDController(AbstractController):
    """PID on the position error with velocity feedforward, saturated at +-max_voltage.

    ``u = k_ff y_d' + k_p e + k_i int e dt + k_d (y_d' - v_hat)``, ``e = y_d - y``, with the
    observer's velocity estimate for the derivative term (the same sensors as the
    sliding-mode loop). Anti-windup by conditional integration: the integral only grows while
    the command is not saturated in the direction of the error. The state is ``int e dt``
    [m s]. F_d is reported as the measured force (no force loop).
    """

    k_p: ArrayLike  # proportional gain [V/m]
    k_i: ArrayLike  # integral gain [V/(m s)]
    k_d: ArrayLike  # derivative gain on the velocity error [V s/m]
    k_ff: ArrayLike  # velocity feedforward [V s/m]

    def init(self, model, dtype):
        return jnp.zeros((), dtype)

    def __call__(self, inputs, state, model, options):
        y_d, yd_d = inputs.reference[0], inputs.reference[1]
        e = y_d - inputs.measurement.position
        de = yd_d - inputs.estimate.velocity_hat
        u_raw = self.k_ff * yd_d + self.k_p * e + self.k_i * state + self.k_d * de
        u = jnp.clip(u_raw, -model.max_voltage, model.max_voltage)
        winding_up = (jnp.abs(u_raw) >= model.max_voltage) & (u_raw * e > 0)
        integral = jnp.where(winding_up, state, state + options.control_period * e)
        zero = jnp.zeros_like(u)
        return ControlOutput(u, u_raw, inputs.force + zero, zero), integral


class ControlSystem(eqx.Module):
    """A controller and its observer: what the closed loop runs and the tuner trains.

    Both are pytrees whose array leaves are gains; ``eqx.partition`` / a filter spec selects
    the trained ones.
    """

    controller: AbstractController
    observer: AbstractObserver


def as_control_system(gains: Gains | ControlSystem) -> ControlSystem:
    """The paper's controller and observer from flat :class:`~jaxhydro.Gains`; a
    ``ControlSystem`` is returned as it is."""
    if isinstance(gains, ControlSystem):
        return gains
    if isinstance(gains, Gains):
        return ControlSystem(
            SlidingModeController(gains.K, gains.phi, gains.k_p, gains.k_v),
            SlidingObserver(gains.L1, gains.L2, gains.M, gains.gamma),
        )
    raise TypeError(
        f"gains: expected jaxhydro.Gains or jaxhydro.ControlSystem, got {type(gains).__name__}"
    )

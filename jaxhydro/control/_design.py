"""Sliding condition (paper eqs. 17-19) and design-rule default gains.

The design rules give a working controller without tuning and the tuner's baseline:

1. Force loop. Inside the boundary layer eq. 20 makes S' ~ -(C/C_hat)(K/phi) S: the slope
   ``lambda_F = K/phi`` acts as a discrete-time loop gain at the sampling period T. It is
   capped so that ``lambda_F T (C_max/C_hat) = force_loop_gain_margin`` (0.5): near 1-2 the
   loop chatters at the Nyquist frequency (docs/model.md, "Sampled-data effects").
2. K from eq. 19 over the uncertainty box, evaluated along the reference (states that track
   y_d exactly, pressures that hold the required force), so the sliding condition holds
   outside the boundary layer; then ``phi = K / lambda_F``.
3. Position loop (eq. 22 with F = F_d): ``m e'' + k_v e' + k_p e = 0``, a chosen bandwidth
   ``omega_p = min(lambda_F/4, omega_h/3)`` (below the force loop and the hydraulic natural
   frequency) and damping ``zeta = 1``: ``k_p = m omega_p^2``, ``k_v = 2 zeta m omega_p``.
   When the true C_gain exceeds C_hat by r, eq. 20 over-cancels the hydraulic damping
   -k_h v of A(x) (k_h = beta (A1^2/V1 + A2^2/V2)), leaving +(r - 1) k_h v: negative
   damping. Linearising M v' = F, F' = -r lambda_F (F - F_d) + (r - 1) k_h v with eq. 21 gives
   the Routh condition ``lambda_F k_v > (1 - 1/r) k_h + k_p / r``; k_v is raised to twice
   that at r = C_max/C_hat when the damping rule gives less (the light bucket axis).
4. Observer: sliding-surface poles at ``-omega_o`` (double), ``omega_o = 2 omega_p``:
   ``L1 = 2 omega_o - w/m``, ``L2 = omega_o^2``; boundary-layer bandwidth
   ``lambda_o = M/(m gamma) = 4 omega_o`` with ``gamma = 1 mm``, so the switching gain
   ``M = lambda_o m gamma`` keeps sliding for velocity errors up to ``M/m = lambda_o gamma``
   (0.36 m/s on the bucket). That capture range must cover the kick of an initial chamber
   pressure imbalance (see docs/design.md, Observer boundary layer). Inside the boundary
   layer the observer is linear, so gamma does not change its poles.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ..plant._cylinder import null_pressures
from ..plant._params import PlantParams, hydraulic_natural_frequency, hydraulic_stiffness
from ._gains import Gains, NominalModel, force_drift
from ._observer import observer_spectral_radius
from ._systems import (
    ControlSystem,
    DirectionalSlidingModeController,
    PIDController,
    as_control_system,
)


class SlidingConditionBox(eqx.Module):
    """Uncertainty box for eqs. 9 and 17-19: true/nominal ratios and the margin eta.

    Ratios are of the true plant value to the controller's nominal (hat) value.
    """

    c_gain_min: float = 0.6
    c_gain_max: float = 1.4
    bulk_modulus_min: float = 0.5
    bulk_modulus_max: float = 1.2
    leakage_min: float = 0.0
    leakage_max: float = 10.0
    eta: float = 1.0e4  # sliding margin of eq. 14 [N/s]

    def __check_init__(self):
        for lo, hi in (
            ("c_gain_min", "c_gain_max"),
            ("bulk_modulus_min", "bulk_modulus_max"),
            ("leakage_min", "leakage_max"),
        ):
            a, b = getattr(self, lo), getattr(self, hi)
            if not (np.isfinite(a) and np.isfinite(b) and 0 <= a <= b):
                raise ValueError(f"SlidingConditionBox.{lo}/{hi}: need 0 <= {lo} <= {hi}")
        if not self.c_gain_min > 0:
            raise ValueError("SlidingConditionBox.c_gain_min: must be > 0")
        if not self.eta >= 0:
            raise ValueError("SlidingConditionBox.eta: must be >= 0")


def drift_uncertainty_bound(
    position, velocity, p_cap, p_rod, model: NominalModel, box: SlidingConditionBox
):
    """alpha of eq. 9: max |A(x) - A_hat(x)| over the box [N/s].

    A is affine in beta and in beta*C_ip, so the maximum is at a corner of the box.
    """
    a_hat = force_drift(position, velocity, p_cap, p_rod, model.bulk_modulus, model.leakage, model)
    worst = jnp.zeros_like(a_hat)
    for rb in (box.bulk_modulus_min, box.bulk_modulus_max):
        for rl in (box.leakage_min, box.leakage_max):
            a = force_drift(
                position, velocity, p_cap, p_rod, rb * model.bulk_modulus, rl * model.leakage, model
            )
            worst = jnp.maximum(worst, jnp.abs(a - a_hat))
    return worst


def sliding_gain_bound(
    position,
    velocity,
    p_cap,
    p_rod,
    force_desired_rate,
    model: NominalModel,
    box: SlidingConditionBox = SlidingConditionBox(),
) -> Float[Array, "..."]:
    """Smallest K that keeps the sliding condition (eq. 17, maximised over the box) [N/s].

    ``K >= max(C_hat/C) (alpha + eta) + max|C_hat/C - 1| |F_d' - A_hat|``, using
    ``C_hat Z |u_eq| = |F_d' - A_hat|`` (eq. 12). With ``C_hat = sqrt(C_min C_max)`` both
    maxima equal the paper's gain margin beta_m (eqs. 18-19), and the bound is eq. 19.
    """
    ratio_max = 1.0 / box.c_gain_min
    deviation_max = max(1.0 / box.c_gain_min - 1.0, 1.0 - 1.0 / box.c_gain_max)
    alpha = drift_uncertainty_bound(position, velocity, p_cap, p_rod, model, box)
    a_hat = force_drift(position, velocity, p_cap, p_rod, model.bulk_modulus, model.leakage, model)
    return ratio_max * (alpha + box.eta) + deviation_max * jnp.abs(force_desired_rate - a_hat)


def _python_floats(model: NominalModel) -> NominalModel:
    # Concrete values only: a traced model can not be static configuration.
    return jax.tree.map(float, model)


def check_sliding_condition(
    gains: Gains, trajectory, model: NominalModel, box: SlidingConditionBox = SlidingConditionBox()
) -> dict:
    """Does ``gains.K`` satisfy eq. 19 along a simulated trajectory (one run)?

    Returns ``{"K": ..., "K_required_max": ..., "satisfied_fraction": ..., "satisfied": ...}``
    where the fraction counts control samples at which K is large enough.
    """
    required = sliding_gain_bound(
        trajectory.position,
        trajectory.velocity_hat,
        trajectory.p_cap,
        trajectory.p_rod,
        trajectory.force_desired_rate,
        model,
        box,
    )
    required = np.asarray(required)
    k = float(gains.K)
    return {
        "K": k,
        "K_required_max": float(required.max()),
        "satisfied_fraction": float(np.mean(k >= required)),
        "satisfied": bool(k >= required.max()),
    }


def _reference_states(plant: PlantParams, model: NominalModel, reference, duration, n=2001):
    # States of a plant that follows y_d exactly, with the pressures that hold the force it
    # then needs (null pressures for that load), and the rate of that force.
    t = jnp.linspace(0.0, duration, n)
    y, v, a, j = reference(t)
    veps = plant.friction_smoothing_velocity
    coulomb = plant.coulomb_friction * jnp.tanh(v / veps)
    force = model.mass * a + model.viscous_friction * v + coulomb + model.external_load
    force_rate = (
        model.mass * j
        + model.viscous_friction * a
        + plant.coulomb_friction * a / veps / jnp.cosh(v / veps) ** 2
    )
    p1, p2 = null_pressures(plant, force)
    return y, v, p1, p2, force_rate


class DesignRules(eqx.Module):
    """Constants of the design rules (see the module docstring)."""

    force_loop_gain_margin: float = 0.5  # lambda_F T C_max/C_hat
    position_to_force_bandwidth: float = 0.25  # omega_p / lambda_F
    position_to_hydraulic_bandwidth: float = 1.0 / 3.0  # omega_p / omega_h
    damping: float = 1.0  # zeta of the position loop
    negative_damping_margin: float = 2.0  # k_v over the Routh bound at C_max
    sliding_gain_margin: float = 1.5  # K over the eq. 19 bound along the reference (transients)
    observer_to_position_bandwidth: float = 2.0  # omega_o / omega_p
    observer_boundary_bandwidth: float = 4.0  # lambda_o / omega_o
    observer_boundary_layer: float = 1.0e-3  # gamma [m]


def design_gains(
    plant: PlantParams,
    model: NominalModel | None = None,
    *,
    period: float = 0.002,
    box: SlidingConditionBox = SlidingConditionBox(),
    rules: DesignRules = DesignRules(),
    reference=None,
    duration: float = 20.0,
) -> Gains:
    """Design-rule gains for one axis (module docstring), as Python floats."""
    return design_report(
        plant, model, period=period, box=box, rules=rules, reference=reference, duration=duration
    )["gains"]


def design_report(
    plant: PlantParams,
    model: NominalModel | None = None,
    *,
    period: float = 0.002,
    box: SlidingConditionBox = SlidingConditionBox(),
    rules: DesignRules = DesignRules(),
    reference=None,
    duration: float = 20.0,
) -> dict:
    """The design-rule gains with every intermediate quantity, for reports."""
    if model is None:
        model = NominalModel.from_plant(plant)
    if reference is None:
        from ..loop._references import paper_reference  # loop sits above control

        reference = paper_reference(model.stroke)
    if not period > 0:
        raise ValueError(f"design_gains: period must be > 0 s, got {period!r}")
    m = float(model.mass)
    lam_f = rules.force_loop_gain_margin / (period * box.c_gain_max)
    omega_h = float(hydraulic_natural_frequency(plant))
    omega_p = min(
        rules.position_to_force_bandwidth * lam_f, rules.position_to_hydraulic_bandwidth * omega_h
    )
    k_p = m * omega_p**2
    k_v = 2.0 * rules.damping * m * omega_p
    y, v, p1, p2, f_rate = _reference_states(plant, model, reference, duration)
    k_h = float(jnp.max(hydraulic_stiffness(model, y)))
    r_max = box.c_gain_max
    k_v_routh = ((1.0 - 1.0 / r_max) * k_h + k_p / r_max) / lam_f
    k_v = max(k_v, rules.negative_damping_margin * k_v_routh)
    omega_o = rules.observer_to_position_bandwidth * omega_p
    l1 = 2.0 * omega_o - float(model.viscous_friction) / m
    l2 = omega_o**2
    lam_o = rules.observer_boundary_bandwidth * omega_o
    gamma = rules.observer_boundary_layer
    big_m = lam_o * m * gamma
    k_required = sliding_gain_bound(y, v, p1, p2, f_rate, model, box)
    k = rules.sliding_gain_margin * float(jnp.max(k_required))
    gains = Gains(K=k, phi=k / lam_f, k_p=k_p, k_v=k_v, L1=l1, L2=l2, M=big_m, gamma=gamma)
    return {
        "gains": gains,
        "force_loop_slope_per_s": lam_f,
        "hydraulic_natural_frequency_rad_s": omega_h,
        "position_bandwidth_rad_s": omega_p,
        "hydraulic_stiffness_max_N_m": k_h,
        "k_v_routh_bound": k_v_routh,
        "observer_bandwidth_rad_s": omega_o,
        "observer_boundary_bandwidth_rad_s": lam_o,
        "observer_spectral_radius": float(observer_spectral_radius(gains, model, period)),
        "observer_max_velocity_error_m_s": big_m / m,
        "K_required_along_reference": k,
    }


class PIDRules(eqx.Module):
    """Constants of the PID baseline's design rules (:func:`design_pid`)."""

    position_to_hydraulic_bandwidth: float = 0.05  # omega_c / omega_h
    integral_to_position_bandwidth: float = 0.1  # omega_i / omega_c
    derivative_fraction: float = 0.0  # k_d as a fraction of k_ff


def design_pid(
    plant: PlantParams, model: NominalModel | None = None, *, rules: PIDRules = PIDRules()
) -> PIDController:
    """Design-rule gains of the PID-with-feedforward baseline (:class:`PIDController`).

    The valve's no-load velocity gain when extending, ``G = k_v sqrt(P_S - p1) / A1`` with
    ``p1 = P_S / (1 + A2/A1)`` (the pressures of an unloaded asymmetric cylinder moving at
    constant speed), gives the feedforward ``k_ff = 1/G`` [V s/m]. With it, ``u = k_ff y_d' +
    k_p e`` leaves ``e' = -G k_p e``: a position bandwidth ``omega_c = G k_p``, chosen a
    fraction of the hydraulic natural frequency (``omega_c = 0.05 omega_h``) so the loop stays
    clear of the oil-column resonance, which a PID does not damp (see docs/design.md, PID
    bandwidth). The integral gain removes steady load errors at
    ``omega_i = omega_c / 10``: ``k_i = k_p omega_i``.
    """
    if model is None:
        model = NominalModel.from_plant(plant)
    a1, a2 = float(model.area_cap), float(model.area_rod)
    ps = float(model.supply_pressure)
    k_valve = float(model.c_gain) / float(model.bulk_modulus)
    p1 = ps / (1.0 + a2 / a1)
    velocity_gain = k_valve * np.sqrt(ps - p1) / a1  # [m/(s V)]
    k_ff = 1.0 / velocity_gain
    omega_c = rules.position_to_hydraulic_bandwidth * float(hydraulic_natural_frequency(plant))
    k_p = omega_c / velocity_gain
    k_i = k_p * rules.integral_to_position_bandwidth * omega_c
    return PIDController(k_p=k_p, k_i=k_i, k_d=rules.derivative_fraction * k_ff, k_ff=k_ff)


CONTROLLERS = ("sliding_mode", "directional", "pid")


def design_control_system(
    plant: PlantParams,
    controller: str = "sliding_mode",
    model: NominalModel | None = None,
    **kwargs,
) -> ControlSystem:
    """Design-rule controller and observer of one kind (``"sliding_mode"``, the paper's;
    ``"directional"``, direction-dependent k_p, k_v starting from the paper's values;
    ``"pid"``, the PID baseline with the paper's observer for its velocity estimate).

    ``kwargs`` go to :func:`design_gains` (period, box, rules, reference, duration).
    """
    if controller not in CONTROLLERS:
        raise ValueError(f"controller: unknown {controller!r}; choose from {CONTROLLERS}")
    gains = design_gains(plant, model, **kwargs)
    system = as_control_system(gains)
    if controller == "directional":
        return ControlSystem(DirectionalSlidingModeController.from_gains(gains), system.observer)
    if controller == "pid":
        return ControlSystem(design_pid(plant, model), system.observer)
    return system

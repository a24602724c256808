"""Penalties of the tuning objective: the stability barrier on the design rules' margins
(:class:`StabilityBarrier`) and the per-sample sliding-demand penalty (:class:`SlidingBarrier`).
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp

import jaxhydro
import jaxhydro as jh


class StabilityBarrier(eqx.Module):
    """Penalty on the stability margins of the design rules (:mod:`jaxhydro.control._design`).

    With ``r`` the largest true-to-nominal C_gain ratio of the uncertainty set, ``T`` the
    control period [s], ``m`` the nominal mass [kg] and ``w`` the nominal viscous friction
    [N s/m], ratios that reach 1 at an edge:

    - observer vs position loop: ``q_O = edge_observer sqrt(k_p/m) / (L1 + w/m)``. The
      observer's velocity estimate converges at a rate set by ``L1 + w/m`` (the sum of its
      error poles; the design rules put the double pole at ``2 omega_p``, so the sum is
      ``4 omega_p``). ``edge_observer = 1.5``. See docs/design.md, Observer margin.
    - force loop: ``q_F = (K/phi) T r / edge_force``; the loop chatters at the Nyquist
      frequency when ``(K/phi) T r`` approaches 1-2. ``edge_force = 2``. See docs/design.md,
      Force-loop edge.
    - position-loop damping at the heaviest plant: ``q_D = edge_damping / zeta``, ``zeta =
      (k_v + w) / (2 sqrt(k_p m_max))`` with ``m_max`` the largest mass of the uncertainty
      set. ``edge_damping = 0.25`` (0: off). See docs/design.md, Damping margin.
    - modal damping at the box's heavy, fast-valve, soft-oil corner: ``q_M = 1 - zeta_M /
      modal_scale``, ``zeta_M`` the smallest damping ratio of the linearised closed loop
      (:func:`jaxhydro.control.linearised_loop_matrix`: position loop, first-order force loop,
      observer with its friction estimate fed back by eq. 21) at the largest mass and valve
      gain and the smallest bulk modulus and viscous friction of the uncertainty set. It sees
      what ``q_D`` does not: the friction estimate reading a heavier mass's missing
      acceleration as friction, which a fast observer (large L2) feeds back.
      ``modal_scale = 0.1`` puts the onset at zeta_M = 0.03 and the full weight at the linear
      stability edge (0: off). See docs/design.md, Modal damping margin.
    - modal damping at the box's light, slow-valve, soft-oil corner: ``q_L = 1 - zeta_L /
      light_modal_scale``, ``zeta_L`` as ``zeta_M`` at the smallest mass, valve gain, bulk
      modulus and viscous friction of the uncertainty set. ``light_modal_scale = 0.25`` (the
      tuner's default) puts the onset at zeta_L = 0.075 (0: off, this class's default). See
      docs/design.md, Light-corner margin.

    The barrier is ``weight * sum(relu(q - onset)^2) / (1 - onset)^2``: zero while every ratio
    stays below ``onset`` of its edge, ``weight`` per ratio at the edge. The Routh bound of
    the over-cancelled damping is not one of the ratios (see docs/design.md, Routh bound).
    """

    period: float = eqx.field(static=True)
    c_gain_ratio_max: float = eqx.field(static=True)
    mass: float = eqx.field(static=True)
    viscous_friction: float = eqx.field(static=True)
    weight: float = eqx.field(static=True, default=10.0)
    onset: float = eqx.field(static=True, default=0.7)
    edge_force: float = eqx.field(static=True, default=2.0)
    edge_observer: float = eqx.field(static=True, default=1.5)
    mass_max: float = eqx.field(static=True, default=0.0)  # 0: the nominal mass
    edge_damping: float = eqx.field(static=True, default=0.25)
    modal_scale: float = eqx.field(static=True, default=0.0)  # 0: no modal-damping margin
    light_modal_scale: float = eqx.field(static=True, default=0.0)  # 0: no light-corner margin
    mass_min: float = eqx.field(static=True, default=0.0)  # 0: the nominal mass
    valve_min: float = eqx.field(static=True, default=1.0)  # corner ratio to nominal
    hydraulic_stiffness: float = eqx.field(static=True, default=0.0)  # nominal, mid-stroke
    valve_max: float = eqx.field(static=True, default=1.0)  # corner ratios to nominal
    bulk_min: float = eqx.field(static=True, default=1.0)
    viscous_min: float = eqx.field(static=True, default=1.0)

    @property
    def heaviest_mass(self) -> float:
        """The uncertainty set's largest mass [kg] (``mass_max``, or the nominal when 0)."""
        return self.mass_max if self.mass_max > 0 else self.mass

    @property
    def lightest_mass(self) -> float:
        """The uncertainty set's smallest mass [kg] (``mass_min``, or the nominal when 0)."""
        return self.mass_min if self.mass_min > 0 else self.mass

    def corner_matrix(self, gains, corner: str = "heavy"):
        """The linearised loop (jaxhydro.control.linearised_loop_matrix) at one of the barrier's
        corners: ``"heavy"`` (largest mass and valve gain) or ``"light"`` (smallest mass and
        valve gain), both at the smallest bulk modulus and viscous friction."""
        if corner not in ("heavy", "light"):
            raise ValueError(f"corner: {corner!r} is not 'heavy' or 'light'")
        heavy = corner == "heavy"
        return jaxhydro.control.linearised_loop_matrix(
            gains,
            mass=self.mass,
            viscous_friction=self.viscous_friction,
            hydraulic_stiffness=self.hydraulic_stiffness,
            mass_ratio=(self.heaviest_mass if heavy else self.lightest_mass) / self.mass,
            valve_ratio=self.valve_max if heavy else self.valve_min,
            bulk_ratio=self.bulk_min,
            viscous_ratio=self.viscous_min,
        )

    def modal_damping(self, gains, corner: str = "heavy"):
        """Smallest damping ratio of the linearised loop at a corner (zeta_M, or zeta_L)."""
        return jaxhydro.control.modal_damping(self.corner_matrix(gains, corner))

    def ratios(self, gains) -> dict:
        lam = gains.K / gains.phi
        q_force = lam * self.period * self.c_gain_ratio_max / self.edge_force
        omega_p = jnp.sqrt(gains.k_p / self.mass)
        q_obs = self.edge_observer * omega_p / (gains.L1 + self.viscous_friction / self.mass)
        out = {"force_loop": q_force, "observer": q_obs}
        if self.edge_damping > 0:
            zeta = (gains.k_v + self.viscous_friction) / (
                2.0 * jnp.sqrt(gains.k_p * self.heaviest_mass)
            )
            out["damping"] = self.edge_damping / zeta
        if self.modal_scale > 0:
            out["modal"] = 1.0 - self.modal_damping(gains) / self.modal_scale
        if self.light_modal_scale > 0:
            out["modal_light"] = 1.0 - self.modal_damping(gains, "light") / self.light_modal_scale
        return out

    def __call__(self, gains):
        total = 0.0
        for q in self.ratios(gains).values():
            total = total + jax.nn.relu(q - self.onset) ** 2
        return self.weight * total / (1.0 - self.onset) ** 2


class SlidingBarrier(eqx.Module):
    """Per-sample penalty where K falls short of the eq. 19 gain the run's own trajectory
    asks for.

    ``q = D / K`` with ``D`` the run's :class:`jaxhydro.loop.SlidingGainDemand` (the power mean,
    p = 8, of the eq. 19 bound along the closed-loop trajectory: true position and pressures,
    the observer's velocity estimate, the controller's F_d'); the sample's cost gains
    ``weight * relu(q - onset)^2``. ``onset = 1``: no penalty while K covers the demand, the
    sliding condition of the paper holding along the run. It enters each sample's cost
    before the mean + CVaR aggregation, so a plant whose trajectory needs a larger K weighs
    in the tail like a plant that tracks badly.

    Raises ``ValueError`` if ``weight`` or ``onset`` is negative or not finite. See
    docs/design.md, Sliding demand.
    """

    metric: jh.loop.SlidingGainDemand = eqx.field(static=True)
    weight: float = eqx.field(static=True, default=1.0)
    onset: float = eqx.field(static=True, default=1.0)

    def __check_init__(self):
        for name in ("weight", "onset"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"SlidingBarrier.{name}: must be finite and >= 0, got {v!r}")

    def cost(self, extra_metrics: dict, gains, valid):
        """The penalty of one or more samples (0 where ``valid`` is false)."""
        demand = extra_metrics["sliding_gain_demand_N_s"]
        safe = jnp.where(valid, demand, jnp.zeros_like(demand))  # double where
        q = safe / gains.K
        return jnp.where(valid, self.weight * jax.nn.relu(q - self.onset) ** 2, 0.0)


def make_barrier(nominal: jh.PlantParams, uncertainty: jh.UncertaintyModel, options, **kwargs):
    """The :class:`StabilityBarrier` of an axis and uncertainty set (design-rule quantities)."""

    def ratio(name, end="hi"):
        if name in uncertainty.names and uncertainty[name].mode == "relative":
            return float(getattr(uncertainty[name], end))
        return 1.0

    r_max = max(ratio("valve_flow_gain") * ratio("bulk_modulus"), 1.0)
    return StabilityBarrier(
        period=float(options.control_period),
        c_gain_ratio_max=float(r_max),
        mass=float(nominal.mass),
        mass_max=float(nominal.mass) * max(ratio("mass"), 1.0),
        mass_min=float(nominal.mass) * min(ratio("mass", "lo"), 1.0),
        valve_min=min(ratio("valve_flow_gain", "lo"), 1.0),
        viscous_friction=float(nominal.viscous_friction),
        hydraulic_stiffness=float(
            jaxhydro.plant.hydraulic_stiffness(nominal, 0.5 * nominal.stroke)
        ),
        valve_max=max(ratio("valve_flow_gain"), 1.0),
        bulk_min=min(ratio("bulk_modulus", "lo"), 1.0),
        viscous_min=min(ratio("viscous_friction", "lo"), 1.0),
        **kwargs,
    )

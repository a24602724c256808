"""The tuning objective: robust loss of a batch of closed-loop runs, and its gradient.

:class:`Objective` bundles what is fixed during a tuning run (gain parametrisation, the
controller's nominal model, simulation options, loss configuration) and evaluates

    theta -> gains = design exp(theta) -> vmap(simulate_one) over the batch -> robust loss
                                                                              (+ barrier)

with each sample's cost raised by the sliding-demand penalty (:class:`SlidingBarrier`) where
its own trajectory asks for a larger sliding gain than K (eq. 19 along the run).

Every per-sample simulation of the tuner goes through :func:`simulate_one` (training
minibatches, CMA-ES candidates, the pool monitor, the worst-case search): the one place to
extend when scenarios carry more than a plant (a task: reference, load).

Gradients with respect to the trainable log-gains come in two modes:

- ``"reverse"`` (default): reverse mode through the scan, whose body is checkpointed, with
  per-sample gradients so that failed samples are dropped exactly and per-plant gradient
  outliers can be clipped (:meth:`Objective._reverse_masked`).
- ``"forward"``: forward-mode AD, one ``jax.jvp`` per trainable gain, batched with ``vmap``
  over the basis vectors (what ``jax.jacfwd`` does). Memory is independent of the number of
  control steps; a failed sample's tangent is dropped by ``jnp.where``.

**Per-plant gradient outliers** (``outlier_factor``). Measured on the bucket's default box
(512 plants x 4 s, float64, design gains): the 5 largest of 512 per-plant cost gradients carry
89 % of the squared norm; they belong to plants that chatter or sit on a limit cycle, whose cost
is rough in the gains (its exact derivative says nothing about the cost a step away). With
``outlier_factor = c > 0`` each valid plant's gradient is scaled down to at most ``c`` times the
median per-plant gradient norm of the batch before the loss's weights combine them.

**Stability barrier** (:class:`StabilityBarrier`): a penalty on the margins the design rules
know (the observer's convergence rate against the position loop's bandwidth, the force loop's
discrete gain), zero inside a safe region, so that the optimiser is kept
away from the stability edge instead of stepping over it and being pulled back.
"""

from __future__ import annotations

import itertools
import math

import equinox as eqx
import jax
import jax.numpy as jnp
from jax.flatten_util import ravel_pytree

import jaxhydro
import jaxhydro as jh

from ._gains import GainParametrisation

GRADIENT_MODES = ("forward", "reverse")


def simulate_one(plant, gains, model, options, initial_pressures, noise_key, task=None, metrics=()):
    """One closed-loop run for the tuner (metrics only). THE per-sample simulation of tuning/.

    Every training, candidate, monitor and worst-case evaluation goes through this function;
    ``task`` (reference and load of one scenario, or ``None``: the paper's sinusoid) is passed
    to :func:`jaxhydro.simulate` only when given.
    """
    kwargs = {} if task is None else {"task": task}
    return jh.simulate(
        plant,
        gains,
        model,
        options=options,
        initial_pressures=initial_pressures,
        noise_key=noise_key,
        save_trajectory=False,
        metrics=metrics,
        **kwargs,
    )


def _scenario_axes(scenarios: jh.Scenarios):
    """The batched per-sample arguments of :func:`simulate_one` (task only when present)."""
    task = getattr(scenarios, "task", None)
    base = (scenarios.plant, scenarios.initial_pressures, scenarios.noise_key)
    return base if task is None else (*base, task)


def simulate_batch(scenarios: jh.Scenarios, gains, model, options, metrics=()):
    """``vmap`` of :func:`simulate_one` over a batch of scenarios (shared gains)."""

    def one(plant, p0, key, task=None):
        return simulate_one(plant, gains, model, options, p0, key, task, metrics)

    return jax.vmap(one)(*_scenario_axes(scenarios))


class StabilityBarrier(eqx.Module):
    """Penalty on the stability margins of the design rules (:mod:`jaxhydro.control._design`).

    With ``r`` the largest true-to-nominal C_gain ratio of the uncertainty set, ``T`` the
    control period and ``m`` the nominal mass, ratios that reach 1 at an edge:

    - observer vs position loop: ``q_O = edge_observer sqrt(k_p/m) / (L1 + w/m)``. The
      observer's velocity estimate converges at a rate set by ``L1 + w/m`` (the sum of its
      error poles; the design rules put the double pole at ``2 omega_p``, so the sum is
      ``4 omega_p``). Measured on the bucket: unconstrained Adam runs lowered L1 and L2 (less
      sensor noise in u) while raising k_p, and when ``(L1 + w/m)/omega_p`` fell below ~1 the
      plants with twice the nominal mass went into a limit cycle (50-110 mm RMS) -- the cliff
      the gradient of the valid plants did not see. ``edge_observer = 1.5``.
    - force loop: ``q_F = (K/phi) T r / edge_force``; the loop chatters at the Nyquist
      frequency when ``(K/phi) T r`` approaches 1-2 (notes); ``edge_force = 2`` (CMA-ES's best
      bucket gains sit at 1.27, so an edge at 1 would exclude the better region).

    - position-loop damping at the heaviest plant: ``q_D = edge_damping / zeta``, ``zeta =
      (k_v + w) / (2 sqrt(k_p m_max))`` with ``m_max`` the largest mass of the uncertainty
      set. Measured on the bucket (seed 0, 4096 held-out plants, after the noise fix): the
      validation loss was lowest while zeta(m_max) was 0.32-0.40 and rose as Adam pushed it
      below 0.3 (k_p 4x, k_v 0.27x of the design values), when 14 corner plants (valve gain
      >= 1.3x, bulk modulus <= 0.77x, mass >= 1.65x) went into 1.7-3.8 mm limit cycles;
      the design rules give 1.87 (boom 0.72, stick 0.81). ``edge_damping = 0.25`` (0: off).

    - modal damping at the box's heavy, fast-valve, soft-oil corner: ``q_M = 1 - zeta_M /
      modal_scale``, ``zeta_M`` the smallest damping ratio of the linearised closed loop
      (:func:`jaxhydro.control.linearised_loop_matrix`: position loop, first-order force loop,
      observer with its friction estimate fed back by eq. 21) at the largest mass and valve
      gain and the smallest bulk modulus and viscous friction of the uncertainty set. It sees
      what ``q_D`` does not: the friction estimate reading a heavier mass's missing
      acceleration as friction, which a fast observer (large L2) feeds back. Measured on the
      bucket, 5 seeds x (Adam, CMA-ES), 4096 held-out plants each: the two runs with limit
      cycles (1.7-3.8 mm on 2-5 plants at valve >= 1.25x, bulk <= 0.83x, mass >= 1.58x)
      have zeta_M = -0.030 and 0.002, the one at 0.009 cycles at 2 mm on one of those
      plants, the seven at 0.020-0.26 are clean; the design rules give 0.47 (boom 0.26,
      stick 0.28), the tuned boom and stick runs 0.078-0.52; the weakest linear mode is at
      10-11 Hz (tuning/README.md, "Modal damping"). ``modal_scale = 0.1`` puts the onset at
      zeta_M = 0.03 and the full weight at the linear stability edge (0: off).

    - modal damping at the box's light, slow-valve, soft-oil corner: ``q_L = 1 - zeta_L /
      light_modal_scale``, ``zeta_L`` as ``zeta_M`` at the smallest mass, valve gain, bulk
      modulus and viscous friction of the uncertainty set. Measured on the boom (seeds 0 and
      3, tuning/README.md, "Light corner"): held-out plants with 0.51-0.55x the mass and
      0.54-0.57x the bulk modulus latched into the end stops, fully saturated, while Adam's
      first steps carried L2 up (restoring L2 alone restored them), and their own linearised
      loops' damping fell below ~0.1, the corner's to 0.035-0.04; the final gains of those
      runs have 0.17-0.19 there. ``light_modal_scale = 0.25`` (the tuner's default) puts
      the onset at zeta_L = 0.075 (0: off, this class's default).

    The Routh bound of the over-cancelled damping is not used: CMA-ES's best bucket gains
    exceed it 2x and are stable on every validation plant (the bound is linear and assumes
    the largest C_gain with the stiffest chamber at once).

    The barrier is ``weight * sum(relu(q - onset)^2) / (1 - onset)^2``: zero while every ratio
    stays below ``onset`` of its edge, ``weight`` per ratio at the edge.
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

    Why (tuning/README.md, "Sliding demand"): on the bucket (seed 4) every run whose K fell
    to <= 1.24e6 N/s had a held-out plant (heavy, soft oil, fast valve, loaded) in a limit
    cycle, and none of the 2048 training plants cycled with those gains; but 58 of them had
    ``q > 1`` (31 with the previous default's gains, K 1.42e6; the held-out plant 4.3):
    the signal the position costs did not carry (``python -m experiments.sliding_demand``).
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


class Objective(eqx.Module):
    """Robust loss of the closed loop as a function of the log-gains ``theta``."""

    param: GainParametrisation
    model: jh.NominalModel
    options: jh.SimulationOptions = eqx.field(static=True)
    loss_config: jh.LossConfig = eqx.field(static=True)
    outlier_factor: float = eqx.field(static=True, default=0.0)  # 0: no outlier clipping
    barrier: StabilityBarrier | None = None
    sliding: SlidingBarrier | None = None
    # Split the per-sample gradients of a batch over all host devices (``shard_map``) when
    # there are several and they divide the batch; each device computes exactly what the
    # single-device vmap computes for its block (the results are the same).
    sharded: bool = eqx.field(static=True, default=False)

    @property
    def scored_time(self) -> float:
        return jh.batch.scored_time(self.options)

    @property
    def metrics(self) -> tuple:
        """The extra streaming metrics the loss needs (the sliding demand, when used)."""
        return () if self.sliding is None else (self.sliding.metric,)

    def simulate(self, theta, scenarios: jh.Scenarios, options=None):
        """``vmap(simulate_one)`` of the batch with the gains of ``theta`` (metrics only)."""
        gains = self.param.gains(theta)
        return simulate_batch(
            scenarios,
            gains,
            self.model,
            self.options if options is None else options,
            self.metrics,
        )

    def sample_costs(self, result, gains):
        """Per-sample :class:`jaxhydro.batch.SampleCosts` of a batch or one run, the sliding
        penalty (when used) added to ``total``."""
        costs = jh.batch.sample_costs(
            result.metrics, result.status, self.loss_config, scored_time=self.scored_time
        )
        if self.sliding is None:
            return costs
        extra = self.sliding.cost(result.extra_metrics, gains, costs.valid)
        return eqx.tree_at(lambda c: c.total, costs, costs.total + extra)

    def penalty(self, theta):
        """The stability barrier of ``theta``'s gains (0 without a barrier)."""
        if self.barrier is None:
            return jnp.zeros((), jnp.result_type(*jax.tree.leaves(theta)))
        return self.barrier(self.param.gains(theta))

    def loss(self, theta, scenarios: jh.Scenarios):
        """``(loss, info)`` of the batch (``theta`` complete: both halves)."""
        result = self.simulate(theta, scenarios)
        costs = self.sample_costs(result, self.param.gains(theta))
        loss, info = jh.batch.aggregate(costs, self.loss_config)
        return loss + self.penalty(theta), info

    def barrier_ratios(self, trainable, fixed):
        """The barrier's margin ratios (:meth:`StabilityBarrier.ratios`, in name order) of the
        gains of ``(trainable, fixed)``, as one vector."""
        ratios = self.barrier.ratios(self.param.gains(eqx.combine(trainable, fixed)))
        return jnp.stack([ratios[k] for k in sorted(ratios)])

    def project_onto_barrier(self, trainable, fixed, reference, iterations: int = 6):
        """``trainable`` moved back to where no barrier ratio exceeds its onset (or its value
        at ``reference``, the point before the step, where that was already above; ``None``:
        the onset for every ratio).

        The closest point in log-gain space, by sequential linearisation: with ``x`` the
        point, each of ``iterations`` steps linearises the ratios at the current ``v``
        (``q(v) + J (y - v)``, ``J`` their Jacobian at ``v``) and moves to the closest point
        to ``x`` under the linearised limits, a quadratic programme with one inequality per
        ratio solved exactly by its KKT conditions over every subset of active ratios (at most
        2^4). The fixed point is the projection's KKT point: a ratio log-linear in the gains
        (the force loop's ``K/phi``) is met on its plane's normal exactly, several curved ones
        where an independent constrained solver meets them (tests/test_barrier_projection.py).
        Then the gain box (:meth:`GainParametrisation.project`). A point that exceeds nothing
        is returned unchanged (bit for bit).

        With ``barrier_projection`` the Adam run applies it after each step: the optimiser
        then slides along the barrier's onset instead of running into the penalty, whose
        steep gradient (weight per ratio over ``1 - onset``) carries Adam's momentum and
        second-moment estimate off for several steps. Off by default: measured, the gains
        that stay on the onset are not safe for every plant (tuning/README.md, "Barrier
        projection"). With ``barrier_step`` (and ``reference=None``) the Adam run moves only
        that fraction of the way to this point, the penalty's gradient kept out of Adam.
        """
        if self.barrier is None:
            return trainable
        vector, unflatten = ravel_pytree(trainable)

        def q(v):
            return self.barrier_ratios(unflatten(v), fixed)

        onset = jnp.asarray(self.barrier.onset, vector.dtype)
        q_point = q(vector)
        if reference is None:
            limit = jnp.full_like(q_point, onset)
        else:
            limit = jnp.maximum(onset, q(ravel_pytree(reference)[0]))

        def linearised_step(_, v):
            # q(v) and its Jacobian from one forward pass (what jax.jacrev computes).
            q_v, pullback = jax.vjp(q, v)
            (jac,) = jax.vmap(pullback)(jnp.eye(q_v.shape[0], dtype=q_v.dtype))
            excess = q_v - limit + jac @ (vector - v)  # the linearised ratios at `vector`
            return vector - jac.T @ _least_distance_multipliers(jac, excess)

        # A loop, not Python-unrolled: one copy of the Jacobian and the KKT solves in the
        # program (the unrolled form took ~30 s more to compile, JAX_LOG_COMPILES=1).
        v = jax.lax.fori_loop(0, iterations, linearised_step, vector)
        moved = jnp.any(q_point > limit)
        return self.param.project(unflatten(jnp.where(moved, v, vector)))

    def split_loss(self, trainable, fixed, scenarios: jh.Scenarios):
        return self.loss(eqx.combine(trainable, fixed), scenarios)

    def value_and_grad(self, trainable, fixed, scenarios: jh.Scenarios, mode: str = "reverse"):
        """``(loss, grad, info)``; ``grad`` is shaped like ``trainable``.

        ``mode``: ``"reverse"`` (per-sample, masked, outliers clipped) or ``"forward"`` (jvp
        per trainable gain, O(1) memory in the horizon; no outlier clipping).
        """
        if mode == "forward":
            return forward_value_and_grad(lambda t: self.split_loss(t, fixed, scenarios), trainable)
        if mode != "reverse":
            raise ValueError(f"gradient mode: unknown {mode!r}; choose from {GRADIENT_MODES}")
        if type(self).loss is not Objective.loss:
            # A subclass's own loss: plain reverse mode through it (a failed sample's NaN can
            # reach the gradient; use mode="forward" where that matters).
            (loss, info), grad = jax.value_and_grad(self.split_loss, has_aux=True)(
                trainable, fixed, scenarios
            )
            return loss, grad, info
        return self._reverse_masked(trainable, fixed, scenarios)[:3]

    def value_grad_and_costs(self, trainable, fixed, scenarios: jh.Scenarios):
        """``(loss, grad, info, costs)``: reverse mode as :meth:`value_and_grad`, plus the
        per-sample :class:`jaxhydro.batch.SampleCosts` (the paired acceptance test uses them)."""
        if type(self).loss is not Objective.loss:
            raise ValueError("value_grad_and_costs: needs the Objective's own loss")
        return self._reverse_masked(trainable, fixed, scenarios)

    def per_sample_grads(self, trainable, fixed, scenarios):
        """``(costs, grads)``: per-sample costs and their gradients (leading axis N)."""
        options, param, metrics = self.options, self.param, self.metrics

        # Everything array-valued is an argument (nothing traced is closed over), so that
        # the sharded form below passes it to every device as a replicated input.
        def per_sample(train, fixed, model, plant, p0, key, task=None):
            gains = param.gains(eqx.combine(train, fixed))
            result = simulate_one(plant, gains, model, options, p0, key, task, metrics)
            costs = self.sample_costs(result, gains)
            return costs.total, costs

        args = _scenario_axes(scenarios)
        batched = jax.vmap(
            jax.value_and_grad(per_sample, has_aux=True),
            in_axes=(None, None, None) + (0,) * len(args),
        )
        devices = len(jax.devices())
        if self.sharded and devices > 1 and scenarios.size % devices == 0:
            batched = _shard_over_batch(batched, len(args))
        (_, costs), grads = batched(trainable, fixed, self.model, *args)
        return costs, grads

    def _reverse_masked(self, trainable, fixed, scenarios):
        """Reverse mode with per-sample gradients, so that failed samples drop out exactly.

        In a batch gradient a failed sample's zero cotangent meets its NaN partials inside the
        scan (``0 * nan = nan``) and poisons the shared gains' gradient. Here each sample's
        cost gradient is computed on its own (``vmap`` of ``value_and_grad``: the same work
        as one batch gradient), optionally clipped (``outlier_factor``), and combined with the
        aggregation's weights ``dL/dc_i`` (mean + CVaR) by ``jnp.where``, which selects rather
        than multiplies.
        """
        config = self.loss_config
        costs, grads = self.per_sample_grads(trainable, fixed, scenarios)
        loss, info = jh.batch.aggregate(costs, config)
        grads = clip_outliers(grads, costs.valid, self.outlier_factor)

        def total_loss(total):
            return jh.batch.aggregate(eqx.tree_at(lambda c: c.total, costs, total), config)[0]

        weights = jax.grad(total_loss)(costs.total)

        def combine(g):
            w = weights.reshape(weights.shape + (1,) * (g.ndim - 1))
            valid = costs.valid.reshape(w.shape)
            return jnp.sum(jnp.where(valid, w * g, jnp.zeros_like(g)), axis=0)

        grad = jax.tree.map(combine, grads)
        if self.barrier is not None:
            value, g_barrier = jax.value_and_grad(lambda t: self.penalty(eqx.combine(t, fixed)))(
                trainable
            )
            loss = loss + value
            grad = jax.tree.map(jnp.add, grad, g_barrier)
        return loss, grad, info, costs


def _least_distance_multipliers(jac, excess):
    """Multipliers ``lam >= 0`` of ``min ||d||^2 subject to excess + jac d <= 0`` (``d = -jac^T
    lam``): the KKT conditions checked on every subset of active rows (a few: one per barrier
    ratio), the valid subset with the shortest ``d`` taken (no rows active if none is exceeded)."""
    n = excess.shape[0]
    gram = jac @ jac.T
    ridge = 1e-12 * (jnp.trace(gram) + 1.0)
    tol = 1e-9 * (1.0 + jnp.max(jnp.abs(excess)))

    def candidate(mask):
        g = jnp.where(mask[:, None] & mask[None, :], gram, 0.0)
        g = g + jnp.diag(jnp.where(mask, ridge, 1.0))
        lam = jnp.where(mask, jnp.linalg.solve(g, jnp.where(mask, excess, 0.0)), 0.0)
        slack = excess - gram @ lam  # the linearised ratios' excess after the move
        valid = jnp.all(lam >= -tol) & jnp.all(jnp.where(mask, True, slack <= tol))
        return lam, jnp.where(valid, lam @ gram @ lam, jnp.inf)

    # Every subset at once (a batch of 2^n small solves), the empty subset first: the first
    # valid subset of least norm (argmin's first minimum), lam = 0 if none is valid.
    masks = jnp.asarray(list(itertools.product((False, True), repeat=n)))
    lams, norms = jax.vmap(candidate)(masks)
    return lams[jnp.argmin(norms)]


def _shard_over_batch(fn, n_batched: int):
    """``fn(train, fixed, model, *batched)`` split over all host devices along the batch axis
    (``shard_map`` on the sweep's mesh): the first three arguments replicated, the outputs
    batched."""
    from jax.sharding import PartitionSpec

    from jaxhydro.batch._sweep import _BATCH_AXIS, _batch_mesh

    batch, shared = PartitionSpec(_BATCH_AXIS), PartitionSpec()
    return jax.shard_map(
        fn,
        mesh=_batch_mesh(),
        in_specs=(shared, shared, shared) + (batch,) * n_batched,
        out_specs=batch,
        # The scan's carry starts from replicated values and becomes per-device in the loop.
        check_vma=False,
    )


def clip_outliers(grads, valid, factor: float):
    """Scale each valid sample's gradient to at most ``factor`` x the median sample norm.

    ``grads``: a pytree with leading axis N (per-sample gradients). ``factor <= 0``: unchanged.
    Invalid samples are ignored in the median (their gradient is dropped later anyway).
    """
    if not factor or factor <= 0:
        return grads
    leaves = jax.tree.leaves(grads)
    sq = sum(
        jnp.reshape(jnp.where(jnp.isfinite(x), x, 0.0) ** 2, (x.shape[0], -1)).sum(1)
        for x in leaves
    )
    norm = jnp.sqrt(sq)
    finite_valid = valid & jnp.isfinite(norm)
    # Median of the valid norms: invalid ones are replaced by +/- inf in equal numbers would
    # bias it, so use nanmedian on a masked copy.
    median = jnp.nanmedian(jnp.where(finite_valid, norm, jnp.nan))
    limit = factor * jnp.where(jnp.isfinite(median) & (median > 0), median, jnp.inf)
    scale = jnp.where(finite_valid & (norm > limit), limit / jnp.where(norm > 0, norm, 1.0), 1.0)

    def apply(x):
        return x * scale.reshape(scale.shape + (1,) * (x.ndim - 1)).astype(x.dtype)

    return jax.tree.map(apply, grads)


def forward_value_and_grad(fun, params):
    """Value, gradient and aux of a scalar ``fun(params) -> (value, aux)`` by forward mode.

    One ``jax.jvp`` per scalar parameter along the basis vectors, vectorised with ``vmap``:
    the primal (and ``aux``) are computed once, unbatched; the result matches
    ``jax.value_and_grad(fun, has_aux=True)`` up to rounding.
    """
    vector, unravel = ravel_pytree(params)

    def flat(v):
        return fun(unravel(v))

    def push(tangent):
        return jax.jvp(flat, (vector,), (tangent,), has_aux=True)

    basis = jnp.eye(vector.size, dtype=vector.dtype)
    value, derivative, aux = jax.vmap(push, out_axes=(None, 0, None))(basis)
    return value, unravel(derivative), aux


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


def cast_floats(tree, dtype):
    """Cast every floating-point leaf of ``tree`` to ``dtype`` (Python floats included).

    Scenarios are sampled in float64 and then cast, so a float32 run sees the same plants as a
    float64 one (sampling directly in float32 would draw different numbers from the same key).
    """

    def cast(x):
        if isinstance(x, float) or (hasattr(x, "dtype") and jnp.issubdtype(x.dtype, jnp.floating)):
            return jnp.asarray(x, dtype)
        return x

    return jax.tree.map(cast, tree)


_ = math  # (kept for type-free helpers above)

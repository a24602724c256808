"""Sampled-data closed loop: controller at period T with zero-order hold, plant in diffrax.

An outer ``lax.scan`` runs one control period per iteration. Within a period the valve
command and the spool's start position are held and diffrax integrates the continuous
plant. The observer (eqs. 23-25) is digital, as on a real controller: one forward-Euler
update per sample from the sampled position and force. (Integrating it continuously against
held samples would bias its sampled position error by v T/2, which the L1 sigma injection
turns into a velocity-proportional acceleration error.)

Two integrators give the same result for fixed steps (tested):
- ``"steps"`` takes ``substeps`` fixed steps per period, unrolled: for explicit Runge-Kutta
  solvers the stages of the diffrax solver's Butcher tableau are unrolled too
  (:func:`_explicit_rk_step`; diffrax's own ``step`` loops over them in a ``while`` loop),
  other solvers call their ``step``. Fixed steps are known in advance, so this skips
  ``diffeqsolve``'s adaptive-loop machinery (a while loop per period); it is the fast
  default. On CPU also see :func:`jaxhydro.configure_cpu`.
- ``"diffeqsolve"`` calls :func:`diffrax.diffeqsolve` once per period with
  ``ConstantStepSize``, and ``"adaptive"`` with a ``PIDController`` (reference accuracy).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import ArrayLike, PRNGKeyArray

from ._controller import (
    Gains,
    NominalModel,
    desired_force,
    desired_force_rate_model,
    sliding_mode_control,
)
from ._integrate import PeriodArgs, integrate_period
from ._metrics import Metrics, accumulate, finalize, init_accumulator
from ._observer import ObserverState, observer_vector_field
from ._options import SimulationOptions
from ._params import PlantParams
from ._plant import (
    PlantState,
    clip_pressures,
    hydraulic_force,
    initial_plant_state,
)
from ._reference import SinusoidReference, paper_reference
from ._valve import spool_position

STATUS_OK = 0
STATUS_NONFINITE = 1
STATUS_SOLVER_FAILED = 2
STATUS_NONFINITE_INPUT = 4
_STATUS_TEXT = {
    STATUS_NONFINITE: "non-finite state",
    STATUS_SOLVER_FAILED: "solver failure",
    STATUS_NONFINITE_INPUT: "non-finite parameter or gain",
}


def status_message(status: int) -> str:
    """Human-readable text for a status flag (bit field; 0 = ok)."""
    status = int(status)
    if status == STATUS_OK:
        return "ok"
    return ", ".join(text for bit, text in _STATUS_TEXT.items() if status & bit)


class LoopState(eqx.Module):
    """What the loop carries from one control period to the next."""

    plant: PlantState
    observer: ObserverState
    spool: ArrayLike  # spool opening at the period start [V]
    force_desired: ArrayLike  # previous F_d, for the "difference" force-rate option [N]
    u: ArrayLike  # previous valve command [V]


class Trajectory(eqx.Module):
    """Everything sampled at the control instants t_k = k T (leading axis: time)."""

    t: ArrayLike  # [s]
    position: ArrayLike  # y [m]
    velocity: ArrayLike  # y' [m/s]
    p_cap: ArrayLike  # p1 [Pa]
    p_rod: ArrayLike  # p2 [Pa]
    position_hat: ArrayLike  # observer y_hat [m]
    velocity_hat: ArrayLike  # observer v_hat [m/s]
    friction_hat: ArrayLike  # observer Ff_hat (friction + load) [N]
    u: ArrayLike  # valve command held over [t_k, t_k + T) [V]
    u_unsaturated: ArrayLike  # eq. 20 before the +-max_voltage clip [V]
    force: ArrayLike  # true hydraulic force A1 p1 - A2 p2 [N]
    force_desired: ArrayLike  # F_d, eq. 21 [N]
    force_desired_rate: ArrayLike  # F_d' used in eq. 20 [N/s]
    reference: ArrayLike  # y_d [m]


class SimulationResult(eqx.Module):
    """Output of :func:`simulate`."""

    metrics: Metrics
    status: ArrayLike  # int bit field: 0 ok, 1 non-finite state, 2 solver failure, 4 bad input
    final: LoopState
    trajectory: Trajectory | None


def initial_loop_state(
    plant: PlantParams, model: NominalModel, reference, initial_pressures=None
) -> LoopState:
    """Plant at rest at y_d(0); observer starting at the measured position and nominal load."""
    y0 = reference(0.0)[0] + jnp.zeros_like(jnp.asarray(plant.stroke))
    plant_state = initial_plant_state(plant, y0, initial_pressures)
    zero = jnp.zeros_like(y0)
    observer = ObserverState(y0, zero, model.external_load + zero)
    return LoopState(plant_state, observer, zero, zero, zero)


def simulate(
    plant: PlantParams,
    gains: Gains,
    model: NominalModel | None = None,
    *,
    options: SimulationOptions = SimulationOptions(),
    reference: SinusoidReference | None = None,
    initial_pressures: tuple[ArrayLike, ArrayLike] | None = None,
    noise_key: PRNGKeyArray | None = None,
    save_trajectory: bool = True,
) -> SimulationResult:
    """Simulate the sampled-data closed loop of one axis.

    **Arguments:**

    - ``plant``: true plant parameters (SI units).
    - ``gains``: controller and observer gains.
    - ``model``: the controller's nominal model; default: matched to ``plant``.
    - ``options``: static configuration (:class:`SimulationOptions`).
    - ``reference``: y_d(t); default the paper's sinusoid ``L/2 + 0.4 L sin(0.1 pi t)``.
    - ``initial_pressures``: ``(p1, p2)`` at t = 0 [Pa]; default the null pressures that
      hold the load with a centred valve.
    - ``noise_key``: PRNG key for pressure-sensor noise of rms ``plant.pressure_noise_std``.
    - ``save_trajectory``: also return the sampled :class:`Trajectory`; with ``False`` only
      the streaming metrics are kept (memory independent of the horizon).

    Pure, and ``jit``/``vmap``/``grad`` compatible (vmap over batched ``plant``, ``gains``,
    ``initial_pressures`` or ``noise_key``). A run whose state becomes non-finite, whose
    solver fails, or whose parameters/gains are non-finite is reported in ``status``, never
    hidden.
    """
    if model is None:
        model = NominalModel.from_plant(plant)
    if reference is None:
        reference = paper_reference(model.stroke)
    period = options.control_period
    n = options.num_steps
    dtype = jnp.result_type(plant.area_cap, gains.K, float)
    state0 = initial_loop_state(plant, model, reference, initial_pressures)
    state0 = jax.tree.map(lambda x: jnp.asarray(x, dtype), state0)
    if noise_key is None:
        noise = jnp.zeros((n, 2), dtype)
    else:
        noise = jax.random.normal(noise_key, (n, 2), dtype) * plant.pressure_noise_std
    final_start = options.duration * 0.9

    def step(carry, xs):
        loop, acc, status = carry
        k, (noise_cap, noise_rod) = xs
        t = k.astype(dtype) * period
        ps, obs = loop.plant, loop.observer
        p_cap_m, p_rod_m = ps.p_cap + noise_cap, ps.p_rod + noise_rod
        force_m = model.area_cap * p_cap_m - model.area_rod * p_rod_m
        ref = reference(t)
        obs_rate = observer_vector_field(obs, ps.position, force_m, gains, model)
        f_d = desired_force(
            ref,
            ps.position,
            obs.velocity_hat,
            obs.friction_hat,
            gains,
            model,
            options.friction_compensation,
        )
        f_d_rate = desired_force_rate_model(
            ref,
            obs.velocity_hat,
            obs_rate.velocity_hat,
            obs_rate.friction_hat,
            gains,
            model,
            options.friction_compensation,
        )
        if options.force_rate == "difference":
            f_d_rate = jnp.where(k > 0, (f_d - loop.force_desired) / period, f_d_rate)
        ctrl = sliding_mode_control(
            ps.position, obs.velocity_hat, p_cap_m, p_rod_m, f_d, f_d_rate, gains, model
        )
        args = PeriodArgs(ctrl.u, loop.spool, t, plant)
        ps_next, failed = integrate_period(ps, t, period, args, options)
        obs_next = jax.tree.map(lambda x, dx: x + period * dx, obs, obs_rate)
        ps_next = clip_pressures(ps_next, plant)
        spool_next = spool_position(ctrl.u, loop.spool, period, plant.spool_time_constant)
        force_true = hydraulic_force(ps.p_cap, ps.p_rod, plant)
        du = jnp.where(k > 0, ctrl.u - loop.u, 0.0)
        saturated = jnp.abs(ctrl.u_unsaturated) >= model.max_voltage
        acc = accumulate(
            acc,
            t,
            ps.position - ref[0],
            force_true - f_d,
            saturated,
            du,
            options.metric_start,
            final_start,
        )
        finite = jnp.all(
            jnp.stack([jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves((ps_next, obs_next))])
        )
        # Bits from bool casts, not jnp.where(cond, 0, bit): with the latter, reverse-mode AD
        # of a vmapped simulate (jax.grad of a batch loss that reads status) segfaults in
        # jax 0.10.2 (tuning/ found it; repro in tests/test_tuning.py).
        status = (
            status
            | (~finite).astype(jnp.int32) * STATUS_NONFINITE
            | jnp.asarray(failed).astype(jnp.int32) * STATUS_SOLVER_FAILED
        )
        record = None
        if save_trajectory:
            record = Trajectory(
                t,
                ps.position,
                ps.velocity,
                ps.p_cap,
                ps.p_rod,
                obs.position_hat,
                obs.velocity_hat,
                obs.friction_hat,
                ctrl.u,
                ctrl.u_unsaturated,
                force_true,
                f_d,
                f_d_rate,
                ref[0],
            )
        return (LoopState(ps_next, obs_next, spool_next, f_d, ctrl.u), acc, status), record

    # Traced parameters skip PlantParams' validation (its run-time tier is this flag): an inf
    # mass or boundary layer can leave the state finite, so check the inputs themselves.
    inputs_finite = jnp.all(
        jnp.stack([jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves((plant, gains, model))])
    )
    status0 = (~inputs_finite).astype(jnp.int32) * STATUS_NONFINITE_INPUT  # bool cast, see step()
    carry0 = (state0, init_accumulator(dtype), status0)
    xs = (jnp.arange(n), (noise[:, 0], noise[:, 1]))
    # Per-step checkpoint: no effect on the forward pass or forward-mode AD; in reverse mode
    # the scan stores only each step's carry and recomputes the body in the backward pass,
    # which on CPU is ~2x faster than storing every residual and ~16x smaller
    # (benchmarks/bench_gradient.py).
    (final, acc, status), traj = jax.lax.scan(jax.checkpoint(step, prevent_cse=False), carry0, xs)
    return SimulationResult(finalize(acc), status, final, traj)

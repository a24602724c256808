"""Integration of the continuous plant over one control period (valve command held).

``integrate_period`` advances the plant state over ``[t0, t0 + T]`` with the command and the
spool's start position held (zero-order hold). Integrators (``SimulationOptions.integrator``):

- ``"steps"`` takes ``substeps`` fixed steps per period, unrolled: for explicit Runge-Kutta
  solvers the stages of the diffrax solver's Butcher tableau are unrolled too
  (:func:`_explicit_rk_step`; diffrax's own ``step`` loops over them in a ``while`` loop),
  other solvers call their ``step``. Fixed steps are known in advance, so this skips
  ``diffeqsolve``'s adaptive-loop machinery (a while loop per period); it is the fast
  default. On CPU also see :func:`jaxhydro.configure_cpu`.
- ``"diffeqsolve"`` calls :func:`diffrax.diffeqsolve` once per period with
  ``ConstantStepSize``, and ``"adaptive"`` with a ``PIDController``.
"""

from __future__ import annotations

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import ArrayLike

from ._loads import AbstractLoad, NoLoad
from ._params import PlantParams
from ._plant import PlantState, plant_vector_field
from ._solvers import SOLVERS
from ._valve import spool_position


class PeriodArgs(eqx.Module):
    """What is held over one control period."""

    u: ArrayLike  # valve command [V]
    spool_start: ArrayLike  # spool opening at the period start [V]
    t_start: ArrayLike  # [s]
    plant: PlantParams
    load: AbstractLoad = NoLoad()  # task load F(t, y, v) [N], on top of plant.external_load


def _rate(elapsed, state: PlantState, args: PeriodArgs) -> PlantState:
    """Plant derivative a time ``elapsed`` [s] after the period start."""
    spool = spool_position(args.u, args.spool_start, elapsed, args.plant.spool_time_constant)
    task = args.load(args.t_start + elapsed, state.position, state.velocity)
    return plant_vector_field(state, spool, args.plant, task)


def _vector_field(t, state: PlantState, args: PeriodArgs) -> PlantState:
    return _rate(t - args.t_start, state, args)


_TERM = diffrax.ODETerm(_vector_field)


def _explicit_tableau(solver):
    """(a_lower, b_sol, c) of an explicit Runge-Kutta solver, or None for other solvers."""
    if isinstance(solver, diffrax.Euler):
        return (), (1.0,), ()
    if isinstance(solver, diffrax.AbstractERK):
        tab = solver.tableau
        return (
            tuple(tuple(float(a) for a in row) for row in tab.a_lower),
            tuple(float(b) for b in tab.b_sol),
            tuple(float(c) for c in tab.c),
        )
    return None


def _stage_rate(elapsed: float, state: PlantState, args: PeriodArgs) -> PlantState:
    # Time enters through the spool's response to the held command and the task load, here
    # at a time ``elapsed`` [s] after the period start known when tracing. A static offset
    # is exact (t - t_start rounds by up to ulp(t): 0.2 % of h/2 at t = 20 s in float32) and
    # lets XLA share the spool decay between stages at equal offsets.
    return _rate(elapsed, state, args)


def _explicit_rk_step(tableau, elapsed: float, h: float, y, args):
    """One explicit Runge-Kutta step of the plant, stages unrolled in Python.

    ``elapsed``: start of the step after the period start [s] (static). The same arithmetic
    as the diffrax solver's ``step`` (``y_i = y0 + h sum_j a_ij k_j``, ``y1 = y0 + h sum_j
    b_j k_j``), but diffrax runs the stages in a ``while`` loop over a stacked stage array;
    unrolled, a period is a few fused elementwise kernels: on CPU several times faster for
    batched runs and about 20x faster under ``jax.grad``.
    """
    a_lower, b_sol, c = tableau

    def combine(coefs, ks):
        # y + h sum_j coefs_j k_j over the nonzero coefficients (leaf by leaf)
        used = [(a, k) for a, k in zip(coefs, ks, strict=True) if a != 0.0]
        if not used:
            return y
        coefs, ks = zip(*used, strict=True)
        return jax.tree.map(
            lambda y0, *kk: y0 + h * sum(a * ki for a, ki in zip(coefs, kk, strict=True)),
            y,
            *ks,
        )

    ks = [_stage_rate(elapsed, y, args)]
    for a_row, c_i in zip(a_lower, c, strict=True):
        ks.append(_stage_rate(elapsed + c_i * h, combine(a_row, ks), args))
    return combine(b_sol, ks)


def integrate_period(state: PlantState, t0, period, args: PeriodArgs, options):
    """Integrate the plant over one control period; returns (state, solver failed).

    ``options``: a :class:`~jaxhydro.SimulationOptions` (solver, integrator, substeps).
    """
    solver = SOLVERS[options.solver]()
    h = period / options.substeps
    if options.integrator == "steps":
        tableau = _explicit_tableau(solver)
        if tableau is not None:
            for i in range(options.substeps):
                state = _explicit_rk_step(tableau, i * h, h, state, args)
            return state, jnp.asarray(False)
        solver_state = solver.init(_TERM, t0, t0 + h, state, args)
        for i in range(options.substeps):
            ta = t0 + i * h
            state, _, _, solver_state, result = solver.step(
                _TERM, ta, ta + h, state, args, solver_state, made_jump=False
            )
        return state, jnp.asarray(False)
    t1 = t0 + period
    if options.integrator == "diffeqsolve":
        # ConstantStepSize takes ceil((t1 - t0)/dt0) steps; with t0 = k T the rounded t1 - t0
        # can exceed substeps * h and give substeps + 1 uneven steps (1, 1/3, 2/3 of h for
        # substeps = 2). dt0 from the rounded interval gives exactly substeps equal steps.
        controller, max_steps = diffrax.ConstantStepSize(), options.substeps + 2
        h = (t1 - t0) / options.substeps
    else:
        controller = diffrax.PIDController(rtol=options.rtol, atol=options.atol)
        max_steps = 100_000
    sol = diffrax.diffeqsolve(
        _TERM,
        solver,
        t0,
        t1,
        h,
        state,
        args,
        saveat=diffrax.SaveAt(t1=True),
        stepsize_controller=controller,
        max_steps=max_steps,
        throw=False,
    )
    final = jax.tree.map(lambda x: x[-1], sol.ys)
    return final, sol.result != diffrax.RESULTS.successful

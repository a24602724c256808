"""Integration of the continuous plant over one control period (valve command held).

``integrate_period`` advances the plant state over ``[t0, t0 + T]`` with the command and the
spool's start position held (zero-order hold). Integrators (``SimulationOptions.integrator``):

- ``"steps"`` takes ``substeps`` fixed steps per period, unrolled: for explicit Runge-Kutta
  solvers the stages of the diffrax solver's Butcher tableau are unrolled too
  (:func:`_explicit_rk_step`; diffrax's own ``step`` loops over them in a ``while`` loop),
  other solvers call their ``step``. Fixed steps are known in advance, so this skips
  ``diffeqsolve``'s adaptive-loop machinery (a while loop per period); it is the fast
  default. On CPU also see :func:`jaxhydro.configure_cpu`. ``solver="etdrk4"`` is an
  exponential RK4 that integrates the laminar orifice modes exactly (:func:`_etd_rk4_step`).
  ``"rk4p"`` and ``"etdrk4p"`` are RK4 and ETDRK4 with the stage pressures projected onto
  [0, relief] before the field is evaluated at a stage (``project`` in
  :func:`_explicit_rk_step`, :func:`_etd_rk4_step`).
- ``"diffeqsolve"`` calls :func:`diffrax.diffeqsolve` once per period with
  ``ConstantStepSize``, and ``"adaptive"`` with a ``PIDController``.
- ``"reference"``: the reference-accuracy mode (:func:`_reference_period`): adaptive steps
  with an error estimate on the state scaled by (stroke, 1 m/s, P_S), the accuracy reference
  for the fixed-step integrators.

Stiffness. Near a vanishing orifice drop (a chamber at the tank or the supply
pressure: resting against an end stop, a start at 0 Pa) the laminar orifice mode
``lambda = beta k_v |u| / (V sqrt(p_tr))`` (:func:`pressure_stiffness`) reaches 4.0e3 1/s
for the nominal boom and 6.7e3 1/s at the box corner (k_v x1.4, beta x1.2): with RK4 (real
stability limit h lambda = 2.785) that needs h <= 0.42 ms, at least 5 substeps of a 2 ms
period. End-stop contact (k = 1e8 N/m on a 150 kg bucket: 0.8e3 rad/s) and the pressure gates
are resolved by accuracy, not stability. The default (``SimulationOptions``: RK4, 6 substeps,
h = 0.33 ms, h lambda <= 2.23 at the box corner) stays within 0.1 % of stroke and of P_S of
the reference integrator. See docs/design.md, Integrator substeps.

Events inside a step. Where the stiff modes are integrated exactly (ETDRK4), the fixed-step
error at h = 1 ms comes from events that fall inside a step: an end-stop impact (contact
stiffness 1e8 N/m, a kink at first contact), a chamber emptied to the p = 0 gate, a velocity
reversal through the friction's smoothing band (2 mm/s), and a chamber drained through the
turbulent orifice into the laminar region within one step (its stiffness grows from ~0 to
its laminar value there, while ETDRK4 freezes it at the step start). Each leaves a local
velocity error the lightly damped hydraulic spring mode (omega_h = sqrt(beta A^2 / (V m)),
h omega_h ~ 0.3 at 1 ms) turns into a pressure oscillation; these errors shrink with h,
not with the method's order.
"""

from __future__ import annotations

import math

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import ArrayLike

from ._cylinder import PlantState, chamber_volumes, clip_pressures, plant_vector_field
from ._loads import AbstractLoad, NoLoad
from ._params import PlantParams
from ._solvers import EXPONENTIAL_SOLVERS, PROJECTED_SOLVERS, SOLVERS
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


def _explicit_rk_step(
    tableau, elapsed: float, h: float, y, args, project: bool = False, rate=_stage_rate
):
    """One explicit Runge-Kutta step of the plant, stages unrolled in Python.

    ``elapsed``: start of the step after the period start [s] (static). The same arithmetic
    as the diffrax solver's ``step`` (``y_i = y0 + h sum_j a_ij k_j``, ``y1 = y0 + h sum_j
    b_j k_j``), but diffrax runs the stages in a ``while`` loop over a stacked stage array;
    unrolled, a period is a few fused elementwise kernels. See docs/design.md, Unrolled
    Runge-Kutta stages. ``project``: the stage states ``y_i`` have their pressures projected
    onto [0, relief] before the field is evaluated there (see :func:`_etd_rk4_step`).
    ``rate(elapsed, y, args)``: the field (default the single axis's; the arm passes its own,
    :mod:`jaxhydro.arm._closed_loop`, with ``project`` off).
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

    ks = [rate(elapsed, y, args)]
    for a_row, c_i in zip(a_lower, c, strict=True):
        y_i = combine(a_row, ks)
        if project:
            y_i = clip_pressures(y_i, args.plant)
        ks.append(rate(elapsed + c_i * h, y_i, args))
    return combine(b_sol, ks)


def pressure_stiffness(state: PlantState, spool, plant: PlantParams):
    """Diagonal of the pressure Jacobian, (d p1'/d p1, d p2'/d p2) [1/s] (both <= 0).

    ``-beta/V_i (k_v |s| r'(dp_i) + C_ip)`` with ``r`` the regularised root
    (:func:`~jaxhydro.plant.regularised_sqrt`) and ``dp_i`` the drop across chamber i's orifice:
    the laminar orifice mode. At a vanishing drop ``r' = p_tr^(-1/2)`` and the mode reaches
    ``beta k_v u_max / (V_L sqrt(p_tr))``, up to 6.7e3 1/s in the default uncertainty box
    (boom) -- h lambda = 6.7 at h = 1 ms, beyond any explicit method's stability interval.
    The pressure gates are ignored (the mode exists on both sides of them).
    """
    ps, pt, ptr = plant.supply_pressure, plant.tank_pressure, plant.transition_pressure
    extend = spool >= 0
    drop1 = jnp.where(extend, ps - state.p_cap, state.p_cap - pt)
    drop2 = jnp.where(extend, state.p_rod - pt, ps - state.p_rod)
    v1, v2 = chamber_volumes(state.position, plant)
    gain = plant.valve_flow_gain * jnp.abs(spool)

    def root_slope(dp):
        # d/dx [x (x^2 + c^2)^(-1/4)] = (x^2/2 + c^2) (x^2 + c^2)^(-5/4)
        s = dp * dp + ptr * ptr
        return (0.5 * dp * dp + ptr * ptr) / (s * jnp.sqrt(jnp.sqrt(s)))

    l1 = -plant.bulk_modulus / v1 * (gain * root_slope(drop1) + plant.leakage)
    l2 = -plant.bulk_modulus / v2 * (gain * root_slope(drop2) + plant.leakage)
    return l1, l2


def _series(z, k: int, terms: int):
    # phi_k(z) = sum_j z^j / (j + k)!, the first ``terms`` terms, Horner form
    acc = jnp.zeros_like(z) + 1.0 / math.factorial(k + terms - 1)
    for j in range(terms - 2, -1, -1):
        acc = acc * z + 1.0 / math.factorial(j + k)
    return acc


def _etd_weights(z):
    """The ETDRK4 weights of ``z = h lambda`` (elementwise, z <= 0), accurate for all z.

    Returns ``(e^(z/2), phi_1(z/2), e^z, w_0, w_mid, w_1)`` with ``phi_k(z) = sum_j z^j /
    (j + k)!`` and the Cox-Matthews weights of the step's stage rates

        w_0 = phi_1 - 3 phi_2 + 4 phi_3,  w_mid = phi_2 - 2 phi_3,  w_1 = -phi_2 + 4 phi_3

    (of ``z``). One ``expm1`` and one division per element: ``e^(z/2) = 1 + expm1(z/2)``,
    ``e^z = (e^(z/2))^2``. For ``|z| >= 1``: ``phi_1(z/2) = expm1(z/2) / (z/2)``, ``phi_1(z) =
    phi_1(z/2) (1 + e^(z/2)) / 2``, ``phi_2 = (phi_1 - 1)/z``, ``phi_3 = (phi_2 - 1/2)/z``. For
    ``|z| < 1``, where those quotients cancel: ``phi_3`` from its series truncated below the
    dtype's rounding (float64: 16 terms, truncation below 1e-17; float32: 9 terms), then the
    recurrence the other way, ``phi_2 = 1/2 + z phi_3``, ``phi_1 = 1 + z phi_2`` (no
    cancellation), and ``phi_1(z/2) = 2 phi_1(z) / (1 + e^(z/2))``. Both branches see safe
    arguments, so gradients stay finite.
    """
    double = jnp.finfo(jnp.result_type(z)).eps < 1e-10
    small = jnp.abs(z) < 1.0
    zs = jnp.where(small, z, 0.0)
    phi3_s = _series(zs, 3, 16 if double else 9)
    phi2_s = 0.5 + zs * phi3_s
    phi1_s = 1.0 + zs * phi2_s
    em1 = jnp.expm1(0.5 * z)
    e_half = 1.0 + em1
    inv = 1.0 / jnp.where(small, 1.0 + e_half, z)
    phi1_half = 2.0 * jnp.where(small, phi1_s, em1) * inv
    phi1 = jnp.where(small, phi1_s, 0.5 * phi1_half * (1.0 + e_half))
    phi2 = jnp.where(small, phi2_s, (phi1 - 1.0) * inv)
    phi3 = jnp.where(small, phi3_s, (phi2 - 0.5) * inv)
    return (
        e_half,
        phi1_half,
        e_half * e_half,
        phi1 - 3.0 * phi2 + 4.0 * phi3,
        phi2 - 2.0 * phi3,
        4.0 * phi3 - phi2,
    )


def _etd_rk4_step(
    elapsed: float, h: float, y: PlantState, args: PeriodArgs, project: bool = False
) -> PlantState:
    """One exponential RK4 step (Cox-Matthews ETDRK4) with a diagonal stiff pressure part.

    The vector field is split exactly as ``f(x) = L x + N(x)`` with ``L = diag(0, 0, l1,
    l2)`` frozen at the step start (:func:`pressure_stiffness`) and ``N = f - L x``. With
    ``E = e^(hL)``, ``E2 = e^(hL/2)``, ``P = phi_1(hL/2)`` and the weights of
    :func:`_etd_weights`:

        a  = E2 x0 + h/2 P N(x0)
        b  = E2 x0 + h/2 P N(a)
        c  = E2 a  + h/2 P (2 N(b) - N(x0))
        x1 = E x0 + h (w_0 N(x0) + 2 w_mid (N(a) + N(b)) + w_1 N(c))

    The laminar orifice modes are integrated exactly (any h lambda), the rest by RK4-like
    stages: with L = 0 the step is the classical RK4 step (position and velocity always take
    it). ``project``: the stage states a, b, c have their pressures projected onto [0,
    relief] (:func:`~jaxhydro.plant.clip_pressures`) before the field is evaluated there, as
    the step's result is: a stage that overshoots a pressure gate would otherwise evaluate
    the hydraulic force and the orifice flows at a negative pressure the gate then holds.
    Four field evaluations per step. Static ``elapsed``/``h`` [s] as in
    :func:`_explicit_rk_step`.
    """
    plant = args.plant
    k0 = _stage_rate(elapsed, y, args)
    spool0 = spool_position(args.u, args.spool_start, elapsed, plant.spool_time_constant)
    l1, l2 = pressure_stiffness(y, spool0, plant)
    w1, w2 = _etd_weights(h * l1), _etd_weights(h * l2)

    def split(x, k):
        # N(x) = f(x) - L x, leaf by leaf (L = 0 on position and velocity)
        return PlantState(k.position, k.velocity, k.p_cap - l1 * x.p_cap, k.p_rod - l2 * x.p_rod)

    def stage(base, n):
        # E2 base + h/2 phi1(hL/2) n on pressures; base + h/2 n on position and velocity
        x = PlantState(
            base.position + 0.5 * h * n.position,
            base.velocity + 0.5 * h * n.velocity,
            w1[0] * base.p_cap + 0.5 * h * w1[1] * n.p_cap,
            w2[0] * base.p_rod + 0.5 * h * w2[1] * n.p_rod,
        )
        return clip_pressures(x, plant) if project else x

    n0 = split(y, k0)
    a = stage(y, n0)
    na = split(a, _stage_rate(elapsed + 0.5 * h, a, args))
    b = stage(y, na)
    nb = split(b, _stage_rate(elapsed + 0.5 * h, b, args))
    c = stage(a, jax.tree.map(lambda p, q: 2.0 * p - q, nb, n0))
    nc = split(c, _stage_rate(elapsed + h, c, args))

    def final(y0, w, k0, ka, kb, kc):
        return w[2] * y0 + h * (w[3] * k0 + 2.0 * w[4] * (ka + kb) + w[5] * kc)

    def rk4(y0, k0, ka, kb, kc):
        return y0 + h / 6.0 * (k0 + 2.0 * (ka + kb) + kc)

    return PlantState(
        rk4(y.position, n0.position, na.position, nb.position, nc.position),
        rk4(y.velocity, n0.velocity, na.velocity, nb.velocity, nc.velocity),
        final(y.p_cap, w1, n0.p_cap, na.p_cap, nb.p_cap, nc.p_cap),
        final(y.p_rod, w2, n0.p_rod, na.p_rod, nb.p_rod, nc.p_rod),
    )


def _scales(plant: PlantParams) -> PlantState:
    # Natural units of the state: stroke [m], 1 m/s, supply pressure [Pa].
    one = jnp.ones_like(jnp.asarray(plant.stroke))
    ps = plant.supply_pressure * one
    return PlantState(plant.stroke * one, one, ps, ps)


def _scaled_field(t, z: PlantState, args: PeriodArgs) -> PlantState:
    scale = _scales(args.plant)
    x = jax.tree.map(lambda a, b: a * b, z, scale)
    return jax.tree.map(lambda a, b: a / b, _vector_field(t, x, args), scale)


_SCALED_TERM = diffrax.ODETerm(_scaled_field)
REFERENCE_MAX_STEPS = 4096  # per control period

REFERENCE_SOLVERS = {"tsit5": diffrax.Tsit5, "dopri8": diffrax.Dopri8, "kvaerno5": diffrax.Kvaerno5}


def _reference_period(state: PlantState, t0, t1, args: PeriodArgs, options):
    """The ``"reference"`` integrator: adaptive steps with an error estimate, scaled state.

    ``options.reference_solver``: ``"tsit5"`` (default), ``"dopri8"`` or ``"kvaerno5"`` (an
    L-stable ESDIRK, for the laminar orifice modes at any step; slower per step). The state
    is divided by (stroke, 1 m/s, P_S, P_S), so ``options.reference_rtol``/``_atol`` are
    relative to those scales (1e-10: 0.04 nm of a 0.4 m stroke, 1.4 mPa of 14 MPa);
    unscaled, an atol in pascals near p = 0 drives the step size to nothing. See
    docs/design.md, Reference integrator tolerance. The PID
    controller rejects steps across the pressure gates' and the end stops' kinks (the
    end-stop force is continuous, :func:`~jaxhydro.plant.end_stop_force`), so no event
    location is needed.
    """
    scale = _scales(args.plant)
    z0 = jax.tree.map(lambda a, b: a / b, state, scale)
    controller = diffrax.PIDController(
        rtol=options.reference_rtol, atol=options.reference_atol, pcoeff=0.3, icoeff=0.4
    )
    sol = diffrax.diffeqsolve(
        _SCALED_TERM,
        REFERENCE_SOLVERS[options.reference_solver](),
        t0,
        t1,
        (t1 - t0) / options.substeps,  # first trial step
        z0,
        args,
        saveat=diffrax.SaveAt(t1=True),
        stepsize_controller=controller,
        max_steps=REFERENCE_MAX_STEPS,
        throw=False,
    )
    final = jax.tree.map(lambda x, b: x[-1] * b, sol.ys, scale)
    return final, sol.result != diffrax.RESULTS.successful


def integrate_period(state: PlantState, t0, period, args: PeriodArgs, options):
    """Integrate the plant over one control period; returns (state, solver failed).

    ``options``: a :class:`~jaxhydro.SimulationOptions` (solver, integrator, substeps).
    """
    h = period / options.substeps
    project = options.solver in PROJECTED_SOLVERS
    if options.integrator == "steps" and options.solver in EXPONENTIAL_SOLVERS:
        for i in range(options.substeps):
            state = _etd_rk4_step(i * h, h, state, args, project)
            state = clip_pressures(state, args.plant)
        return state, jnp.asarray(False)
    solver = SOLVERS[options.solver]()
    if options.integrator == "steps":
        tableau = _explicit_tableau(solver)
        if tableau is not None:

            def substep(elapsed, state):
                state = _explicit_rk_step(tableau, elapsed, h, state, args, project)
                # Project onto [0, relief] after every step, not only per period: a step that
                # crosses a pressure gate overshoots it, and the overshoot (a negative
                # pressure the gate then holds) would persist to the period's end. See
                # docs/design.md, Per-substep pressure projection.
                return clip_pressures(state, args.plant)

            if options.unroll_substeps:  # None (auto) outside run_sweep: the loop
                for i in range(options.substeps):
                    state = substep(i * h, state)
            else:
                # One substep in a fori_loop: the same arithmetic with a traced offset, and a
                # program substeps times smaller (faster to compile, slower to run). See
                # docs/design.md, Substep loop or unrolled substeps.
                state = jax.lax.fori_loop(
                    0, options.substeps, lambda i, s: substep(i * h, s), state
                )
            return state, jnp.asarray(False)
        solver_state = solver.init(_TERM, t0, t0 + h, state, args)
        for i in range(options.substeps):
            ta = t0 + i * h
            state, _, _, solver_state, result = solver.step(
                _TERM, ta, ta + h, state, args, solver_state, made_jump=False
            )
        return state, jnp.asarray(False)
    t1 = t0 + period
    if options.integrator == "reference":
        return _reference_period(state, t0, t1, args, options)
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

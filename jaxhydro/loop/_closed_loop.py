"""Sampled-data closed loop composed of swappable parts, one control period per scan step.

An outer ``lax.scan`` runs one control period ``T`` per iteration. At each sample ``t_k``:

1. the **sensor** (:class:`~jaxhydro.loop.AbstractSensor`) measures the plant;
2. the **observer** (:class:`~jaxhydro.control.AbstractObserver`; the paper's eqs. 23-25 by default)
   estimates velocity, friction and their rates from the measured position and force, and
   advances digitally (one forward-Euler update per sample, as on a real controller);
3. the **controller** (:class:`~jaxhydro.control.AbstractController`; eq. 20-21 by default) computes
   the valve command from the **reference** (:class:`~jaxhydro.loop.AbstractReference`) and the
   estimates;
4. the command is held (zero-order hold) and the plant, with the task **load**
   (:class:`~jaxhydro.plant.AbstractLoad`) in its force balance, is integrated over the period
   (:func:`~jaxhydro.plant.integrate_period`);
5. every **metric** (:class:`~jaxhydro.loop.AbstractMetric`) updates its accumulator, and the
   run's status collects non-finite states, solver failures and physically implausible
   behaviour.

Each part is an ``eqx.Module`` and a pytree: a batch of parts with batched leaves vmaps like
a batch of plants. The paper's configuration is the default composition.
"""

from __future__ import annotations

import enum
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import ArrayLike, PRNGKeyArray

from .._util import is_concrete as _is_concrete
from ..control._gains import Gains, NominalModel
from ..control._systems import ControllerInput, ControlSystem, as_control_system
from ..plant._cylinder import PlantState, clip_pressures, hydraulic_force, initial_plant_state
from ..plant._loads import AbstractLoad, NoLoad
from ..plant._params import PlantParams
from ..plant._period import PeriodArgs, integrate_period
from ..plant._valve import spool_position
from ._metrics import AbstractMetric, Metrics, StepSample, accumulate, finalize, init_accumulator
from ._options import SimulationOptions
from ._references import AbstractReference, check_reference, paper_reference
from ._sensors import AbstractSensor, PressureNoiseSensor


class RESULTS(enum.IntFlag):
    """Per-sample status of a run: a bit field, ``RESULTS.ok`` (0) when no check failed.

    Status arrays (``SimulationResult.status``, ``SweepResult.status``) hold these bits as
    integers, so ``status == RESULTS.ok`` and ``status & RESULTS.left_stroke`` work on NumPy and
    JAX arrays alike; ``RESULTS(int(s)).message`` says in words which checks failed.
    """

    ok = 0
    nonfinite_state = 1
    solver_failed = 2
    nonfinite_input = 4
    left_stroke = 8
    observer_implausible = 16
    pressure_pinned = 32
    large_error = 64
    chattering = 128

    @property
    def message(self) -> str:
        """The failed checks in words, ``"ok"`` when none failed."""
        if self == RESULTS.ok:
            return "ok"
        return ", ".join(_MESSAGES[flag] for flag in RESULTS if flag and flag in self)


_MESSAGES = {
    RESULTS.nonfinite_state: "non-finite state",
    RESULTS.solver_failed: "solver failure",
    RESULTS.nonfinite_input: "non-finite parameter or gain",
    RESULTS.left_stroke: "piston left the stroke",
    RESULTS.observer_implausible: "observer estimate implausible",
    RESULTS.pressure_pinned: "pressure pinned at a bound",
    RESULTS.large_error: "RMS error beyond max_rms_error_fraction of the stroke",
    RESULTS.chattering: "valve command chatters beyond max_valve_variation_fraction",
}


def status_message(status: int) -> str:
    """:attr:`RESULTS.message` of an integer status (bit field; 0 = ok)."""
    return RESULTS(int(status)).message


class LoopState(eqx.Module):
    """What the loop carries from one control period to the next."""

    plant: PlantState
    observer: Any  # the observer's state (ObserverState for the paper's)
    controller: Any  # the controller's state (previous F_d for the paper's)
    spool: ArrayLike  # spool opening at the period start [V]
    u: ArrayLike  # previous valve command [V]
    pinned_time: ArrayLike  # time a chamber pressure has sat at a clip bound [s]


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
    u_unsaturated: ArrayLike  # command before the +-max_voltage clip [V]
    force: ArrayLike  # true hydraulic force A1 p1 - A2 p2 [N]
    force_desired: ArrayLike  # F_d, eq. 21 [N]
    force_desired_rate: ArrayLike  # F_d' used in eq. 20 [N/s]
    reference: ArrayLike  # y_d [m]
    load: ArrayLike  # task load F(t_k, y, v) [N] (on top of plant.external_load)

    # SI unit of each field (the CSV header of :meth:`to_csv`: ``t [s]``, ``position [m]``, ...).
    UNITS = {
        "t": "s",
        "position": "m",
        "velocity": "m/s",
        "p_cap": "Pa",
        "p_rod": "Pa",
        "position_hat": "m",
        "velocity_hat": "m/s",
        "friction_hat": "N",
        "u": "V",
        "u_unsaturated": "V",
        "force": "N",
        "force_desired": "N",
        "force_desired_rate": "N/s",
        "reference": "m",
        "load": "N",
    }

    def to_dict(self) -> dict:
        """``{field: numpy array}`` in SI units (:attr:`UNITS`), in field order."""
        import dataclasses

        import numpy as np

        return {f.name: np.asarray(getattr(self, f.name)) for f in dataclasses.fields(self)}

    def to_csv(self, path) -> None:
        """Write one run as CSV, one row per control instant, header with units
        (``t [s],position [m],...``), written atomically (mode 0644). No pandas needed;
        ``jaxhydro.loop.RecordedReference``'s CSV reader reads the ``t [s]`` and ``position [m]``
        columns back. ``ValueError`` for a batched trajectory (index one run first:
        ``jax.tree.map(lambda x: x[i], traj)``)."""
        import io

        import numpy as np

        from ..io._files import atomic_write_text

        data = self.to_dict()
        t = data["t"]
        if t.ndim != 1:
            raise ValueError(
                f"to_csv: one run expected (t of shape [T]), got t of shape {t.shape}; index a "
                "batched trajectory first"
            )
        columns = np.column_stack(
            [np.broadcast_to(v, t.shape).astype(float) for v in data.values()]
        )
        buf = io.StringIO()
        buf.write(",".join(f"{k} [{self.UNITS[k]}]" for k in data) + "\n")
        np.savetxt(buf, columns, delimiter=",", fmt="%.17g")
        atomic_write_text(path, buf.getvalue())


class SimulationResult(eqx.Module):
    """Output of :func:`simulate`."""

    metrics: Metrics
    status: ArrayLike  # int bit field, 0 = ok (:func:`status_message`)
    final: LoopState
    trajectory: Trajectory | None
    extra_metrics: dict  # {name: value} of the ``metrics=(...)`` passed to simulate


def _flag(condition, bit):
    # Bits from bool casts, not jnp.where(cond, bit, 0): with the latter, reverse-mode AD of a
    # vmapped simulate (jax.grad of a batch loss that reads status) segfaults in jax 0.10.2
    # (repro in tests/test_tuning.py).
    return jnp.asarray(condition).astype(jnp.int32) * bit


def _is_inexact(x) -> bool:
    if isinstance(x, (bool, int, str)) or x is None:
        return False
    return isinstance(x, float) or jnp.issubdtype(jnp.result_type(x), jnp.inexact)


def _all_concrete(*trees) -> bool:
    return all(_is_concrete(x) for x in jax.tree.leaves(trees))


def _inexact_leaves(tree):
    return [x for x in jax.tree.leaves(tree) if _is_inexact(x)]


def initial_loop_state(
    plant: PlantParams,
    model: NominalModel,
    reference,
    control: ControlSystem,
    initial_pressures=None,
    dtype=None,
) -> LoopState:
    """Plant at rest at y_d(0); observer and controller in their initial states."""
    y0 = reference(0.0)[0] + jnp.zeros_like(jnp.asarray(plant.stroke))
    plant_state = initial_plant_state(plant, y0, initial_pressures)
    zero = jnp.zeros_like(y0)
    dtype = jnp.result_type(y0) if dtype is None else dtype
    observer = control.observer.init(y0, model)
    controller = control.controller.init(model, dtype)
    return LoopState(plant_state, observer, controller, zero, zero, zero)


def _metric_names(metrics) -> None:
    seen = set()
    for m in metrics:
        if not isinstance(m, AbstractMetric):
            raise ValueError(f"simulate: metrics must be AbstractMetric instances, got {m!r}")
        for name in m.names:
            if name in seen:
                raise ValueError(f"simulate: metric name {name!r} is given twice")
            seen.add(name)


def simulate(
    plant: PlantParams,
    gains: Gains | ControlSystem,
    model: NominalModel | None = None,
    *,
    options: SimulationOptions = SimulationOptions(),
    reference: AbstractReference | None = None,
    load: AbstractLoad | None = None,
    task=None,
    sensor: AbstractSensor | None = None,
    metrics: tuple[AbstractMetric, ...] = (),
    initial_pressures: tuple[ArrayLike, ArrayLike] | None = None,
    noise_key: PRNGKeyArray | None = None,
    save_trajectory: bool = True,
) -> SimulationResult:
    """Simulate the sampled-data closed loop of one axis (module docstring).

    **Arguments:**

    - ``plant``: true plant parameters (SI units).
    - ``gains``: the paper's flat :class:`Gains` (eq. 20-21 controller and eq. 23-25
      observer), or any :class:`ControlSystem` (controller + observer).
    - ``model``: the controller's nominal model; default: matched to ``plant``.
    - ``options``: static configuration (:class:`SimulationOptions`).
    - ``reference``: y_d(t) (:class:`AbstractReference`); default the paper's sinusoid
      ``L/2 + 0.4 L sin(0.1 pi t)``.
    - ``load``: task load F(t, y, v) [N] opposing extension, on top of the plant's constant
      ``external_load`` (:class:`AbstractLoad`); default none.
    - ``task``: a :class:`~jaxhydro.Task` (reference and load together), instead of
      ``reference`` and ``load``.
    - ``sensor``: measurement model; default :class:`PressureNoiseSensor` (pressure noise of
      rms ``plant.pressure_noise_std`` when ``noise_key`` is given).
    - ``metrics``: further :class:`AbstractMetric` s, returned in ``extra_metrics``.
    - ``initial_pressures``: ``(p1, p2)`` at t = 0 [Pa]; default the null pressures that
      hold the load with a centred valve.
    - ``noise_key``: PRNG key of the sensor noise (drawn step by step inside the loop).
    - ``save_trajectory``: also return the sampled :class:`Trajectory`; with ``False`` only
      the streaming metrics are kept (memory independent of the horizon).

    Pure, and ``jit``/``vmap``/``grad`` compatible (vmap over batched plants, gains, tasks,
    initial pressures or keys). A run whose state becomes non-finite, whose solver fails,
    whose inputs are non-finite, or that behaves implausibly (leaves the stroke, observer
    estimates outside the physical range, a pressure pinned at a bound, an RMS error beyond
    ``options.max_rms_error_fraction`` of the stroke) is reported in ``status``, never
    hidden.
    """
    if task is not None:
        if reference is not None or load is not None:
            raise ValueError("simulate: give either task or reference/load, not both")
        reference, load = task.reference, task.load
    if model is None:
        model = NominalModel.from_plant(plant)
    if reference is None:
        reference = paper_reference(model.stroke)
    if load is None:
        load = NoLoad()
    if sensor is None:
        sensor = PressureNoiseSensor()
    if _all_concrete(reference, plant.stroke):
        # A concrete reference (also one closed over by a jitted function) is checked up
        # front: a clear error, not a run against an end stop. Traced ones (batched tasks
        # inside vmap) are checked by run_sweep / sample_tasks, and the status reports runs.
        with jax.ensure_compile_time_eval():
            check_reference(reference, plant.stroke, options.duration, options.control_period)
    metrics = tuple(metrics)
    _metric_names(metrics)
    control = as_control_system(gains)
    period = options.control_period
    n = options.num_steps
    dtype = jnp.result_type(plant.area_cap, *_inexact_leaves(control), float)
    state0 = initial_loop_state(plant, model, reference, control, initial_pressures, dtype)
    state0 = jax.tree.map(lambda x: jnp.asarray(x, dtype), state0)
    final_start = options.duration * 0.9
    stroke = plant.stroke
    stroke_tol = options.stroke_tolerance * stroke
    speed_limit = (
        options.observer_speed_factor
        * plant.valve_flow_gain
        * plant.max_voltage
        * jnp.sqrt(plant.supply_pressure)
        / plant.area_rod
    )

    def step(carry, k):
        loop, acc, extra, status = carry
        t = k.astype(dtype) * period
        ps = loop.plant
        meas = sensor(ps, plant, noise_key, k)
        force_m = hydraulic_force(meas.p_cap, meas.p_rod, model)
        ref = reference(t)
        est, obs_next = control.observer(loop.observer, meas.position, force_m, model, period)
        inputs = ControllerInput(t, k, ref, meas, force_m, est)
        out, ctrl_next = control.controller(inputs, loop.controller, model, options)
        args = PeriodArgs(out.u, loop.spool, t, plant, load)
        ps_next, failed = integrate_period(ps, t, period, args, options)
        ps_next = clip_pressures(ps_next, plant)
        spool_next = spool_position(out.u, loop.spool, period, plant.spool_time_constant)
        force_true = hydraulic_force(ps.p_cap, ps.p_rod, plant)
        task_load = load(t, ps.position, ps.velocity) + jnp.zeros_like(t)
        du = jnp.where(k > 0, out.u - loop.u, 0.0)
        saturated = jnp.abs(out.u_unsaturated) >= model.max_voltage
        acc = accumulate(
            acc,
            t,
            ps.position - ref[0],
            force_true - out.force_desired,
            saturated,
            du,
            options.metric_start,
            final_start,
        )
        if metrics:
            sample = StepSample(
                t=t,
                active=t >= options.metric_start,
                final=t >= final_start,
                position=ps.position,
                velocity=ps.velocity,
                p_cap=ps.p_cap,
                p_rod=ps.p_rod,
                reference=ref,
                u=out.u,
                u_unsaturated=out.u_unsaturated,
                du=du,
                force=force_true,
                force_desired=out.force_desired,
                load=task_load,
                velocity_hat=est.velocity_hat,
                force_desired_rate=out.force_desired_rate,
                period=period,
            )
            extra = tuple(m.update(a, sample, plant) for m, a in zip(metrics, extra, strict=True))
        finite = jnp.all(
            jnp.stack(
                [jnp.all(jnp.isfinite(x)) for x in _inexact_leaves((ps_next, obs_next, ctrl_next))]
            )
        )
        left = (ps.position < -stroke_tol) | (ps.position > stroke + stroke_tol)
        implausible = (
            (est.position_hat < -0.5 * stroke)
            | (est.position_hat > 1.5 * stroke)
            | (jnp.abs(est.velocity_hat) > speed_limit)
        )
        relief = plant.relief_pressure
        at_bound = ((ps_next.p_cap <= 0) | (ps_next.p_rod <= 0) | (ps_next.p_cap >= relief)) | (
            ps_next.p_rod >= relief
        )
        pinned_time = jnp.where(at_bound, loop.pinned_time + period, 0.0)
        status = (
            status
            | _flag(~finite, RESULTS.nonfinite_state)
            | _flag(failed, RESULTS.solver_failed)
            | _flag(left, RESULTS.left_stroke)
            | _flag(implausible, RESULTS.observer_implausible)
            | _flag(pinned_time > options.max_pinned_time, RESULTS.pressure_pinned)
        )
        record = None
        if save_trajectory:
            record = Trajectory(
                t,
                ps.position,
                ps.velocity,
                ps.p_cap,
                ps.p_rod,
                est.position_hat,
                est.velocity_hat,
                est.friction_hat,
                out.u,
                out.u_unsaturated,
                force_true,
                out.force_desired,
                out.force_desired_rate,
                ref[0],
                task_load,
            )
        loop_next = LoopState(ps_next, obs_next, ctrl_next, spool_next, out.u, pinned_time)
        return (loop_next, acc, extra, status), record

    # Traced parameters skip PlantParams' validation (its run-time tier is this flag): an inf
    # mass or boundary layer can leave the state finite, so check the inputs themselves.
    inputs = _inexact_leaves((plant, control, model, reference, load))
    inputs_finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in inputs]))
    status0 = _flag(~inputs_finite, RESULTS.nonfinite_input)
    extra0 = tuple(m.init(dtype) for m in metrics)
    carry0 = (state0, init_accumulator(dtype), extra0, status0)
    # Per-step checkpoint: no effect on the forward pass or forward-mode AD; in reverse mode
    # the scan stores only each step's carry and recomputes the body in the backward pass
    # (see docs/design.md, "Checkpointed scan").
    (final, acc, extra, status), traj = jax.lax.scan(
        jax.checkpoint(step, prevent_cse=False), carry0, jnp.arange(n)
    )
    result_metrics = finalize(acc)
    large = result_metrics.rms_position_error_m > options.max_rms_error_fraction * stroke
    status = status | _flag(large, RESULTS.large_error)
    mean_step = acc.total_variation / jnp.maximum(acc.count, 1.0)  # mean |u_k - u_{k-1}| [V]
    chatters = mean_step > options.max_valve_variation_fraction * 2 * plant.max_voltage
    status = status | _flag(chatters, RESULTS.chattering)
    extra_metrics = {}
    for m, a in zip(metrics, extra, strict=True):
        extra_metrics.update(m.finalize(a))
    return SimulationResult(result_metrics, status, final, traj, extra_metrics)

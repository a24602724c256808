"""Parameter estimation from machine logs through the differentiable plant model.

:func:`estimate_parameters` fits chosen :class:`~jaxhydro.PlantParams` fields to one or more
logged experiments (:class:`~jaxhydro.io.Log`) by replaying the logged valve command through the
same plant (:func:`~jaxhydro.plant.plant_vector_field`) and integrator
(:func:`~jaxhydro.plant.integrate_period`, command held over each sample interval, exact spool lag)
that the closed-loop simulation uses: an open-loop output-error fit.

**Objective.** Weighted least squares of the position and both chamber pressures,
``sum_k [(y_k - y^_k)/s_y]^2 + [(p1_k - p1^_k)/s_p]^2 + [(p2_k - p2^_k)/s_p]^2``, with the
sensor standard deviations of :class:`SensorNoise` (position: Gaussian noise and the
quantisation step ``q``, variance ``std^2 + q^2/12``), plus a weak Gaussian prior on the free
parameters (``prior_sigma`` in log units: a factor ``e`` by default) that keeps directions the
data do not inform bounded and leaves informed ones untouched (their data information is
``10^4-10^6`` times larger). Solved by ``optimistix.least_squares`` with
``optimistix.LevenbergMarquardt`` (forward-mode Jacobian; damped normal equations by
``lineax.Normal(lineax.Cholesky())``: half the time of the default QR on a 30,000 x 86
Jacobian, with the same estimates), all of it jit-compiled. Each segment's Jacobian is
computed by its own forward-mode pass (``p + 4`` directions, a custom JVP) rather than the
``p + 4 S`` directions of a dense Jacobian: 8x fewer for 20 segments. Termination: RMS norms,
``rtol = atol = 1e-4`` (a last step that changes the weighted residuals by 1e-4 RMS moves the
estimates by ~0.02 standard errors).

**Parametrisation.** Positive parameters are fitted in log space relative to the start value,
``value = start exp(z)``; ``stribeck_ratio`` as ``1 + (start - 1) exp(z)``; ``external_load``
and ``tank_pressure`` (which may be zero) linearly, ``value = start + scale z``. All ``z`` are
O(1), which the damping of Levenberg-Marquardt (a multiple of the identity) needs.

**Segments (multiple shooting without continuity constraints).** An open-loop replay of a long
log drifts: position integrates the flow, so a 30 % valve-gain error moves a 20 s replay by
centimetres, the piston of the model reaches an end stop the machine never touched, and the
least-squares landscape becomes ragged. Each log is therefore cut into segments of
``segment_duration`` (default 1 s); every segment starts from its own initial state
``(y, v, p1, p2)``, a nuisance parameter initialised from the measurement at the segment start
(velocity from a local line fit of the position) and *estimated with the physical parameters*.
Periodic resets to the *measured* state were rejected: a reset inherits the sensor error
(a quantised position offset of up to q/2 persists over the whole segment, the position is an
integrator), which biases the fit and makes its standard errors optimistic. With estimated
initial states the model of every segment is exact and the Gauss-Newton covariance is that of
a correct model. Continuity between segments is not imposed: it would add information on the
initial states only, couple all segments into one long, drifting trajectory again, and the
segments are long compared with the hydraulic time constants (tens of ms), so the initial
states are well determined by the data of their own segment. Measured in
``benchmarks/bench_identify.py`` on 20 s bucket logs: 0.5 s segments take twice the time of
1 s ones for the same accuracy, 4 s segments let the replay drift into a wrong minimum (errors
of hundreds of percent), 1 s and 2 s are equally good; 1 s is the default.

**Uncertainty.** At the optimum, the Gauss-Newton information ``F = J^T W J`` (plus the
prior's diagonal) in the fitted coordinates gives the covariance in sandwich form
``F^-1 M F^-1``, ``M = sum_c s_c^2 kappa_c J_c^T W_c J_c`` over the channels ``c`` (y, p1,
p2): ``s_c^2`` the channel's residual variance (``r^T W r / (N - P)`` per channel: 1 when the
sensor noise is right), ``kappa_c >= 1`` the long-run variance factor of its residuals'
autocorrelation (Bartlett window of ``max_lag`` samples). White residuals give ``M = F`` and
the textbook ``s^2 F^-1``. The correction matters for the position: a quantised position
that moves slowly has a quantisation error that is constant over many samples, not white
noise of variance ``q^2/12``, and white-noise standard errors of the parameters the position
informs (valve gain, friction, load) are then too small (measured in
``benchmarks/bench_identify.py``). The block of the physical parameters (segment states
marginalised) gives standard errors (log-space standard errors are relative ones) and
correlations. The identifiability report uses the data-only information of the physical
parameters (Schur complement over the segment states) in relative units: its condition number,
and its eigen-directions whose standard error exceeds ``max_relative_se``, named by the
parameters with the largest components. A parameter whose relative standard error exceeds
``max_relative_se`` (default 0.25), or that dominates such a direction, is flagged
``identifiable = False``: its value in :attr:`EstimationResult.plant` is the prior (start)
value, not the fit.

**Sensor noise assumptions.** Independent between channels; the autocorrelation correction
covers correlation in time within a channel. Unmodelled dynamics show up as ``s^2`` well above
1 and as ``kappa`` well above 1 in the pressure channels: the report warns, and the standard
errors, though inflated, then describe a wrong model.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from collections.abc import Sequence
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx
from jaxtyping import Array, Float, PRNGKeyArray

from ..batch._uncertainty import (
    UNCERTAIN_QUANTITIES,
    Uncertain,
    UncertaintyModel,
    default_uncertainty,
)
from ..io._logs import Log, validate_log
from ..loop._options import SimulationOptions
from ..plant._cylinder import PlantState, clip_pressures, initial_plant_state
from ..plant._params import AXES, PLANT_FIELDS, UNITS, PlantParams, axis_provenance
from ..plant._period import PeriodArgs, integrate_period
from ..plant._valve import spool_position

# Fields that can be estimated, and how each is parametrised (module docstring).
LOG_FIELDS = (
    "valve_flow_gain",
    "bulk_modulus",
    "coulomb_friction",
    "viscous_friction",
    "mass",
    "leakage",
    "spool_time_constant",
    "dead_volume_cap",
    "dead_volume_rod",
    "stribeck_velocity",
    "supply_pressure",
)
EXCESS_FIELDS = ("stribeck_ratio",)
LINEAR_FIELDS = ("external_load", "tank_pressure")
ESTIMABLE = LOG_FIELDS + EXCESS_FIELDS + LINEAR_FIELDS
DEFAULT_FREE = (
    "valve_flow_gain",
    "bulk_modulus",
    "coulomb_friction",
    "viscous_friction",
    "external_load",
    "mass",
)
# Start values for fields whose shipped nominal is 0 (or 1 for the Stribeck ratio), where a
# log-space fit can not start.
_DEFAULT_START = {
    "viscous_friction": 1000.0,
    "coulomb_friction": 100.0,
    "leakage": 1e-13,
    "spool_time_constant": 0.002,
    "stribeck_ratio": 1.3,
}
# Scale of the linear fields [N, Pa] when their start value is 0.
_LINEAR_SCALE = {"external_load": 1000.0, "tank_pressure": 1e5}
_VELOCITY_SCALE = 1e-3  # scale of the segment initial velocities [m/s]


class SensorNoise(eqx.Module):
    """Sensor noise model: white Gaussian noise per channel, position quantisation.

    - ``position_std``: Gaussian noise of the position sensor [m] (before quantisation; the
      default 2 um dithers the quantisation, so that its error is random, as that of a real
      sensor with electrical noise; without it, the quantisation error of a slowly moving
      piston is a deterministic, correlated error, the same in every synthetic log of the
      same trajectory);
    - ``position_resolution``: quantisation step of the position sensor [m] (0 = none);
    - ``pressure_std``: Gaussian noise of each pressure transducer [Pa] (also ``ps``).
    """

    position_std: float = eqx.field(static=True, default=2e-6)
    position_resolution: float = eqx.field(static=True, default=1e-5)
    pressure_std: float = eqx.field(static=True, default=5e4)

    def __check_init__(self):
        for name in ("position_std", "position_resolution", "pressure_std"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not v >= 0:
                raise ValueError(f"SensorNoise.{name}: must be a number >= 0, got {v!r}")
        if self.position_sigma <= 0:
            raise ValueError("SensorNoise.position_std: position_std or resolution must be > 0")
        if self.pressure_std <= 0:
            raise ValueError("SensorNoise.pressure_std: must be > 0 (weights are 1/std)")

    @property
    def position_sigma(self) -> float:
        """Standard deviation of the position error, sqrt(std^2 + q^2/12) [m]."""
        return math.sqrt(self.position_std**2 + self.position_resolution**2 / 12)


# -- excitation ----------------------------------------------------------------------------

EXCITATIONS = ("chirp", "multistep", "prbs", "chirp+prbs")
_LFSR_TAPS = {5: (5, 3), 6: (6, 5), 7: (7, 6), 8: (8, 6, 5, 4), 9: (9, 5), 10: (10, 7)}


def _prbs_bits(order: int, n: int, seed: int) -> np.ndarray:
    """Maximal-length LFSR sequence (period 2^order - 1) of ``n`` bits, nonzero seed."""
    taps = _LFSR_TAPS[order]
    state = (seed % (2**order - 1)) + 1
    out = np.empty(n, dtype=np.int8)
    for i in range(n):
        out[i] = state & 1
        bit = 0
        for t in taps:
            bit ^= (state >> (order - t)) & 1
        state = (state >> 1) | (bit << (order - 1))
    return out


def excitation_signal(
    kind: str,
    duration: float,
    dt: float = 0.002,
    *,
    amplitude: float = 2.0,
    f0: float = 0.2,
    f1: float = 8.0,
    step_time: float = 0.25,
    seed: int = 0,
    max_voltage: float = 10.0,
) -> tuple[np.ndarray, np.ndarray]:
    """A valve command for identification experiments: ``(t [s], u [V])``, ``n = duration/dt+1``.

    - ``"chirp"``: ``amplitude sin(2 pi (f0 t + (f1 - f0) t^2 / (2 duration)))``, a linear sweep
      ``f0 -> f1`` [Hz] (low frequencies excite friction and load, high ones the oil stiffness);
    - ``"multistep"``: levels drawn uniformly in ``[-amplitude, amplitude]``, held ``step_time``
      [s] each (seeded), zero-mean;
    - ``"prbs"``: ``+-amplitude`` from a maximal-length pseudo-random binary sequence clocked at
      ``step_time``; its steps excite the pressure transients that identify the bulk modulus;
    - ``"chirp+prbs"``: half the amplitude of each.

    Valve limits: ``|u| <= amplitude <= max_voltage`` (``ValueError`` otherwise). Stroke
    limits: an open-loop command integrates into position, and no command alone can keep an
    unknown plant inside its stroke. Run the excitation around a **mild proportional position
    hold**, ``u = u_exc + k_hold (y_c - y)`` (slow: ``k_hold`` of ~20 V/m gives a ~3 s time
    constant on the bucket, well below the excitation band), as :func:`simulate_log` does with
    ``position_hold``; the logged command is the total, which is what the fit replays. The
    sweep's lowest frequency sets the displacement: ``A k_q / (2 pi f0)`` with ``k_q`` the
    velocity per volt (about 15 mm/s/V for the bucket), so keep ``f0`` above ~0.1 Hz.
    """
    if kind not in EXCITATIONS:
        raise ValueError(f"excitation_signal: kind: unknown {kind!r}; choose from {EXCITATIONS}")
    for name, v in (("duration", duration), ("dt", dt), ("step_time", step_time)):
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise ValueError(f"excitation_signal: {name} must be a number > 0 [s], got {v!r}")
    if not duration >= 10 * dt:
        raise ValueError(f"excitation_signal: duration must be >= 10 dt, got {duration!r}")
    if not (0 < amplitude <= max_voltage):
        raise ValueError(
            f"excitation_signal: amplitude must lie in (0, max_voltage = {max_voltage}] V, "
            f"got {amplitude!r}"
        )
    if not (0 < f0 < f1 <= 0.5 / dt):
        raise ValueError(
            f"excitation_signal: need 0 < f0 < f1 <= Nyquist {0.5 / dt} Hz, got {f0!r}, {f1!r}"
        )
    n = int(round(duration / dt)) + 1
    t = np.arange(n) * dt

    # Clock index of each sample: rounded first, so that t = k step_time is on its clock edge.
    clock = np.floor(np.round(t / step_time, 9)).astype(int)

    def chirp(a):
        return a * np.sin(2 * np.pi * (f0 * t + (f1 - f0) * t**2 / (2 * duration)))

    def prbs(a):
        clocks = int(clock[-1]) + 1
        order = next(o for o in sorted(_LFSR_TAPS) if 2**o - 1 >= clocks or o == 10)
        bits = _prbs_bits(order, clocks, seed)
        return a * (2.0 * bits[np.minimum(clock, clocks - 1)] - 1.0)

    if kind == "chirp":
        u = chirp(amplitude)
    elif kind == "prbs":
        u = prbs(amplitude)
    elif kind == "chirp+prbs":
        u = chirp(amplitude / 2) + prbs(amplitude / 2)
    else:
        clocks = int(clock[-1]) + 1
        levels = np.random.default_rng(seed).uniform(-amplitude, amplitude, clocks)
        levels = np.clip(levels - levels.mean(), -amplitude, amplitude)
        u = levels[np.minimum(clock, clocks - 1)]
    return t, np.clip(u, -amplitude, amplitude)


# -- replay ----------------------------------------------------------------------------------


def _period_step(plant: PlantParams, dt: float, options: SimulationOptions):
    """One sample interval of the open-loop plant: (state, spool), (u, ps) -> next."""

    def step(carry, xs):
        state, spool = carry
        u, ps = xs
        p = plant
        if ps is not None:
            p = eqx.tree_at(
                lambda q: (q.supply_pressure, q.relief_pressure),
                plant,
                (ps, jnp.maximum(plant.relief_pressure, ps)),
            )
        u = jnp.clip(u, -p.max_voltage, p.max_voltage)
        new, _ = integrate_period(state, 0.0, dt, PeriodArgs(u, spool, 0.0, p), options)
        new = clip_pressures(new, p)
        spool = spool_position(u, spool, dt, p.spool_time_constant)
        return (new, spool), new

    return step


def replay(
    plant: PlantParams,
    state0: PlantState,
    u: Float[Array, " n"],
    dt: float,
    *,
    spool0=None,
    ps: Float[Array, " n"] | None = None,
    substeps: int = 2,
    solver: str = "rk4",
) -> PlantState:
    """Open-loop response to the command ``u`` [V] held over each ``dt`` [s] from ``state0``.

    Returns the states at the ``n + 1`` sample times (``state0`` first). ``spool0``: spool
    opening at the start [V] (default ``u[0]``, settled); ``ps``: supply pressure per
    interval [Pa] (default the constant ``plant.supply_pressure``). The same integrator as
    :func:`~jaxhydro.simulate` (``substeps`` fixed steps of ``solver`` per interval).
    """
    options = SimulationOptions(
        control_period=dt, duration=dt, metric_start=0.0, substeps=substeps, solver=solver
    )
    u = jnp.asarray(u)
    spool0 = u[0] if spool0 is None else spool0
    step = _period_step(plant, dt, options)
    if ps is None:
        (_, _), states = jax.lax.scan(lambda c, x: step(c, (x, None)), (state0, spool0), u)
    else:
        (_, _), states = jax.lax.scan(step, (state0, spool0), (u, jnp.asarray(ps)))
    return jax.tree.map(lambda a, b: jnp.concatenate([jnp.asarray(a)[None], b]), state0, states)


# -- synthetic logs --------------------------------------------------------------------------


def simulate_log(
    plant: PlantParams,
    u: Float[Array, " n"],
    dt: float = 0.002,
    *,
    key: PRNGKeyArray,
    noise: SensorNoise = SensorNoise(),
    position_hold: float = 20.0,
    position_target: float | None = None,
    y0: float | None = None,
    initial_pressures: tuple[float, float] | None = None,
    log_supply: bool = False,
    substeps: int = 4,
    source: str = "simulate_log",
) -> Log:
    """A synthetic log of ``plant`` driven by the excitation ``u`` [V] sampled every ``dt`` [s].

    The applied command is ``clip(u_k + position_hold (position_target - y_meas_k))``: a mild
    proportional position hold [V/m] on the *measured* position keeps the piston inside the
    stroke (0 = pure open loop); the log records the applied command. Sensor noise: Gaussian
    ``noise.position_std`` then quantisation to ``noise.position_resolution`` on ``y``,
    Gaussian ``noise.pressure_std`` on ``p1``, ``p2`` (and ``ps`` with ``log_supply``).
    Seeded by ``key``: the same key gives the same log. The plant starts at rest at ``y0``
    (default mid-stroke) with the load-holding null pressures (or ``initial_pressures``).
    Integrated with ``substeps`` RK4 steps per interval (default 4, finer than the fit's 2,
    so a fit of a synthetic log does not meet its own discretisation exactly).
    """
    u = jnp.asarray(u)
    n = int(u.shape[0])
    if n < 10:
        raise ValueError(f"simulate_log: u needs at least 10 samples, got {n}")
    dtype = jnp.result_type(plant.mass, float)
    y0 = plant.stroke / 2 if y0 is None else y0
    target = plant.stroke / 2 if position_target is None else position_target
    state0 = jax.tree.map(
        lambda x: jnp.asarray(x, dtype), initial_plant_state(plant, y0, initial_pressures)
    )
    out = _simulate_log(
        plant,
        state0,
        u.astype(dtype),
        jnp.asarray(target, dtype),
        jnp.asarray(position_hold, dtype),
        key,
        noise,
        dt,
        substeps,
    )
    yq, p1m, p2m, psm, u_applied = (np.asarray(a) for a in out)
    t = np.arange(n) * dt
    return Log(t, u_applied, yq, p1m, p2m, psm if log_supply else None, source=source)


@eqx.filter_jit
def _simulate_log(plant, state0, u, target, hold, key, noise, dt, substeps):
    options = SimulationOptions(control_period=dt, duration=dt, metric_start=0.0, substeps=substeps)
    n = u.shape[0]
    dtype = u.dtype
    ky, kp1, kp2, kps = jax.random.split(key, 4)
    ny = jax.random.normal(ky, (n,), dtype) * noise.position_std
    np1 = jax.random.normal(kp1, (n,), dtype) * noise.pressure_std
    np2 = jax.random.normal(kp2, (n,), dtype) * noise.pressure_std
    nps = jax.random.normal(kps, (n,), dtype) * noise.pressure_std
    q = noise.position_resolution

    def measure(y, e):
        ym = y + e
        return jnp.round(ym / q) * q if q > 0 else ym

    step = _period_step(plant, dt, options)

    def body(carry, xs):
        state, spool = carry
        u_exc, e_y, e1, e2 = xs
        y_m = measure(state.position, e_y)
        u_k = jnp.clip(u_exc + hold * (target - y_m), -plant.max_voltage, plant.max_voltage)
        rec = (y_m, state.p_cap + e1, state.p_rod + e2, u_k)
        (state, spool), _ = step((state, spool), (u_k, None))
        return (state, spool), rec

    spool0 = jnp.zeros((), dtype)
    _, (ym, p1m, p2m, ua) = jax.lax.scan(body, (state0, spool0), (u, ny, np1, np2))
    psm = plant.supply_pressure + nps
    return ym, p1m, p2m, psm, ua


# -- estimation ------------------------------------------------------------------------------

# -- estimation ------------------------------------------------------------------------------


class _Param(eqx.Module):
    """How one free field maps from the fitted coordinate z to its value (module docstring)."""

    name: str = eqx.field(static=True)
    kind: str = eqx.field(static=True)  # "log" | "excess" | "linear"
    start: float = eqx.field(static=True)
    scale: float = eqx.field(static=True)  # linear only [SI]

    def value(self, z, start=None, scale=None):
        start = self.start if start is None else start
        scale = self.scale if scale is None else scale
        return _value(self.kind, z, start, scale)

    def relative_scale(self, value: float) -> float:
        """Relative change of the value per unit of z, d value / d z / |value| (at ``value``)."""
        if self.kind == "log":
            return 1.0
        if self.kind == "excess":
            return float((value - 1.0) / value)
        return float(self.scale / max(abs(value), self.scale))


def _value(kind: str, z, start, scale):
    if kind == "log":
        return start * jnp.exp(z)
    if kind == "excess":
        return 1.0 + (start - 1.0) * jnp.exp(z)
    return start + scale * z


def _make_params(free, nominal: PlantParams, initial: dict) -> tuple[_Param, ...]:
    params = []
    for name in free:
        if name not in ESTIMABLE:
            raise ValueError(
                f"estimate_parameters: free: {name!r} can not be estimated; choose from "
                f"{', '.join(ESTIMABLE)}"
            )
        given = name in initial
        start = float(initial[name]) if given else float(getattr(nominal, name))
        if not math.isfinite(start):
            raise ValueError(f"estimate_parameters: initial: {name!r} is not finite: {start!r}")
        if name in LOG_FIELDS:
            if start <= 0 and not given:
                start = _DEFAULT_START.get(name, 0.0)
            if not start > 0:
                raise ValueError(
                    f"estimate_parameters: initial: {name!r} must be > 0 [{UNITS[name]}] to be "
                    f"fitted in log space, got {start!r}"
                )
            params.append(_Param(name, "log", start, 1.0))
        elif name in EXCESS_FIELDS:
            if start <= 1 and not given:
                start = _DEFAULT_START[name]
            if not start > 1:
                raise ValueError(f"estimate_parameters: initial: {name!r} must be > 1")
            params.append(_Param(name, "excess", start, 1.0))
        else:
            scale = max(abs(start), _LINEAR_SCALE[name])
            params.append(_Param(name, "linear", start, scale))
    return tuple(params)


class _Segments(eqx.Module):
    """All segments of all logs, padded to one length L (masks mark real samples)."""

    u: Array  # [S, L] commands over the intervals [V]
    ps: Array  # [S, L] supply pressure per interval [Pa] (0 where not logged)
    has_ps: Array  # [S] bool
    u_pre: Array  # [S, L] commands before the segment (spool history) [V]
    y: Array  # [S, L+1] measured [m]
    p1: Array  # [S, L+1] [Pa]
    p2: Array  # [S, L+1] [Pa]
    mask: Array  # [S, L+1] 1 for real samples
    x0: Array  # [S, 4] initial-state guesses (y, v, p1, p2)
    log_index: tuple[int, ...] = eqx.field(static=True)  # [S] which log
    start_index: tuple[int, ...] = eqx.field(static=True)  # [S] first sample in its log


def _segment(logs: Sequence[Log], length: int) -> _Segments:
    cols = {k: [] for k in ("u", "ps", "has_ps", "u_pre", "y", "p1", "p2", "mask", "x0")}
    log_index, start_index = [], []
    for li, log in enumerate(logs):
        c = log.columns()
        n, dt = log.n, log.dt
        starts = list(range(0, n - 1, length))
        if len(starts) > 1 and n - 1 - starts[-1] < length // 4:
            # A short tail would be fitted from a poorly determined start state: dropped.
            starts = starts[:-1]
        for s in starts:
            stop = min(s + length, n - 1)
            m = stop - s  # intervals in this segment

            def take(a, lo, hi, width):
                seg = a[lo:hi]
                return np.concatenate([seg, np.full(width - len(seg), seg[-1])])

            cols["u"].append(take(c["u"], s, stop, length))
            has_ps = "ps" in c
            cols["ps"].append(take(c["ps"], s, stop, length) if has_ps else np.zeros(length))
            cols["has_ps"].append(has_ps)
            pre = c["u"][max(0, s - length) : s]
            cols["u_pre"].append(np.concatenate([np.full(length - len(pre), c["u"][0]), pre]))
            for k in ("y", "p1", "p2"):
                cols[k].append(take(c[k], s, stop + 1, length + 1))
            cols["mask"].append(np.concatenate([np.ones(m + 1), np.zeros(length - m)]))
            # Velocity guess: least-squares line through the position over +-10 samples.
            lo, hi = max(0, s - 10), min(n, s + 11)
            v0 = np.polyfit((np.arange(lo, hi) - s) * dt, c["y"][lo:hi], 1)[0]
            cols["x0"].append([c["y"][s], v0, c["p1"][s], c["p2"][s]])
            log_index.append(li)
            start_index.append(s)
    arrays = {k: jnp.asarray(np.asarray(v, dtype=np.float64)) for k, v in cols.items()}
    arrays["has_ps"] = jnp.asarray(np.asarray(cols["has_ps"], dtype=bool))
    return _Segments(**arrays, log_index=tuple(log_index), start_index=tuple(start_index))


class _Consts(eqx.Module):
    """Dynamic constants of a fit (not differentiated): a recompile is not needed per plant."""

    nominal: PlantParams
    start: Array  # [p] start values [SI]
    scale: Array  # [p] scales of the linear fields [SI]


class _Problem(eqx.Module):
    """Static description of one fit (hashable, no array leaves)."""

    names: tuple[str, ...] = eqx.field(static=True)
    kinds: tuple[str, ...] = eqx.field(static=True)
    dt: float = eqx.field(static=True)
    sigma_y: float = eqx.field(static=True)
    sigma_p: float = eqx.field(static=True)
    prior_sigma: float | None = eqx.field(static=True)
    substeps: int = eqx.field(static=True)
    solver: str = eqx.field(static=True)

    def plant(self, z, c: _Consts) -> PlantParams:
        values = [_value(k, z[i], c.start[i], c.scale[i]) for i, k in enumerate(self.kinds)]
        return eqx.tree_at(lambda q: [getattr(q, n) for n in self.names], c.nominal, values)

    def x0_scale(self):
        return jnp.asarray([self.sigma_y, _VELOCITY_SCALE, self.sigma_p, self.sigma_p])

    def segment_outputs(self, z, a_s, data_s, c: _Consts):
        """Simulated (y, p1, p2) stacked [3, L+1] of one segment (z: [p], a_s: [4])."""
        x0g_s, u_s, ps_s, has_ps_s, u_pre_s = data_s
        plant = self.plant(z, c)
        options = SimulationOptions(
            control_period=self.dt,
            duration=self.dt,
            metric_start=0.0,
            substeps=self.substeps,
            solver=self.solver,
        )
        x0_s = x0g_s + a_s * self.x0_scale()
        step = _period_step(plant, self.dt, options)

        def spool_step(sp, uk):
            uk = jnp.clip(uk, -plant.max_voltage, plant.max_voltage)
            return spool_position(uk, sp, self.dt, plant.spool_time_constant), None

        spool0, _ = jax.lax.scan(spool_step, u_pre_s[0], u_pre_s)
        state0 = PlantState(x0_s[0], x0_s[1], x0_s[2], x0_s[3])
        ps_s = jnp.where(has_ps_s, ps_s, plant.supply_pressure)
        _, states = jax.lax.scan(step, (state0, spool0), (u_s, ps_s))
        ys = jnp.concatenate([x0_s[0:1], states.position])
        p1 = jnp.concatenate([x0_s[2:3], states.p_cap])
        p2 = jnp.concatenate([x0_s[3:4], states.p_rod])
        return jnp.stack([ys, p1, p2])

    def simulate(self, z, a, seg: _Segments, c: _Consts):
        """Simulated (y, p1, p2), each [S, L+1], for fitted coordinates z and nuisance a [S, 4].

        A segment's outputs depend on z and on its own 4 initial-state coordinates only, so its
        Jacobian is computed per segment (:func:`_segment_outputs`: p + 4 forward-mode
        directions instead of the p + 4 S of a dense Jacobian).
        """
        data = (seg.x0, seg.u, seg.ps, seg.has_ps, seg.u_pre)
        out = jax.vmap(lambda a_s, d: _segment_outputs(self, z, a_s, d, c))(a, data)
        return out[:, 0], out[:, 1], out[:, 2]

    def residual(self, theta, seg: _Segments, c: _Consts):
        """Flat weighted residual: data [3 S (L+1)] (masked), then the prior [p]."""
        z, a = theta
        ys, p1, p2 = self.simulate(z, a, seg, c)
        r = jnp.stack(
            [
                (ys - seg.y) / self.sigma_y,
                (p1 - seg.p1) / self.sigma_p,
                (p2 - seg.p2) / self.sigma_p,
            ]
        )
        r = (r * seg.mask[None]).ravel()
        if self.prior_sigma is None:
            return r
        return jnp.concatenate([r, z / self.prior_sigma])


@functools.partial(jax.custom_jvp, nondiff_argnums=(0,))
def _segment_outputs(problem: _Problem, z, a_s, data_s, c):
    return problem.segment_outputs(z, a_s, data_s, c)


@_segment_outputs.defjvp
def _segment_outputs_jvp(problem, primals, tangents):
    # A segment's data and the fit's constants are not differentiated: their tangents are
    # ignored (they are zero in every use: optimistix and the Fisher information).
    z, a_s, data_s, c = primals
    dz, da, _, _ = tangents

    def f(z, a_s):
        out = problem.segment_outputs(z, a_s, data_s, c)
        return out, out

    (jz, ja), out = jax.jacfwd(f, argnums=(0, 1), has_aux=True)(z, a_s)
    return out, jnp.tensordot(jz, dz, axes=1) + jnp.tensordot(ja, da, axes=1)


@eqx.filter_jit
def _solve(problem: _Problem, seg: _Segments, c: _Consts, theta0, rtol, atol, max_steps):
    solver = optx.LevenbergMarquardt(
        rtol=rtol, atol=atol, norm=optx.rms_norm, linear_solver=lx.Normal(lx.Cholesky())
    )
    sol = optx.least_squares(
        lambda th, args: problem.residual(th, *args),
        solver,
        theta0,
        args=(seg, c),
        max_steps=max_steps,
        throw=False,
    )
    # The Jacobian at the last accepted point, which is sol.value: its linearisation is in the
    # solver state, so materialising it costs no new compilation of the simulation.
    f_info = sol.state.f_info
    jac = f_info.jac.as_matrix()
    return sol.value, f_info.residual, jac, sol.result, sol.stats["num_steps"]


@dataclasses.dataclass(frozen=True)
class EstimationResult:
    """Outcome of :func:`estimate_parameters` (numpy values, SI units).

    - ``names``: the free parameters, in order; ``estimate``/``start``/``stderr``: values and
      standard errors [SI units of each field]; ``relative_stderr``: standard error relative
      to the value (the log-space standard error for log-parametrised fields);
    - ``correlation``: [p, p] correlations of the estimates (segment states marginalised);
    - ``identifiable``: per parameter: relative standard error <= ``max_relative_se`` and no
      large component in a near-null direction;
    - ``condition_number``: of the data-only information matrix in relative (log) units
      (Schur complement over the segment states); ``near_null``: ``(relative standard error
      of the direction, {parameter: component})`` for eigen-directions whose standard error
      exceeds ``max_relative_se``;
    - ``residual_variance``: ``s^2`` overall and per channel (``y``, ``p1``, ``p2``); 1 for a
      correct model and sensor noise model; ``correlation_factor``: per channel, the long-run
      variance factor ``kappa >= 1`` of the residuals' autocorrelation (1: white); the
      covariance uses both (sandwich form, module docstring);
    - ``plant``: the fitted plant with non-identifiable parameters kept at their start value
      (what to tune on); ``fitted_plant``: every free parameter at its fitted value;
    - ``simulated``: per log, ``{"y", "p1", "p2"}`` arrays of the fitted model's segment-wise
      replay at the log's samples (NaN where a dropped tail has no segment);
    - ``converged``, ``iterations``, ``wall_s`` (including compilation).
    """

    names: tuple[str, ...]
    estimate: dict[str, float]
    start: dict[str, float]
    stderr: dict[str, float]
    relative_stderr: dict[str, float]
    correlation: np.ndarray
    identifiable: dict[str, bool]
    condition_number: float
    near_null: list
    residual_variance: dict[str, float]
    correlation_factor: dict[str, float]
    plant: PlantParams
    fitted_plant: PlantParams
    simulated: list
    converged: bool
    iterations: int
    wall_s: float
    n_residuals: int
    n_segments: int
    segment_duration: float
    max_relative_se: float
    noise: SensorNoise
    sources: tuple[str, ...]

    @property
    def unidentifiable(self) -> tuple[str, ...]:
        """Names of the parameters the data do not identify."""
        return tuple(n for n in self.names if not self.identifiable[n])

    def summary(self) -> str:
        """A plain-text table of the estimates."""
        lines = [f"{'parameter':<22}{'estimate':>14}{'std err':>12}{'rel':>9}  identifiable"]
        for n in self.names:
            lines.append(
                f"{n:<22}{self.estimate[n]:>14.5g}{self.stderr[n]:>12.3g}"
                f"{100 * self.relative_stderr[n]:>8.3f}%  "
                f"{'yes' if self.identifiable[n] else 'NO'}"
            )
        lines.append(
            f"condition number {self.condition_number:.3g}; s^2 = "
            + ", ".join(f"{k} {v:.3g}" for k, v in self.residual_variance.items())
            + f"; {self.iterations} iterations, {self.wall_s:.1f} s"
        )
        return "\n".join(lines)


def _prepare(logs, nominal, free, noise, initial, segment_duration, prior_sigma, substeps, solver):
    if not jax.config.jax_enable_x64:
        raise ValueError(
            "estimate_parameters: needs float64; call jax.config.update('jax_enable_x64', True)"
        )
    logs = (logs,) if isinstance(logs, Log) else tuple(logs)
    if not logs:
        raise ValueError("estimate_parameters: logs: give at least one Log")
    for log in logs:
        if not isinstance(log, Log):
            raise ValueError(f"estimate_parameters: logs: expected Log, got {type(log).__name__}")
        validate_log(log)
    dts = [log.dt for log in logs]
    if max(dts) - min(dts) > 1e-6 * min(dts):
        raise ValueError(
            f"estimate_parameters: logs: sampling intervals differ ({dts}); resample to one"
        )
    dt = dts[0]
    free = tuple(free)
    if not free:
        raise ValueError("estimate_parameters: free: choose at least one parameter")
    if len(set(free)) != len(free):
        raise ValueError(f"estimate_parameters: free: a parameter is listed twice: {free}")
    if "supply_pressure" in free and any(log.ps is not None for log in logs):
        raise ValueError(
            "estimate_parameters: free: 'supply_pressure' is measured (ps column); not fitted"
        )
    initial = {} if initial is None else dict(initial)
    unknown = [k for k in initial if k not in free]
    if unknown:
        raise ValueError(f"estimate_parameters: initial: not free: {', '.join(unknown)}")
    if not (isinstance(segment_duration, (int, float)) and segment_duration >= 10 * dt):
        raise ValueError(
            f"estimate_parameters: segment_duration must be >= 10 samples ({10 * dt} s), "
            f"got {segment_duration!r}"
        )
    if prior_sigma is not None and not prior_sigma > 0:
        raise ValueError(f"estimate_parameters: prior_sigma must be > 0, got {prior_sigma!r}")
    params = _make_params(free, nominal, initial)
    seg = _segment(logs, int(round(segment_duration / dt)))
    problem = _Problem(
        tuple(p.name for p in params),
        tuple(p.kind for p in params),
        dt,
        noise.position_sigma,
        float(noise.pressure_std),
        None if prior_sigma is None else float(prior_sigma),
        substeps,
        solver,
    )
    consts = _Consts(
        jax.tree.map(lambda x: jnp.asarray(x, jnp.float64), nominal),
        jnp.asarray([p.start for p in params], jnp.float64),
        jnp.asarray([p.scale for p in params], jnp.float64),
    )
    theta0 = (jnp.zeros((len(params),), jnp.float64), jnp.zeros(seg.x0.shape, jnp.float64))
    return logs, params, seg, problem, consts, theta0


def estimate_parameters(
    logs: Log | Sequence[Log],
    nominal: PlantParams,
    free: Sequence[str] = DEFAULT_FREE,
    *,
    noise: SensorNoise = SensorNoise(),
    initial: dict[str, float] | None = None,
    segment_duration: float = 1.0,
    prior_sigma: float | None = 1.0,
    max_relative_se: float = 0.25,
    substeps: int = 2,
    solver: str = "rk4",
    rtol: float = 1e-4,
    atol: float = 1e-4,
    max_steps: int = 100,
    max_lag: int = 100,
) -> EstimationResult:
    """Fit the ``free`` fields of ``nominal`` to logged experiments (module docstring).

    **Arguments:**

    - ``logs``: one :class:`~jaxhydro.io.Log` or several (same sampling interval), each validated
      (:func:`~jaxhydro.io.validate_log`); bad data raise ``ValueError`` before any fitting;
    - ``nominal``: the plant the fit starts from and that supplies every fixed field (geometry,
      supply pressure unless ``ps`` is logged, ...);
    - ``free``: fields to estimate (``ESTIMABLE``); default valve gain, bulk modulus, Coulomb and
      viscous friction, external load and mass;
    - ``noise``: the sensors' noise (weights ``1/std``);
    - ``initial``: start values overriding ``nominal`` (fields whose nominal is 0 start from
      built-in values otherwise);
    - ``segment_duration``: shooting segment length [s] (module docstring);
    - ``prior_sigma``: weak prior around the start values, in log units (``None``: none);
    - ``max_relative_se``: identifiability threshold on the relative standard error [-];
    - ``substeps``/``solver``: the integrator (as :class:`~jaxhydro.SimulationOptions`);
    - ``max_lag``: residual autocorrelation lags [samples] of the standard errors' correction
      for correlated residuals (0: assume white residuals);
    - ``rtol``/``atol``/``max_steps``: Levenberg-Marquardt termination (RMS norms of the
      step in fitted coordinates and of the change of the weighted residuals; a residual
      change of 1e-4 RMS is ~0.02 standard errors of the estimates).

    Needs float64 (``jax.config.update("jax_enable_x64", True)``): pressure residuals of
    0.05 MPa on 10 MPa are near float32's resolution of a replay.
    """
    t_start = time.perf_counter()
    logs, params, seg, problem, consts, theta0 = _prepare(
        logs, nominal, free, noise, initial, segment_duration, prior_sigma, substeps, solver
    )
    p = len(params)
    (z, a), r, jac, result, steps = _solve(
        problem, seg, consts, theta0, float(rtol), float(atol), int(max_steps)
    )
    z, r, jac = np.asarray(z), np.asarray(r), np.asarray(jac)
    n_prior = 0 if prior_sigma is None else p
    n_rows = r.shape[0] - n_prior
    r_data, j_data = r[:n_rows], jac[:n_rows]
    n_nuis = j_data.shape[1] - p
    mask = np.asarray(seg.mask).ravel()
    n_samples = int(mask.sum())
    n_data = 3 * n_samples
    dof = max(n_data - p - n_nuis, 1)
    s2 = float(np.sum(r_data**2) / dof)
    r3 = r_data.reshape(3, -1)
    per = {
        ch: float(np.sum(r3[i] ** 2) / max(n_samples - (p + n_nuis) / 3, 1))
        for i, ch in enumerate(("y", "p1", "p2"))
    }
    # Information in the fitted coordinates; nuisance states marginalised (Schur complement).
    jz, ja = j_data[:, :p], j_data[:, p:]
    f_zz, f_za, f_aa = jz.T @ jz, jz.T @ ja, ja.T @ ja
    schur = f_zz - f_za @ _pinv_sym(f_aa) @ f_za.T
    prior_info = np.eye(p) / prior_sigma**2 if prior_sigma is not None else np.zeros((p, p))
    # Sandwich covariance F^-1 M F^-1 with a per-channel meat s_c^2 kappa_c J_c^T J_c: s_c^2
    # the channel's residual variance, kappa_c >= 1 the long-run variance factor of its
    # residuals' autocorrelation (Bartlett window, module docstring). White residuals give
    # kappa = 1, s^2 = 1 and the plain inverse information.
    shape = (3,) + tuple(seg.mask.shape)
    kappa = _autocorrelation_factor(r_data.reshape(shape), np.asarray(seg.mask), max_lag)
    chans = ("y", "p1", "p2")
    f_full = j_data.T @ j_data
    f_full[:p, :p] += prior_info
    meat = np.zeros_like(f_full)
    meat[:p, :p] += prior_info
    jc = j_data.reshape(3, -1, j_data.shape[1])
    for i, ch in enumerate(chans):
        meat += per[ch] * kappa[ch] * (jc[i].T @ jc[i])
    f_inv = _pinv_sym(f_full)
    cov_z = (f_inv @ meat @ f_inv)[:p, :p]
    sd_z = np.sqrt(np.maximum(np.diag(cov_z), 0.0))
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov_z / np.outer(sd_z, sd_z)
    corr = np.where(np.isfinite(corr), corr, 0.0)
    np.fill_diagonal(corr, 1.0)
    names = tuple(pp.name for pp in params)
    est, start, se, rel, ident = {}, {}, {}, {}, {}
    for i, pp in enumerate(params):
        zi = jnp.asarray(z[i])
        v = float(pp.value(zi))
        dv = float(jax.grad(lambda zz, pp=pp: pp.value(zz))(zi))
        est[pp.name], start[pp.name] = v, pp.start
        se[pp.name] = float(abs(dv) * sd_z[i])
        rel[pp.name] = se[pp.name] / max(abs(v), pp.scale if pp.kind == "linear" else 0.0)
        ident[pp.name] = bool(rel[pp.name] <= max_relative_se)
    # Identifiability: data-only information per unit relative change of each parameter.
    scale = np.array([pp.relative_scale(est[pp.name]) for pp in params])
    info_rel = schur / s2 / np.outer(scale, scale)
    w, vecs = np.linalg.eigh(0.5 * (info_rel + info_rel.T))
    w = np.maximum(w, 0.0)
    cond = float(w.max() / w.min()) if w.min() > 0 else math.inf
    near_null = []
    for k in range(p):
        sd_dir = 1.0 / math.sqrt(w[k]) if w[k] > 0 else math.inf
        if sd_dir > max_relative_se:
            order = np.argsort(-np.abs(vecs[:, k]))
            comps = {names[i]: float(vecs[i, k]) for i in order if abs(vecs[i, k]) >= 0.2}
            near_null.append((sd_dir, comps))
            for nm, comp in comps.items():
                if abs(comp) >= 0.5:
                    ident[nm] = False
    zj = jnp.asarray(z)
    fitted = problem.plant(zj, consts)
    kept = jnp.asarray([z[i] if ident[n] else 0.0 for i, n in enumerate(names)])
    plant = problem.plant(kept, consts)
    ys, p1s, p2s = (np.asarray(x) for x in jax.jit(problem.simulate)(zj, a, seg, consts))
    simulated = []
    for li, log in enumerate(logs):
        out = {k: np.full(log.n, np.nan) for k in ("y", "p1", "p2")}
        for si in np.flatnonzero(np.asarray(seg.log_index) == li):
            s0 = int(seg.start_index[si])
            m = int(np.asarray(seg.mask[si]).sum())
            for k, arr in (("y", ys), ("p1", p1s), ("p2", p2s)):
                out[k][s0 : s0 + m] = arr[si, :m]
        simulated.append(out)
    return EstimationResult(
        names=names,
        estimate=est,
        start=start,
        stderr=se,
        relative_stderr=rel,
        correlation=corr,
        identifiable=ident,
        condition_number=cond,
        near_null=near_null,
        residual_variance={"all": s2, **per},
        correlation_factor=kappa,
        plant=_concrete(plant),
        fitted_plant=_concrete(fitted),
        simulated=simulated,
        converged=bool(result == optx.RESULTS.successful),
        iterations=int(steps),
        wall_s=time.perf_counter() - t_start,
        n_residuals=n_data,
        n_segments=int(seg.x0.shape[0]),
        segment_duration=int(round(segment_duration / logs[0].dt)) * logs[0].dt,
        max_relative_se=float(max_relative_se),
        noise=noise,
        sources=tuple(log.source for log in logs),
    )


def _autocorrelation_factor(r: np.ndarray, mask: np.ndarray, max_lag: int) -> dict:
    """Per channel, ``kappa = max(1, 1 + 2 sum_k (1 - k/(K+1)) rho_k)`` over lags 1..K.

    ``r``: [3, S, L+1] residuals, ``mask`` [S, L+1]; autocorrelations ``rho_k`` within
    segments. ``kappa`` is the factor by which correlated residuals inflate the variance of
    a mean (Bartlett/Newey-West window); floored at 1 (conservative).
    """
    out = {}
    for i, ch in enumerate(("y", "p1", "p2")):
        x = r[i] * mask
        denom = float(np.sum(x * x))
        kappa = 1.0
        if denom > 0 and max_lag > 0:
            for k in range(1, min(max_lag, x.shape[1] - 1) + 1):
                rho = float(np.sum(x[:, k:] * x[:, :-k])) / denom
                kappa += 2 * (1 - k / (max_lag + 1)) * rho
        out[ch] = max(1.0, kappa)
    return out


def _pinv_sym(m: np.ndarray) -> np.ndarray:
    """Pseudo-inverse of a symmetric positive semi-definite matrix (Jacobi-scaled eigh)."""
    if m.size == 0:
        return m
    d = np.sqrt(np.maximum(np.diag(m), 1e-300))
    ms = m / np.outer(d, d)
    w, v = np.linalg.eigh(0.5 * (ms + ms.T))
    keep = w > max(w.max(), 0.0) * 1e-13
    inv = (v[:, keep] / w[keep]) @ v[:, keep].T
    return inv / np.outer(d, d)


def _concrete(plant: PlantParams) -> PlantParams:
    return PlantParams(**{f: float(getattr(plant, f)) for f in PLANT_FIELDS})


def residual_function(
    logs: Log | Sequence[Log],
    nominal: PlantParams,
    free: Sequence[str] = DEFAULT_FREE,
    *,
    noise: SensorNoise = SensorNoise(),
    segment_duration: float = 1.0,
    prior_sigma: float | None = 1.0,
    substeps: int = 2,
):
    """The weighted residual ``fn(theta) -> r`` that :func:`estimate_parameters` minimises.

    ``theta = (z, a)``: ``z`` [p] the fitted coordinates of ``free`` (0 = the start values),
    ``a`` [S, 4] the segment initial states in sensor-noise units (0 = measured). Returns
    ``(fn, theta0)``; ``fn`` is jit-compatible and differentiable (for finite-difference
    checks of the Jacobian and for inspecting the objective).
    """
    _, _, seg, problem, consts, theta0 = _prepare(
        logs, nominal, free, noise, None, segment_duration, prior_sigma, substeps, "rk4"
    )
    return (lambda theta: problem.residual(theta, seg, consts)), theta0


__all__ = [
    "SensorNoise",
    "EstimationResult",
    "estimate_parameters",
    "excitation_signal",
    "simulate_log",
    "replay",
    "residual_function",
    "ESTIMABLE",
    "DEFAULT_FREE",
    "fitted_axis_text",
    "uncertainty_from_estimate",
    "uncertainty_toml_text",
]


# -- outputs: fitted axis file and uncertainty box -------------------------------------------

FITTED_TAG = "F"  # provenance tag of an estimated value (S, C, E: see jaxhydro/data/*.toml)


def _toml_string(s: str) -> str:
    return '"' + s.replace("\\", "\\\\").replace('"', '\\"').replace("\n", " ") + '"'


def fitted_axis_text(
    result: EstimationResult, axis: str | Path = "bucket", source: str | None = None
) -> str:
    """An axis TOML (the schema of ``jaxhydro/data/*.toml``) for ``result.plant``.

    Fitted fields get tag ``"F"`` and source ``"estimated from <source>: value +- standard
    error"``; non-identifiable ones keep the prior value and provenance with a note; the
    others keep ``axis``'s provenance. ``jaxhydro.load_axis(path)`` loads the file.
    """
    _, prov = axis_provenance(axis)
    source = source or ", ".join(Path(s).name for s in result.sources if s) or "a log"
    name = axis if isinstance(axis, str) and axis in AXES else Path(axis).stem
    lines = [
        f"# {name} axis: parameters estimated from machine logs ({source}) by",
        "# jaxhydro.estimate_parameters. Tags: F fitted to the logs, S published value or",
        "# tool/datasheet default, C computed from other rows, E engineering estimate.",
        f"# Residual variance s^2 = {result.residual_variance['all']:.3g} (1 = model and "
        f"sensor noise consistent); condition number {result.condition_number:.3g}.",
        "",
        "[axis]",
        f"name = {_toml_string(name)}",
        "",
    ]
    for f in PLANT_FIELDS:
        value = float(getattr(result.plant, f))
        unit, tag, src = UNITS[f], prov[f].get("tag", ""), prov[f].get("source", "")
        if f in result.names and result.identifiable[f]:
            tag = FITTED_TAG
            src = (
                f"estimated from {source}: {value:.6g} +- {result.stderr[f]:.3g} {unit} "
                f"(1 standard error, {100 * result.relative_stderr[f]:.3g} %)"
            )
        elif f in result.names:
            src = (
                f"{src}; NOT identifiable from {source} (relative standard error "
                f"{100 * result.relative_stderr[f]:.3g} %): prior value kept"
            )
        lines += [
            f"[parameters.{f}]",
            f"value = {value!r}",
            f"unit = {_toml_string(unit)}",
            f"tag = {_toml_string(tag)}",
            f"source = {_toml_string(src)}",
            "",
        ]
    return "\n".join(lines)


def uncertainty_from_estimate(
    result: EstimationResult,
    k_sigma: float = 3.0,
    *,
    keep_default: bool = False,
    source: str | None = None,
) -> tuple[UncertaintyModel, list[str]]:
    """An uncertainty box centred on the estimate, ``+-k_sigma`` standard errors wide.

    Ranges are relative to the *fitted* nominal (load the fitted axis file as the nominal):
    log-parametrised fields ``uniform`` on ``[exp(-k s), exp(k s)]`` (``s`` the log-space
    standard error), linear ones ``absolute`` on ``value +- k SE`` (clipped at 0, which
    uncertainty files require). A non-identifiable parameter gets the default box's range
    (``jaxhydro.default_uncertainty``) or, if it has none, a factor-of-3 range, not a
    confident one. Fields that are geometry in jaxhydro's uncertainty model (dead volumes)
    can not be listed and are fixed at the estimate. ``keep_default``: also keep the default
    box's ranges of the quantities that were not fitted (initial pressures, supply pressure,
    payload, ...). Returns the model and notes on what was clipped or left out.
    """
    if not (isinstance(k_sigma, (int, float)) and math.isfinite(k_sigma) and k_sigma > 0):
        raise ValueError(f"uncertainty_from_estimate: k_sigma must be > 0, got {k_sigma!r}")
    source = source or ", ".join(Path(s).name for s in result.sources if s) or "a log"
    default = default_uncertainty("bucket")  # relative, the same for every axis
    specs, notes = [], []
    for n in result.names:
        if n not in UNCERTAIN_QUANTITIES:
            notes.append(f"{n}: geometry in the uncertainty model, fixed at the estimate")
            continue
        v, se = result.estimate[n], result.stderr[n]
        if not result.identifiable[n]:
            if n in default.names:
                d = default[n]
                specs.append(
                    dataclasses.replace(d, note=f"not identifiable from {source}: default range")
                )
            else:
                specs.append(
                    Uncertain(n, "log_uniform", 1 / 3, 3.0, "relative", note="not identifiable")
                )
            notes.append(f"{n}: not identifiable, default/wide range kept")
            continue
        note = f"estimated from {source}: {v:.6g} +- {k_sigma:g} x {se:.3g}"
        if n in LOG_FIELDS:
            s = result.relative_stderr[n]
            specs.append(
                Uncertain(n, "uniform", math.exp(-k_sigma * s), math.exp(k_sigma * s), note=note)
            )
        else:  # linear, excess: absolute range
            lo, hi = v - k_sigma * se, v + k_sigma * se
            if hi <= 0 or (n == "stribeck_ratio" and hi <= 1):
                notes.append(f"{n}: range {lo:.4g}..{hi:.4g} not representable, fixed")
                continue
            if n == "stribeck_ratio" and lo < 1:
                lo = 1.0
                notes.append(f"{n}: lower bound clipped at 1")
            if lo < 0:
                lo = 0.0
                notes.append(f"{n}: lower bound clipped at 0")
            specs.append(Uncertain(n, "uniform", lo, hi, "absolute", note=note))
    if keep_default:
        for q in default.quantities:
            if q.quantity not in result.names:
                specs.append(q)
    return UncertaintyModel(tuple(specs)), notes


def uncertainty_toml_text(model: UncertaintyModel, header: str = "") -> str:
    """An uncertainty TOML (``[uncertainty.<quantity>]`` tables, :func:`load_uncertainty`)."""
    lines = [f"# {ln}" for ln in header.splitlines()] + ([""] if header else [])
    for name, spec in model.to_dict().items():
        lines.append(f"[uncertainty.{name}]")
        for k, v in spec.items():
            lines.append(f"{k} = {_toml_string(v) if isinstance(v, str) else repr(float(v))}")
        lines.append("")
    return "\n".join(lines)

"""The least-squares problem of a fit: parametrisation, segments, weighted residual.

Notation and equations as in :mod:`jaxhydro.estimation`: ``z`` [p] the fitted coordinates of the
free fields (0 = start values), ``a`` [S, 4] the segment initial states in sensor-noise units
(0 = the measured state; velocity in units of 1 mm/s), ``L`` samples per segment.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

from ..io._logs import Log, validate_log
from ..loop._options import SimulationOptions
from ..plant._cylinder import PlantState
from ..plant._params import UNITS, PlantParams
from ..plant._valve import spool_position
from ._replay import _period_step

# Fields that can be estimated, by parametrisation: value = start exp(z) (LOG_FIELDS),
# 1 + (start - 1) exp(z) (EXCESS_FIELDS), start + scale z (LINEAR_FIELDS).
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


class _Param(eqx.Module):
    """How one free field maps from its fitted coordinate ``z`` to its value [SI]."""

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

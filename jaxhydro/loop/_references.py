"""Reference trajectories y_d(t) of the piston position, with their first three derivatives.

Every reference is an :class:`AbstractReference`: calling it at a time ``t`` [s] (a scalar,
possibly traced) returns ``(y_d, y_d', y_d'', y_d''')`` in m, m/s, m/s^2, m/s^3. The
controller needs all four: eq. 21 uses y_d, y_d', y_d'' and its force rate F_d' (eq. 20) uses
y_d'''. References are pure functions of ``t`` and of their array leaves, so they ``jit``,
``vmap`` (over times, or over a batch of references whose array leaves carry a leading axis)
and ``grad`` (with respect to ``t`` or to their parameters).

Concrete references (equinox's abstract/final pattern: each of these is final):

- :class:`SinusoidReference`: the paper's sinusoid (Section V), ``paper_reference``;
- :class:`PointToPointReference`: smooth rest-to-rest moves through waypoints (minimum-jerk
  quintic, or a septic profile with continuous jerk), e.g. the digging cycle of
  :func:`~jaxhydro.loop.digging_reference` (``_digging.py``);
- :class:`TrapezoidalReference`: trapezoidal velocity with smoothed corners (triangular when a
  move is too short to reach the maximum velocity);
- :class:`~jaxhydro.loop.RecordedReference` (``_recorded.py``): a C2 cubic spline (interpax)
  through samples ``(t, y)``, e.g. from a CSV file.

:func:`check_reference` verifies, for concrete values, that a reference stays inside the stroke
``[0, L]`` at every control instant. Extension point: subclass :class:`AbstractReference` and
implement ``__call__``.
"""

from __future__ import annotations

import abc
import math
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from .._util import all_concrete as _all_concrete
from .._util import float_array as _float_array
from .._util import is_concrete as _is_concrete

PROFILES = ("minimum_jerk", "septic")


class AbstractReference(eqx.Module):
    """A desired piston position y_d(t) with derivatives (module docstring)."""

    @abc.abstractmethod
    def __call__(self, t: ArrayLike) -> tuple[Array, Array, Array, Array]:
        """``(y_d, y_d', y_d'', y_d''')`` [m, m/s, m/s^2, m/s^3] at a scalar time ``t`` [s]."""
        raise NotImplementedError


# --- the paper's sinusoid -----------------------------------------------------------------


class SinusoidReference(AbstractReference):
    """``y_d = center + amplitude sin(omega t)`` (paper Section V) [m].

    Calling it returns ``(y_d, y_d', y_d'', y_d''')`` in m, m/s, m/s^2, m/s^3 (analytic).
    """

    center: Float[ArrayLike, "*batch"]  # [m]
    amplitude: Float[ArrayLike, "*batch"]  # [m]
    omega: Float[ArrayLike, "*batch"]  # angular frequency [rad/s]

    def __call__(self, t):
        s, c = jnp.sin(self.omega * t), jnp.cos(self.omega * t)
        a, w = self.amplitude, self.omega
        return self.center + a * s, a * w * c, -a * w**2 * s, -a * w**3 * c


def paper_reference(stroke: ArrayLike) -> SinusoidReference:
    """``y_d = L/2 + 0.4 L sin(0.1 pi t)``: the Section V sinusoid, 20 s period."""
    return SinusoidReference(0.5 * stroke, 0.4 * stroke, 0.1 * jnp.pi)


# --- smooth rest-to-rest moves --------------------------------------------------------------


def _profile(tau: Array, profile: str) -> tuple[Array, Array, Array, Array]:
    """A rest-to-rest shape s(tau) on [0, 1] (0 before, 1 after) and ds/dtau, d2, d3.

    ``"minimum_jerk"``: s = 10 tau^3 - 15 tau^4 + 6 tau^5 (Flash & Hogan 1985, the
    minimum-jerk move; C2: its jerk jumps from 0 to 60 at both ends). ``"septic"``:
    s = 35 tau^4 - 84 tau^5 + 70 tau^6 - 20 tau^7 (C3: zero jerk at both ends).
    """
    x = jnp.clip(tau, 0.0, 1.0)
    inside = (tau > 0) & (tau < 1)
    if profile == "minimum_jerk":
        s = x**3 * (10.0 + x * (-15.0 + 6.0 * x))
        s1 = 30.0 * x**2 * (1.0 - x) ** 2
        s2 = 60.0 * x * (1.0 + x * (-3.0 + 2.0 * x))
        s3 = jnp.where(inside, 60.0 + x * (-360.0 + 360.0 * x), 0.0)
    else:
        s = x**4 * (35.0 + x * (-84.0 + x * (70.0 - 20.0 * x)))
        s1 = 140.0 * x**3 * (1.0 - x) ** 3
        s2 = 420.0 * x**2 * (1.0 + x * (-4.0 + x * (5.0 - 2.0 * x)))
        s3 = 840.0 * x * (1.0 + x * (-6.0 + x * (10.0 - 5.0 * x)))
    return s, s1, s2, s3


class Phase(NamedTuple):
    """One move of a :class:`PointToPointReference`: times [s] and end positions [m]."""

    start: Array  # [s]
    end: Array  # [s]
    y_start: Array  # [m]
    y_end: Array  # [m]


def _check_moves(where: str, waypoints, start_times, durations) -> None:
    w, t0, d = (np.asarray(x, dtype=float) for x in (waypoints, start_times, durations))
    if t0.ndim < 1 or w.shape[-1] != t0.shape[-1] + 1:
        raise ValueError(
            f"{where}: waypoints must hold one more entry than start_times (the initial "
            f"position), got shapes {w.shape} and {t0.shape}"
        )
    for name, x in (("waypoints", w), ("start_times", t0), ("durations", d)):
        if not np.all(np.isfinite(x)):
            raise ValueError(f"{where}.{name}: must be finite, got {x}")
    if not np.all(d > 0):
        raise ValueError(f"{where}.durations: every move needs a duration > 0 s, got {d}")
    end = t0[..., :-1] + d[..., :-1]
    gap = t0[..., 1:] - end
    scale = 1e-12 * np.maximum(1.0, np.abs(end))
    if np.any(gap < -scale):
        k = int(np.argwhere(gap < -scale)[0][-1])
        raise ValueError(
            f"{where}.start_times: move {k + 1} starts before move {k} ends "
            f"(moves must not overlap; start_times {t0}, durations {d})"
        )


class PointToPointReference(AbstractReference):
    """Smooth rest-to-rest moves through waypoints (e.g. pick-and-place, a digging cycle).

    Move ``k`` goes from ``waypoints[k]`` to ``waypoints[k+1]`` during
    ``[start_times[k], start_times[k] + durations[k]]`` with a rest-to-rest shape s(tau),
    tau = (t - t_k)/D_k; the reference rests at each waypoint between moves, at
    ``waypoints[0]`` before the first and at ``waypoints[-1]`` after the last:

        y_d(t) = w_0 + sum_k (w_{k+1} - w_k) s((t - t_k) / D_k)

    ``profile = "minimum_jerk"`` (default) is the quintic s = 10 tau^3 - 15 tau^4 + 6 tau^5 of
    Flash & Hogan, "The coordination of arm movements", J. Neurosci. 5(7), 1985 (zero velocity
    and acceleration at both ends, peak velocity 1.875 distance/D; its jerk jumps at the start
    and end of each move); ``"septic"`` is the C3 septic (zero jerk at both ends too, peak
    velocity 2.1875 distance/D). Moves must not overlap (checked for concrete values).

    Array leaves may carry leading batch axes (same number of moves in each), so a batch of
    tasks ``vmap`` s. ``labels`` optionally names the moves (the phases of a digging cycle);
    :meth:`phase` returns a move's times and positions.
    """

    waypoints: Float[Array, "*batch m+1"]  # rest positions; [0] is the initial one [m]
    start_times: Float[Array, "*batch m"]  # start of each move [s]
    durations: Float[Array, "*batch m"]  # duration of each move [s]
    profile: str = eqx.field(static=True, default="minimum_jerk")
    labels: tuple[str, ...] = eqx.field(static=True, default=())

    def __init__(self, waypoints, start_times, durations, profile: str = "minimum_jerk", labels=()):
        self.waypoints = _float_array(waypoints)
        self.start_times = _float_array(start_times)
        self.durations = _float_array(durations)
        self.profile = profile
        self.labels = tuple(labels)

    def __check_init__(self):
        if self.profile not in PROFILES:
            raise ValueError(
                f"PointToPointReference.profile: unknown {self.profile!r}; choose from {PROFILES}"
            )
        if self.labels and len(self.labels) != np.shape(self.start_times)[-1]:
            raise ValueError(
                f"PointToPointReference.labels: {len(self.labels)} labels for "
                f"{np.shape(self.start_times)[-1]} moves"
            )
        if np.shape(self.durations) != np.shape(self.start_times):
            raise ValueError(
                "PointToPointReference.durations: must have the shape of start_times, got "
                f"{np.shape(self.durations)} and {np.shape(self.start_times)}"
            )
        if _all_concrete(self.waypoints, self.start_times, self.durations):
            _check_moves("PointToPointReference", self.waypoints, self.start_times, self.durations)

    @classmethod
    def from_moves(
        cls,
        waypoints,
        durations,
        dwells: ArrayLike = 0.0,
        start_time: ArrayLike = 0.0,
        profile: str = "minimum_jerk",
        labels=(),
    ) -> PointToPointReference:
        """Moves back to back: move ``k`` starts ``dwells[k-1]`` after move ``k-1`` ends.

        ``waypoints`` [m] (m + 1 entries), ``durations`` [s] (m), ``dwells`` [s] (a scalar or
        m - 1 entries: rest between moves), ``start_time`` [s]: rest before the first move.
        Unbatched (build a batch with ``jax.vmap``).
        """
        durations = _float_array(durations)
        m = durations.shape[-1]
        dwells = jnp.broadcast_to(_float_array(dwells), (max(m - 1, 0),))
        gaps = jnp.concatenate([jnp.zeros((1,), durations.dtype), durations[:-1] + dwells])
        start_times = jnp.asarray(start_time, durations.dtype) + jnp.cumsum(gaps)
        return cls(waypoints, start_times, durations, profile, labels)

    @property
    def end_times(self) -> Float[Array, "*batch m"]:
        """End of each move [s]."""
        return self.start_times + self.durations

    def phase(self, label: str | int) -> Phase:
        """Start/end time [s] and position [m] of a move, by label or index."""
        k = self.labels.index(label) if isinstance(label, str) else int(label)
        return Phase(
            self.start_times[..., k],
            self.start_times[..., k] + self.durations[..., k],
            self.waypoints[..., k],
            self.waypoints[..., k + 1],
        )

    def phases(self) -> dict[str, Phase]:
        """Every labelled move's :class:`Phase` (e.g. for plotting a digging cycle's phases)."""
        return {label: self.phase(k) for k, label in enumerate(self.labels)}

    def __call__(self, t):
        t = jnp.asarray(t, self.waypoints.dtype)
        dur = self.durations
        s, s1, s2, s3 = _profile((t - self.start_times) / dur, self.profile)
        dw = self.waypoints[..., 1:] - self.waypoints[..., :-1]
        y = self.waypoints[..., 0] + jnp.sum(dw * s, axis=-1)
        v = jnp.sum(dw * s1 / dur, axis=-1)
        a = jnp.sum(dw * s2 / dur**2, axis=-1)
        j = jnp.sum(dw * s3 / dur**3, axis=-1)
        return y, v, a, j


# --- trapezoidal velocity ---------------------------------------------------------------------

# Peak of ds/dtau for the quintic smoothstep s = 10 tau^3 - 15 tau^4 + 6 tau^5 (at tau = 1/2).
_SMOOTHSTEP_PEAK = 1.875


def _ramp(tau: Array) -> tuple[Array, Array, Array, Array]:
    """I(tau) = integral of the clamped quintic smoothstep (0 before 0, tau - 1/2 after 1).

    Returns I, I' = s, I'' = s', I''' = s'' (all continuous: s' and s'' vanish at both ends).
    """
    x = jnp.clip(tau, 0.0, 1.0)
    integral = x**4 * (2.5 + x * (-3.0 + x)) + jnp.maximum(tau - 1.0, 0.0)
    s = x**3 * (10.0 + x * (-15.0 + 6.0 * x))
    s1 = 30.0 * x**2 * (1.0 - x) ** 2
    s2 = 60.0 * x * (1.0 + x * (-3.0 + 2.0 * x))
    return integral, s, s1, s2


class TrapezoidalReference(AbstractReference):
    """Moves with a trapezoidal velocity profile whose corners are smoothed.

    Each move ``k`` (from ``waypoints[k]`` to ``waypoints[k+1]``, starting at
    ``start_times[k]``) accelerates to the cruise velocity v_p <= ``max_velocity`` with
    velocity v_p s(tau), s the quintic smoothstep 10 tau^3 - 15 tau^4 + 6 tau^5 over the
    acceleration time T_a = 1.875 v_p / ``max_acceleration`` (so the peak acceleration is
    exactly ``max_acceleration``), cruises, and decelerates symmetrically. The velocity is C2
    (the jerk is continuous), unlike the textbook trapezoid with its acceleration steps
    (Biagiotti & Melchiorri, *Trajectory Planning for Automatic Machines and Robots*,
    Springer 2008, sec. 3.2 and 3.4: trapezoidal velocity, and polynomial smoothing of its
    acceleration phases). A distance D shorter than 1.875 v_max^2 / a_max gives the triangular
    profile: v_p = sqrt(D a_max / 1.875), no cruise. Move duration: T_a + D / v_p.

    Velocity of a move as the difference of two delayed smoothsteps,
    v(t) = v_p [s((t - t_k)/T_a) - s((t - t_k - T_a - T_c)/T_a)], integrated analytically.
    ``max_velocity`` and ``max_acceleration`` are scalars or per move. Moves must not overlap
    (checked for concrete values). Array leaves may carry leading batch axes.
    """

    waypoints: Float[Array, "*batch m+1"]  # rest positions; [0] is the initial one [m]
    start_times: Float[Array, "*batch m"]  # start of each move [s]
    max_velocity: Float[Array, "*batch #m"]  # cruise velocity limit [m/s]
    max_acceleration: Float[Array, "*batch #m"]  # peak acceleration [m/s^2]

    def __init__(self, waypoints, start_times, max_velocity, max_acceleration):
        self.waypoints = _float_array(waypoints)
        self.start_times = _float_array(start_times)
        self.max_velocity = _float_array(max_velocity)
        self.max_acceleration = _float_array(max_acceleration)

    def __check_init__(self):
        leaves = (self.waypoints, self.start_times, self.max_velocity, self.max_acceleration)
        if not _all_concrete(*leaves):
            return
        for name in ("max_velocity", "max_acceleration"):
            x = np.asarray(getattr(self, name))
            if not np.all(np.isfinite(x) & (x > 0)):
                raise ValueError(f"TrapezoidalReference.{name}: must be finite and > 0, got {x}")
        _, _, _, dur = self._timing()
        _check_moves("TrapezoidalReference", self.waypoints, self.start_times, np.asarray(dur))

    def _timing(self):
        """Per move: direction, peak velocity v_p [m/s], T_a [s], duration [s]."""
        dw = self.waypoints[..., 1:] - self.waypoints[..., :-1]
        dist = jnp.abs(dw)
        moving = dist > 0
        dist_safe = jnp.where(moving, dist, 1.0)
        vmax, amax = self.max_velocity, self.max_acceleration
        v_peak = jnp.minimum(vmax, jnp.sqrt(dist_safe * amax / _SMOOTHSTEP_PEAK))
        t_acc = _SMOOTHSTEP_PEAK * v_peak / amax
        duration = jnp.where(moving, t_acc + dist_safe / v_peak, t_acc)
        direction = jnp.where(moving, jnp.sign(dw), 0.0)
        return direction, v_peak, t_acc, duration

    @property
    def durations(self) -> Float[Array, "*batch m"]:
        """Duration of each move [s] (acceleration + cruise + deceleration)."""
        return self._timing()[3]

    @property
    def end_times(self) -> Float[Array, "*batch m"]:
        """End of each move [s]."""
        return self.start_times + self.durations

    def __call__(self, t):
        t = jnp.asarray(t, self.waypoints.dtype)
        direction, v_peak, t_acc, duration = self._timing()
        rel = t - self.start_times
        i1, s1, a1, j1 = _ramp(rel / t_acc)
        i2, s2, a2, j2 = _ramp((rel - (duration - t_acc)) / t_acc)
        gain = direction * v_peak
        y = self.waypoints[..., 0] + jnp.sum(gain * t_acc * (i1 - i2), axis=-1)
        v = jnp.sum(gain * (s1 - s2), axis=-1)
        a = jnp.sum(gain * (a1 - a2) / t_acc, axis=-1)
        j = jnp.sum(gain * (j1 - j2) / t_acc**2, axis=-1)
        return y, v, a, j


# --- stroke check ---------------------------------------------------------------------------------


@eqx.filter_jit
def _sample_positions(reference, times, batched: bool):
    def positions(ref):
        y = jax.vmap(lambda t: ref(t)[0])(times)
        return y

    if batched:
        return eqx.filter_vmap(positions)(reference)
    return positions(reference)


def _core_leaf(reference) -> Array | None:
    """A leaf of a shipped reference whose unbatched rank is 1 (None for other references)."""
    from ._recorded import RecordedReference  # _recorded.py builds on this module

    if isinstance(reference, (PointToPointReference, TrapezoidalReference)):
        return reference.waypoints
    if isinstance(reference, RecordedReference):
        return reference.times
    return None


def check_reference(
    reference: AbstractReference,
    stroke: ArrayLike,
    duration: float,
    period: float = 0.002,
) -> None:
    """Raise ``ValueError`` if y_d leaves the stroke ``[0, L]`` (or is not finite).

    y_d is sampled at every control instant ``k * period`` [s], ``0 <= k <= duration /
    period``. A batch of references (array leaves with one leading axis n) is checked by
    vmapping; ``stroke`` [m] is a scalar or one per sample. The message names the sample, the
    time and the value. Only for concrete values (call it outside ``jit``).
    """
    leaves = [x for x in jax.tree.leaves(reference) if eqx.is_array(x)]
    if not all(_is_concrete(x) for x in leaves + [stroke]):
        raise ValueError("check_reference: needs concrete values (call it outside jit)")
    if not (duration >= 0 and math.isfinite(duration)) or not period > 0:
        raise ValueError(f"check_reference: bad duration {duration!r} or period {period!r}")
    k = int(math.floor(duration / period + 1e-9))
    times = np.arange(k + 1) * period
    dtypes = {x.dtype for x in leaves if jnp.issubdtype(x.dtype, jnp.floating)}
    dtype = dtypes.pop() if len(dtypes) == 1 else jnp.result_type(float)
    times = jnp.asarray(times, dtype)
    core = _core_leaf(reference)
    if core is not None:  # the shipped references know their unbatched ranks
        batched, shape = core.ndim > 1, ()
    else:  # another reference: one that broadcasts over batched leaves, or else vmapped
        try:
            shape = jax.eval_shape(reference, jnp.zeros((), dtype))[0].shape
            batched = False
        except Exception:
            shape, batched = (), True
    y = np.asarray(_sample_positions(reference, times, batched))
    if not batched and shape != ():
        y = np.moveaxis(y, 0, -1)  # broadcasting reference: (times, n) -> (n, times)
    y = y.reshape(-1, times.shape[0])
    length = np.broadcast_to(np.asarray(stroke, dtype=float).reshape(-1, 1), (y.shape[0], 1))
    tol = 1e-12 * length
    bad = ~np.isfinite(y) | (y < -tol) | (y > length + tol)
    if np.any(bad):
        i, j = (int(v) for v in np.argwhere(bad)[0])
        sample = f" (sample {i} of the batch)" if y.shape[0] > 1 else ""
        value = float(y[i, j])
        raise ValueError(
            f"reference leaves the stroke [0, {length[i, 0]:g}] m{sample}: y_d = {value!r} m "
            f"at t = {float(times[j]):g} s"
        )


__all__ = [
    "PROFILES",
    "AbstractReference",
    "Phase",
    "PointToPointReference",
    "SinusoidReference",
    "TrapezoidalReference",
    "check_reference",
    "paper_reference",
]

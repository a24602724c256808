"""Valve commands for identification experiments (chirp, multistep, PRBS)."""

from __future__ import annotations

import math

import numpy as np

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

    The command stays within ``|u| <= amplitude``. An open-loop command integrates into
    position, so run the excitation around a mild proportional position hold, ``u = u_exc +
    k_hold (y_c - y)`` with a time constant well below the excitation band (``k_hold = 20
    V/m``: about 3 s on the bucket), as :func:`simulate_log` does with ``position_hold``; the
    logged command is the total, which is what the fit replays. The sweep's lowest frequency
    sets the displacement, ``A k_q / (2 pi f0)`` with ``k_q`` the piston velocity per volt.

    Raises ``ValueError`` for an unknown ``kind``, a ``duration``, ``dt`` or ``step_time``
    that is not a finite number > 0, ``duration < 10 dt``, ``amplitude`` outside ``(0,
    max_voltage]`` [V], or frequencies outside ``0 < f0 < f1 <= 1 / (2 dt)`` [Hz].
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

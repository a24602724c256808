"""The closed loop as a plain ``scipy.integrate.solve_ivp`` loop: the benchmark's CPU baseline.

One sample at a time, one ``solve_ivp(method="LSODA", rtol=1e-6)`` call per control period
with the valve command held (zero-order hold), and the same controller (eqs. 20-21,
model-based F_d'), digital observer (eqs. 23-25, forward Euler at T), pressure clipping,
end stops, spool lag (as a fifth state, ``tau s' = u - s``, instead of the closed form) and
metrics as :func:`jaxhydro.simulate` with its defaults, in Python floats. This is what a
straightforward SciPy implementation costs; the benchmark times a few samples over a short
horizon and extrapolates per control step.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.integrate import solve_ivp

RTOL = 1e-6
# Absolute tolerances per state [m, m/s, Pa, Pa, V]: far below the resolution that matters
# (um, Pa), so that rtol governs.
ATOL = (1e-9, 1e-9, 1e-3, 1e-3, 1e-9)

PLANT_FIELDS = (
    "area_cap",
    "area_rod",
    "stroke",
    "dead_volume_cap",
    "dead_volume_rod",
    "mass",
    "external_load",
    "viscous_friction",
    "coulomb_friction",
    "stribeck_ratio",
    "stribeck_velocity",
    "friction_smoothing_velocity",
    "valve_flow_gain",
    "supply_pressure",
    "tank_pressure",
    "relief_pressure",
    "bulk_modulus",
    "leakage",
    "max_voltage",
    "spool_time_constant",
    "transition_pressure",
    "end_stop_stiffness",
    "end_stop_damping",
)
MODEL_FIELDS = (
    "area_cap",
    "area_rod",
    "stroke",
    "dead_volume_cap",
    "dead_volume_rod",
    "mass",
    "viscous_friction",
    "external_load",
    "bulk_modulus",
    "leakage",
    "c_gain",
    "supply_pressure",
    "tank_pressure",
    "transition_pressure",
    "max_voltage",
)
GAIN_FIELDS = ("K", "phi", "k_p", "k_v", "L1", "L2", "M", "gamma")


def _root(dp: float, ptr: float) -> float:
    # regularised signed square root of the orifice model
    return dp / math.sqrt(math.sqrt(dp * dp + ptr * ptr))


def _rhs(t, x, p, u):
    y, v, p1, p2, s = x
    a1, a2 = p["area_cap"], p["area_rod"]
    tau = p["spool_time_constant"]
    spool = s if tau > 0 else u
    vol1 = p["dead_volume_cap"] + a1 * y
    vol2 = p["dead_volume_rod"] + a2 * (p["stroke"] - y)
    ps, pt, ptr = p["supply_pressure"], p["tank_pressure"], p["transition_pressure"]
    if spool >= 0:
        q1 = p["valve_flow_gain"] * spool * _root(ps - p1, ptr)
        q2 = p["valve_flow_gain"] * spool * _root(p2 - pt, ptr)
    else:
        q1 = p["valve_flow_gain"] * spool * _root(p1 - pt, ptr)
        q2 = p["valve_flow_gain"] * spool * _root(ps - p2, ptr)
    leak = p["leakage"] * (p1 - p2)
    fc = p["coulomb_friction"]
    stribeck = math.exp(-((v / p["stribeck_velocity"]) ** 2))
    friction = p["viscous_friction"] * v + (fc + (p["stribeck_ratio"] - 1.0) * fc * stribeck) * (
        math.tanh(v / p["friction_smoothing_velocity"])
    )
    stop = 0.0
    if y < 0:
        stop = -p["end_stop_stiffness"] * y - p["end_stop_damping"] * v
    elif y > p["stroke"]:
        stop = -p["end_stop_stiffness"] * (y - p["stroke"]) - p["end_stop_damping"] * v
    accel = (a1 * p1 - a2 * p2 - friction - p["external_load"] + stop) / p["mass"]
    r1 = p["bulk_modulus"] / vol1 * (q1 - a1 * v - leak)
    r2 = p["bulk_modulus"] / vol2 * (-q2 + a2 * v + leak)
    relief = p["relief_pressure"]
    if (p1 <= 0 and r1 < 0) or (p1 >= relief and r1 > 0):
        r1 = 0.0
    if (p2 <= 0 and r2 < 0) or (p2 >= relief and r2 > 0):
        r2 = 0.0
    ds = (u - s) / tau if tau > 0 else 0.0
    return [v, accel, r1, r2, ds]


class _EvaluationBudgetError(Exception):
    pass


def simulate_scipy(
    plant: dict,
    gains: dict,
    model: dict,
    initial_pressures: tuple[float, float],
    noise: np.ndarray | None = None,
    *,
    duration: float = 20.0,
    period: float = 0.002,
    metric_start: float = 1.0,
    max_evaluations_per_period: int = 100_000,
) -> tuple[dict[str, float], dict]:
    """One closed-loop run; returns ``(metrics, info)``.

    ``plant``, ``gains``, ``model``: plain float dicts (:data:`PLANT_FIELDS`,
    :data:`GAIN_FIELDS`, :data:`MODEL_FIELDS`). ``noise``: ``[steps, 2]`` pressure-sensor
    noise [Pa] added to the measured p1, p2 (as ``simulate`` draws it), or None.

    LSODA can stall on the discontinuous right-hand side where a chamber pressure sits at the
    cavitation bound (the gate of ``jaxhydro.plant._cylinder``: p = 0 with an outward rate), taking
    ever smaller steps. A period that needs more than ``max_evaluations_per_period``
    right-hand-side evaluations ends the run early: ``info`` gives ``steps`` (control periods
    completed), ``aborted_at`` (time [s] or None), ``failures`` (solve_ivp failures) and
    ``evaluations``; metrics are then those of the completed periods.
    """
    p, g, m = plant, gains, model
    n = int(round(duration / period))
    final_start = 0.9 * duration
    center, amp, om = 0.5 * m["stroke"], 0.4 * m["stroke"], 0.1 * math.pi
    y, v = center, 0.0
    p1, p2 = initial_pressures
    yh, vh, fh = center, 0.0, m["external_load"]
    s, u_prev = 0.0, 0.0
    acc = dict(cnt=0.0, se=0.0, me=0.0, sf=0.0, sat=0.0, tv=0.0, cf=0.0, sfin=0.0)
    failures, steps, evaluations, aborted_at = 0, 0, 0, None
    a1, a2 = m["area_cap"], m["area_rod"]
    for k in range(n):
        t = k * period
        sn, cs = math.sin(om * t), math.cos(om * t)
        yd, yd1, yd2, yd3 = center + amp * sn, amp * om * cs, -amp * om**2 * sn, -amp * om**3 * cs
        p1m, p2m = (p1, p2) if noise is None else (p1 + noise[k, 0], p2 + noise[k, 1])
        force_m = a1 * p1m - a2 * p2m
        sigma = g["M"] * math.tanh((y - yh) / g["gamma"])
        dyh = vh + sigma / m["mass"]
        dvh = (force_m - m["viscous_friction"] * vh - fh + g["L1"] * sigma) / m["mass"]
        dfh = -g["L2"] * sigma
        f_d = m["mass"] * yd2 - g["k_v"] * (vh - yd1) - g["k_p"] * (y - yd)
        f_d += m["viscous_friction"] * vh + fh
        f_d_rate = (
            m["mass"] * yd3
            - g["k_v"] * (dvh - yd2)
            - g["k_p"] * (vh - yd1)
            + m["viscous_friction"] * dvh
            + dfh
        )
        vol1 = m["dead_volume_cap"] + a1 * y
        vol2 = m["dead_volume_rod"] + a2 * (m["stroke"] - y)
        drift = -m["bulk_modulus"] * (a1 * a1 / vol1 + a2 * a2 / vol2) * vh
        drift -= m["bulk_modulus"] * m["leakage"] * (p1m - p2m) * (a1 / vol1 + a2 / vol2)
        num = f_d_rate - drift - g["K"] * math.tanh((force_m - f_d) / g["phi"])
        ps, pt, ptr = m["supply_pressure"], m["tank_pressure"], m["transition_pressure"]
        if num >= 0:
            dp1, dp2 = ps - p1m, p2m - pt
        else:
            dp1, dp2 = p1m - pt, ps - p2m
        z = a1 * _root(dp1, ptr) / vol1 + a2 * _root(dp2, ptr) / vol2
        z = max(z, 1e-3 * a1 * math.sqrt(ps) / (m["dead_volume_cap"] + m["dead_volume_rod"]))
        u_raw = num / (m["c_gain"] * z)
        u = min(max(u_raw, -m["max_voltage"]), m["max_voltage"])
        # metrics, sampled at t_k (as jaxhydro.loop._metrics)
        active, final = float(t >= metric_start), float(t >= final_start)
        e, ef = y - yd, a1 * p1 - a2 * p2 - f_d
        du = u - u_prev if k > 0 else 0.0
        acc["cnt"] += active
        acc["se"] += active * e * e
        acc["me"] = max(acc["me"], active * abs(e))
        acc["sf"] += active * ef * ef
        acc["sat"] += active * float(abs(u_raw) >= m["max_voltage"])
        acc["tv"] += active * abs(du)
        acc["cf"] += final
        acc["sfin"] += final * e * e
        # plant over the period with u held
        budget = [max_evaluations_per_period]

        def rhs(t, x, p, u, budget=budget):
            budget[0] -= 1
            if budget[0] < 0:
                raise _EvaluationBudgetError
            return _rhs(t, x, p, u)

        try:
            sol = solve_ivp(
                rhs,
                (t, t + period),
                [y, v, p1, p2, s],
                method="LSODA",
                rtol=RTOL,
                atol=ATOL,
                args=(p, u),
            )
        except _EvaluationBudgetError:
            evaluations += max_evaluations_per_period
            aborted_at = t
            break
        evaluations += max_evaluations_per_period - budget[0]
        steps += 1
        failures += int(not sol.success)
        y, v, p1, p2, s = sol.y[:, -1]
        relief = p["relief_pressure"]
        p1, p2 = min(max(p1, 0.0), relief), min(max(p2, 0.0), relief)
        if not p["spool_time_constant"] > 0:
            s = u
        yh, vh, fh = yh + period * dyh, vh + period * dvh, fh + period * dfh
        u_prev = u

    def rms(total, count):
        return math.sqrt(max(total / max(count, 1.0), 1e-30))

    metrics = {
        "rms_position_error_m": rms(acc["se"], acc["cnt"]),
        "max_position_error_m": acc["me"],
        "rms_force_error_N": rms(acc["sf"], acc["cnt"]),
        "steady_state_error_m": rms(acc["sfin"], acc["cf"]),
        "saturation_fraction": acc["sat"] / max(acc["cnt"], 1.0),
        "control_total_variation_V": acc["tv"],
    }
    info = {
        "steps": steps,
        "aborted_at": aborted_at,
        "failures": failures,
        "evaluations": evaluations,
    }
    return metrics, info

"""Independent NumPy implementation of the plant of docs/model.md, for scipy references.

Written from ``docs/model.md`` ("Plant", paper eqs. 1-3) and the regularised-root
formula documented in ``jaxhydro.plant._valve.regularised_sqrt``, without importing any of
jaxhydro's model code: only the parameter values are shared. State ``[y, v, p1, p2]``
(optionally with the spool opening ``s`` appended when the spool lag is modelled).

    M v'  = A1 p1 - A2 p2 - w v - F_f(v) - F_ext
    p1'   = beta/V1 ( Q1 - A1 v - C_ip (p1 - p2))
    p2'   = beta/V2 (-Q2 + A2 v + C_ip (p1 - p2))
    tau s' = u - s

``rhs`` leaves out the end stops and the pressure bounds: its callers check that the
reference stays away from them (``assert_inside``). ``rhs_bounded`` adds them as the notes
ask for a real simulator, written from the notes and the PlantParams docstrings:

    end stops: F_stop = -k_s d - clip(c_s v, -k_s |d|, k_s |d|),  d = min(y, 0) + max(y - L, 0)
    pressure bounds: p_i' = 0 where p_i <= 0 and p_i' < 0, or p_i >= p_relief and p_i' > 0

and ``held_run`` integrates it with scipy over a sequence of held (zero-order-hold) commands,
one solve per control period, for the integration-accuracy tests and benchmarks.
"""

from __future__ import annotations

import math

import numpy as np

FIELDS = (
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
    "spool_time_constant",
    "transition_pressure",
    "end_stop_stiffness",
    "end_stop_damping",
    "max_voltage",
)


def as_floats(plant) -> dict[str, float]:
    """Plain Python floats of the parameters the reference needs."""
    return {k: float(getattr(plant, k)) for k in FIELDS}


def rsqrt(dp: float, p_tr: float) -> float:
    """Signed, laminar-regularised root dp / (dp^2 + p_tr^2)^(1/4)."""
    return dp / (dp * dp + p_tr * p_tr) ** 0.25


def flows(u: float, p1: float, p2: float, q: dict) -> tuple[float, float]:
    """(Q1 into the cap chamber, Q2 out of the rod chamber), notes' branch table."""
    kv, ps, pt, ptr = (
        q["valve_flow_gain"],
        q["supply_pressure"],
        q["tank_pressure"],
        q["transition_pressure"],
    )
    if u >= 0:
        return kv * u * rsqrt(ps - p1, ptr), kv * u * rsqrt(p2 - pt, ptr)
    return kv * u * rsqrt(p1 - pt, ptr), kv * u * rsqrt(ps - p2, ptr)


def friction(v: float, q: dict) -> float:
    """w v + [F_c + (F_s - F_c) exp(-(v/v_s)^2)] tanh(v/v_eps)."""
    fc = q["coulomb_friction"]
    fs = q["stribeck_ratio"] * fc
    stribeck = fc + (fs - fc) * math.exp(-((v / q["stribeck_velocity"]) ** 2))
    return q["viscous_friction"] * v + stribeck * math.tanh(v / q["friction_smoothing_velocity"])


def rhs(t: float, x: np.ndarray, q: dict, voltage) -> np.ndarray:
    """d/dt of [y, v, p1, p2] (+ [s] when q["spool_time_constant"] > 0)."""
    y, v, p1, p2 = x[:4]
    tau = q["spool_time_constant"]
    u_cmd = voltage(t)
    s = x[4] if tau > 0 else u_cmd
    a1, a2 = q["area_cap"], q["area_rod"]
    vol1 = q["dead_volume_cap"] + a1 * y
    vol2 = q["dead_volume_rod"] + a2 * (q["stroke"] - y)
    q1, q2 = flows(s, p1, p2, q)
    leak = q["leakage"] * (p1 - p2)
    beta = q["bulk_modulus"]
    out = [
        v,
        (a1 * p1 - a2 * p2 - friction(v, q) - q["external_load"]) / q["mass"],
        beta / vol1 * (q1 - a1 * v - leak),
        beta / vol2 * (-q2 + a2 * v + leak),
    ]
    if tau > 0:
        out.append((u_cmd - s) / tau)
    return np.array(out)


def assert_inside(ys: np.ndarray, q: dict, margin: float = 1e-3) -> None:
    """The reference run stays inside the stroke and the pressure bounds (no gates active)."""
    y, p1, p2 = ys[0], ys[2], ys[3]
    assert np.all(y > margin) and np.all(y < q["stroke"] - margin), "piston hit an end stop"
    for p in (p1, p2):
        assert np.all(p > 1e4) and np.all(p < q["relief_pressure"]), "pressure bound reached"


def stop_force(y: float, v: float, q: dict) -> float:
    """End-stop contact force [N]: spring k d, damper c v bounded by the spring force."""
    if 0.0 <= y <= q["stroke"]:
        return 0.0
    d = y if y < 0.0 else y - q["stroke"]
    spring = q["end_stop_stiffness"] * d
    damper = min(max(q["end_stop_damping"] * v, -abs(spring)), abs(spring))
    return -spring - damper


def rhs_bounded(t: float, x: np.ndarray, q: dict, voltage) -> np.ndarray:
    """``rhs`` with the end stops and the pressure bounds [0, relief] (see module docstring)."""
    out = rhs(t, x, q, voltage)
    out[1] += stop_force(x[0], x[1], q) / q["mass"]
    for i in (2, 3):
        if (x[i] <= 0.0 and out[i] < 0.0) or (x[i] >= q["relief_pressure"] and out[i] > 0.0):
            out[i] = 0.0
    return out


def held_run(
    q: dict,
    x0,
    commands,
    period: float,
    method: str = "DOP853",
    rtol: float = 1e-11,
) -> np.ndarray:
    """States [y, v, p1, p2] at the end of each period of held ``commands`` [V].

    ``x0``: [y, v, p1, p2] (the spool starts at 0 V when q["spool_time_constant"] > 0; the
    commands are saturated at +-max_voltage first). Absolute tolerances scale with the
    stroke (position), 1 m/s (velocity) and the supply pressure (pressures), times ``rtol``.
    Returns an array of shape (len(commands), 4).
    """
    from scipy.integrate import solve_ivp

    lag = q["spool_time_constant"] > 0
    x = np.append(np.asarray(x0, float), 0.0) if lag else np.asarray(x0, float)
    scale = np.array([q["stroke"], 1.0, q["supply_pressure"], q["supply_pressure"], 10.0])
    atol = rtol * scale[: len(x)]
    out = np.empty((len(commands), 4))
    umax = q["max_voltage"]
    for k, u in enumerate(commands):
        u = min(max(float(u), -umax), umax)
        sol = solve_ivp(
            rhs_bounded,
            (k * period, (k + 1) * period),
            x,
            method=method,
            rtol=rtol,
            atol=atol,
            args=(q, lambda t, u=u: u),
        )
        assert sol.status == 0, sol.message
        x = sol.y[:, -1]
        # the same projection onto [0, relief] that a sampled simulator applies per period
        x[2:4] = np.clip(x[2:4], 0.0, q["relief_pressure"])
        out[k] = x[:4]
    return out

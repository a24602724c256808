"""Open-loop replay of a valve command through the plant, and synthetic logs."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, PRNGKeyArray

from ..io._logs import Log
from ..loop._options import SimulationOptions
from ..plant._cylinder import PlantState, clip_pressures, initial_plant_state
from ..plant._params import PlantParams
from ..plant._period import PeriodArgs, integrate_period
from ..plant._valve import spool_position
from ._sensors import SensorNoise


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

    Raises ``ValueError`` when ``u`` has fewer than 10 samples.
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

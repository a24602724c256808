"""The open-loop integration cases of the integrator accuracy test and of
``python -m benchmarks.bench_integrators``: held (zero-order-hold) valve commands of
``PERIOD`` seconds, each axis at its nominal values and at two corners of the default
uncertainty box (:data:`CORNERS`), without and with a spool lag of ``LAG`` seconds.

Importing this module does not import JAX: the functions that need it take ``jaxhydro`` as
their first argument (``jh``).
"""

from __future__ import annotations

import numpy as np

PERIOD = 0.002
LAG = 0.005  # spool time constant of the lagged variants [s]

# Corners of the default uncertainty box that set the fastest and the slowest modes:
# "stiff": true C_gain 1.68x (k_v 1.4 x beta 1.2), mass 0.5x, P_S 1.1x, leakage 10x;
# "soft": C_gain 0.3x, mass 2x, P_S 0.9x, load 2x, friction 1.5x.
CORNERS = {
    "nominal": {},
    "stiff": {
        "valve_flow_gain": 1.4,
        "bulk_modulus": 1.2,
        "mass": 0.5,
        "supply_pressure": 1.1,
        "leakage": 10.0,
    },
    "soft": {
        "valve_flow_gain": 0.6,
        "bulk_modulus": 0.5,
        "mass": 2.0,
        "supply_pressure": 0.9,
        "external_load": 2.0,
        "coulomb_friction": 1.5,
        "viscous_friction": 1.5,
    },
}

REST_FLOOR = 1e3  # [Pa]: resting pressures are compared relative to max(|p|, 1 kPa)


def _seq(pairs):
    return np.concatenate([np.full(int(round(d / PERIOD)), float(u)) for u, d in pairs])


def case_commands(name: str, quick: bool = False) -> np.ndarray:
    """Held valve commands [V] of a case, one per control period."""
    s = 0.4 if quick else 1.0
    if name == "valve_steps":
        pairs = [(3, 0.05), (-6, 0.05), (10, 0.03), (0, 0.04), (-10, 0.03), (1.5, 0.05)]
        return _seq(pairs[:3] if quick else pairs)
    if name == "extend_to_stop":  # 0.8 s: even the heaviest, softest boom comes to rest
        return _seq([(10.0, 0.8 * s)])
    if name == "retract_to_stop":
        return _seq([(-10.0, 0.8 * s)])
    if name == "zero_pressure_start":
        return _seq([(0.0, 0.02), (4.0, 0.05 * s), (-4.0, 0.05)])
    raise ValueError(name)


CASES = ("valve_steps", "extend_to_stop", "retract_to_stop", "zero_pressure_start")


def case_start(name: str, q: dict, null: tuple[float, float]) -> np.ndarray:
    """Initial [y, v, p1, p2] of a case (SI units)."""
    stroke = q["stroke"]
    if name == "valve_steps":
        return np.array([stroke / 2, 0.0, *null])
    if name == "extend_to_stop":
        return np.array([stroke - 0.02, 0.0, *null])
    if name == "retract_to_stop":
        return np.array([0.02, 0.0, *null])
    return np.array([stroke / 2, 0.0, 0.0, 0.0])


def make_plant(jh, axis: str, corner: str, lag: float):
    """An axis at a corner of the default box, with spool time constant ``lag`` [s]."""
    import equinox as eqx
    import jax.numpy as jnp

    plant = jh.load_axis(axis)
    changes = {n: float(getattr(plant, n)) * f for n, f in CORNERS[corner].items()}
    changes["spool_time_constant"] = lag
    names = tuple(changes)
    return eqx.tree_at(
        lambda p: tuple(getattr(p, n) for n in names),
        plant,
        tuple(jnp.asarray(changes[n], float) for n in names),
    )


def open_loop_runner(jh, options):
    """jit(vmap) of held-command periods: (plants, x0 [n,4], commands [k]) -> states [n,k,4]."""
    import jax
    import jax.numpy as jnp

    b = jh.plant

    def one(plant, x0, us):
        def body(carry, xs):
            state, spool = carry
            k, u = xs
            t0 = k.astype(us.dtype) * PERIOD
            args = b.PeriodArgs(u, spool, t0, plant)
            state, failed = b.integrate_period(state, t0, PERIOD, args, options)
            state = b.clip_pressures(state, plant)
            spool = b.spool_position(u, spool, PERIOD, plant.spool_time_constant)
            out = jnp.stack([state.position, state.velocity, state.p_cap, state.p_rod])
            return (state, spool), (out, failed)

        state0 = b.PlantState(x0[0], x0[1], x0[2], x0[3])
        xs = (jnp.arange(us.shape[0]), us)
        return jax.lax.scan(body, (state0, jnp.zeros((), us.dtype)), xs)[1]

    return jax.jit(jax.vmap(one, in_axes=(0, 0, None)))


def stack_plants(plants):
    """The plants as one batched pytree (a leading axis on every leaf)."""
    import jax
    import jax.numpy as jnp

    return jax.tree.map(lambda *x: jnp.stack(x), *plants)

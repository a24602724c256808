"""Adversarial worst case: the plants of an uncertainty box that maximise the tracking error.

:func:`worst_case` searches the box of an :class:`~jaxhydro.UncertaintyModel` (every uncertain
quantity, the initial chamber pressures included) for given gains by projected gradient ascent
through the differentiable simulation: each quantity is mapped to a coordinate ``z`` in
``[0, 1]`` (``lo + z (hi - lo)`` of its range, in log for ``log_uniform``; the distribution's
shape plays no part, only its support), ``optax.adam`` ascends the objective in ``z`` and
``optax.projections.projection_box`` keeps ``z`` in the box after every step. Many starts run
at once (``vmap``); each start keeps the best point it visited. A start's sensor-noise
realisation is fixed (its own key), so the search is over plants, not over noise.

Starts are random points of the box, optionally the worst of a random screen (``screen``
plants sampled and simulated first, the ``starts`` worst kept): the search then refines the
screen's worst cases.

Each start may carry its own **task** (``task``: a batched :class:`~jaxhydro.Task` with one
reference and load per start, e.g. the tasks of sampled scenarios): the search then varies the
plant under that start's task, and the result's scenarios carry it. Without a task every start
runs the paper's sinusoid.

The objective is the RMS position error (``objective="rms_position_error"``, default) or the
robust loss's per-sample cost (``"cost"``). Invalid runs (status not ok: non-finite state,
solver failure, or the validity bits of the simulation such as left stroke or a large error)
are masked (double ``where``): they contribute no gradient, and the search reports how many of
the visited points were invalid (``invalid_found``) -- for gains under test an invalid plant
inside the box is itself a worst case.
"""

from __future__ import annotations

import functools
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jaxtyping import Array, Float

from ..control._gains import NominalModel
from ..loop._closed_loop import RESULTS, simulate
from ..loop._options import SimulationOptions
from ..plant._cylinder import null_pressures
from ..plant._params import PLANT_FIELDS, PlantParams
from ._losses import LossConfig, sample_costs
from ._scenarios import Scenarios, sample_scenarios
from ._uncertainty import INITIAL_PRESSURES, UncertaintyModel

OBJECTIVES = ("rms_position_error", "cost")


class WorstCaseResult(eqx.Module):
    """Result of :func:`worst_case` (NumPy arrays; ``S`` = starts, best first)."""

    value: np.ndarray  # [S] best objective value of each start (valid runs only)
    z: np.ndarray  # [S, Q] box coordinates of each start's best point
    scenarios: Scenarios  # [S] the best plant of each start (with its initial pressures)
    quantities: tuple[str, ...] = eqx.field(static=True)
    start_value: np.ndarray  # [S] objective value at each start point
    history: np.ndarray  # [steps + 1, S] objective value along the ascent (0 where invalid)
    invalid_found: int  # visited points whose run was invalid (status not ok)
    evaluations: int  # simulated trajectories spent (starts x (steps + 1), plus the screen)

    @property
    def worst(self) -> float:
        return float(self.value[0])

    def parameters(self, i: int = 0) -> dict[str, float]:
        """Values (SI units) of every uncertain quantity of start ``i``'s best plant."""
        vals = self.scenarios.values(self.quantities)
        return {k: float(v[i]) for k, v in vals.items()}


def _ranges(uncertainty: UncertaintyModel):
    return tuple((q.quantity, q.distribution, q.mode, q.lo, q.hi) for q in uncertainty.quantities)


def scenarios_from_box(
    z, nominal: PlantParams, uncertainty: UncertaintyModel, noise_key, task=None
):
    """Scenarios at box coordinates ``z`` [N, Q] (``Q`` = the model's quantities, in order);
    ``task``: their batched tasks [N] (``None``: the paper's sinusoid)."""
    z = jnp.asarray(z)
    n = z.shape[0]
    dtype = z.dtype
    fields = {
        name: jnp.full((n,), jnp.asarray(getattr(nominal, name), dtype)) for name in PLANT_FIELDS
    }
    p_frac = {}
    for j, (name, dist, mode, lo, hi) in enumerate(_ranges(uncertainty)):
        zj = z[:, j]
        if dist == "log_uniform" and lo > 0 and hi > lo:
            draw = jnp.exp(math.log(lo) + zj * (math.log(hi) - math.log(lo)))
        else:
            draw = lo + zj * (hi - lo)
        if name in INITIAL_PRESSURES:
            p_frac[name] = (mode, draw)
        elif mode == "relative":
            fields[name] = fields[name] * draw
        else:
            fields[name] = draw
    fields["relief_pressure"] = jnp.maximum(fields["relief_pressure"], fields["supply_pressure"])
    plant = PlantParams(**fields)
    p0 = list(null_pressures(plant))
    for i, name in enumerate(INITIAL_PRESSURES):
        if name in p_frac:
            mode, draw = p_frac[name]
            if mode == "fraction":
                pt, ps = fields["tank_pressure"], fields["supply_pressure"]
                draw = pt + draw * (ps - pt)
            p0[i] = draw
    return Scenarios(plant, (p0[0], p0[1]), noise_key, nominal, task)


def box_from_scenarios(scenarios: Scenarios, uncertainty: UncertaintyModel, nominal) -> np.ndarray:
    """Box coordinates [N, Q] of sampled scenarios (inverse of :func:`scenarios_from_box`)."""
    vals = scenarios.values(uncertainty.names)
    out = []
    for name, dist, mode, lo, hi in _ranges(uncertainty):
        v = np.asarray(vals[name], np.float64)
        if name in INITIAL_PRESSURES and mode == "fraction":
            pt = np.asarray(scenarios.plant.tank_pressure, np.float64)
            ps = np.asarray(scenarios.plant.supply_pressure, np.float64)
            v = (v - pt) / (ps - pt)
        elif mode == "relative":
            v = v / float(getattr(nominal, name))
        if hi == lo:
            out.append(np.zeros_like(v))
        elif dist == "log_uniform" and lo > 0:
            out.append((np.log(v) - math.log(lo)) / (math.log(hi) - math.log(lo)))
        else:
            out.append((v - lo) / (hi - lo))
    return np.clip(np.stack(out, axis=1), 0.0, 1.0)


def _objective_value(result, objective, loss_config, scored_time):
    valid = (result.status == RESULTS.ok) & jnp.isfinite(result.metrics.rms_position_error_m)
    if objective == "rms_position_error":
        x = result.metrics.rms_position_error_m
        safe = jnp.where(valid, x, jnp.zeros_like(x))
    else:
        costs = sample_costs(
            jax.tree.map(lambda a: a[None], result.metrics),
            result.status[None],
            loss_config,
            scored_time=scored_time,
        )
        safe, valid = costs.total[0], costs.valid[0]
    return jnp.where(valid, safe, jnp.zeros_like(safe)), valid


def worst_case(
    gains,
    nominal: PlantParams,
    uncertainty: UncertaintyModel,
    model: NominalModel | None = None,
    *,
    options: SimulationOptions = SimulationOptions(
        duration=4.0, metric_start=1.0, unroll_substeps=False
    ),
    key=None,
    starts: int = 16,
    steps: int = 30,
    learning_rate: float = 0.05,
    screen: int = 0,
    initial=None,
    objective: str = "rms_position_error",
    loss_config: LossConfig = LossConfig(),
    simulate_fn=None,
    dtype=None,
    task=None,
) -> WorstCaseResult:
    """Plants of ``uncertainty``'s box that maximise the tracking error for ``gains``.

    Projected gradient ascent (module docstring) from ``starts`` points at once, ``steps``
    Adam steps of ``learning_rate`` in box coordinates (the box is [0, 1] per quantity).
    ``screen > 0``: the starts are the worst of ``screen`` random plants instead of random
    points; ``initial = (z [S, Q], noise_keys [S])``: given starts. ``model``: the
    controller's nominal model (default: ``nominal``'s). ``simulate_fn(plant, gains, model,
    options, p0, key[, task=])``: the per-sample simulation (default :func:`jaxhydro.simulate`,
    metrics only; ``task`` is passed only when given). ``task``: a batched
    :class:`~jaxhydro.Task` with leading axis ``starts`` (start ``i`` runs task ``i``; with
    ``screen``, the screen's plant ``j`` runs task ``j mod starts``), or ``None``. Returns a
    :class:`WorstCaseResult`, starts sorted worst first, its scenarios with their tasks.
    Compiled once per (uncertainty, options, steps, learning_rate, objective, simulate_fn,
    dtype).
    """
    if objective not in OBJECTIVES:
        raise ValueError(f"worst_case: unknown objective {objective!r}; choose from {OBJECTIVES}")
    if not (isinstance(starts, int) and starts >= 1 and isinstance(steps, int) and steps >= 0):
        raise ValueError("worst_case: starts must be >= 1 and steps >= 0 (integers)")
    if not len(uncertainty.quantities):
        raise ValueError("worst_case: the uncertainty model has no quantity to search over")
    dtype = jnp.result_type(float) if dtype is None else jnp.dtype(dtype)
    if model is None:
        model = NominalModel.from_plant(nominal)

    def cast(tree):
        return jax.tree.map(
            lambda x: jnp.asarray(x, dtype) if eqx.is_inexact_array_like(x) else x, tree
        )

    model, gains, nom = cast(model), cast(gains), cast(nominal)
    if task is not None:
        task = cast(task)
        sizes = {int(np.shape(x)[0]) for x in jax.tree.leaves(task) if eqx.is_array(x)}
        if sizes != {starts}:
            raise ValueError(
                f"worst_case: task must be batched with leading axis starts = {starts}, "
                f"got leading sizes {sorted(sizes)}"
            )
    key = jax.random.key(0) if key is None else key
    k_start, k_noise, k_screen = jax.random.split(key, 3)
    nq = len(uncertainty.quantities)
    evaluations = 0
    fns = _compiled(
        uncertainty,
        options,
        float(learning_rate),
        objective,
        loss_config,
        _default_simulate if simulate_fn is None else simulate_fn,
    )
    if initial is not None:
        z0 = jnp.asarray(initial[0], dtype)
        noise_keys = initial[1]
        if z0.shape != (starts, nq):
            raise ValueError(
                f"worst_case: initial z must have shape {(starts, nq)}, got {z0.shape}"
            )
    elif screen > 0:
        sampled = sample_scenarios(k_screen, nominal, screen, uncertainty).astype(dtype)
        z_all = jnp.asarray(box_from_scenarios(sampled, uncertainty, nominal), dtype)
        screen_task = None
        if task is not None:
            which = np.arange(screen) % starts
            screen_task = jax.tree.map(lambda x: x[which] if eqx.is_array(x) else x, task)
        vals = np.asarray(fns["screen"](z_all, sampled.noise_key, screen_task, gains, nom, model))
        order = np.argsort(-np.where(np.isfinite(vals), vals, -np.inf))[:starts]
        z0 = z_all[order]
        noise_keys = sampled.noise_key[order]
        if task is not None:  # each kept plant keeps the task it was screened with
            task = jax.tree.map(lambda x: x[which[order]] if eqx.is_array(x) else x, task)
        evaluations += screen
    else:
        z0 = jax.random.uniform(k_start, (starts, nq), dtype)
        noise_keys = jax.random.split(k_noise, starts)
    best_z, best_v, trace, invalid = fns["ascend"](z0, noise_keys, task, gains, nom, model, steps)
    evaluations += starts * (steps + 1)
    best_v = np.asarray(best_v)
    order = np.argsort(-np.where(np.isfinite(best_v), best_v, -np.inf))
    best_z = np.asarray(best_z)[order]
    trace = np.asarray(trace)[order].T
    if task is not None:
        task = jax.tree.map(lambda x: x[order] if eqx.is_array(x) else x, task)
    scen = scenarios_from_box(
        jnp.asarray(best_z, dtype), nom, uncertainty, jnp.asarray(noise_keys)[order]
    )
    scen = Scenarios(scen.plant, scen.initial_pressures, scen.noise_key, nominal, task)
    return WorstCaseResult(
        value=best_v[order],
        z=best_z,
        scenarios=scen,
        quantities=tuple(uncertainty.names),
        start_value=trace[0],
        history=trace,
        invalid_found=int(np.sum(np.asarray(invalid))),
        evaluations=int(evaluations),
    )


def _default_simulate(plant, gains, model, options, p0, key, task=None):
    return simulate(
        plant,
        gains,
        model,
        options=options,
        task=task,
        initial_pressures=p0,
        noise_key=key,
        save_trajectory=False,
    )


@functools.lru_cache(maxsize=16)
def _compiled(uncertainty, options, learning_rate, objective, loss_config, simulate_fn):
    scored = float(options.duration - options.metric_start)
    opt = optax.adam(learning_rate)

    def value_of(z1, noise_key, task, gains, nominal, model):
        scen = scenarios_from_box(z1[None], nominal, uncertainty, noise_key[None])
        plant, p0 = jax.tree.map(lambda a: a[0], (scen.plant, scen.initial_pressures))
        kwargs = {} if task is None else {"task": task}
        result = simulate_fn(plant, gains, model, options, p0, noise_key, **kwargs)
        return _objective_value(result, objective, loss_config, scored)

    @jax.jit
    def screen_values(z, keys, tasks, gains, nominal, model):
        return jax.vmap(lambda a, b, c: value_of(a, b, c, gains, nominal, model)[0])(z, keys, tasks)

    def value_and_grad_one(z, noise_key, task, gains, nominal, model):
        (v, valid), g = jax.value_and_grad(
            lambda z1: value_of(z1, noise_key, task, gains, nominal, model), has_aux=True
        )(z)
        return v, valid, jnp.where(valid & jnp.isfinite(g), g, jnp.zeros_like(g))

    @jax.jit
    def step(z, state, keys, tasks, gains, nominal, model):
        """One projected Adam ascent step of every start (a Python loop drives it: an outer
        ``lax.scan`` around the simulation's scan made XLA's CPU compile take minutes)."""
        v, valid, g = jax.vmap(lambda a, b, c: value_and_grad_one(a, b, c, gains, nominal, model))(
            z, keys, tasks
        )
        dtype = z.dtype
        # optax minimises: ascend by descending -v. int32 step counts under strict promotion
        # (tests) need the standard rules.
        with jax.numpy_dtype_promotion("standard"):
            updates, state = opt.update(-g, state, z)
            z_new = optax.apply_updates(z, updates)
        z_new = optax.projections.projection_box(z_new, jnp.zeros((), dtype), jnp.ones((), dtype))
        return z_new, state, v, valid

    def ascend(z0, keys, tasks, gains, nominal, model, steps):
        with jax.numpy_dtype_promotion("standard"):
            state = opt.init(z0)
        z = z0
        best_z = np.asarray(z0)
        best_v = np.full(z0.shape[0], -np.inf)
        invalid = 0
        trace = []
        for i in range(steps + 1):
            if i < steps:
                z_next, state, v, valid = step(z, state, keys, tasks, gains, nominal, model)
            else:  # the last point counts too
                v, valid = screen_pair(z, keys, tasks, gains, nominal, model)
                z_next = z
            v, valid = np.asarray(v), np.asarray(valid)
            better = valid & (v > best_v)
            best_z = np.where(better[:, None], np.asarray(z), best_z)
            best_v = np.where(better, v, best_v)
            invalid += int((~valid).sum())
            trace.append(v)
            z = z_next
        return best_z, best_v, np.stack(trace, axis=1), invalid

    @jax.jit
    def screen_pair(z, keys, tasks, gains, nominal, model):
        return jax.vmap(lambda a, b, c: value_of(a, b, c, gains, nominal, model))(z, keys, tasks)

    return {"screen": screen_values, "ascend": ascend}


def worst_of(values: Float[Array, " N"]) -> tuple[int, float]:
    """Index and value of the largest finite entry."""
    v = np.where(np.isfinite(values), values, -np.inf)
    i = int(np.argmax(v))
    return i, float(v[i])


__all__ = [
    "OBJECTIVES",
    "WorstCaseResult",
    "worst_case",
    "scenarios_from_box",
    "box_from_scenarios",
]

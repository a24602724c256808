"""Seeded sampling of batches of tasks: :func:`sample_tasks`.

:func:`sample_tasks` draws ``n`` tasks of a :class:`~jaxhydro.loop.TaskDistribution` as ONE
batched :class:`~jaxhydro.Task` pytree (every array leaf with leading axis n, the same static
structure for every sample), ready for ``jax.vmap``.
"""

from __future__ import annotations

import functools
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import PRNGKeyArray

from ..plant._loads import NoLoad, SoilParams
from ..plant._params import PlantParams
from ._digging import DIGGING_CYCLES, _as_soil, _cycle_reference, _soil_load
from ._references import PointToPointReference, SinusoidReference, check_reference
from ._task_distribution import TaskDistribution, load_task_distribution
from ._tasks import Task


def _auto_moves(dist: TaskDistribution, duration: float) -> int:
    if dist.moves:
        return dist.moves
    span = duration - dist["start_time"].lo
    per_move = dist["move_duration"].lo + dist["dwell"].lo
    return max(1, int(math.ceil(span / per_move))) if span > 0 else 1


def _draws(key, dist: TaskDistribution, dtype, n: int):
    def draw(name, shape=(n,)):
        return dist[name].sample(key, shape, dtype)

    return draw


@functools.partial(jax.jit, static_argnames=("n", "dist"))
def _draw_paper(key, stroke, *, n: int, dist: TaskDistribution) -> Task:
    draw = _draws(key, dist, stroke.dtype, n)
    reference = SinusoidReference(
        stroke * draw("center"), stroke * draw("amplitude"), 2.0 * jnp.pi / draw("period")
    )
    return Task(reference, NoLoad())


@functools.partial(jax.jit, static_argnames=("n", "m", "dist"))
def _draw_point_to_point(key, stroke, *, n: int, m: int, dist: TaskDistribution) -> Task:
    draw = _draws(key, dist, stroke.dtype, n)
    waypoints = stroke * jnp.concatenate([draw("start")[:, None], draw("target", (n, m))], axis=1)
    durations, dwells = draw("move_duration", (n, m)), draw("dwell", (n, m))[:, :-1]

    def build(w, dur, dw, t0):
        return PointToPointReference.from_moves(w, dur, dw, t0, dist.profile)

    return Task(jax.vmap(build)(waypoints, durations, dwells, draw("start_time")), NoLoad())


@functools.partial(jax.jit, static_argnames=("n", "dist", "cycle"))
def _draw_digging(key, stroke, soil: SoilParams, *, n: int, dist: TaskDistribution, cycle):
    draw = _draws(key, dist, stroke.dtype, n)

    def build(depth, drag, scale, t0, k, c, cut, ramp):
        ref = _cycle_reference(stroke, cycle, depth, drag, None, scale, t0, dist.profile)
        sampled_soil = SoilParams(
            stiffness=soil.stiffness * k,
            damping=soil.damping * c,
            cutting_linear=soil.cutting_linear * cut,
            cutting_quadratic=soil.cutting_quadratic * cut,
            cutting_velocity=soil.cutting_velocity,
        )
        return Task(ref, _soil_load(ref, sampled_soil, cycle.direction, ramp))

    names = (
        "depth", "drag", "time_scale", "start_time", "stiffness", "damping", "cutting",
        "ramp_time",
    )  # fmt: skip
    return jax.vmap(build)(*(draw(name) for name in names))


def sample_tasks(
    key: PRNGKeyArray,
    nominal_plant: PlantParams,
    n: int,
    distribution: TaskDistribution | str | Path = "paper",
    duration: float = 20.0,
    period: float = 0.002,
) -> Task:
    """Draw ``n`` tasks for ``nominal_plant`` (its stroke) as one batched :class:`Task`.

    ``distribution``: a :class:`TaskDistribution`, a kind name (its shipped default) or a
    TOML file. Seeded and reproducible (one stream per quantity, see
    :class:`~jaxhydro.loop.TaskDistribution`); the float
    dtype is that of ``nominal_plant.stroke``. Every array leaf has leading axis ``n`` and the
    static structure is the same for all samples (point-to-point: a fixed number of moves,
    ``moves`` or, if 0, as many as fill ``duration``), so the result vmaps. Each task is
    checked with :func:`~jaxhydro.loop.check_reference` over ``[0, duration]`` at every ``period``
    (``ValueError`` naming the sample, time and value if it leaves the stroke).
    """
    if not isinstance(distribution, TaskDistribution):
        distribution = load_task_distribution(distribution)
    if isinstance(n, bool) or not (isinstance(n, (int, np.integer)) and n >= 1):
        raise ValueError(f"sample_tasks: n must be an integer >= 1, got {n!r}")
    if not (isinstance(duration, (int, float)) and math.isfinite(duration) and duration > 0):
        raise ValueError(f"sample_tasks: duration must be a finite number > 0 s, got {duration!r}")
    n = int(n)
    if np.ndim(nominal_plant.stroke) != 0:
        raise ValueError("sample_tasks: nominal_plant must be one (unbatched) plant")
    stroke = jnp.asarray(nominal_plant.stroke)
    dtype = jnp.result_type(stroke, float)
    stroke = stroke.astype(dtype)
    d = distribution
    if d.kind == "paper":
        task = _draw_paper(key, stroke, n=n, dist=d)
    elif d.kind == "point_to_point":
        task = _draw_point_to_point(key, stroke, n=n, m=_auto_moves(d, duration), dist=d)
    else:
        soil = jax.tree.map(lambda x: jnp.asarray(x, dtype), _as_soil(d.soil))
        task = _draw_digging(key, stroke, soil, n=n, dist=d, cycle=DIGGING_CYCLES[d.axis])
    try:
        check_reference(task.reference, stroke, duration, period)
    except ValueError as err:
        raise ValueError(f"sample_tasks ({d.kind}): {err}") from None
    return task


__all__ = ["sample_tasks"]

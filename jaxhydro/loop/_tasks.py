"""Tasks: a reference and a load together.

A :class:`Task` is what an axis is asked to do: follow ``reference`` y_d(t) while ``load``
F(t, y, v) acts on the piston. Builders: :func:`paper_task` (the paper's sinusoid, no load),
:func:`point_to_point_task`, :func:`~jaxhydro.loop.digging_task` (a digging cycle against
soil, ``_digging.py``). Distributions of tasks and their sampling:
``_task_distribution.py``, ``_task_sampling.py``.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from ..plant._loads import AbstractLoad, NoLoad
from ..plant._params import AXES, PlantParams, load_axis
from ._references import AbstractReference, PointToPointReference, paper_reference


class Task(eqx.Module):
    """What an axis is asked to do: follow ``reference`` against ``load``.

    A pytree: a batch of tasks is a Task whose array leaves carry a leading axis n (from
    :func:`sample_tasks`, or ``jax.vmap`` of a builder), to ``vmap`` over with the plants.
    """

    reference: AbstractReference
    load: AbstractLoad = NoLoad()

    def __check_init__(self):
        if not isinstance(self.reference, AbstractReference):
            raise ValueError(
                f"Task.reference: must be an AbstractReference, got {self.reference!r}"
            )
        if not isinstance(self.load, AbstractLoad):
            raise ValueError(f"Task.load: must be an AbstractLoad, got {self.load!r}")

    def astype(self, dtype) -> Task:
        """The same task with every floating array leaf cast to ``dtype`` (e.g. float32)."""

        def cast(x):
            if eqx.is_array(x) and jnp.issubdtype(x.dtype, jnp.floating):
                return x.astype(dtype)
            return x

        return jax.tree.map(cast, self)

    def take(self, index) -> Task:
        """A sub-batch of a batched task (``index``: integer, slice, index array or mask)."""
        return jax.tree.map(lambda x: x[index] if eqx.is_array(x) else x, self)


def _plant_stroke(plant: PlantParams | str):
    if isinstance(plant, str):
        if plant not in AXES:
            raise ValueError(f"axis: unknown axis {plant!r}; choose from {AXES}")
        plant = load_axis(plant)
    if not isinstance(plant, PlantParams):
        raise ValueError(f"expected PlantParams or an axis name, got {type(plant)}")
    return plant.stroke


def paper_task(plant: PlantParams | str) -> Task:
    """The paper's Section V task: ``y_d = L/2 + 0.4 L sin(0.1 pi t)``, no task load."""
    return Task(paper_reference(_plant_stroke(plant)), NoLoad())


def point_to_point_task(
    waypoints,
    durations,
    dwells=0.0,
    start_time=0.0,
    *,
    profile: str = "minimum_jerk",
    load: AbstractLoad | None = None,
) -> Task:
    """Rest-to-rest moves through ``waypoints`` [m] (m + 1: the first is the initial rest).

    ``durations`` [s] of the m moves, ``dwells`` [s] of rest between them (scalar or m - 1),
    ``start_time`` [s] of rest before the first (:meth:`PointToPointReference.from_moves`);
    ``load`` default none.
    """
    ref = PointToPointReference.from_moves(waypoints, durations, dwells, start_time, profile)
    return Task(ref, NoLoad() if load is None else load)


__all__ = ["Task", "paper_task", "point_to_point_task"]

"""The digging cycle of an excavator axis: its reference and its task against soil.

:func:`digging_reference` is a :class:`~jaxhydro.loop.PointToPointReference` through the rest
poses of the axis's :class:`DiggingCycle` (approach, penetrate, drag, lift, dump, return);
:func:`digging_task` pairs it with a :class:`~jaxhydro.plant.SoilContactLoad` that engages
from the start of the penetration to the start of the lift.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, NamedTuple

import jax.numpy as jnp
from jaxtyping import ArrayLike

from .._util import float_array as _float_array
from ..plant._loads import SoilContactLoad, SoilParams, load_soil
from ..plant._params import AXES, PlantParams, load_axis
from ._references import PointToPointReference
from ._tasks import Task

DIGGING_PHASES = ("approach", "penetrate", "drag", "lift", "dump", "return")


class DiggingCycle(NamedTuple):
    """Per-axis rest poses (fractions of the stroke) and phase durations of a digging cycle.

    ``direction``: +1 if the axis pushes the tool into the soil by extending, -1 by
    retracting. ``contact``: pose where the tool meets the soil (end of "approach").
    ``durations`` [s]: approach, penetrate, drag, lift, dump, return. Engineering estimates
    (E): poses of a typical backhoe cycle, durations chosen so that no phase's peak velocity
    (1.875 x distance / duration) exceeds about 55 % of the axis's valve-limited no-load
    speed at +-10 V (bucket 0.15-0.18 m/s, stick 0.19-0.22 m/s, boom 0.22 m/s), which
    leaves the controller authority to reject the soil load.
    """

    direction: int
    start: float
    contact: float
    lift: float
    dump: float
    durations: tuple[float, float, float, float, float, float]


# Typical backhoe conventions (E): the bucket cylinder curls the bucket by extending, the
# stick cylinder crowds the stick in by extending, the boom cylinder lowers the boom by
# retracting. Each cycle starts and ends at ``start``, on the free side of the contact pose,
# so the approach moves towards the soil.
DIGGING_CYCLES: dict[str, DiggingCycle] = {
    "bucket": DiggingCycle(1, 0.20, 0.30, 0.70, 0.25, (1.5, 1.0, 1.5, 2.0, 3.0, 1.0)),
    "stick": DiggingCycle(1, 0.15, 0.20, 0.60, 0.30, (1.5, 1.0, 1.5, 2.0, 2.0, 1.5)),
    "boom": DiggingCycle(-1, 0.60, 0.45, 0.75, 0.70, (1.5, 1.0, 1.5, 2.5, 1.0, 1.5)),
}


def _axis_and_stroke(axis_or_plant, axis: str | None) -> tuple[str, Any]:
    if isinstance(axis_or_plant, PlantParams):
        name = "bucket" if axis is None else axis
        stroke = axis_or_plant.stroke
    elif isinstance(axis_or_plant, str):
        if axis is not None and axis != axis_or_plant:
            raise ValueError(f"axis: {axis!r} contradicts {axis_or_plant!r}")
        name = axis_or_plant
        if name not in AXES:
            raise ValueError(f"axis: unknown axis {name!r}; choose from {AXES}")
        stroke = load_axis(name).stroke
    else:
        raise ValueError(f"expected an axis name or PlantParams, got {type(axis_or_plant)}")
    if name not in DIGGING_CYCLES:
        raise ValueError(f"axis: unknown axis {name!r}; choose from {tuple(DIGGING_CYCLES)}")
    return name, stroke


def digging_reference(
    axis_or_plant: str | PlantParams,
    *,
    axis: str | None = None,
    depth: ArrayLike = 0.06,
    drag: ArrayLike = 0.04,
    durations: ArrayLike | None = None,
    time_scale: ArrayLike = 1.0,
    start_time: ArrayLike = 0.5,
    cycle: DiggingCycle | None = None,
    profile: str = "minimum_jerk",
) -> PointToPointReference:
    """One digging cycle of an axis: approach, penetrate, drag, lift, dump, return.

    A :class:`PointToPointReference` with ``labels = DIGGING_PHASES``, moving back to back
    (rest-to-rest at each phase boundary) through the rest poses of ``DIGGING_CYCLES[axis]``
    (fractions of the stroke L; or ``cycle``):

        start -> contact -> contact + dir depth -> contact + dir (depth + drag) -> lift
              -> dump -> start

    ``depth`` and ``drag`` are fractions of the stroke travelled past the soil contact while
    penetrating and dragging, in the axis's penetration direction ``dir``; ``durations`` [s]
    the six phase durations (default ``cycle.durations``), multiplied by ``time_scale``;
    ``start_time`` [s] the rest before the approach. ``axis_or_plant``: an axis name (its
    shipped stroke) or a plant (its stroke; the cycle of ``axis``, default "bucket").

    Phase boundaries: ``ref.phase("penetrate")`` etc. (times and positions); the soil contact
    position is ``ref.phase("penetrate").y_start``. Scalar arguments only; build a batch with
    ``jax.vmap`` (as :func:`~jaxhydro.sample_tasks` does).
    """
    name, stroke = _axis_and_stroke(axis_or_plant, axis)
    c = DIGGING_CYCLES[name] if cycle is None else cycle
    return _cycle_reference(stroke, c, depth, drag, durations, time_scale, start_time, profile)


def _cycle_reference(stroke, c, depth, drag, durations, time_scale, start_time, profile):
    stroke = _float_array(stroke)
    dtype = stroke.dtype
    depth, drag = jnp.asarray(depth, dtype), jnp.asarray(drag, dtype)
    d = float(c.direction)
    fractions = [
        jnp.asarray(c.start, dtype),
        jnp.asarray(c.contact, dtype),
        c.contact + d * depth,
        c.contact + d * (depth + drag),
        jnp.asarray(c.lift, dtype),
        jnp.asarray(c.dump, dtype),
        jnp.asarray(c.start, dtype),
    ]
    waypoints = stroke * jnp.stack(fractions)
    durs = jnp.asarray(c.durations if durations is None else durations, dtype)
    if durs.shape != (len(DIGGING_PHASES),):
        raise ValueError(f"durations: need {len(DIGGING_PHASES)} phase durations, got {durs}")
    durs = durs * jnp.asarray(time_scale, dtype)
    return PointToPointReference.from_moves(
        waypoints, durs, 0.0, jnp.asarray(start_time, dtype), profile, DIGGING_PHASES
    )


def _as_soil(soil: str | Path | SoilParams) -> SoilParams:
    return soil if isinstance(soil, SoilParams) else load_soil(soil)


def digging_task(
    axis_or_plant: str | PlantParams,
    soil: str | Path | SoilParams = "medium_clay",
    *,
    axis: str | None = None,
    depth=0.06,
    drag=0.04,
    durations=None,
    time_scale=1.0,
    start_time=0.5,
    ramp_time=0.3,
    profile: str = "minimum_jerk",
) -> Task:
    """A digging cycle (:func:`~jaxhydro.loop.digging_reference`) against a soil contact load.

    The :class:`~jaxhydro.plant.SoilContactLoad` has its contact at the end of the approach
    (``ref.phase("penetrate").y_start``) and the axis's penetration direction; its window
    opens over ``ramp_time`` [s] from the start of the penetration (the contact builds up) and
    closes over ``ramp_time`` from the start of the lift (the other axes lift the tool out).
    ``soil``: a shipped soil name, a soil TOML file or :class:`~jaxhydro.plant.SoilParams`.
    Scalars only; build a batch with :func:`~jaxhydro.sample_tasks` or ``jax.vmap``.
    """
    name, _ = _axis_and_stroke(axis_or_plant, axis)
    ref = digging_reference(
        axis_or_plant,
        axis=axis,
        depth=depth,
        drag=drag,
        durations=durations,
        time_scale=time_scale,
        start_time=start_time,
        profile=profile,
    )
    return Task(ref, _soil_load(ref, _as_soil(soil), DIGGING_CYCLES[name].direction, ramp_time))


def _soil_load(ref: PointToPointReference, soil: SoilParams, direction: int, ramp_time):
    penetrate, lift = ref.phase("penetrate"), ref.phase("lift")
    ramp = jnp.asarray(ramp_time, penetrate.start.dtype)
    return SoilContactLoad(
        contact_position=penetrate.y_start,
        soil=soil,
        direction=direction,
        engaged_from=penetrate.start,
        engaged_until=lift.start,
        ramp_time=ramp,
    )


__all__ = [
    "DIGGING_CYCLES",
    "DIGGING_PHASES",
    "DiggingCycle",
    "digging_reference",
    "digging_task",
]

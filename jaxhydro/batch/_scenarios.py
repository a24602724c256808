"""Batches of robustness scenarios: :class:`Scenarios` and seeded :func:`sample_scenarios`.

A scenario is a true plant drawn from an :class:`~jaxhydro.UncertaintyModel` around the
nominal one, its initial chamber pressures and its sensor-noise key (and optionally a task).
:func:`sample_scenarios` draws ``n`` of them as one batched pytree (leading axis ``n``), ready
for ``jax.vmap(simulate)`` or :func:`~jaxhydro.run_sweep`. Initial pressures that are not
listed in the model are the null pressures of each sampled plant (at rest, holding its load
with a centred valve).
"""

from __future__ import annotations

import functools
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import PRNGKeyArray

from .._util import stream_id as _stream_id
from ..plant._cylinder import null_pressures
from ..plant._params import PLANT_FIELDS, PlantParams
from ._uncertainty import INITIAL_PRESSURES, UncertaintyModel, default_uncertainty


class Scenarios(eqx.Module):
    """A batch of robustness scenarios: one batched pytree with leading axis N.

    A scenario is a true plant, its initial chamber pressures, its sensor-noise key and,
    optionally, its **task** (a :class:`~jaxhydro.Task`: reference and load, every array leaf
    batched with leading axis N; ``None``: the paper's sinusoid without task load).
    ``nominal`` is the unbatched nominal plant the samples were drawn around (the
    controller's model is ``NominalModel.from_plant(nominal)``); it is not part of the batch.
    """

    plant: PlantParams  # batched true plants, every field [N]
    initial_pressures: tuple  # (p1[N], p2[N]) at t = 0 [Pa]
    noise_key: PRNGKeyArray  # [N] keys of the pressure-sensor noise
    nominal: PlantParams | None = None  # unbatched
    task: Any = None  # batched Task [N], or None

    @property
    def size(self) -> int:
        return int(np.shape(self.plant.mass)[0])

    def _batch(self):
        return (self.plant, self.initial_pressures, self.noise_key, self.task)

    def values(self, names) -> dict[str, np.ndarray]:
        """Sampled values of ``names`` (plant fields or initial pressures), SI units, [N]."""
        out = {}
        for name in names:
            if name == "initial_pressure_cap":
                out[name] = np.asarray(self.initial_pressures[0])
            elif name == "initial_pressure_rod":
                out[name] = np.asarray(self.initial_pressures[1])
            elif name in PLANT_FIELDS:
                out[name] = np.asarray(getattr(self.plant, name))
            else:
                raise ValueError(f"scenarios: unknown quantity {name!r}")
        return out

    def astype(self, dtype) -> Scenarios:
        """The same scenarios with every float (plant, initial pressures, task) in ``dtype``.

        Sample in float64 and cast, so that float32 and float64 runs see the same plants.
        """

        def cast(x):
            if eqx.is_array(x) and jnp.issubdtype(x.dtype, jnp.floating):
                return jnp.asarray(x, dtype)
            if isinstance(x, float):
                return jnp.asarray(x, dtype)
            return x

        nominal = None if self.nominal is None else jax.tree.map(cast, self.nominal)
        p0 = tuple(cast(jnp.asarray(p)) for p in self.initial_pressures)
        task = None if self.task is None else jax.tree.map(cast, self.task)
        return Scenarios(jax.tree.map(cast, self.plant), p0, self.noise_key, nominal, task)

    def with_task(self, task) -> Scenarios:
        """The same plants with ``task``: batched (leading axis N) or one task for all."""
        n = self.size
        leaves = [x for x in jax.tree.leaves(task) if eqx.is_array_like(x)]
        batched = bool(leaves) and all(np.ndim(x) >= 1 and np.shape(x)[0] == n for x in leaves)
        if not batched:
            task = jax.tree.map(
                lambda x: (
                    jnp.broadcast_to(jnp.asarray(x), (n,) + np.shape(x))
                    if eqx.is_array_like(x)
                    else x
                ),
                task,
            )
        return Scenarios(self.plant, self.initial_pressures, self.noise_key, self.nominal, task)

    def concatenate(self, other: Scenarios) -> Scenarios:
        """This batch followed by ``other`` (same nominal plant, same kind of task)."""
        if (self.task is None) != (other.task is None):
            raise ValueError("scenarios: can not concatenate batches with and without tasks")
        batch = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), self._batch(), other._batch())
        return Scenarios(*batch[:3], self.nominal, batch[3])

    def take(self, index) -> Scenarios:
        """A sub-batch (``index``: slice, integer array or boolean mask)."""
        plant, p0, keys, task = jax.tree.map(lambda x: x[index], self._batch())
        return Scenarios(plant, p0, keys, self.nominal, task)


def sample_scenarios(
    key: PRNGKeyArray,
    nominal: PlantParams,
    n: int,
    uncertainty: UncertaintyModel | None = None,
    task=None,
) -> Scenarios:
    """Draw ``n`` true plants around ``nominal`` (default: :func:`default_uncertainty`).

    Seeded and reproducible: the same ``key`` gives identical samples. Fields that are not
    uncertain are broadcast from ``nominal``. Float dtype: that of ``nominal``'s fields
    (float64 with x64 enabled unless they were cast). ``task``: a :class:`~jaxhydro.Task`
    for every scenario (one task, broadcast, or a batch of ``n``, e.g. from
    :func:`~jaxhydro.sample_tasks`); default none (the paper's sinusoid).
    """
    if uncertainty is None:
        uncertainty = default_uncertainty()
    if not (isinstance(n, (int, np.integer)) and n >= 1):
        raise ValueError(f"sample_scenarios: n must be an integer >= 1, got {n!r}")
    n = int(n)
    dtype = jnp.result_type(nominal.supply_pressure, float)
    base = {}
    for name in PLANT_FIELDS:
        base[name] = jnp.asarray(getattr(nominal, name), dtype)
        if np.ndim(base[name]) != 0:
            raise ValueError(f"sample_scenarios: nominal field {name!r} must be a scalar")
    fields, p0, noise_key = _draw(key, base, n, uncertainty)
    # Built outside the jitted draw, so PlantParams checks concrete samples (ValueError).
    scenarios = Scenarios(PlantParams(**fields), p0, noise_key, nominal)
    return scenarios if task is None else scenarios.with_task(task)


@functools.partial(jax.jit, static_argnums=(2, 3))
def _draw(key, base: dict, n: int, uncertainty: UncertaintyModel):
    dtype = base["supply_pressure"].dtype
    fields = {name: jnp.full((n,), x) for name, x in base.items()}
    for q in uncertainty.quantities:
        if q.quantity in INITIAL_PRESSURES:
            continue
        draw = q.sample_draws(key, n, dtype)
        fields[q.quantity] = fields[q.quantity] * draw if q.mode == "relative" else draw
    # The relief bound must stay above the (sampled) supply pressure.
    fields["relief_pressure"] = jnp.maximum(fields["relief_pressure"], fields["supply_pressure"])
    p0 = list(null_pressures(PlantParams(**fields)))
    for i, name in enumerate(INITIAL_PRESSURES):
        if name in uncertainty.names:
            q = uncertainty[name]
            draw = q.sample_draws(key, n, dtype)
            if q.mode == "fraction":
                pt, ps = fields["tank_pressure"], fields["supply_pressure"]
                draw = pt + draw * (ps - pt)
            p0[i] = draw
    noise_key = jax.random.split(jax.random.fold_in(key, _stream_id("pressure_noise")), n)
    return fields, (p0[0], p0[1]), noise_key


def nominal_scenario(nominal: PlantParams, n: int = 1) -> Scenarios:
    """``n`` copies of the nominal plant (null initial pressures, its own noise level)."""
    return sample_scenarios(jax.random.key(0), nominal, n, UncertaintyModel(()))


__all__ = ["Scenarios", "nominal_scenario", "sample_scenarios"]

"""Sweeps over batches of arms: many arms through :func:`~jaxhydro.arm.simulate_arm` in one
compiled, vmapped program, chunked (:func:`run_arm_sweep`).

As :func:`~jaxhydro.run_sweep` does for one axis: the arms are copied to the host once, then
simulated ``chunk_size`` at a time by one program compiled for the chunk's shape (the last
chunk is padded with copies of its first arm and the padding dropped), without trajectories;
the options' numbers (thresholds, ``metric_start``) are arguments of that program, so runs that
differ only in them share it. Each arm keeps its own status; nothing is averaged here: a failed
arm (non-finite state, a piston out of its stroke, a pinned pressure, a large error) is flagged
in ``status`` and ``axis_status`` and its metrics are whatever its run produced.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import ArrayLike, Float, Int

from ..batch._chunks import auto_chunk_size, run_chunks
from ..batch._sweep import _cast, failure_reasons
from ..control._gains import NominalModel
from ..control._systems import ControlSystem
from ..loop._closed_loop import RESULTS
from ..loop._metrics import METRIC_NAMES, Metrics
from ..loop._options import SimulationOptions
from ..loop._references import AbstractReference
from ._closed_loop import simulate_arm
from ._hydraulics import ArmPlant


class ArmSweepResult(eqx.Module):
    """Per-arm output of :func:`run_arm_sweep` (host NumPy arrays, leading axis N)."""

    metrics: Metrics  # every field [N, 3]: per arm, per axis (boom, stick, bucket)
    status: Int[np.ndarray, " N"]  # simulate_arm's bits of any axis per arm (0 ok)
    axis_status: Int[np.ndarray, "N 3"]  # simulate_arm's bits per arm and axis

    @property
    def size(self) -> int:
        return int(np.shape(self.status)[0])

    @property
    def ok(self) -> np.ndarray:
        """Arms with status ok *and* finite metrics on every axis [N]."""
        finite = np.all(
            [np.all(np.isfinite(getattr(self.metrics, k)), axis=-1) for k in METRIC_NAMES], axis=0
        )
        return (np.asarray(self.status) == RESULTS.ok) & finite

    def failure_reasons(self) -> list[str]:
        """Reason per arm: ``"ok"``, ``status_message`` text or ``"non-finite metrics"``."""
        return failure_reasons(self.status, self.ok)


def arm_batch_size(plants: ArmPlant) -> int:
    """Number of arms N of a batch whose every array leaf has leading axis N.

    ``ValueError`` naming the first leaf that does not (an unbatched arm, or leaves of
    different batch sizes)."""
    link_mass = plants.arm.link_mass
    if np.ndim(link_mass) != 2:
        raise ValueError(
            "run_arm_sweep: plants must be a batch of arms (arm.link_mass of shape (N, 3)), got "
            f"shape {np.shape(link_mass)}; sample_arms gives one"
        )
    n = int(np.shape(link_mass)[0])
    for path, leaf in jax.tree_util.tree_leaves_with_path(plants):
        if np.ndim(leaf) < 1 or np.shape(leaf)[0] != n:
            raise ValueError(
                f"run_arm_sweep: plants{jax.tree_util.keystr(path)} must have leading axis "
                f"{n} (one value per arm), got shape {np.shape(leaf)}"
            )
    return n


@functools.lru_cache(maxsize=16)
def _chunk_function(options: SimulationOptions, tip: str):
    """Jitted (plants, control, model, references, tip force, numbers) -> (metrics, status,
    axis status) for one chunk of arms. ``options`` is the static part of the run's options
    (its numbers ``None``), ``numbers`` the other part; ``tip`` ``"per_arm"`` (a force per
    arm), ``"shared"`` (one force for all) or ``"none"``."""

    def one(plant, control, model, references, tip_force, numbers):
        result = simulate_arm(
            plant,
            control,
            model,
            references,
            options=eqx.combine(numbers, options),
            tip_force=tip_force,
            save_trajectory=False,
        )
        return result.metrics, result.status, result.axis_status

    tip_axis = 0 if tip == "per_arm" else None
    fn = jax.vmap(one, in_axes=(0, None, None, None, tip_axis, None))
    return eqx.filter_jit(fn)


def run_arm_sweep(
    plants: ArmPlant,
    control: ControlSystem,
    model: NominalModel,
    references: Sequence[AbstractReference],
    *,
    options: SimulationOptions = SimulationOptions(),
    tip_force: Float[ArrayLike, "2"] | Float[ArrayLike, "N 2"] | None = None,
    chunk_size: int | None = None,
    progress: bool = False,
) -> ArmSweepResult:
    """Simulate every arm of a batch (:func:`~jaxhydro.arm.simulate_arm` with
    ``save_trajectory=False``), chunked (module docstring).

    **Arguments:**

    - ``plants``: N arms, every array leaf with leading axis N
      (:func:`~jaxhydro.arm.sample_arms`).
    - ``control``, ``model``: the three axes' control systems and nominal models, stacked
      (:func:`~jaxhydro.arm.design_arm_control`), shared by every arm; cast to the arms'
      float dtype.
    - ``references``: the boom's, stick's and bucket's piston references, shared.
    - ``options``: as for ``simulate_arm`` (substeps in a loop unless
      ``unroll_substeps=True``: unrolled, the arm compiles longer and runs no faster).
    - ``tip_force``: a constant force on the bucket tip ``(F_x, F_y)`` [N], one for all arms
      (shape ``(2,)``) or one per arm (``(N, 2)``); default none.
    - ``chunk_size``: arms per compiled call; default :func:`~jaxhydro.auto_chunk_size`
      (as for N single-axis samples).
    - ``progress``: report progress over the chunks on stderr (a compiling phase, then the
      arms done).

    Returns per-arm, per-axis metrics and the status per arm and axis as NumPy arrays.
    ``ValueError`` for a batch whose leaves are not all of leading axis N, a tip force of
    another shape, a chunk size that is not an integer >= 1, or what ``simulate_arm`` refuses
    (a solver other than fixed-step RK4, not three references).
    """
    n = arm_batch_size(plants)
    dtype = jnp.result_type(plants.axes.area_cap)
    control = _cast(control, dtype)
    model = _cast(model, dtype)
    references = tuple(references)
    tip, tip_np = "none", None
    if tip_force is not None:
        tip_np = np.asarray(tip_force, dtype)
        if tip_np.shape == (2,):
            tip = "shared"
        elif tip_np.shape == (n, 2):
            tip = "per_arm"
        else:
            raise ValueError(
                f"run_arm_sweep: tip_force must have shape (2,) or ({n}, 2) [N], got {tip_np.shape}"
            )
    if chunk_size is None:
        chunk_size = auto_chunk_size(n, options, np.dtype(dtype).itemsize)
    elif isinstance(chunk_size, bool) or not (
        isinstance(chunk_size, (int, np.integer)) and chunk_size >= 1
    ):
        raise ValueError(f"run_arm_sweep: chunk_size must be an integer >= 1, got {chunk_size!r}")
    chunk_size = int(chunk_size)

    plants_np = jax.tree.map(np.asarray, plants)  # host copies of the batch
    numbers, program_options = eqx.partition(options, lambda _: True)
    # Weakly typed arrays: traced arguments of the program (not static), in any float dtype.
    numbers = jax.tree.map(jnp.asarray, numbers)
    fn = _chunk_function(program_options, tip)
    tip_shared = jnp.asarray(tip_np) if tip == "shared" else None

    bar = None
    if progress:
        from ..io._cli import Progress

        bar = Progress(n, "arm sweep", "arm")
    metric_parts, status_parts, axis_parts = [], [], []

    def call(index):
        chunk = jax.tree.map(lambda x: jnp.asarray(x[index]), plants_np)
        force = jnp.asarray(tip_np[index]) if tip == "per_arm" else tip_shared
        return fn(chunk, control, model, references, force, numbers)

    def collect(outputs, count):
        chunk_metrics, status, axis_status = outputs
        metric_parts.append(jax.tree.map(lambda x: np.asarray(x)[:count], chunk_metrics))
        status_parts.append(np.asarray(status)[:count])
        axis_parts.append(np.asarray(axis_status)[:count])
        if bar is not None:
            bar.update(count)

    run_chunks(n, chunk_size, call, collect, bar)
    return ArmSweepResult(
        jax.tree.map(lambda *xs: np.concatenate(xs), *metric_parts),
        np.concatenate(status_parts).astype(np.int32),
        np.concatenate(axis_parts).astype(np.int32),
    )


__all__ = ["ArmSweepResult", "arm_batch_size", "run_arm_sweep"]

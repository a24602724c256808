"""Atomic file output and checkpoints.

Every output is written to a temporary file in the target's directory and moved into place
with ``os.replace`` (atomic on POSIX), so an interrupted run never leaves a half-written
``gains.json`` or checkpoint behind: a reader sees the old file or the new one.
"""

from __future__ import annotations

import pickle
from pathlib import Path
from typing import Any

import jax
import numpy as np

from jaxhydro._io import (  # noqa: E402, F401 (the shared I/O module)
    atomic_write_bytes,
    atomic_write_csv,
    atomic_write_json,
    atomic_write_text,
)
from jaxhydro._io import jsonable as _jsonable  # noqa: E402, F401

CHECKPOINT_NAME = "checkpoint.pkl"
CHECKPOINT_VERSION = 1


class ResumeError(ValueError):
    """A checkpoint is missing or does not belong to this run (``--resume``)."""


def save_checkpoint(out_dir: str | Path, payload: dict[str, Any], arrays) -> None:
    """Write ``payload`` (JSON-like) and the leaves of the pytree ``arrays`` atomically."""
    leaves = [np.asarray(x) for x in jax.tree.leaves(arrays)]
    blob = {"version": CHECKPOINT_VERSION, "payload": payload, "leaves": leaves}
    atomic_write_bytes(Path(out_dir) / CHECKPOINT_NAME, pickle.dumps(blob, protocol=4))


def load_checkpoint(out_dir: str | Path, like):
    """``(payload, arrays)`` from a checkpoint; ``arrays`` takes the structure of ``like``.

    Raises ``ValueError`` when there is no checkpoint or it does not fit ``like``.
    """
    path = Path(out_dir) / CHECKPOINT_NAME
    if not path.exists():
        raise ResumeError(f"--resume: no checkpoint at {path}")
    with open(path, "rb") as f:
        blob = pickle.load(f)
    if blob.get("version") != CHECKPOINT_VERSION:
        raise ResumeError(f"{path}: checkpoint version {blob.get('version')!r} is not supported")
    like_leaves, treedef = jax.tree.flatten(like)
    leaves = blob["leaves"]
    if len(leaves) != len(like_leaves) or any(
        np.shape(a) != np.shape(b) or np.asarray(a).dtype != np.asarray(b).dtype
        for a, b in zip(leaves, like_leaves, strict=False)
    ):
        raise ResumeError(
            f"{path}: checkpoint does not match this run's optimiser state (other trainable "
            "gains, method or dtype?)"
        )
    return blob["payload"], jax.tree.unflatten(treedef, [jax.numpy.asarray(x) for x in leaves])

"""Atomic file output and checkpoints.

Every output is written to a temporary file in the target's directory and moved into place
with ``os.replace`` (atomic on POSIX), so an interrupted run never leaves a half-written
``gains.json`` or checkpoint behind: a reader sees the old file or the new one.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import pickle
import tempfile
from pathlib import Path
from typing import Any

import jax
import numpy as np

CHECKPOINT_NAME = "checkpoint.pkl"
CHECKPOINT_VERSION = 1


class ResumeError(ValueError):
    """A checkpoint is missing or does not belong to this run (``--resume``)."""


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_text(path: str | Path, text: str) -> None:
    atomic_write_bytes(path, text.encode())


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (np.floating, float)):
        x = float(x)
        return x if math.isfinite(x) else None  # JSON has no NaN/inf
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, np.bool_):
        return bool(x)
    return x


def atomic_write_json(path: str | Path, data: Any) -> None:
    atomic_write_text(path, json.dumps(_jsonable(data), indent=2) + "\n")


def atomic_write_csv(path: str | Path, rows: list[dict]) -> None:
    buf = io.StringIO()
    if rows:
        keys = list(rows[0])
        for r in rows[1:]:
            keys += [k for k in r if k not in keys]
        writer = csv.DictWriter(buf, fieldnames=keys)
        writer.writeheader()
        for r in rows:
            writer.writerow({k: _jsonable(r.get(k)) for k in keys})
    atomic_write_text(path, buf.getvalue())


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

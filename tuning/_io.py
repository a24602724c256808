"""Atomic file output, the run directory, and checkpoints.

Every output is written to a temporary file in the target's directory and moved into place
with ``os.replace`` (atomic on POSIX), so an interrupted run never leaves a half-written
``gains.json`` or checkpoint behind: a reader sees the old file or the new one. Temporary files
that a killed process left behind are removed when the next run in the directory starts
(:func:`prepare_out_dir`).

**Outputs as one set.** A finished run's outputs (:data:`OUTPUT_NAMES`) are written into a
staging directory ``.outputs.staging`` inside ``--out`` (:func:`staged_outputs`); when all are
written, the directory is renamed to ``.outputs.ready`` (one atomic rename: the commit point),
then its files are moved over the run's. A kill before the commit leaves the previous set
untouched and the staging directory is deleted by the next start; a kill after it is rolled
forward by the next start (:func:`recover_staged_outputs`), so ``--out`` never holds a mix of
two runs' outputs. (The experiments' :class:`jaxhydro.io._files.OutputDir` replaces a whole
directory instead; a tuning directory also holds the checkpoint that ``--resume`` needs, so
its outputs are staged inside it.)

**Checkpoints** (``checkpoint.jhck``) hold no pickle, so loading one runs no code whatever its
content. One file, written atomically::

    b"JAXHYDRO-CHECKPOINT\\n"           magic line
    8 bytes, little-endian uint64       length of the header
    header: UTF-8 JSON                  format version, the run's JSON payload (config,
                                        history, counters), each array leaf's shape and dtype,
                                        SHA-256 and length of the array section
    array section                       the optimiser state's leaves, by
                                        ``equinox.tree_serialise_leaves`` (NumPy ``.npy``
                                        records, no pickle)

A missing, truncated, corrupted, foreign or mismatching checkpoint is a :class:`ResumeError`
(a ``ValueError``) that says which, never a traceback from the decoder.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import os
import shutil
import struct
from pathlib import Path
from typing import Any

import equinox as eqx
import jax
import numpy as np

from jaxhydro.io._files import (  # noqa: E402, F401 (the shared I/O module)
    atomic_write_bytes,
    atomic_write_csv,
    atomic_write_json,
    atomic_write_text,
)
from jaxhydro.io._files import jsonable as _jsonable  # noqa: E402, F401

CHECKPOINT_NAME = "checkpoint.jhck"
LEGACY_CHECKPOINT_NAME = "checkpoint.pkl"  # written by jaxhydro <= 0.2; never loaded
CHECKPOINT_VERSION = 2
MAGIC = b"JAXHYDRO-CHECKPOINT\n"
# What a tuning run writes into its --out directory (besides the checkpoint).
OUTPUT_NAMES = (
    "gains.json",
    "validation.json",
    "history.json",
    "history.csv",
    "validation_history.csv",
    "config.json",
    "report.md",
    "loss_curve.png",
    "validation_distribution.png",
    "trajectories.png",
)


class ResumeError(ValueError):
    """A checkpoint is missing or does not belong to this run (``--resume``)."""


class OutputExistsError(ValueError):
    """``--out`` holds another run's outputs and neither ``--resume`` nor ``--overwrite`` is
    given."""


def _plain(x):
    """``json.dumps`` default: NumPy values as Python ones (non-finite floats kept)."""
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, tuple):
        return list(x)
    raise TypeError(f"checkpoint payload: {type(x).__name__} is not JSON-serialisable")


def save_checkpoint(out_dir: str | Path, payload: dict[str, Any], arrays) -> None:
    """Write ``payload`` (JSON-like) and the array leaves of the pytree ``arrays`` atomically
    (module docstring for the format)."""
    buf = io.BytesIO()
    eqx.tree_serialise_leaves(buf, arrays)
    data = buf.getvalue()
    header = {
        "format": "jaxhydro tuning checkpoint",
        "version": CHECKPOINT_VERSION,
        "payload": payload,
        "leaves": [
            {"shape": list(np.shape(x)), "dtype": str(np.asarray(x).dtype)}
            for x in jax.tree.leaves(arrays)
        ],
        "arrays_sha256": hashlib.sha256(data).hexdigest(),
        "arrays_bytes": len(data),
    }
    head = json.dumps(header, default=_plain).encode()
    blob = MAGIC + struct.pack("<Q", len(head)) + head + data
    atomic_write_bytes(Path(out_dir) / CHECKPOINT_NAME, blob)


def _read_checkpoint(out_dir: str | Path):
    """``(path, header, array bytes, corrupt)`` of a checkpoint whose header and checksum are
    sound (:class:`ResumeError` otherwise); ``corrupt(why)`` builds the error for later checks."""
    path = Path(out_dir) / CHECKPOINT_NAME
    if not path.exists():
        legacy = Path(out_dir) / LEGACY_CHECKPOINT_NAME
        hint = (
            f" ({legacy.name} there is a pickle written by an older jaxhydro; pickles are "
            "never loaded, since loading one can run arbitrary code: start afresh)"
            if legacy.exists()
            else ""
        )
        raise ResumeError(f"--resume: no checkpoint at {path}{hint}")
    try:
        raw = path.read_bytes()
    except OSError as err:
        raise ResumeError(f"{path}: cannot read the checkpoint: {err}") from None

    def corrupt(why):
        return ResumeError(
            f"{path}: {why}; the checkpoint can not be used (start afresh without --resume)"
        )

    if not raw.startswith(MAGIC):
        raise corrupt("not a jaxhydro tuning checkpoint (wrong magic bytes)")
    start = len(MAGIC) + 8
    if len(raw) < start:
        raise corrupt("truncated (no header)")
    (n_head,) = struct.unpack("<Q", raw[len(MAGIC) : start])
    if len(raw) < start + n_head:
        raise corrupt("truncated (header cut short)")
    try:
        header = json.loads(raw[start : start + n_head].decode())
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise corrupt(f"corrupted header ({err})") from None
    if not isinstance(header, dict) or header.get("version") != CHECKPOINT_VERSION:
        version = header.get("version") if isinstance(header, dict) else None
        raise corrupt(f"format version {version!r}, this jaxhydro reads {CHECKPOINT_VERSION}")
    data = raw[start + n_head :]
    if len(data) != header.get("arrays_bytes"):
        raise corrupt(f"truncated ({len(data)} of {header.get('arrays_bytes')} array bytes)")
    if hashlib.sha256(data).hexdigest() != header.get("arrays_sha256"):
        raise corrupt("corrupted (the array section's SHA-256 does not match)")
    return path, header, data, corrupt


def read_checkpoint_payload(out_dir: str | Path) -> dict[str, Any]:
    """The JSON payload of a checkpoint (config, step, history, counters) without its arrays;
    the same checks as :func:`load_checkpoint` but the fit to an optimiser state."""
    return _read_checkpoint(out_dir)[1]["payload"]


def load_checkpoint(out_dir: str | Path, like):
    """``(payload, arrays)`` from a checkpoint; ``arrays`` takes the structure of ``like``.

    Raises :class:`ResumeError` when there is no checkpoint, it is truncated or corrupted, not
    a jaxhydro checkpoint, of another format version, or does not fit ``like``.
    """
    path, header, data, corrupt = _read_checkpoint(out_dir)
    like_leaves = jax.tree.leaves(like)
    saved = header.get("leaves", [])
    mismatch = len(saved) != len(like_leaves) or any(
        list(np.shape(b)) != s.get("shape") or str(np.asarray(b).dtype) != s.get("dtype")
        for s, b in zip(saved, like_leaves, strict=False)
    )
    if mismatch:
        raise ResumeError(
            f"{path}: the checkpoint's optimiser state ({len(saved)} arrays) does not match "
            f"this run's ({len(like_leaves)}): other trainable gains, method or dtype, or a "
            "checkpoint of an earlier tuner version? Start afresh without --resume"
        )
    try:
        arrays = eqx.tree_deserialise_leaves(io.BytesIO(data), like)
    except Exception as err:  # a decoder error despite the checksum: report, never a traceback
        raise corrupt(f"unreadable array section ({type(err).__name__}: {err})") from None
    return header["payload"], arrays


def remove_stale_temporaries(out_dir: str | Path) -> list[Path]:
    """Delete the temporary files (``.<name>.*.tmp``) of interrupted atomic writes."""
    removed = []
    for name in (CHECKPOINT_NAME, *OUTPUT_NAMES):
        for tmp in Path(out_dir).glob(f".{name}.*.tmp"):
            try:
                tmp.unlink()
                removed.append(tmp)
            except OSError:
                pass
    return removed


STAGING_NAME = ".outputs.staging"
READY_NAME = ".outputs.ready"


def recover_staged_outputs(out_dir: str | Path) -> str | None:
    """Finish or undo an interrupted commit of a run's outputs (module docstring).

    Returns ``"rolled forward"`` (a committed set was moved into place), ``"discarded"`` (an
    uncommitted staging directory was deleted) or ``None`` (nothing to do).
    """
    out = Path(out_dir)
    done = None
    staging, ready = out / STAGING_NAME, out / READY_NAME
    if ready.is_dir():
        for f in sorted(ready.iterdir()):
            os.replace(f, out / f.name)
        ready.rmdir()
        done = "rolled forward"
    if staging.is_dir():
        shutil.rmtree(staging)
        done = done or "discarded"
    return done


@contextlib.contextmanager
def staged_outputs(out_dir: str | Path):
    """Context manager: yields a staging directory to write a run's outputs into; on normal
    exit they replace the run's outputs in ``out_dir`` as one set (module docstring). On an
    exception the staging directory is deleted and ``out_dir`` is left as it was."""
    out = Path(out_dir)
    recover_staged_outputs(out)
    staging = out / STAGING_NAME
    staging.mkdir()
    try:
        yield staging
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    unknown = sorted(f.name for f in staging.iterdir() if f.name not in OUTPUT_NAMES)
    if unknown:  # a programming error: every output must be known to --overwrite
        shutil.rmtree(staging, ignore_errors=True)
        raise RuntimeError(f"outputs not listed in OUTPUT_NAMES: {unknown}")
    _fsync_dir(staging)
    os.replace(staging, out / READY_NAME)  # the commit point
    _fsync_dir(out)
    recover_staged_outputs(out)


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def prepare_out_dir(out_dir: str | Path, *, resume: bool, overwrite: bool) -> Path:
    """Check and prepare a tuning run's ``--out`` directory before any work.

    - ``out_dir`` must be a directory (created if missing) that this process can write to;
    - without ``resume`` or ``overwrite``, a directory holding another run's checkpoint or
      outputs is refused (:class:`OutputExistsError`): nothing is overwritten silently;
    - with ``overwrite`` (fresh start), the earlier run's checkpoint and outputs are deleted
      first, so that no stale file sits beside the new run's;
    - stale temporary files of interrupted writes are removed, and an interrupted commit of
      outputs is finished or undone (:func:`recover_staged_outputs`).
    """
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out}: exists and is not a directory")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise ValueError(f"--out {out}: cannot create the directory: {err.strerror}") from None
    if not os.access(out, os.W_OK | os.X_OK):
        raise ValueError(f"--out {out}: not writable")
    remove_stale_temporaries(out)
    recover_staged_outputs(out)
    previous = [
        n for n in (CHECKPOINT_NAME, LEGACY_CHECKPOINT_NAME, *OUTPUT_NAMES) if (out / n).exists()
    ]
    if resume:
        return out
    if previous and not overwrite:
        raise OutputExistsError(
            f"--out {out}: holds another run's outputs ({', '.join(previous[:3])}"
            f"{', ...' if len(previous) > 3 else ''}); give --resume to continue that run, "
            "--overwrite to replace it, or another --out"
        )
    for name in previous:
        (out / name).unlink()
    return out

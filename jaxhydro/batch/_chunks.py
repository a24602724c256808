"""Chunk size of a sweep (:func:`auto_chunk_size`): samples per device per compiled call,
from the host's cache size, the dtype and a memory budget."""

from __future__ import annotations

import functools
from pathlib import Path

import jax
import numpy as np

from ..loop._options import SimulationOptions

# Memory bound of one chunk's per-sample arrays (noise drawn up front, scan inputs).
DEFAULT_CHUNK_BYTES = 256 * 2**20
MAX_CHUNK_SIZE = 4096
MIN_CHUNK_SIZE = 32
# Values per sample that every control step reads and writes (plant, spool, observer and
# controller states, stage temporaries, metric accumulators): ~40 scalars.
STATE_VALUES_PER_SAMPLE = 40
# Fraction of a core's L2 cache that one chunk's state may fill on a CPU: 1/16 puts both
# float32 and float64 at the best chunk size of the chunk benchmark, at RK4 x 6 and x 2 (see
# docs/design.md, "Chunk size").
L2_FRACTION = 1 / 16
# Per-core L2 assumed where the operating system does not report it: the smallest of current
# x86 server and laptop cores.
FALLBACK_L2_BYTES = 512 * 1024
# Per-sample memory of a chunk: the scan's carry and the vmapped temporaries of one step
# (noise is drawn in the loop; nothing grows with the horizon when no trajectory is saved).
_PER_SAMPLE_BYTES = 64 * 1024


@functools.cache
def l2_cache_bytes() -> int:
    """Per-core L2 cache of this host [bytes], from Linux sysfs; else :data:`FALLBACK_L2_BYTES`."""
    root = Path("/sys/devices/system/cpu/cpu0/cache")
    try:
        for index in sorted(root.glob("index*")):
            level = (index / "level").read_text().strip()
            kind = (index / "type").read_text().strip()
            if level == "2" and kind in ("Unified", "Data"):
                text = (index / "size").read_text().strip().upper()
                scale = {"K": 1024, "M": 2**20}.get(text[-1:], 1)
                return int(text.rstrip("KM")) * scale
    except (OSError, ValueError):
        pass
    return FALLBACK_L2_BYTES


def auto_chunk_size(
    n: int,
    options: SimulationOptions,
    itemsize: int = 8,
    devices: int = 1,
    budget_bytes: int = DEFAULT_CHUNK_BYTES,
    cache_bytes: int | None = None,
) -> int:
    """Samples per device per compiled call, from the cache size and the dtype.

    On a CPU, the largest power of two whose per-step state (:data:`STATE_VALUES_PER_SAMPLE`
    values of ``itemsize`` bytes per sample) fills at most :data:`L2_FRACTION` of a core's L2
    cache (``cache_bytes``; default :func:`l2_cache_bytes`), at least
    :data:`MIN_CHUNK_SIZE`: with a 512 KiB L2, 64 samples in float64 and 128 in float32
    (see :data:`L2_FRACTION`).
    On an accelerator, :data:`MAX_CHUNK_SIZE`. Both within ``budget_bytes`` of memory per
    device (:data:`_PER_SAMPLE_BYTES` per sample) and no larger than needed to hold N samples
    on ``devices`` devices.

    Sensor noise is drawn inside the loop, so a chunk's memory does not grow with the horizon
    (``options`` is kept for the signature and a future trajectory-saving mode). Chunking does
    not change results beyond rounding (other vector widths compile to other kernels).
    """
    del options
    if jax.default_backend() == "cpu":
        cache = l2_cache_bytes() if cache_bytes is None else int(cache_bytes)
        fit = int(cache * L2_FRACTION) // (STATE_VALUES_PER_SAMPLE * int(itemsize))
        best = max(MIN_CHUNK_SIZE, fit)
    else:
        best = MAX_CHUNK_SIZE
    size = max(1, min(MAX_CHUNK_SIZE, best, budget_bytes // _PER_SAMPLE_BYTES))
    size = 2 ** int(np.floor(np.log2(size)))
    return max(1, min(size, -(-n // devices)))


def run_chunks(n: int, chunk_size: int, call, collect, bar=None) -> None:
    """Run ``call(index)`` on each chunk of ``chunk_size`` sample indices of ``range(n)`` (the
    last chunk padded with copies of its first index, so that every call has one shape) and
    ``collect(outputs, count)`` on each chunk's outputs with its number of real samples.

    Each chunk is dispatched (JAX runs it asynchronously) before the previous one is
    collected: at most two chunks are in flight and the host's work overlaps the computation.
    ``bar``: a :class:`~jaxhydro.io._cli.Progress`, told when the first call has compiled and
    closed at the end.
    """
    pending = None
    try:
        for start in range(0, n, chunk_size):
            stop = min(start + chunk_size, n)
            index = np.arange(start, start + chunk_size)
            index = np.where(index < stop, index, start)
            current = (call(index), stop - start)
            if bar is not None:
                bar.compiled()  # jit compiles synchronously at the first call
            if pending is not None:
                collect(*pending)
            pending = current
        if pending is not None:
            collect(*pending)
    finally:
        if bar is not None:
            bar.close()


__all__ = ["auto_chunk_size", "l2_cache_bytes", "run_chunks"]

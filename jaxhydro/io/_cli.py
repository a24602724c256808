"""Support shared by the command-line tools: argument types, memory bounds, progress.

- :class:`HelpFormatter`: ``--help`` with the defaults;
- :func:`count_arg`: an argparse ``type`` for counts that accepts ``4096`` and ``5e7`` (an
  integral number in scientific notation) and refuses anything else with a one-line message.
- :func:`sweep_memory_bytes` / :func:`check_memory`: estimate what a sweep of ``n`` samples
  over a horizon will hold in memory, and refuse before any work when that exceeds what the
  machine has (``ValueError`` naming the arguments, with the estimate).
- :class:`Progress`: a progress report with a separate *compiling* phase (so that the ETA
  counts only the work after compilation), a tqdm bar on a terminal, and periodic plain
  lines when the stream is a file or a pipe (a log stays readable).
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time

# Fields a Trajectory holds per control step (jaxhydro.Trajectory).
TRAJECTORY_FIELDS = 15
_GIB = 2**30


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """``ArgumentDefaultsHelpFormatter`` that shows ``(default: ...)`` only for real values:
    not for ``None`` (the help text says what happens then) nor for flags (``False``)."""

    def _get_help_string(self, action):
        if action.default is None or action.default is False:
            return action.help
        return super()._get_help_string(action)


def count_arg(text: str) -> int:
    """argparse ``type``: an integer >= 1, written as ``4096`` or ``5e7``."""
    try:
        value = int(text)
    except ValueError:
        try:
            number = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
        if not (math.isfinite(number) and number == int(number)):
            raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
        value = int(number)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {text!r}")
    return value


def available_memory_bytes() -> int | None:
    """Memory available to a new allocation [bytes] (``MemAvailable``), or ``None``."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_AVPHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return None


def sweep_memory_bytes(
    n: int, num_steps: int, itemsize: int = 8, *, devices: int = 1, trajectories: int = 0
) -> int:
    """Rough peak memory [bytes] of a sweep of ``n`` samples over ``num_steps`` steps.

    - per sample, on the host and the device: the sampled plant, its initial pressures,
      noise key, metrics and status (about 40 float64 values, kept in three copies: the
      sampled batch, its host copy and the results);
    - per compiled chunk: at least one sample per device, each holding its pressure noise
      and a few scan carries of ``num_steps x 2`` values (as
      :func:`~jaxhydro.batch.auto_chunk_size` counts them);
    - ``trajectories`` runs re-simulated with their trajectories saved (``15`` values per
      step, on the device and copied to the host).
    """
    per_sample = 3 * 40 * 8
    chunk = devices * (4 * num_steps * 2 * itemsize + 16_384)
    traj = trajectories * num_steps * TRAJECTORY_FIELDS * itemsize * 2
    return int(n) * per_sample + chunk + traj


def check_memory(needed: int, what: str, available: int | None = None) -> None:
    """``ValueError`` when ``needed`` bytes exceed the available memory.

    ``what`` names the arguments that set the size (e.g. ``"--samples 50000000 x --duration
    20 s"``); the message gives the estimate and what is available. Nothing is checked when
    the available memory is unknown.
    """
    available = available_memory_bytes() if available is None else available
    if available is None or needed <= 0.8 * available:
        return
    raise ValueError(
        f"{what} needs about {needed / _GIB:.3g} GiB of memory, more than the "
        f"{available / _GIB:.3g} GiB available; reduce them"
    )


def _is_terminal(stream) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):
        return False


def _seconds(s: float) -> str:
    if not math.isfinite(s):
        return "?"
    if s < 120:
        return f"{s:.0f} s"
    if s < 7200:
        return f"{s / 60:.1f} min"
    return f"{s / 3600:.1f} h"


class Progress:
    """Progress of ``total`` units of work, with compilation reported apart.

    ``Progress(total, desc, unit)`` prints ``"<desc>: compiling ..."``; call
    :meth:`compiled` once the first compiled call has returned (compilation is synchronous in
    JAX, execution asynchronous), then :meth:`update` as units complete, and :meth:`close`.
    The rate and ETA count only the units done after :meth:`compiled`. On a terminal a tqdm
    bar is drawn; otherwise (a log file, a pipe) one plain line every ``interval`` seconds
    [s] and one at the end. ``enabled=False`` prints nothing.
    """

    def __init__(
        self,
        total: int,
        desc: str,
        unit: str = "it",
        *,
        enabled: bool = True,
        compiling: bool = True,
        file=None,
        interval: float = 10.0,
    ):
        self.total, self.desc, self.unit = int(total), desc, unit
        self.enabled = enabled
        self.file = sys.stderr if file is None else file
        self.interval = interval
        self.n = 0
        self._bar = None
        self._created = time.perf_counter()
        self._start = None
        self._n_start = 0
        self._last_line = 0.0
        if enabled and compiling:
            self._print(f"{desc}: compiling ...")
        if not compiling:
            self._begin()

    def _print(self, text: str) -> None:
        if self.enabled:
            print(text, file=self.file, flush=True)

    def _begin(self) -> None:
        self._start = self._last_line = time.perf_counter()
        self._n_start = self.n
        if self.enabled and _is_terminal(self.file):
            from tqdm.auto import tqdm

            self._bar = tqdm(
                total=self.total, initial=self.n, desc=self.desc, unit=self.unit, file=self.file
            )

    def compiled(self) -> None:
        """End of the compiling phase (idempotent): the rate and ETA start here."""
        if self._start is not None:
            return
        self._print(f"{self.desc}: compiled in {time.perf_counter() - self._created:.1f} s")
        self._begin()

    def update(self, k: int = 1) -> None:
        """``k`` more units done."""
        self.n += k
        if self._bar is not None:
            self._bar.update(k)
            return
        if self._start is None or not self.enabled:
            return
        now = time.perf_counter()
        if now - self._last_line >= self.interval or self.n >= self.total:
            self._last_line = now
            self._print(self.line(now))

    def line(self, now: float | None = None) -> str:
        """The plain progress line: done, percentage, elapsed and remaining time."""
        now = time.perf_counter() if now is None else now
        elapsed = now - (self._start if self._start is not None else self._created)
        done = self.n - self._n_start
        rate = done / elapsed if elapsed > 0 and done > 0 else math.nan
        eta = (self.total - self.n) / rate if rate > 0 else math.nan
        pct = 100.0 * self.n / self.total if self.total else 100.0
        return (
            f"{self.desc}: {self.n}/{self.total} {self.unit} ({pct:.0f} %), "
            f"{_seconds(elapsed)} elapsed, ETA {_seconds(eta)}"
        )

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

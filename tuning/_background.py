"""Work of a tuning run off its main thread (:class:`Background`): compiling programs the run
needs later (the Adam updates, the report's trajectory program) and the worst-case searches
of the checks, while the main thread validates and trains.

XLA compiles a program on one core, and a worst-case search runs on one host device, while
the validation sweeps and the training steps are split over all host devices with pauses
between calls: one worker thread fills the idle core with that work. Every job computes
what the main thread would compute (the same programs on the same inputs), so the results
are the same bit for bit; a program compiled ahead (:func:`compile_ahead`) is the one the
later call finds in its function's cache (no second trace, no second compile).
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any


class Background:
    """Jobs run in submission order on one worker thread, or, with ``threads=0``, each on
    the calling thread when :meth:`result` first asks for it (the same results, nothing
    overlapped: the reference the tests compare the threaded run against).

    ``names`` lists the jobs submitted so far; ``done`` those finished (by the worker or on
    demand).
    """

    def __init__(self, threads: int = 1):
        if threads not in (0, 1):
            raise ValueError(f"Background: threads must be 0 or 1, got {threads!r}")
        self._pool = (
            ThreadPoolExecutor(max_workers=1, thread_name_prefix="tuning-background")
            if threads
            else None
        )
        self._jobs: dict[str, Future | Callable[[], Any]] = {}
        self._values: dict[str, Any] = {}
        self._lock = threading.Lock()
        self.names: list[str] = []
        self.done: list[str] = []

    def submit(self, name: str, fn: Callable, *args, **kwargs) -> None:
        """Queue ``fn(*args, **kwargs)`` as job ``name`` (unique; ``ValueError`` if taken)."""
        if name in self._jobs:
            raise ValueError(f"Background: a job named {name!r} was already submitted")

        def job():
            value = fn(*args, **kwargs)
            with self._lock:
                self.done.append(name)
            return value

        self.names.append(name)
        self._jobs[name] = job if self._pool is None else self._pool.submit(job)

    def __contains__(self, name: str) -> bool:
        return name in self._jobs

    def result(self, name: str):
        """The value of job ``name``, waiting for it; its exception is raised here.
        ``KeyError`` for a name never submitted."""
        job = self._jobs[name]
        if isinstance(job, Future):
            return job.result()
        if name not in self._values:
            self._values[name] = job()
        return self._values[name]

    def close(self) -> None:
        """Drop the jobs not started and wait for the running one (a run that stops early
        or fails leaves no computation behind); its exception, if any, is not raised."""
        if self._pool is None:
            return
        for job in self._jobs.values():
            job.cancel()
        self._pool.shutdown(wait=True)


def compile_ahead(jitted, *args) -> None:
    """Trace and compile ``jitted`` (a ``jax.jit`` function) for ``args`` without running it:
    a later call with arguments of the same shapes, dtypes and shardings runs that program."""
    jitted.lower(*args).compile()

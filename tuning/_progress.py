"""Progress display of a tuning run."""

from __future__ import annotations

import time


class RunProgress:
    """The tuner's progress: :class:`jaxhydro.io._cli.Progress` (a "compiling" phase apart, so
    the ETA counts only compiled steps; a tqdm bar on a terminal, a plain line every 10 s in
    a log) plus ``write`` for validation lines and ``set_postfix`` for the bar."""

    def __init__(self, total, desc, initial=0, enabled=True):
        from jaxhydro.io._cli import Progress

        self._p = Progress(total, desc, "step", enabled=enabled)
        self._p.n = int(initial)
        self._enabled = enabled

    def write(self, text: str) -> None:
        if not self._enabled:
            return
        bar = self._p._bar
        if bar is not None:
            bar.write(text)
        else:
            print(text, file=self._p.file, flush=True)

    def update(self, k: int = 1) -> None:
        self._p.compiled()  # after the first step has returned: compilation is over
        self._p.update(k)

    def set_postfix(self, **values) -> None:
        if self._p._bar is not None:
            self._p._bar.set_postfix(**values)

    def close(self) -> None:
        self._p.close()


def elapsed(t_start: float) -> float:
    """Wall time [s] since ``t_start`` (a :func:`time.perf_counter` reading)."""
    return time.perf_counter() - t_start

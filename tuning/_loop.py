"""The run skeleton that both methods share (:func:`run_loop`): validation of the design
gains, the steps, validation at the scheduled steps, checkpoints, ``--resume``,
``stop_after`` and the final validation. Each method is a :class:`Strategy`
(:class:`tuning._adam.AdamStrategy`, :class:`tuning._cmaes.CmaesStrategy`)."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Protocol

from ._background import Background
from ._checkpoint import check_resume, save_state
from ._checks import compile_report_trajectories, worst_case_search
from ._io import load_checkpoint
from ._progress import RunProgress, elapsed
from ._setup import RunResult, Setup
from ._validate import evaluate, validate_into


class Strategy(Protocol):
    """One optimisation method inside :func:`run_loop`.

    ``step`` counts the steps done (Adam steps, CMA-ES generations) of ``total``;
    ``history_keys`` names the lists of ``history``; ``compiles`` is how often the method's
    step compiled (for :class:`RunResult`).
    """

    name: str  # progress-bar label ("adam", "cmaes")
    step: int  # steps done
    total: int  # steps of the whole run
    history_keys: tuple[str, ...]  # the lists of history (train, validation, ...)
    compiles: int  # how often the step was traced in this process

    def like(self) -> Any:
        """The checkpoint's arrays as a template (shapes and dtypes) for loading."""

    def restore(self, payload: dict, arrays) -> None:
        """Continue from a checkpoint's payload and arrays (``--resume``)."""

    def prepare(self, history: dict) -> None:
        """Build (or fetch from the setup's cache) the compiled functions; ``history``: the
        run's history, which :meth:`advance` appends to."""

    def advance(self, bar) -> None:
        """One step: draw, evaluate, update, record it in the history."""

    def validates(self) -> bool:
        """Whether the learning curve takes a validation point after this step."""

    def point(self):
        """The complete log-gains the learning curve validates now."""

    def trajectories(self) -> int:
        """Simulated training-horizon trajectories so far."""

    def arrays(self):
        """The checkpoint's arrays (the optimiser state)."""

    def extra(self) -> dict:
        """The checkpoint's JSON payload beyond config, step, history and ``before``."""

    def precompile(self, background: Background) -> None:
        """Optional: submit the compiles of the programs the steps will call to
        ``background`` (and wait for each before its first call)."""

    def finish(self) -> tuple[Any, int, dict]:
        """``(theta, selected_step, trajectories)``: the result, the step it was taken at and
        the trajectory counts (``train``, ``total``)."""


def run_loop(
    setup: Setup,
    strategy: Strategy,
    out_dir: str | Path,
    *,
    resume: bool = False,
    progress: bool = True,
    stop_after: int | None = None,
    on_checkpoint=None,
    background: bool = False,
) -> RunResult | None:
    """Run ``strategy`` to its end and validate the result; ``None`` if stopped early.

    ``out_dir`` receives the checkpoint (every ``checkpoint_every`` steps and at the end;
    ``on_checkpoint(step)`` after each); ``resume`` continues from it (raises
    :class:`tuning._io.ResumeError` if it was written with another configuration);
    ``stop_after``: return ``None`` after that many steps of this call (a resumable stop).

    ``background``: a worker thread runs :func:`start_jobs` and the worst-case search of the
    result (during its validation); the report collects the searches from
    ``RunResult.background``. ``False`` (default): each job runs here when it is needed.
    """
    config = setup.config
    out_dir = Path(out_dir)
    t_start = time.perf_counter()
    theta0 = setup.param.init(setup.dtype)
    history: dict[str, list] = {k: [] for k in strategy.history_keys}
    before = None
    if resume:
        payload, arrays = load_checkpoint(out_dir, strategy.like())
        check_resume(payload, config, out_dir)
        history, before = payload["history"], payload["before"]
        strategy.restore(payload, arrays)
    strategy.prepare(history)
    jobs = start_jobs(setup, strategy, theta0, background)
    bar = RunProgress(strategy.total, f"{strategy.name} {config.axis}", strategy.step, progress)

    def save():
        state = (strategy.step, history, before, strategy.arrays(), on_checkpoint)
        save_state(out_dir, config, *state, extra=strategy.extra())

    before_result, finished = None, False
    try:
        if before is None:
            before, before_result = validate_into(setup, theta0, 0, 0, history, bar, full=True)
            save()
        done_here = 0
        while strategy.step < strategy.total:
            strategy.advance(bar)
            done_here += 1
            if strategy.validates():
                point, spent = strategy.point(), strategy.trajectories()
                validate_into(setup, point, strategy.step, spent, history, bar, elapsed(t_start))
            if (
                strategy.step % config.validation.checkpoint_every == 0
                or strategy.step == strategy.total
            ):
                save()
            if stop_after is not None and done_here >= stop_after:
                if strategy.step < strategy.total:
                    return None
        theta, selected, counts = strategy.finish()
        if "worst_case_before" in jobs:  # the result's search while it is validated
            jobs.submit("worst_case_after", worst_case_search, setup, theta)
        after, after_result = validate_into(
            setup, theta, strategy.step, counts["total"], history, bar, elapsed(t_start), full=True
        )
        after.update(selected_step=selected, trajectories=counts)
        finished = True
    finally:
        bar.close()
        if not finished:  # stopped early or failed: leave no work running
            jobs.close()
    if before_result is None:  # resumed: the sweep of the design gains is cheap to redo
        before_result = evaluate(setup, theta0)[1]
    wall_s = time.perf_counter() - t_start
    results = (before, after, before_result, after_result)
    return RunResult(theta, history, *results, strategy.compiles, wall_s, background=jobs)


def start_jobs(setup: Setup, strategy: Strategy, theta0, background: bool) -> Background:
    """The run's background jobs (:func:`run_loop`; :class:`tuning._background.Background`,
    one worker thread if ``background``, else on demand), in the order they are needed: the
    strategy's compiles ahead (:meth:`Strategy.precompile`), the worst-case check's search
    for the design gains ``theta0`` (``"worst_case_before"``, :func:`tuning._checks.
    worst_case_search`, when the check is on) and the report's trajectory program
    (:func:`tuning._checks.compile_report_trajectories`)."""
    jobs = Background(1 if background else 0)
    precompile = getattr(strategy, "precompile", None)
    if precompile is not None:
        precompile(jobs)
    if setup.config.validation.check_worst_case_starts > 0:
        jobs.submit("worst_case_before", worst_case_search, setup, theta0)
    jobs.submit("compile_report_trajectories", compile_report_trajectories, setup, theta0)
    return jobs

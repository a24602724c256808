"""The Adam run: gradient descent on the log-gains (:func:`run_adam`, :class:`AdamStrategy`)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import equinox as eqx
import jax.numpy as jnp
import numpy as np

import jaxhydro as jh

from ._acceptance import halved, recovered, undo_last_step
from ._background import compile_ahead
from ._loop import run_loop
from ._setup import RunResult, Setup, cached
from ._steps import (
    counted_update,
    make_optimizer,
    paired_ratio,
    replicate,
    unreplicate,
    uses_paired_test,
)


def _info_dict(info) -> dict[str, float]:
    return {f.name: float(getattr(info, f.name)) for f in dataclasses.fields(info)}


def run_adam(
    setup: Setup,
    out_dir: str | Path,
    *,
    resume: bool = False,
    progress: bool = True,
    stop_after: int | None = None,
    on_checkpoint=None,
    background: bool = False,
) -> RunResult | None:
    """Gradient descent (Adam) on the log-gains. Returns ``None`` if stopped early.

    The result is the last point. ``out_dir`` receives the checkpoint
    (every ``checkpoint_every`` steps; ``on_checkpoint(step)`` is called after each);
    ``resume`` continues from it and raises :class:`tuning._io.ResumeError` if it was written
    with another configuration. ``stop_after``: return ``None`` after that many steps of this
    call (a resumable stop). Raises :class:`jaxhydro.batch.TooManyFailuresError` when a
    minibatch fails more plants than ``max_failure_fraction`` and there is no step to undo.
    The skeleton is :func:`tuning._loop.run_loop`; the method :class:`AdamStrategy`.
    ``background``: compile ahead and run the worst-case check's searches on a worker thread
    during the run (:func:`tuning._loop.run_loop`; the CLI does; the same results).

    **Paired acceptance test** (``accept_factor > 0``, reverse mode): consecutive minibatches
    share half their plants; a step that raises a shared plant's cost more than
    ``accept_factor`` times (:func:`tuning._acceptance.paired_ratio`), or leads to a point
    that fails too many plants, is undone (parameters and Adam moments) and the learning-rate
    scale halved; every accepted step multiplies it by ``accept_recovery`` (at most 1).

    ``history["train"][i]["trajectories"]`` counts the simulated training-horizon
    trajectories so far (the minibatches).
    """
    strategy = AdamStrategy(setup)
    return run_loop(
        setup,
        strategy,
        out_dir,
        resume=resume,
        progress=progress,
        stop_after=stop_after,
        on_checkpoint=on_checkpoint,
        background=background,
    )


class AdamStrategy:
    """Adam on the log-gains as a :class:`tuning._loop.Strategy` (see :func:`run_adam`).

    State: the iterate and its optimiser state, the point before the last accepted step (the
    paired test's undo), the learning-rate scale, and the JSON-able bookkeeping (``accept``,
    ``counts``) that the checkpoint holds with them.
    """

    name = "adam"
    history_keys = ("train", "validation")

    def __init__(self, setup: Setup):
        config = setup.config
        self.setup, self.config, self.param = setup, config, setup.param
        self.optimizer, self.schedule = make_optimizer(config)
        trainable, self.fixed = setup.param.partition(setup.param.init(setup.dtype))
        self.trainable, self.opt_state = trainable, self.optimizer.init(trainable)
        self.prev = (self.trainable, self.opt_state)  # before the last accepted step
        self.lr_scale = 1.0  # the paired test's factor on the schedule's step
        self.paired = uses_paired_test(setup)
        # Paired test: the shared half's per-plant costs before the current point's step.
        self.accept = {"ref": None, "rejected": [], "can_undo": False}
        self.counts = {"train": 0}
        self.step, self.total, self.history = 0, config.budget.steps, None
        self.background = None  # the run's background jobs (precompile)

    # -- checkpoint ----------------------------------------------------------------------

    def arrays(self):
        """(iterate, state, previous iterate, previous state)."""
        return (self.trainable, self.opt_state, *self.prev)

    like = arrays  # before a resume, the initial state is the template

    def extra(self) -> dict:
        return {"lr_scale": self.lr_scale, "counts": self.counts, "accept": self.accept}

    def restore(self, payload: dict, arrays) -> None:
        self.trainable, self.opt_state = arrays[0], arrays[1]
        self.prev = (arrays[2], arrays[3])
        self.step, self.lr_scale = payload["step"], payload["lr_scale"]
        self.counts, self.accept = payload["counts"], payload["accept"]

    # -- the run -------------------------------------------------------------------------

    def prepare(self, history: dict) -> None:
        setup = self.setup
        self.history = history
        # The sharded update returns arrays replicated over the host devices; its inputs
        # start out that way too, so that the second call sees the same shardings.
        state = replicate(setup, (self.trainable, self.fixed, self.opt_state, self.prev))
        self.trainable, self.fixed, self.opt_state, self.prev = state
        self.pool = replicate(setup, setup.pool)
        # counter.count: how often the update step was traced (compiled) in this process
        # for this setup, over every run that reused it; 1 means it compiled once.
        self.counter, self.update, self.early_update = cached(
            setup, "adam_update", lambda: counted_update(setup, self.optimizer)
        )

    def _args(self):
        """The update step's arguments at the current point (but the bound constants)."""
        scale = jnp.asarray(self.lr_scale, self.setup.dtype)
        return (
            self.trainable,
            self.fixed,
            self.opt_state,
            self.pool,
            jnp.asarray(self.step),
            scale,
        )

    def precompile(self, background) -> None:
        """Compile the update steps still to come (the early phase's, then the full
        minibatch's) on ``background`` for the arguments :meth:`advance` passes: the same
        shapes, dtypes and shardings, so that the first call runs the compiled program."""
        self.background = background
        early = self.early_update is not None and self.step < self.config.budget.early_steps
        for name, update in (
            ("compile_early_update", self.early_update if early else None),
            ("compile_update", self.update),
        ):
            if update is not None and update.jitted._cache_size() == 0:
                background.submit(name, compile_ahead, update.jitted, *self._args(), update.bound)

    def _compiled(self, early: bool) -> None:
        """Wait for the update step's compile ahead (:meth:`precompile`), if one was started."""
        name = "compile_early_update" if early else "compile_update"
        if self.background is not None and name in self.background:
            self.background.result(name)

    @property
    def compiles(self) -> int:
        return self.counter.count

    def advance(self, bar) -> None:
        config, step = self.config, self.step
        early = step < config.budget.early_steps
        self._compiled(early)
        step_update = self.early_update if early else self.update
        new = step_update(*self._args())
        ratio, action = self.accept_or_undo(new)
        self.step = step = step + 1
        self.counts["train"] += config.budget.batch_at(step - 1)
        record = self.train_record(new[2], ratio, action)
        self.history["train"].append(record)
        bar.update(1)
        bar.set_postfix(loss=f"{record['loss']:.4g}", failed=int(record["info_failed"]))

    def accept_or_undo(self, new):
        """Take the step ``new = (trainable, opt_state, stats)`` or, by the paired test
        (:func:`tuning._acceptance.undo_last_step`), undo the previous one and halve the
        learning-rate scale (this step's gradient, taken at the rejected point, is
        discarded). Returns ``(paired ratio or None, action)``; raises
        :class:`jaxhydro.batch.TooManyFailuresError` when the batch fails too many plants and
        there is no step to undo."""
        config, accept, stats = self.config, self.accept, new[2]
        ratio = None
        if self.step == config.budget.early_steps and config.budget.early_steps:
            # The first full-size minibatch's halves are not the last early one's.
            accept["ref"] = None
        if self.paired and accept["ref"] is not None:
            # The current point came from the last step; this minibatch's first half is that
            # step's second half: the same plants, before and after it.
            ratio = paired_ratio(stats["head"], accept["ref"], config.optimiser.accept_floor)
        try:
            where = f"training step {self.step}"
            jh.batch.check_failures(stats["info"], self.setup.objective.loss_config, where)
            too_many = None
        except jh.batch.TooManyFailuresError as err:
            too_many = err
        can_undo = self.paired and accept["can_undo"]
        if undo_last_step(ratio, config.optimiser.accept_factor, can_undo, too_many is not None):
            self.trainable, self.opt_state = self.prev
            self.lr_scale = halved(self.lr_scale)
            accept.update(ref=None, can_undo=False)
            accept["rejected"].append(self.step)
            return ratio, "undid the previous step"
        if too_many is not None:  # nothing to undo: the run stops
            raise too_many
        self.prev = (self.trainable, self.opt_state)
        self.trainable, self.opt_state = new[0], new[1]
        if self.paired:
            accept["ref"] = [float(c) for c in np.asarray(stats["tail"])]
            accept["can_undo"] = True
            self.lr_scale = recovered(self.lr_scale, config.optimiser.accept_recovery)
        return ratio, "accepted"

    def train_record(self, stats, ratio, action) -> dict:
        """The ``history["train"]`` record of the step just done."""
        info = _info_dict(stats["info"])
        gains = self.param.gains_dict(eqx.combine(self.trainable, self.fixed))
        return {
            "step": self.step,
            "trajectories": self.trajectories(),
            "train_trajectories": self.counts["train"],
            "loss": float(stats["loss"]),
            "grad_norm": float(stats["grad_norm"]),
            "learning_rate": float(self.schedule(self.step - 1)) * self.lr_scale,
            "paired_ratio": ratio,
            "action": action,
            **{f"info_{k}": v for k, v in info.items() if k != "loss"},
            **{f"gain_{k}": v for k, v in gains.items()},
        }

    def trajectories(self) -> int:
        return self.counts["train"]

    def validates(self) -> bool:
        return self.config.validates_at(self.step)

    def point(self):
        return eqx.combine(self.trainable, self.fixed)

    def finish(self):
        # Back to plain (uncommitted) arrays: later checks then run on one device as usual.
        theta = unreplicate(eqx.combine(self.trainable, self.fixed))
        return theta, self.step, dict(self.counts, total=self.trajectories())

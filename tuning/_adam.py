"""The Adam run: gradient descent on the log-gains (:func:`run_adam`, :class:`AdamStrategy`)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import jaxhydro as jh

from ._acceptance import halved, monitor_decision, recovered, undo_last_step
from ._background import compile_ahead
from ._checkpoint import extra_arrays, extra_from_arrays
from ._loop import run_loop
from ._setup import RunResult, Setup, cached
from ._steps import (
    adversarial_search,
    average_iterate,
    averaged_point,
    counted_update,
    make_optimizer,
    make_pool_loss,
    monitor_pool,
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

    The result is the last point (or the iterate average, below), or, with the pool monitor
    on, the point with the best monitored pool loss. ``out_dir`` receives the checkpoint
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

    **Pool monitor** (``monitor_every > 0``, off by default): every ``monitor_every`` steps the
    robust loss of the training pool (or its first ``monitor_samples`` plants; training
    horizon, forward only) is evaluated. A step that raises it above ``reject_factor`` times
    the best value so far is rejected: parameters and optimiser state go back to the best point
    and the learning rate is halved (doubled again, up to the schedule's, at each new best).
    Its trajectories count in the budget.

    **Adversarial training** (``adversarial_every > 0``): every ``adversarial_every`` steps a
    worst-case search (:func:`jaxhydro.worst_case`, per-sample cost, from random pool plants)
    refreshes a buffer of ``adversarial_keep`` plants that every following minibatch contains
    (in place of as many pool plants). Its trajectories count in the budget.

    **Iterate averaging** (``average_decay > 0``): the learning curve and the result are the
    bias-corrected exponential moving average of the iterates (:func:`average_iterate`); the
    minibatch losses and ``gain_*`` of ``history["train"]`` stay those of the iterates.

    ``history["train"][i]["trajectories"]`` counts every simulated training-horizon
    trajectory so far: minibatches, monitor and adversarial searches.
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

    State: the iterate and its optimiser state, the pool monitor's best point, the point
    before the last accepted step (the paired test's undo), the iterate average's running
    sum, the adversarial buffer, and the JSON-able bookkeeping (``monitor``, ``accept``,
    ``counts``, ``avg``) that the checkpoint holds with them.
    """

    name = "adam"
    history_keys = ("train", "validation", "monitor", "adversarial")

    def __init__(self, setup: Setup):
        config = setup.config
        self.setup, self.config, self.param = setup, config, setup.param
        self.optimizer, self.schedule = make_optimizer(config)
        trainable, self.fixed = setup.param.partition(setup.param.init(setup.dtype))
        self.trainable, self.opt_state = trainable, self.optimizer.init(trainable)
        self.best = (self.trainable, self.opt_state)
        self.prev = self.best  # the point before the last accepted step (paired test)
        # Iterate averaging: the running weighted sum of the iterates and its total weight.
        self.avg_sum = jax.tree.map(jnp.zeros_like, trainable)
        self.avg = {"weight": 0.0}
        self.monitor = {"best_loss": None, "best_step": 0, "lr_scale": 1.0, "rejected": []}
        self.paired = uses_paired_test(setup)
        # Paired test: the shared half's per-plant costs before the current point's step.
        self.accept = {"ref": None, "rejected": [], "can_undo": False}
        self.counts = {"train": 0, "monitor": 0, "adversarial": 0}
        self.adversarial = config.adversarial.adversarial_every > 0
        keep = slice(0, config.adversarial.adversarial_keep)
        self.extra_plants = setup.pool.take(keep) if self.adversarial else None
        self.step, self.total, self.history = 0, config.budget.steps, None
        self.background = None  # the run's background jobs (precompile)

    # -- checkpoint ----------------------------------------------------------------------

    def arrays(self):
        """(iterate, state, best iterate, best state, adversarial buffer, previous iterate,
        previous state, average sum)."""
        plants = extra_arrays(self.extra_plants)
        return (self.trainable, self.opt_state, *self.best, plants, *self.prev, self.avg_sum)

    like = arrays  # before a resume, the initial state is the template

    def extra(self) -> dict:
        return {
            "monitor": self.monitor,
            "counts": self.counts,
            "accept": self.accept,
            "average": self.avg,
        }

    def restore(self, payload: dict, arrays) -> None:
        self.trainable, self.opt_state = arrays[0], arrays[1]
        self.best = (arrays[2], arrays[3])
        self.extra_plants = extra_from_arrays(arrays[4], self.setup.pool.nominal)
        self.prev = (arrays[5], arrays[6])
        self.avg_sum = arrays[7]
        self.step = payload["step"]
        self.monitor, self.counts = payload["monitor"], payload["counts"]
        self.accept, self.avg = payload["accept"], payload["average"]

    # -- the run -------------------------------------------------------------------------

    def prepare(self, history: dict) -> None:
        setup = self.setup
        self.history = history
        # The sharded update returns arrays replicated over the host devices; its inputs
        # start out that way too, so that the second call sees the same shardings.
        state = (self.trainable, self.fixed, self.opt_state, self.best, self.prev)
        state = replicate(setup, (*state, self.extra_plants, self.avg_sum))
        self.trainable, self.fixed, self.opt_state, self.best, self.prev = state[:5]
        self.extra_plants, self.avg_sum = state[5], state[6]
        self.pool = replicate(setup, setup.pool)
        # counter.count: how often the update step was traced (compiled) in this process
        # for this setup, over every run that reused it; 1 means it compiled once.
        self.counter, self.update, self.early_update = cached(
            setup, "adam_update", lambda: counted_update(setup, self.optimizer)
        )
        self.pool_loss = cached(setup, "pool_loss", lambda: make_pool_loss(setup))
        self.watched = monitor_pool(setup)

    def precompile(self, background) -> None:
        """Compile the update steps still to come (the early phase's, then the full
        minibatch's) on ``background`` for the arguments :meth:`advance` passes: the same
        shapes, dtypes and shardings, so that the first call runs the compiled program."""
        self.background = background
        args = (
            self.trainable,
            self.fixed,
            self.opt_state,
            self.pool,
            jnp.asarray(self.step),
            jnp.asarray(self.monitor["lr_scale"], self.setup.dtype),
            self.extra_plants,
        )
        early = self.early_update is not None and self.step < self.config.budget.early_steps
        for name, update in (
            ("compile_early_update", self.early_update if early else None),
            ("compile_update", self.update),
        ):
            if update is not None and update.jitted._cache_size() == 0:
                background.submit(name, compile_ahead, update.jitted, *args, update.bound)

    def _compiled(self, early: bool) -> None:
        """Wait for the update step's compile ahead (:meth:`precompile`), if one was started."""
        name = "compile_early_update" if early else "compile_update"
        if self.background is not None and name in self.background:
            self.background.result(name)

    @property
    def compiles(self) -> int:
        return self.counter.count

    def start(self, bar) -> None:
        if self.config.optimiser.monitor_every:
            self.check_pool(bar)
        if self.adversarial:
            self.refresh_adversarial()

    def advance(self, bar) -> None:
        config, step = self.config, self.step
        early = step < config.budget.early_steps
        self._compiled(early)
        step_update = self.early_update if early else self.update
        scale = jnp.asarray(self.monitor["lr_scale"], self.setup.dtype)
        new = step_update(
            self.trainable,
            self.fixed,
            self.opt_state,
            self.pool,
            jnp.asarray(step),
            scale,
            self.extra_plants,
        )
        ratio, action = self.accept_or_undo(new)
        self.step = step = step + 1
        self.counts["train"] += config.budget.batch_at(step - 1)
        if config.optimiser.average_decay:
            self.avg_sum, self.avg["weight"] = average_iterate(
                self.avg_sum, self.avg["weight"], self.trainable, config.optimiser.average_decay
            )
        if config.optimiser.monitor_every and (
            step % config.optimiser.monitor_every == 0 or step == config.budget.steps
        ):
            self.check_pool(bar)
        if (
            self.adversarial
            and step % config.adversarial.adversarial_every == 0
            and step < config.budget.steps
        ):
            self.refresh_adversarial()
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
            self.monitor["lr_scale"] = halved(self.monitor["lr_scale"])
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
            scale = self.monitor["lr_scale"]
            self.monitor["lr_scale"] = recovered(scale, config.optimiser.accept_recovery)
        return ratio, "accepted"

    def train_record(self, stats, ratio, action) -> dict:
        """The ``history["train"]`` record of the step just done."""
        info = _info_dict(stats["info"])
        step, lr_scale = self.step, self.monitor["lr_scale"]
        gains = self.param.gains_dict(eqx.combine(self.trainable, self.fixed))
        return {
            "step": step,
            "trajectories": self.trajectories(),
            "train_trajectories": self.counts["train"],
            "loss": float(stats["loss"]),
            "grad_norm": float(stats["grad_norm"]),
            "learning_rate": float(self.schedule(step - 1)) * lr_scale,
            "paired_ratio": ratio,
            "action": action,
            **{f"info_{k}": v for k, v in info.items() if k != "loss"},
            **{f"gain_{k}": v for k, v in gains.items()},
        }

    def check_pool(self, bar) -> None:
        """The pool monitor (:func:`tuning._acceptance.monitor_decision`): a new best is
        kept as the result and lets the scale recover (x 2, at most 1); a rejected point
        goes back to the best one with the scale halved."""
        config, monitor = self.config, self.monitor
        value, info = self.pool_loss(self.trainable, self.fixed, self.watched)
        self.counts["monitor"] += self.watched.size
        value = float(value)
        record = {"step": self.step, "pool_loss": value, "failed": float(info.failed)}
        decision = monitor_decision(value, monitor["best_loss"], config.optimiser.reject_factor)
        if decision == "best":
            monitor["best_loss"], monitor["best_step"] = value, self.step
            self.best = (self.trainable, self.opt_state)
            monitor["lr_scale"] = recovered(monitor["lr_scale"], 2.0)
            record["action"] = "best"
        elif decision == "rejected":
            self.trainable, self.opt_state = self.best
            monitor["lr_scale"] = halved(monitor["lr_scale"])
            monitor["rejected"].append(self.step)
            record["action"] = f"rejected: back to step {monitor['best_step']}"
            bar.write(
                f"step {self.step}: pool loss {value:.4g} > "
                f"{config.optimiser.reject_factor:g} x best {monitor['best_loss']:.4g} "
                f"(step {monitor['best_step']}); back to the best point, learning rate x "
                f"{monitor['lr_scale']:g}"
            )
        else:
            record["action"] = "kept"
        self.history["monitor"].append(record)

    def refresh_adversarial(self) -> None:
        """A worst-case search from the current point refills the adversarial buffer."""
        rnd = len(self.history["adversarial"])
        theta = eqx.combine(self.trainable, self.fixed)
        found, values, spent = adversarial_search(self.setup, theta, rnd)
        self.extra_plants = replicate(self.setup, found)
        self.counts["adversarial"] += spent
        self.history["adversarial"].append(
            {"step": self.step, "costs": [float(v) for v in values], "trajectories": spent}
        )

    def trajectories(self) -> int:
        return self.counts["train"] + self.counts["monitor"] + self.counts["adversarial"]

    def validates(self) -> bool:
        return self.config.validates_at(self.step)

    def evaluated(self):
        """The point the curve and the result report: the iterate, or its average."""
        if not self.config.optimiser.average_decay or self.avg["weight"] == 0.0:
            return self.trainable
        return averaged_point(self.avg_sum, self.avg["weight"])

    def point(self):
        return eqx.combine(self.evaluated(), self.fixed)

    def finish(self):
        config = self.config
        final = self.best[0] if config.optimiser.monitor_every else self.evaluated()
        # Back to plain (uncommitted) arrays: later checks then run on one device as usual.
        theta = unreplicate(eqx.combine(final, self.fixed))
        selected = self.monitor["best_step"] if config.optimiser.monitor_every else self.step
        return theta, selected, dict(self.counts, total=self.trajectories())

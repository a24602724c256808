"""The Adam run: gradient descent on the log-gains (:func:`run_adam`)."""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import jaxhydro as jh

from ._checkpoint import check_resume, extra_arrays, extra_from_arrays, save_state
from ._io import load_checkpoint
from ._progress import RunProgress, elapsed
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
from ._validate import evaluate, validate_into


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
) -> RunResult | None:
    """Gradient descent (Adam) on the log-gains. Returns ``None`` if stopped early.

    The result is the last point (or the iterate average, below), or, with the pool monitor
    on, the point with the best monitored pool loss. ``out_dir`` receives the checkpoint
    (every ``checkpoint_every`` steps; ``on_checkpoint(step)`` is called after each);
    ``resume`` continues from it and raises :class:`tuning._io.ResumeError` if it was written
    with another configuration. ``stop_after``: return ``None`` after that many steps of this
    call (a resumable stop). Raises :class:`jaxhydro.batch.TooManyFailuresError` when a
    minibatch fails more plants than ``max_failure_fraction`` and there is no step to undo.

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
    config, param = setup.config, setup.param
    out_dir = Path(out_dir)
    t_start = time.perf_counter()
    optimizer, schedule = make_optimizer(config)
    theta0 = param.init(setup.dtype)
    trainable, fixed = param.partition(theta0)
    opt_state = optimizer.init(trainable)
    best = (trainable, opt_state)
    prev = (trainable, opt_state)  # the point before the last accepted step (paired test)
    # Iterate averaging: the running weighted sum of the iterates and its total weight.
    avg_sum = jax.tree.map(jnp.zeros_like, trainable)
    avg = {"weight": 0.0}
    monitor = {"best_loss": None, "best_step": 0, "lr_scale": 1.0, "rejected": []}
    paired = uses_paired_test(setup)
    # Paired acceptance test: the shared half's per-plant costs before the current point's step.
    accept = {"ref": None, "rejected": [], "can_undo": False}
    counts = {"train": 0, "monitor": 0, "adversarial": 0}
    adversarial = config.adversarial_every > 0
    extra = setup.pool.take(slice(0, config.adversarial_keep)) if adversarial else None
    step = 0
    history: dict[str, list] = {"train": [], "validation": [], "monitor": [], "adversarial": []}
    before = None
    if resume:
        like = (trainable, opt_state, trainable, opt_state, extra_arrays(extra), *prev, avg_sum)
        payload, arrays = load_checkpoint(out_dir, like)
        check_resume(payload, config, out_dir)
        trainable, opt_state = arrays[0], arrays[1]
        best = (arrays[2], arrays[3])
        extra = extra_from_arrays(arrays[4], setup.pool.nominal)
        prev = (arrays[5], arrays[6])
        avg_sum = arrays[7]
        step, history, before = payload["step"], payload["history"], payload["before"]
        monitor, counts, accept = payload["monitor"], payload["counts"], payload["accept"]
        avg = payload["average"]
    # The sharded update returns arrays replicated over the host devices; its inputs start
    # out that way too, so that the second call sees the same shardings (no recompile).
    trainable, fixed, opt_state, best, prev, extra, avg_sum = replicate(
        setup, (trainable, fixed, opt_state, best, prev, extra, avg_sum)
    )
    pool = replicate(setup, setup.pool)
    # counter.count: how often the update step was traced (compiled) in this process for this
    # setup, over every run that reused it; 1 means it compiled once.
    counter, update, early_update = cached(
        setup, "adam_update", lambda: counted_update(setup, optimizer)
    )
    pool_loss = cached(setup, "pool_loss", lambda: make_pool_loss(setup))
    watched = monitor_pool(setup)
    bar = RunProgress(config.steps, f"adam {config.axis}", step, progress)
    before_result = None

    def total():
        return counts["train"] + counts["monitor"] + counts["adversarial"]

    def save():
        save_state(
            out_dir,
            config,
            step,
            history,
            before,
            (trainable, opt_state, *best, extra_arrays(extra), *prev, avg_sum),
            on_checkpoint,
            extra={"monitor": monitor, "counts": counts, "accept": accept, "average": avg},
        )

    def check_pool():
        nonlocal trainable, opt_state, best
        value, info = pool_loss(trainable, fixed, watched)
        counts["monitor"] += watched.size
        value = float(value)
        record = {"step": step, "pool_loss": value, "failed": float(info.failed)}
        finite = np.isfinite(value)
        if monitor["best_loss"] is None or (finite and value <= monitor["best_loss"]):
            monitor["best_loss"], monitor["best_step"] = value, step
            best = (trainable, opt_state)
            # A new best: let the step size recover (doubling, up to the schedule's own).
            monitor["lr_scale"] = min(1.0, 2.0 * monitor["lr_scale"])
            record["action"] = "best"
        elif not finite or value > config.reject_factor * monitor["best_loss"]:
            trainable, opt_state = best
            monitor["lr_scale"] *= 0.5
            monitor["rejected"].append(step)
            record["action"] = f"rejected: back to step {monitor['best_step']}"
            bar.write(
                f"step {step}: pool loss {value:.4g} > {config.reject_factor:g} x best "
                f"{monitor['best_loss']:.4g} (step {monitor['best_step']}); back to the best "
                f"point, learning rate x {monitor['lr_scale']:g}"
            )
        else:
            record["action"] = "kept"
        history["monitor"].append(record)

    def refresh_adversarial():
        nonlocal extra
        rnd = len(history["adversarial"])
        found, values, spent = adversarial_search(setup, eqx.combine(trainable, fixed), rnd)
        extra = replicate(setup, found)
        counts["adversarial"] += spent
        history["adversarial"].append(
            {"step": step, "costs": [float(v) for v in values], "trajectories": spent}
        )

    def evaluated():
        """The point the curve and the result report: the iterate, or its average."""
        if not config.average_decay or avg["weight"] == 0.0:
            return trainable
        return averaged_point(avg_sum, avg["weight"])

    try:
        if before is None:
            before, before_result = validate_into(setup, theta0, 0, 0, history, bar, full=True)
            if config.monitor_every:
                check_pool()
            if adversarial:
                refresh_adversarial()
            save()
        done_here = 0
        while step < config.steps:
            step_update = early_update if step < config.early_steps else update
            new_trainable, new_opt_state, stats = step_update(
                trainable,
                fixed,
                opt_state,
                pool,
                jnp.asarray(step),
                jnp.asarray(monitor["lr_scale"], setup.dtype),
                extra,
            )
            info = _info_dict(stats["info"])
            ratio = None
            if step == config.early_steps and config.early_steps:
                # The first full-size minibatch's halves are not the last early one's.
                accept["ref"] = None
            if paired and accept["ref"] is not None:
                # The current point came from the last step; this minibatch's first half is
                # that step's second half: the same plants, before and after it.
                ratio = paired_ratio(stats["head"], accept["ref"], config.accept_floor)
            where = f"training step {step}"
            try:
                jh.batch.check_failures(stats["info"], setup.objective.loss_config, where)
                too_many = None
            except jh.batch.TooManyFailuresError as err:
                too_many = err
            worse = ratio is not None and not ratio <= config.accept_factor  # NaN: worse
            if paired and accept["can_undo"] and (worse or too_many is not None):
                # Undo the last step (parameters and Adam moments) and halve the step size;
                # this step's gradient, taken at the rejected point, is discarded. Also when
                # the point fails too many plants of this batch (a cliff's far side).
                trainable, opt_state = prev
                monitor["lr_scale"] *= 0.5
                accept["ref"] = None
                accept["can_undo"] = False
                accept["rejected"].append(step)
                action = "undid the previous step"
            else:
                if too_many is not None:  # nothing to undo: the run stops
                    raise too_many
                prev = (trainable, opt_state)
                trainable, opt_state = new_trainable, new_opt_state
                if paired:
                    accept["ref"] = [float(c) for c in np.asarray(stats["tail"])]
                    accept["can_undo"] = True
                    monitor["lr_scale"] = min(1.0, monitor["lr_scale"] * config.accept_recovery)
                action = "accepted"
            step += 1
            done_here += 1
            counts["train"] += config.batch_at(step - 1)
            if config.average_decay:
                avg_sum, avg["weight"] = average_iterate(
                    avg_sum, avg["weight"], trainable, config.average_decay
                )
            if config.monitor_every and (step % config.monitor_every == 0 or step == config.steps):
                check_pool()
            if adversarial and step % config.adversarial_every == 0 and step < config.steps:
                refresh_adversarial()
            record = {
                "step": step,
                "trajectories": total(),
                "train_trajectories": counts["train"],
                "loss": float(stats["loss"]),
                "grad_norm": float(stats["grad_norm"]),
                "learning_rate": float(schedule(step - 1)) * monitor["lr_scale"],
                "paired_ratio": ratio,
                "action": action,
                **{f"info_{k}": v for k, v in info.items() if k != "loss"},
                **{
                    f"gain_{k}": v
                    for k, v in param.gains_dict(eqx.combine(trainable, fixed)).items()
                },
            }
            history["train"].append(record)
            bar.update(1)
            bar.set_postfix(loss=f"{record['loss']:.4g}", failed=int(info["failed"]))
            if config.validates_at(step):
                validate_into(
                    setup,
                    eqx.combine(evaluated(), fixed),
                    step,
                    total(),
                    history,
                    bar,
                    elapsed(t_start),
                )
            if step % config.checkpoint_every == 0 or step == config.steps:
                save()
            if stop_after is not None and done_here >= stop_after and step < config.steps:
                return None
        final = best[0] if config.monitor_every else evaluated()
        # Back to plain (uncommitted) arrays: later checks then run on one device as usual.
        theta = unreplicate(eqx.combine(final, fixed))
        after, after_result = validate_into(
            setup, theta, step, total(), history, bar, elapsed(t_start), full=True
        )
        after["selected_step"] = monitor["best_step"] if config.monitor_every else step
        after["trajectories"] = dict(counts, total=total())
    finally:
        bar.close()
    if before_result is None:  # resumed: the sweep of the design gains is cheap to redo
        before_result = evaluate(setup, theta0)[1]
    return RunResult(
        theta,
        history,
        before,
        after,
        before_result,
        after_result,
        counter.count,
        time.perf_counter() - t_start,
    )

"""Validation of a tuning run: sweeps of the held-out plants and the learning-curve records."""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp

import jaxhydro as jh

from ._setup import Setup


def evaluate(setup: Setup, theta: jh.Gains, scenarios=None, options=None):
    """Sweep ``scenarios`` (default: the validation set) with the gains of ``theta``.

    Returns ``(summary, result)``: ``summary`` is :func:`jaxhydro.summarize`'s dict (the sweep
    CLI's ``summary.json`` form) plus a ``"loss"`` entry with the robust loss of the set and
    its parts; ``result`` the per-sample :class:`~jaxhydro.SweepResult`.
    """
    scenarios = setup.val if scenarios is None else scenarios
    options = setup.val_options if options is None else options
    gains = setup.param.gains(theta)
    # Sharded over all host devices when there are several (jh.configure_cpu(devices="auto")):
    # the sweep's results are then identical to a single-device run.
    sharded = len(jax.devices()) > 1
    result = jh.run_sweep(scenarios, gains, setup.model, options=options, sharded=sharded)
    return summarize_result(setup, result, options), result


def summarize_result(setup: Setup, result: jh.SweepResult, options=None) -> dict:
    """:func:`jaxhydro.summarize` of ``result`` plus its robust loss (``"loss"``)."""
    options = setup.val_options if options is None else options
    summary = jh.summarize(result)
    metrics = jax.tree.map(lambda x: jnp.asarray(x, setup.dtype), result.metrics)
    _, info = jh.robust_loss(
        metrics,
        jnp.asarray(result.status),
        setup.objective.loss_config,
        scored_time=jh.batch.scored_time(options),
        chattering_limit=setup.objective.chattering_limit,
    )
    summary["loss"] = {f.name: float(getattr(info, f.name)) for f in dataclasses.fields(info)}
    return summary


def curve_size(setup: Setup) -> int:
    """Validation plants of the learning curve: the first ``val_curve_samples`` (0: all)."""
    n = setup.config.validation.val_curve_samples
    return setup.val.size if n == 0 else min(n, setup.val.size)


def validation_record(step: int, trajectories: int, summary: dict) -> dict:
    """One row of the validation history."""
    pos = summary["rms_position_error_m"]
    return {
        "step": step,
        "trajectories": trajectories,
        "loss": summary["loss"]["loss"],
        "loss_mean": summary["loss"]["mean"],
        "loss_cvar": summary["loss"]["cvar"],
        "failed": summary["failed"]["count"],
        "rms_position_mean_m": pos["mean"],
        "rms_position_p95_m": pos["p95"],
        "rms_position_cvar90_m": pos["cvar90"],
        "saturation_mean": summary["saturation_fraction"]["mean"],
        "control_tv_p95_V": summary["control_total_variation_V"]["p95"],
    }


def validate_into(setup, theta, step, trajectories, history, bar=None, wall_s=0.0, *, full=False):
    """Validate ``theta`` and append a learning-curve record; ``wall_s``: the run's wall time
    so far, of which the time spent in earlier validations is subtracted (``record["wall_s"]``:
    the optimiser's own wall time).

    The curve record is on the first :func:`curve_size` validation plants. ``full``: sweep the
    whole validation set (the design gains and the result), take the curve record from the
    same sweep's first plants and return ``(summary, result)`` of the whole set; otherwise
    sweep the curve plants only and return ``None``.
    """
    t0 = time.perf_counter()
    n = curve_size(setup)
    if full or n == setup.val.size:
        summary, result = evaluate(setup, theta)
        if n == setup.val.size:
            curve = summary
        else:
            curve = summarize_result(setup, jax.tree.map(lambda x: x[:n], result))
        out = (summary, result)
    else:
        curve, _ = evaluate(setup, theta, setup.val.take(slice(0, n)))
        out = None
    record = validation_record(step, trajectories, curve)
    record["samples"] = n
    spent = history.get("validation_wall_s", 0.0)
    record["wall_s"] = max(float(wall_s) - spent, 0.0)
    history["validation_wall_s"] = spent + (time.perf_counter() - t0)
    history["validation"].append(record)
    if bar is not None:
        bar.write(
            f"validation @ step {step} ({n} plants): loss {record['loss']:.4g}, RMS position "
            f"error CVaR90 {record['rms_position_cvar90_m'] * 1e3:.3f} mm, "
            f"p95 {record['rms_position_p95_m'] * 1e3:.3f} mm, failed {record['failed']}"
        )
    return out


def trajectories_to_reach(history: dict, target: float, key: str = "loss") -> int | None:
    """Simulated trajectories at the first validation whose ``key`` (the robust loss, or
    e.g. ``"rms_position_cvar90_m"``) is <= ``target``."""
    for rec in history["validation"]:
        if rec.get(key) is not None and rec[key] <= target and rec["trajectories"] > 0:
            return int(rec["trajectories"])
    return None

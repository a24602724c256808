"""Outputs of a tuning run: gains.json, validation.json, history, plots and report.md."""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import jaxhydro as jh

from ._checks import (
    limit_cycle_plants,
    limits_check,
    simulate_report_trajectories,
    sliding_condition_table,
    uncertainty_box,
    verdict,
    worst_case_check,
)
from ._figures import write_plots
from ._io import atomic_write_csv, atomic_write_json, staged_outputs
from ._markdown import write_markdown
from ._setup import RunResult, Setup


def write_outputs(
    out_dir: str | Path, setup: Setup, run: RunResult, *, method: str, command: str
) -> dict:
    """Write every output file of a finished run, committed as one set
    (:func:`tuning._io.staged_outputs`); returns the validation.json content."""
    try:
        with staged_outputs(out_dir) as stage:
            return _write_outputs(stage, setup, run, method=method, command=command)
    finally:
        if run.background is not None:
            run.background.close()


def _write_outputs(out_dir: Path, setup: Setup, run: RunResult, *, method: str, command: str):
    config = setup.config
    t_outputs = time.perf_counter()
    theta0 = setup.param.init(setup.dtype)
    gains_before = setup.param.gains_dict(theta0)
    gains_after = setup.param.gains_dict(run.theta)
    jh.control.gains_from_dict(gains_after)  # what the sweep CLI's --gains will do
    atomic_write_json(out_dir / "gains.json", gains_after)

    limits = limits_check(run.before, run.after, config)
    scen, labels, index, traj_b, traj_a = simulate_report_trajectories(
        setup, theta0, run.theta, run.before_result, run.after_result, run.background
    )
    boxes = {
        "design box": jh.control.SlidingConditionBox(),
        "uncertainty set": uncertainty_box(setup.uncertainty),
    }
    sliding = {
        name: {
            "box": {f.name: getattr(box, f.name) for f in dataclasses.fields(box)},
            "before": sliding_condition_table(setup, setup.param.gains(theta0), traj_b, box),
            "after": sliding_condition_table(setup, setup.param.gains(run.theta), traj_a, box),
        }
        for name, box in boxes.items()
    }
    t_worst = time.perf_counter()
    worst = worst_case_check(setup, theta0, run.theta, run.background)
    t_worst = time.perf_counter() - t_worst
    judged = verdict(run.before, run.after, limits, worst)
    cycles = limit_cycle_plants(setup, run.after_result, run.after)
    validation = {
        "improved": judged["improved"],
        "reasons": judged["reasons"],
        "warnings": judged["warnings"],
        "improvements": judged["improvements"],
        "worst_case": worst,
        "trajectories": run.after.get("trajectories"),
        "axis": config.axis,
        "method": method,
        "samples": config.budget.samples_val,
        "seed": config.seed + config.budget.val_seed_offset,
        "duration_s": config.validation.val_duration_s,
        "dtype": config.dtype,
        "before": run.before,
        "after": run.after,
        "limits": limits,
        "sliding_condition": sliding,
        "limit_cycle_plants": cycles,
        # Where the time went [s]: the optimiser (the training steps),
        # the validation sweeps, the worst-case check (what the report waits for: its
        # searches run in the background during the run, tuning._background), and the
        # report's checks in all (trajectories, eq. 19, the worst-case check; the plots
        # after it are not counted).
        "wall_s": {
            "optimiser": run.wall_s - run.history.get("validation_wall_s", 0.0),
            "validation": run.history.get("validation_wall_s", 0.0),
            "worst_case_check": t_worst,
            "report_checks": time.perf_counter() - t_outputs,
        },
    }
    atomic_write_json(out_dir / "validation.json", validation)
    atomic_write_json(out_dir / "history.json", run.history)
    atomic_write_csv(out_dir / "history.csv", run.history["train"])
    atomic_write_csv(out_dir / "validation_history.csv", run.history["validation"])
    atomic_write_json(out_dir / "config.json", config.to_dict())
    files = write_plots(out_dir, setup, run, labels, traj_b, traj_a, method)
    write_markdown(
        out_dir,
        setup,
        run,
        validation,
        gains_before,
        gains_after,
        files,
        method,
        command,
        labels,
    )
    return validation

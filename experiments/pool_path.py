"""The whole training pool's loss along a tuning run's path: ``python -m experiments.pool_path``.

    python -m experiments.pool_path --run DIR [--steps 20,40,60] [--out FILE.md]

Reads a finished Adam run (``python -m tuning.optimize``'s output folder: ``config.json`` and
``history.json``, whose training records hold the gains and the minibatch loss after every
step), rebuilds its training pool from its config (the same seed: the same plants and tasks),
and evaluates the robust loss of the **whole pool** (``samples_train`` plants, the training
horizon, forward only; the objective the minibatches estimate, barrier included) at the gains
of each ``--steps`` step (default: 0, every curve point and the last step). Beside it: the
next step's minibatch loss (at the same gains) and the learning curve's loss where the step is
a curve point.

A minibatch gradient descends the pool loss only in expectation: where the pool loss rises
over a stretch of steps while the minibatch losses stay low, the steps follow the minibatches'
noise or bias, not the objective.

Prints a markdown table (and writes it to ``--out``, with the values in the ``.json`` beside
it). Example: ``--run runs/bench/lr/bucket-4/adam``.

Exit codes: 0 done; 2 bad arguments, a missing or unreadable run file, or a step the run does
not have (one line on stderr).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from ._runs import (
    adam_run_parser,
    emit_table,
    int_list,
    read_adam_run,
    run_setup,
    step_gains,
)


def build_parser() -> argparse.ArgumentParser:
    p = adam_run_parser(
        "python -m experiments.pool_path",
        __doc__,
        "comma-separated training steps (default: the curve's)",
    )
    p.add_argument("--out", type=Path, help="also write the table here")
    return p


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    config_dict, history = read_adam_run(parser, args.run)
    train = history["train"]
    curve = {r["step"]: r for r in history.get("validation", [])}
    steps = int_list(parser, "--steps", args.steps)
    if steps is None:
        steps = sorted({0, *curve, train[-1]["step"]})
    for s in steps:
        if s > 0 and step_gains(history, s) is None:
            parser.error(f"--steps: the run has no training step {s}")

    config, setup = run_setup(parser, args.run, config_dict)
    import numpy as np

    from tuning._run import make_pool_loss

    pool_loss = make_pool_loss(setup)
    design = setup.param.gains_dict(setup.param.init(setup.dtype))
    by_step = {r["step"]: r for r in train}
    rows = []
    for s in steps:
        gains = design if s == 0 else step_gains(history, s)
        theta = setup.param.theta_from_dict(gains, setup.dtype)
        trainable, fixed = setup.param.partition(theta)
        value, info = pool_loss(trainable, fixed, setup.pool)
        rec, nxt = by_step.get(s, {}), by_step.get(s + 1, {})
        rows.append(
            {
                "step": s,
                "trajectories": rec.get("trajectories", 0),
                "pool_loss": float(value),
                "pool_failed": float(info.failed),
                "minibatch_loss": nxt.get("loss"),  # the next step's batch, at these gains
                "curve_loss": curve[s]["loss"] if s in curve else None,
                "gains": gains,
            }
        )

    def fmt(x):
        return "-" if x is None else f"{x:.4g}"

    names = list(design)
    lines = [
        f"# Pool loss along `{args.run}`",
        "",
        f"Command: `python -m experiments.pool_path --run {args.run}"
        + (f" --steps {args.steps}`" if args.steps else "`")
        + f". The whole training pool: {setup.pool.size} plants, {config.train_duration_s:g} s, "
        f"{config.dtype}; minibatch loss: the next step's minibatch at these gains; "
        f"curve loss: the learning curve's (first {config.val_curve_samples} held-out "
        "plants). Gains as log-ratios to the design gains.",
        "",
        "| step | trajectories | pool loss | pool failed | minibatch loss | curve loss | "
        + " | ".join(names)
        + " |",
        "|" + "---|" * (6 + len(names)),
    ]
    for r in rows:
        logs = [f"{np.log(r['gains'][k] / design[k]):+.2f}" for k in names]
        lines.append(
            f"| {r['step']} | {r['trajectories']} | {fmt(r['pool_loss'])} | "
            f"{r['pool_failed']:g} | {fmt(r['minibatch_loss'])} | {fmt(r['curve_loss'])} | "
            + " | ".join(logs)
            + " |"
        )
    emit_table(lines, args.out, {"run": str(args.run), "rows": rows})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""The first steps of the default tuner, per seed: ``python -m experiments.early_curve``.

    python -m experiments.early_curve [--axis bucket] [--seeds 0,1,2,3,4] [--stop 40]
        [--config FILE.toml] [--set NAME=VALUE ...] [--compare DIR] [--out FILE.md]

Runs Adam (:func:`tuning._run.run_adam`, exactly the steps of ``python -m tuning.optimize
--axis A --seed S`` with ``--config`` and every ``--set`` applied) for its first ``--stop``
steps on each seed, and tabulates its learning curve (the run's own curve points: held-out
plants, ``val_curve_samples`` of them) up to there, with the largest training-minibatch loss
and the gains at the stop. A screen of an option on the early part of the curve, where the
5x-reach target of ``benchmarks.bench_tuning`` is decided, at a fraction of a whole table's
cost; the steps are the whole run's (the same schedule and minibatches), so a later full run
of the same configuration follows this curve exactly.

``--compare DIR``: a ``benchmarks.bench_tuning --dir`` folder whose ``AXIS-SEED/comparison.json``
gives, per seed, CMA-ES's trajectory count and the loss of its final point on the same curve
plants (``cmaes_curve_final_loss``, the target of ``tuning.compare``'s reach). The table then
gives the first curve point at or below that loss, as trajectories and as the ratio to
CMA-ES's (the target is >= 5x), or "not by" the stop.

``--set NAME=VALUE``: a field of the ``[tuning]`` table (``tuning/_config.py``), the value in
TOML syntax (``--set adam_b1=0.7``, ``--set 'val_steps=[10, 20]'``); repeatable.

Exit codes: 0 done; 2 bad arguments, configuration or ``--compare`` folder (one line on stderr).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
import tomllib
from pathlib import Path

from ._runs import emit_table, int_list, start_jax


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m experiments.early_curve",
        description=__doc__.split("\n\n")[0].replace("``", ""),
    )
    p.add_argument("--axis", default="bucket", help="boom, stick or bucket (default: bucket)")
    p.add_argument("--seeds", default="0,1,2,3,4", help="comma-separated (default: 0-4)")
    p.add_argument("--stop", type=int, default=40, help="steps to run (default: 40)")
    p.add_argument("--config", type=Path, help="TOML file with a [tuning] table")
    p.add_argument(
        "--set", action="append", default=[], metavar="NAME=VALUE", help="a [tuning] field"
    )
    p.add_argument("--compare", type=Path, help="bench_tuning --dir with CMA-ES's runs")
    p.add_argument("--out", type=Path, help="also write the table here (and .json beside it)")
    return p


def parse_sets(parser, items: list[str]) -> dict:
    """``--set NAME=VALUE`` items as a ``[tuning]`` table (values in TOML syntax)."""
    table = {}
    for item in items:
        name, sep, text = item.partition("=")
        name = name.strip()
        if not sep or not name:
            parser.error(f"--set: expected NAME=VALUE, got {item!r}")
        try:
            table[name] = tomllib.loads(f"value = {text.strip()}")["value"]
        except tomllib.TOMLDecodeError:
            parser.error(f"--set {name}: {text!r} is not a TOML value (strings need quotes)")
    return table


def cmaes_target(parser, folder: Path, axis: str, seed: int) -> dict:
    """CMA-ES's final curve loss (its final point on the curve plants) and its trajectories,
    for one seed of a benchmark folder."""
    path = folder / f"{axis}-{seed}" / "comparison.json"
    try:
        c = json.loads(path.read_text())
        # The loss of CMA-ES's final point on the same curve plants (tuning.compare's target).
        loss, trajectories = float(c["cmaes_curve_final_loss"]), c["cmaes_trajectories"]
        return {"loss": loss, "trajectories": int(trajectories)}
    except FileNotFoundError:
        parser.error(f"--compare: {path} not found (a benchmarks.bench_tuning --dir folder?)")
    except (OSError, ValueError, KeyError, TypeError) as err:
        parser.error(f"--compare: {path} unreadable ({type(err).__name__}: {err})")
    raise AssertionError  # parser.error exits


def early_run(config, stop: int) -> dict:
    """The history of the first ``stop`` Adam steps of ``config``'s run (a temporary folder)."""
    from tuning._io import read_checkpoint_payload
    from tuning._run import make_setup, run_adam

    config = config.replace(checkpoint_every=stop)  # the checkpoint at the stop holds it all
    setup = make_setup(config)
    with tempfile.TemporaryDirectory() as tmp:
        run_adam(setup, tmp, progress=True, stop_after=stop)
        return read_checkpoint_payload(tmp)["history"]


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    seeds = int_list(parser, "--seeds", args.seeds)
    table = parse_sets(parser, args.set)
    if args.stop < 1:
        parser.error(f"--stop: must be >= 1, got {args.stop}")
    start_jax()
    import jaxhydro as jh
    from tuning._config import config_from_dict, load_config

    try:
        base = load_config(args.config) if args.config is not None else None
        base = config_from_dict({**table, "axis": args.axis}, base)
    except (OSError, ValueError) as err:
        parser.error(str(err))
    if base.method != "adam":
        parser.error(f"tuning.method: early_curve runs Adam, got {base.method!r}")
    if args.stop >= base.steps:
        parser.error(f"--stop: must be below tuning.steps ({base.steps}), got {args.stop}")
    targets = {}
    if args.compare is not None:
        targets = {s: cmaes_target(parser, args.compare, args.axis, s) for s in seeds}
    # The tuner CLI's persistent compilation cache: a later seed loads the compiled programs.
    jh.io.configure_compilation_cache(enable=True)
    points = [k for k in range(1, args.stop + 1) if base.validates_at(k)]
    head = " | ".join(f"step {k}" for k in points)
    lines = [
        f"# Early learning curve: {args.axis}, the first {args.stop} steps",
        "",
        f"Command: `python -m experiments.early_curve --axis {args.axis} --seeds "
        f"{','.join(map(str, seeds))} --stop {args.stop}"
        + (f" --config {args.config}" if args.config else "")
        + "".join(f" --set '{s}'" for s in args.set)
        + (f" --compare {args.compare}" if args.compare else "")
        + "`. Curve loss on the run's "
        f"{base.val_curve_samples} curve plants (held out); trajectories counted as the tuner "
        "counts them."
        + (
            " Reach: the first curve point at or below the loss of CMA-ES's final point on the "
            "same curve plants "
            f"(`{args.compare}`), as trajectories and the ratio to CMA-ES's."
            if args.compare
            else ""
        ),
        "",
        f"| seed | {head} | max minibatch loss (step) | reach | K, phi, k_p, k_v at the stop |",
        "|---|" + "---|" * len(points) + "---|---|---|",
    ]
    record = {"axis": args.axis, "stop": args.stop, "sets": table, "seeds": {}}
    for seed in seeds:
        config = base.replace(seed=seed)
        t0 = time.perf_counter()
        history = early_run(config, args.stop)
        curve = {r["step"]: r for r in history["validation"] if r["step"] > 0}
        train = history["train"]
        worst = max(train, key=lambda r: r["loss"])
        reach = None
        target = targets.get(seed)
        if target is not None:
            hit = [curve[k] for k in points if curve[k]["loss"] <= target["loss"]]
            reach = hit[0]["trajectories"] if hit else None
        last = train[-1]
        record["seeds"][seed] = {
            "curve": [{"step": k, **curve[k]} for k in points],
            "train_loss": [r["loss"] for r in train],
            "gains_at_stop": {k[5:]: v for k, v in last.items() if k.startswith("gain_")},
            "cmaes": target,
            "reach_trajectories": reach,
            "wall_s": time.perf_counter() - t0,
        }
        if target is None:
            reach_text = "-"
        elif reach is None:
            reach_text = f"not by {last['trajectories']} (CMA-ES {target['loss']:.3g})"
        else:
            ratio = target["trajectories"] / reach
            reach_text = f"{reach} ({ratio:.3g}x; CMA-ES {target['loss']:.3g})"
        gains = ", ".join(f"{last[f'gain_{k}']:.4g}" for k in ("K", "phi", "k_p", "k_v"))
        cells = " | ".join(f"{curve[k]['loss']:.3g}" for k in points)
        lines.append(
            f"| {seed} | {cells} | {worst['loss']:.3g} ({worst['step']}) | {reach_text} | {gains} |"
        )
        print(lines[-1], flush=True)
    emit_table(lines, args.out, record)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Which gain makes a tuning run's bad plants bad: ``python -m experiments.gain_swap``.

    python -m experiments.gain_swap --run DIR [--set NAME=VALUE ...] [--compare DIR ...]
        [--out FILE.md]

Reads a finished tuning run (``python -m tuning.optimize``'s output folder: ``config.json``,
``gains.json``, ``validation.json``), rebuilds its held-out validation plants from its config
(the same seed, so the same plants and tasks), and reruns the plants its verdict found in a
limit cycle (``validation.json``, ``limit_cycle_plants``) over the run's full validation task
(:func:`jaxhydro.run_sweep`, the run's dtype) with:

- the run's tuned gains, and the run's design-rule gains;
- for each ``--set NAME=VALUE``: the tuned gains with that one gain replaced;
- for each ``--compare DIR``: another run's tuned gains, and those gains with each ``--set``
  gain taken from this run (swapped the other way).

Prints a markdown table of the RMS position error of every plant for every gain set (and
writes it to ``--out``, with the unrounded values in the ``.json`` beside it). Example:
``--run runs/bench/tuning2/bucket-3/adam --set L2=4711 --compare
runs/bench/tuning2/bucket-4/adam``.

Exit codes: 0 done; 2 bad arguments, a missing or unreadable run file, or a run without
limit-cycle plants (one line on stderr).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from ._runs import emit_table, read_run_json, run_setup


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m experiments.gain_swap",
        description=__doc__.split("\n\n")[0].replace("``", ""),
    )
    p.add_argument("--run", type=Path, required=True, help="tuning output folder")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="replace one tuned gain (repeatable)",
    )
    p.add_argument("--compare", type=Path, action="append", default=[], help="another run's folder")
    p.add_argument("--out", type=Path, help="also write the table here")
    return p


def _parse_sets(parser, items: list[str], gains: dict) -> dict[str, float]:
    out = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or name not in gains:
            parser.error(
                f"--set: expected NAME=VALUE with NAME one of {sorted(gains)}, got {item!r}"
            )
        try:
            out[name] = float(value)
        except ValueError:
            parser.error(f"--set {name}: not a number: {value!r}")
        if not out[name] > 0:
            parser.error(f"--set {name}: gains must be > 0, got {value}")
    return out


def rms_m(result) -> list[float]:
    """The RMS position error [m] of every sample of a :class:`jaxhydro.SweepResult`."""
    return [float(x) for x in result.metrics.rms_position_error_m]


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    config_dict = read_run_json(parser, args.run, "config.json")
    tuned = read_run_json(parser, args.run, "gains.json")
    validation = read_run_json(parser, args.run, "validation.json")
    sets = _parse_sets(parser, args.set, tuned)
    plants = validation.get("limit_cycle_plants", {}).get("plants", [])
    if not plants:
        parser.error(f"{args.run / 'validation.json'}: no limit-cycle plants to rerun")
    others = {str(d): read_run_json(parser, d, "gains.json") for d in args.compare}

    config, setup = run_setup(parser, args.run, config_dict)
    import jax
    import jax.numpy as jnp

    import jaxhydro as jh

    index = [int(p["index"]) for p in plants]
    scenarios = setup.val.take(jnp.asarray(index))
    variants = {
        "tuned": tuned,
        "design rules": setup.param.gains_dict(setup.param.init(setup.dtype)),
    }
    for name, value in sets.items():
        variants[f"tuned, {name} = {value:g}"] = {**tuned, name: value}
    for folder, gains in others.items():
        variants[f"{folder}"] = gains
        for name in sets:
            variants[f"{folder}, {name} = {tuned[name]:g} (this run's)"] = {
                **gains,
                name: tuned[name],
            }
    lines = [
        f"# Limit-cycle plants of `{args.run}` rerun with other gains",
        "",
        f"{len(index)} plants (validation indices {', '.join(map(str, index))}), "
        f"{config.val_duration_s:g} s, {config.dtype}; RMS position error [mm] and whether "
        "the run is valid (status 0).",
        "",
        "| gains | " + " | ".join(f"plant {i}" for i in index) + " | max | all valid |",
        "|---|" + "---|" * (len(index) + 2),
    ]
    record = {"run": str(args.run), "plants": index}
    for label, values in variants.items():
        gains = jh.control.gains_from_dict(
            {k: v for k, v in values.items() if not isinstance(v, str)}
        )
        gains = jax.tree.map(lambda x: jnp.asarray(x, setup.dtype), gains)
        result = jh.run_sweep(scenarios, gains, setup.model, options=setup.val_options)
        rms = [x * 1e3 for x in rms_m(result)]
        valid = all(int(s) == 0 for s in result.status)
        record[label] = {"gains": values, "rms_position_error_m": rms_m(result), "valid": valid}
        lines.append(
            f"| {label} | "
            + " | ".join(f"{x:.3g}" for x in rms)
            + f" | {max(rms):.3g} | {'yes' if valid else 'no'} |"
        )
    emit_table(lines, args.out, record)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

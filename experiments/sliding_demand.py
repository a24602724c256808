"""How much sliding gain a tuning run's plants ask for: ``python -m experiments.sliding_demand``.

    python -m experiments.sliding_demand --run DIR [--compare DIR ...] [--plants pool|val]
        [--threshold 0.8] [--out FILE.md]

Reads a finished tuning run (``python -m tuning.optimize``'s output folder: ``config.json``,
``gains.json``), rebuilds its training pool or its held-out validation plants from its config
(the same seed, so the same plants and tasks), and sweeps them over the run's full validation
task (:func:`jaxhydro.run_sweep`, the run's dtype) with the run's tuned gains, its design-rule
gains, and each ``--compare`` run's tuned gains, with the metric
:class:`jaxhydro.loop.SlidingGainDemand`: ``D``, the eq. 19 sliding gain each plant's own
closed-loop trajectory asks for (a power mean, p = 8, of the bound along the run). For each
gain set it prints ``K``, how many plants have ``D/K`` above ``--threshold`` and above 1, the
largest ``D/K`` (with that plant's index and RMS error), and the largest RMS error, as a
markdown table (written to ``--out`` as well, with every plant's values in the ``.json``
beside it). The tuner's sliding-demand penalty (``sliding_weight``) acts where ``D/K > 1``.

Exit codes: 0 done; 2 bad arguments or a missing or unreadable run file (one line on stderr).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from ._runs import emit_table, read_run_json, run_setup


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m experiments.sliding_demand",
        description=__doc__.split("\n\n")[0].replace("``", ""),
    )
    p.add_argument("--run", type=Path, required=True, help="tuning output folder")
    p.add_argument("--compare", type=Path, action="append", default=[], help="another run's folder")
    p.add_argument("--plants", choices=("pool", "val"), default="pool", help="which plants")
    p.add_argument("--threshold", type=float, default=0.8, help="D/K counted above this")
    p.add_argument("--out", type=Path, help="also write the table here")
    return p


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not args.threshold > 0:
        parser.error(f"--threshold: must be > 0, got {args.threshold!r}")
    config_dict = read_run_json(parser, args.run, "config.json")
    tuned = read_run_json(parser, args.run, "gains.json")
    others = {str(d): read_run_json(parser, d, "gains.json") for d in args.compare}
    config, setup = run_setup(parser, args.run, config_dict)
    import jax
    import jax.numpy as jnp
    import numpy as np

    import jaxhydro as jh

    scenarios = setup.pool if args.plants == "pool" else setup.val
    metric = jh.loop.SlidingGainDemand(jh.NominalModel.from_plant(setup.nominal))
    variants = {
        "tuned": tuned,
        "design rules": setup.param.gains_dict(setup.param.init(setup.dtype)),
        **others,
    }
    lines = [
        f"# Sliding demand of `{args.run}`'s {args.plants} plants",
        "",
        f"{scenarios.size} plants ({'training pool' if args.plants == 'pool' else 'held out'}),"
        f" {config.val_duration_s:g} s, {config.dtype}; D: the eq. 19 gain each plant's own "
        "trajectory asks for (jaxhydro.loop.SlidingGainDemand, power mean p = 8).",
        "",
        f"| gains | K [N/s] | D/K > {args.threshold:g} | D/K > 1 | max D/K (plant, RMS [mm]) "
        "| max RMS [mm] | all valid |",
        "|---|---|---|---|---|---|---|",
    ]
    record = {"run": str(args.run), "plants": args.plants, "threshold": args.threshold}
    for label, values in variants.items():
        gains = jh.control.gains_from_dict(
            {k: v for k, v in values.items() if not isinstance(v, str)}
        )
        gains = jax.tree.map(lambda x: jnp.asarray(x, setup.dtype), gains)
        result = jh.run_sweep(
            scenarios, gains, setup.model, options=setup.val_options, metrics=(metric,)
        )
        demand = np.asarray(result.extra_metrics["sliding_gain_demand_N_s"], float)
        rms = np.asarray(result.metrics.rms_position_error_m, float)
        k = float(values["K"])
        q = demand / k
        worst = int(np.argmax(q))
        valid = bool(np.all(np.asarray(result.status) == 0))
        record[label] = {
            "gains": values,
            "sliding_gain_demand_N_s": demand.tolist(),
            "rms_position_error_m": rms.tolist(),
            "valid": valid,
        }
        lines.append(
            f"| {label} | {k:.4g} | {int(np.sum(q > args.threshold))} | {int(np.sum(q > 1))} "
            f"| {q[worst]:.3g} ({worst}, {rms[worst] * 1e3:.3g}) | {rms.max() * 1e3:.3g} "
            f"| {'yes' if valid else 'no'} |"
        )
    emit_table(lines, args.out, record)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

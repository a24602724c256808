"""Held-out plants that fail along a tuning run's way: ``python -m experiments.curve_failures``.

    python -m experiments.curve_failures --run DIR [--steps 12,15] [--reference STEP]
        [--plants 0,17] [--out FILE.md]

Reads a finished Adam run (``python -m tuning.optimize``'s output folder: ``config.json`` and
``history.json``, whose training records hold the gains after every step), rebuilds its
held-out validation plants from its config (the same seed: the same plants and tasks), and
sweeps the learning curve's plants (the first ``val_curve_samples``) over the run's full
validation task (:func:`jaxhydro.run_sweep`, the run's dtype) with the gains of each
``--steps`` step (default: every curve point with failed plants). For the plants that fail
(status not 0; or the ``--plants`` given) it reports:

- each plant's status and its ratios to the nominal axis of the uncertain quantities
  (mass, valve flow gain, bulk modulus, leakage, viscous friction) and its initial chamber
  pressures;
- a gain swap at the first of the steps: the plants rerun with that step's gains and one gain
  taken from the ``--reference`` step (default: the last curve point before it where no plant
  failed), and with every gain but one taken from it: which gain makes them fail;
- the smallest damping ratio of the linearised closed loop
  (:func:`jaxhydro.control.linearised_loop_matrix`) at each plant's own mass, valve gain, bulk
  modulus and viscous friction, and at the stability barrier's heavy and light corners
  (:class:`tuning._objective.StabilityBarrier`), for the reference step's gains and each
  step's.

Prints markdown tables (and writes them to ``--out``, with the values in the ``.json`` beside
it). Example: ``--run runs/bench/base/boom-0/adam --steps 12,15``.

Exit codes: 0 done; 2 bad arguments, a missing or unreadable run file, a step the run does not
have, or no failing plant to report (one line on stderr).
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

RATIOS = ("mass", "valve_flow_gain", "bulk_modulus", "leakage", "viscous_friction")


def build_parser() -> argparse.ArgumentParser:
    p = adam_run_parser(
        "python -m experiments.curve_failures",
        __doc__,
        "comma-separated training steps (default: failing curve points)",
    )
    p.add_argument("--reference", type=int, help="step whose gains the swap takes")
    p.add_argument("--plants", help="comma-separated curve-plant indices (default: the failing)")
    p.add_argument("--out", type=Path, help="also write the tables here")
    return p


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    config_dict, history = read_adam_run(parser, args.run)
    curve = history.get("validation", [])
    steps = int_list(parser, "--steps", args.steps)
    if steps is None:
        steps = [r["step"] for r in curve if r.get("failed", 0) > 0 and r["step"] > 0]
        if not steps:
            parser.error(f"{args.run}: no curve point with failed plants (give --steps)")
    reference = args.reference
    if reference is None:
        clean = [r["step"] for r in curve if r["step"] < steps[0] and r.get("failed", 0) == 0]
        reference = max(clean) if clean else 0
    for s in [*steps, reference]:
        if s > 0 and step_gains(history, s) is None:
            parser.error(f"--steps/--reference: the run has no training step {s}")
    chosen = int_list(parser, "--plants", args.plants)

    config, setup = run_setup(parser, args.run, config_dict)
    import jax
    import jax.numpy as jnp
    import numpy as np

    import jaxhydro
    import jaxhydro as jh
    from jaxhydro.loop._closed_loop import status_message
    from tuning._objective import make_barrier
    from tuning._run import curve_size

    n = curve_size(setup)
    if chosen is not None and max(chosen) >= n:
        parser.error(f"--plants: the curve has plants 0-{n - 1}, got {max(chosen)}")
    design = setup.param.gains_dict(setup.param.init(setup.dtype))

    def gains_of(step):
        return design if step == 0 else step_gains(history, step)

    def sweep(scenarios, values):
        gains = jh.control.gains_from_dict(
            {k: v for k, v in values.items() if not isinstance(v, str)}
        )
        gains = jax.tree.map(lambda x: jnp.asarray(x, setup.dtype), gains)
        result = jh.run_sweep(scenarios, gains, setup.model, options=setup.val_options)
        return np.asarray(result.status), np.asarray(result.metrics.rms_position_error_m)

    curve_plants = setup.val.take(slice(0, n))
    failing: dict[int, list[int]] = {}
    status_at: dict[int, np.ndarray] = {}
    for s in steps:
        status, _ = sweep(curve_plants, gains_of(s))
        status_at[s] = status
        failing[s] = [int(i) for i in np.nonzero(status != 0)[0]]
    index = chosen if chosen is not None else sorted({i for v in failing.values() for i in v})
    if not index:
        parser.error(f"{args.run}: no curve plant fails at steps {steps} (give --plants)")
    picked = setup.val.take(jnp.asarray(index))
    nominal = setup.nominal

    def ratio(i, name):
        return float(getattr(picked.plant, name)[i]) / float(getattr(nominal, name))

    plants = []
    for k, i in enumerate(index):
        plants.append(
            {
                "index": i,
                **{name: ratio(k, name) for name in RATIOS if float(getattr(nominal, name))},
                "initial_pressures_MPa": [float(p[k]) / 1e6 for p in picked.initial_pressures],
                "status": {str(s): status_message(int(status_at[s][i])) for s in steps},
            }
        )

    # Gain swap at the first step: which gain, taken from the reference, restores the plants.
    first, ref = gains_of(steps[0]), gains_of(reference)
    variants = {f"step {steps[0]}": first, f"step {reference} (reference)": ref}
    for name in ref:
        if ref[name] != first[name]:
            variants[f"step {steps[0]}, {name} of step {reference}"] = {**first, name: ref[name]}
            variants[f"step {reference}, {name} of step {steps[0]}"] = {**ref, name: first[name]}
    swap = {}
    for label, values in variants.items():
        status, rms = sweep(picked, values)
        swap[label] = {
            "failed": [int(i) for i, s in zip(index, status, strict=True) if s != 0],
            "rms_position_error_m": [float(x) for x in rms],
        }

    # Linear damping at each plant's own ratios and at the barrier's corners.
    barrier = make_barrier(
        nominal,
        setup.uncertainty,
        config.train_options(),
        modal_scale=1.0,
        light_modal_scale=1.0,
    )
    linear_args = dict(
        mass=barrier.mass,
        viscous_friction=barrier.viscous_friction,
        hydraulic_stiffness=barrier.hydraulic_stiffness,
    )
    damping = {}
    for s in [reference, *steps]:
        g = jh.control.gains_from_dict(gains_of(s))
        row = {
            "heavy corner": float(barrier.modal_damping(g, "heavy")),
            "light corner": float(barrier.modal_damping(g, "light")),
        }
        for k, i in enumerate(index):
            jac = jaxhydro.control.linearised_loop_matrix(
                g,
                **linear_args,
                mass_ratio=ratio(k, "mass"),
                valve_ratio=ratio(k, "valve_flow_gain"),
                bulk_ratio=ratio(k, "bulk_modulus"),
                viscous_ratio=ratio(k, "viscous_friction"),
            )
            row[f"plant {i}"] = float(jaxhydro.control.modal_damping(jac))
        damping[str(s)] = row

    cols = [name for name in RATIOS if name in plants[0]]
    lines = [
        f"# Curve plants of `{args.run}` that fail along the run",
        "",
        f"{n} curve plants, {config.val_duration_s:g} s, {config.dtype}; failing at steps "
        + ", ".join(f"{s}: {failing[s] or 'none'}" for s in steps)
        + ".",
        "",
        "| plant | " + " | ".join(f"{c} [x nominal]" for c in cols) + " | p0 [MPa] | status |",
        "|---|" + "---|" * (len(cols) + 2),
    ]
    for p in plants:
        status = "; ".join(f"step {s}: {m or 'ok'}" for s, m in p["status"].items())
        p0 = ", ".join(f"{x:.2f}" for x in p["initial_pressures_MPa"])
        lines.append(
            f"| {p['index']} | " + " | ".join(f"{p[c]:.3f}" for c in cols) + f" | {p0} | {status} |"
        )
    lines += [
        "",
        f"Gain swap between steps {steps[0]} and {reference}: the plants that fail, and their RMS "
        "position error [mm].",
        "",
        "| gains | failing | " + " | ".join(f"plant {i}" for i in index) + " |",
        "|---|---|" + "---|" * len(index),
    ]
    for label, v in swap.items():
        rms = " | ".join(f"{x * 1e3:.3g}" for x in v["rms_position_error_m"])
        lines.append(f"| {label} | {v['failed'] or 'none'} | {rms} |")
    keys = list(next(iter(damping.values())))
    lines += [
        "",
        "Smallest damping ratio of the linearised loop, by step.",
        "",
        "| step | " + " | ".join(keys) + " |",
        "|---|" + "---|" * len(keys),
    ]
    for s, row in damping.items():
        lines.append(f"| {s} | " + " | ".join(f"{row[k]:.4f}" for k in keys) + " |")
    emit_table(
        lines,
        args.out,
        {
            "run": str(args.run),
            "steps": steps,
            "reference": reference,
            "failing": {str(s): v for s, v in failing.items()},
            "plants": plants,
            "swap": swap,
            "damping": damping,
        },
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

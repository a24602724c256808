"""Modal damping of tuned gains at the box's weak corner: ``python -m experiments.modal_damping``.

    python -m experiments.modal_damping --dir DIR [--out FILE.md]

For every tuning run under ``DIR`` (``bench_tuning``'s layout: ``DIR/<axis>-<seed>/<method>/``
with ``config.json``, ``gains.json`` and ``validation.json``), and for each axis's design-rule
gains, computes the smallest damping ratio ``zeta_M`` of the linearised closed loop
(:func:`jaxhydro.control.linearised_loop_matrix`, :func:`jaxhydro.control.modal_damping`) at the
run's uncertainty box's heavy, fast-valve, soft-oil, low-friction corner (the corner of the
stability barrier's modal margin, :class:`tuning._objective.StabilityBarrier`), that mode's
frequency, and puts them beside the run's held-out result: CVaR90 and max of the RMS position
error and the number of limit-cycle plants (max > 5x CVaR90). Prints a markdown table (and
writes it to ``--out``, with the values in the ``.json`` beside it).

Exit codes: 0 done; 2 bad arguments or no run folders under ``DIR`` (one line on stderr).
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

from ._runs import emit_table

METHODS = ("adam", "cmaes")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m experiments.modal_damping",
        description=__doc__.split("\n\n")[0].replace("``", ""),
    )
    p.add_argument("--dir", type=Path, required=True, help="bench_tuning's run folder")
    p.add_argument("--out", type=Path, help="also write the table here")
    return p


def runs_in(folder: Path) -> list[tuple[str, int, str, Path]]:
    """``(axis, seed, method, path)`` of every finished run under ``folder``, sorted."""
    out = []
    for sub in sorted(folder.glob("*-*")):
        axis, _, seed = sub.name.rpartition("-")
        if not seed.isdigit():
            continue
        for method in METHODS:
            run = sub / method
            if all((run / f).is_file() for f in ("config.json", "gains.json", "validation.json")):
                out.append((axis, int(seed), method, run))
    return sorted(out, key=lambda r: (r[0], r[2], r[1]))


def corner_damping(barrier, gains) -> tuple[float, float]:
    """``(zeta_M, frequency [Hz])`` of the weakest mode at the barrier's corner."""
    import numpy as np

    s = np.linalg.eigvals(np.asarray(barrier.corner_matrix(gains)))
    i = int(np.argmin(-s.real / np.abs(s)))
    return float(-s[i].real / abs(s[i])), float(abs(s[i]) / (2 * math.pi))


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    runs = runs_in(args.dir)
    if not runs:
        parser.error(f"--dir {args.dir}: no <axis>-<seed>/<method>/ run folders with results")
    import jax

    jax.config.update("jax_enable_x64", True)
    import jaxhydro as jh
    from tuning._config import config_from_dict
    from tuning._objective import make_barrier

    rows, barriers = [], {}
    for axis, seed, method, run in runs:
        stored = json.loads((run / "config.json").read_text())
        config = config_from_dict({k: v for k, v in stored.items() if v is not None})
        nominal = jh.load_axis(config.axis)
        barrier = make_barrier(nominal, config.uncertainty_model(), config.train_options())
        barriers.setdefault(axis, (barrier, jh.design_gains(nominal)))
        gains = json.loads((run / "gains.json").read_text())
        gains = jh.control.gains_from_dict(
            {k: v for k, v in gains.items() if not isinstance(v, str)}
        )
        zeta, freq = corner_damping(barrier, gains)
        val = json.loads((run / "validation.json").read_text())
        after = val["after"]["rms_position_error_m"]
        cycles = val.get("limit_cycle_plants", {}).get("count", 0)
        rows.append(
            dict(
                axis=axis,
                seed=seed,
                method=method,
                zeta_m=zeta,
                frequency_hz=freq,
                cvar90_m=after["cvar90"],
                max_m=after["max"],
                limit_cycle_plants=cycles,
            )
        )
    b0 = next(iter(barriers.values()))[0]
    lines = [
        f"# Modal damping at the box's weak corner, runs in `{args.dir}`",
        "",
        "zeta_M: smallest damping ratio of the linearised closed loop (jaxhydro.blocks."
        "linearised_loop_matrix) at the uncertainty box's corner: mass x"
        f"{b0.mass_max / b0.mass:g}, valve flow gain x{b0.valve_max:g}, bulk modulus "
        f"x{b0.bulk_min:g}, viscous friction x{b0.viscous_min:g}; f: that mode's frequency. "
        "Held-out results from each run's validation.json (limit cycle: max > 5x CVaR90).",
        "",
        "| axis | gains | zeta_M | f [Hz] | CVaR90 [mm] | max [mm] | limit-cycle plants |",
        "|---|---|---|---|---|---|---|",
    ]
    for axis, (barrier, design) in barriers.items():
        zeta, freq = corner_damping(barrier, design)
        lines.append(f"| {axis} | design rules | {zeta:.3f} | {freq:.1f} | | | |")
        rows.append(dict(axis=axis, method="design", zeta_m=zeta, frequency_hz=freq))
        for r in (r for r in rows if r["axis"] == axis and r["method"] != "design"):
            lines.append(
                f"| {axis} | {r['method']} seed {r['seed']} | {r['zeta_m']:.3f} | "
                f"{r['frequency_hz']:.1f} | {r['cvar90_m'] * 1e3:.3g} | {r['max_m'] * 1e3:.3g} | "
                f"{r['limit_cycle_plants']} |"
            )
    emit_table(lines, args.out, {"dir": str(args.dir), "rows": rows})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

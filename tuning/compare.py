"""Gradient descent against CMA-ES at equal budget: ``python -m tuning.compare``.

    python -m tuning.optimize --axis bucket --config tuning/configs/compare.toml \\
        --out runs/compare/bucket-adam
    python -m tuning.optimize --axis bucket --config tuning/configs/compare.toml \\
        --method cmaes --out runs/compare/bucket-cmaes
    python -m tuning.compare --adam runs/compare/bucket-adam --cmaes runs/compare/bucket-cmaes

Both runs minimise the same loss on minibatches of the same training pool and are validated
on the same held-out plants; the budget is counted in simulated training trajectories. The
comparison counts every simulated trajectory of both methods (training minibatches or
candidates), reports both final results side by side
and the number of trajectories Adam needed
to first reach (at a validation) the validation loss CMA-ES ended with: the ratio of the
CMA-ES budget to that number measures what the gradient is worth. The Adam count is
rounded up to a validation point (the curve's steps: ``val_steps``), so the ratio is a lower
bound. The learning curves (and so the trajectories to reach) are on the first
``val_curve_samples`` validation plants, the same plants for both runs; the final results in
the table are on the whole validation set (``validation.json``). Writes
``comparison.md``/``.json``/``.png`` (validation CVaR90 against trajectories and against wall
time; default: in the Adam run's folder) and prints the table.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from ._config import flat_fields
from ._io import atomic_write_text
from ._validate import trajectories_to_reach, validation_record

# The settings both runs must share (field names: config.json's groups merged).
SHARED_FIELDS = (
    "axis",
    "seed",
    "samples_train",
    "samples_val",
    "val_curve_samples",
    "train_duration_s",
    "loss",
    "dtype",
)
# The table's rows: label, key of a validation record, format, scale.
ROWS = (
    ("validation loss", "loss", "{:.4g}", 1.0),
    ("RMS position error CVaR90 [mm]", "rms_position_cvar90_m", "{:.4g}", 1e3),
    ("RMS position error p95 [mm]", "rms_position_p95_m", "{:.4g}", 1e3),
    ("RMS position error mean [mm]", "rms_position_mean_m", "{:.4g}", 1e3),
    ("saturated share mean", "saturation_mean", "{:.3g}", 1.0),
    ("control TV p95 [V]", "control_tv_p95_V", "{:.4g}", 1.0),
    ("failed samples", "failed", "{}", 1),
)


def _previous_point(run: dict, reached: int) -> str:
    """The curve point before the one at ``reached`` trajectories (how coarse the count is)."""
    points = [r["trajectories"] for r in run["history"]["validation"]]
    before = [t for t in points if t < reached]
    return f"{before[-1]} trajectories" if before else "the start"


def _load(folder: Path) -> dict:
    """A run folder's history, validation and config (its fields by name, groups merged: a
    run saved before the groups, with a flat config.json, reads the same)."""
    out = {}
    for name in ("history", "validation", "config"):
        path = folder / f"{name}.json"
        if not path.exists():
            raise ValueError(f"{path}: missing (run python -m tuning.optimize first)")
        out[name] = json.loads(path.read_text())
    out["config"] = flat_fields(out["config"])
    return out


def _final_record(run: dict, which: str = "after") -> dict:
    """A validation-history-like record of the whole-set summary in ``validation.json``."""
    summary = run["validation"][which]
    record = validation_record(0, 0, summary)
    if which == "after":
        record["trajectories"] = run["history"]["validation"][-1]["trajectories"]
    return record


def compare(adam_dir: Path, cmaes_dir: Path) -> tuple[str, dict]:
    """The comparison of the Adam run in ``adam_dir`` with the CMA-ES run in ``cmaes_dir``:
    ``(markdown, result)`` (module docstring). Raises ``ValueError`` for a missing file or
    runs that differ in a setting of :data:`SHARED_FIELDS`."""
    adam, cma = _load(adam_dir), _load(cmaes_dir)
    for k in SHARED_FIELDS:
        if adam["config"].get(k) != cma["config"].get(k):
            raise ValueError(
                f"the runs differ in {k!r}: {adam['config'].get(k)} vs {cma['config'].get(k)}"
            )
    result = _result(adam, cma)
    finals = (_final_record(adam, "before"), _final_record(adam), _final_record(cma))
    return "\n".join(_lines(adam, cma, result, finals)), result


def _result(adam: dict, cma: dict) -> dict:
    """The comparison's numbers (``comparison.json``)."""
    # Trajectories to reach CMA-ES's final point: on the learning curves (the same plants).
    cma_curve = cma["history"]["validation"][-1]
    cma_budget = cma_curve["trajectories"]
    reached = trajectories_to_reach(adam["history"], cma_curve["loss"])
    reached_cvar = trajectories_to_reach(
        adam["history"], cma_curve["rms_position_cvar90_m"], "rms_position_cvar90_m"
    )
    # The final results: the whole validation set.
    adam_final, cma_final = _final_record(adam), _final_record(cma)
    return {
        "axis": adam["config"]["axis"],
        "cmaes_final_validation_loss": cma_final["loss"],
        "cmaes_trajectories": cma_budget,
        "adam_final_validation_loss": adam_final["loss"],
        "adam_trajectories": adam_final["trajectories"],
        "adam_trajectories_to_reach_cmaes_final": reached,
        "trajectory_ratio": (cma_budget / reached) if reached else None,
        "adam_trajectories_to_reach_cmaes_final_cvar90": reached_cvar,
        "trajectory_ratio_cvar90": (cma_budget / reached_cvar) if reached_cvar else None,
        "adam_final_cvar90_m": adam_final["rms_position_cvar90_m"],
        "cmaes_final_cvar90_m": cma_final["rms_position_cvar90_m"],
        "curve_samples": cma_curve.get("samples", adam["config"]["samples_val"]),
        "cmaes_curve_final_loss": cma_curve["loss"],
        "cmaes_curve_final_cvar90_m": cma_curve["rms_position_cvar90_m"],
        "adam_wall_s": adam["history"]["validation"][-1].get("wall_s"),
        "cmaes_wall_s": cma_curve.get("wall_s"),
    }


def _lines(adam: dict, cma: dict, result: dict, finals: tuple) -> list[str]:
    """The markdown of the comparison: the table of ``finals`` (design-rule gains, Adam,
    CMA-ES on the whole validation set), the trajectories to reach and the curves."""
    design, adam_final, cma_final = finals
    curve_n, cma_budget = result["curve_samples"], result["cmaes_trajectories"]
    lines = [
        f"# Adam (gradients through the simulation) vs CMA-ES: {result['axis']} axis",
        "",
        f"Same loss, training pool (seed {adam['config']['seed']}), "
        f"{adam['config']['samples_val']} held-out validation plants, "
        f"{adam['config']['val_duration_s']:g} s validation task; budgets in simulated "
        f"{adam['config']['train_duration_s']:g} s training trajectories. The table: the "
        f"whole validation set; the learning curves and the trajectories to reach: its first "
        f"{curve_n} plants.",
        "",
        "| | design-rule gains | Adam | CMA-ES |",
        "|---|---|---|---|",
        f"| simulated trajectories (all) | 0 | {adam_final['trajectories']} | {cma_budget} |",
    ]
    for label, key, fmt, scale in ROWS:

        def f(rec, key=key, fmt=fmt, scale=scale):
            v = rec.get(key)
            return "n/a" if v is None else fmt.format(v * scale if scale != 1 else v)

        lines.append(f"| {label} | {f(design)} | {f(adam_final)} | {f(cma_final)} |")
    lines += ["", *_reach_lines(adam, result)]
    lines += [
        "",
        f"Learning curves ({curve_n} validation plants; trajectories: loss):",
        "",
        "- Adam: "
        + ", ".join(f"{r['trajectories']}: {r['loss']:.4g}" for r in adam["history"]["validation"]),
        "- CMA-ES: "
        + ", ".join(f"{r['trajectories']}: {r['loss']:.4g}" for r in cma["history"]["validation"]),
        "",
    ]
    return lines


def _reach_lines(adam: dict, result: dict) -> list[str]:
    """How many trajectories Adam needed to reach CMA-ES's final loss and CVaR90."""
    reached = result["adam_trajectories_to_reach_cmaes_final"]
    reached_cvar = result["adam_trajectories_to_reach_cmaes_final_cvar90"]
    cma_budget, curve_n = result["cmaes_trajectories"], result["curve_samples"]
    cma_loss, cma_cvar = result["cmaes_curve_final_loss"], result["cmaes_curve_final_cvar90_m"]
    lines = []
    if reached:
        lines.append(
            f"Adam first reached CMA-ES's final validation loss ({cma_loss:.4g} on "
            f"the curve's {curve_n} plants) after "
            f"**{reached}** trajectories (at a validation point), against CMA-ES's {cma_budget}: "
            f"**{cma_budget / reached:.1f}x fewer** simulated trajectories (a lower bound: "
            f"the previous validation point was at {_previous_point(adam, reached)})."
        )
    else:
        lines.append(
            f"Adam did not reach CMA-ES's final validation loss ({cma_loss:.4g}) within its budget."
        )
    if reached_cvar:
        lines.append(
            f"\nOn the headline metric, Adam first reached CMA-ES's final validation CVaR90 "
            f"({cma_cvar * 1e3:.4g} mm) after **{reached_cvar}** "
            f"trajectories: **{cma_budget / reached_cvar:.1f}x fewer**."
        )
    else:
        lines.append(
            f"\nAdam did not reach CMA-ES's final validation CVaR90 "
            f"({cma_cvar * 1e3:.4g} mm) within its budget."
        )
    return lines


def plot_comparison(runs: dict, path: Path, title: str | None = None) -> Path:
    """Validation CVaR90 of the RMS position error against trajectories (all counted) and
    against the optimiser's wall time (validations excluded), one line per run folder."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ._io import atomic_write_bytes

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for label, folder in runs.items():
        hist = json.loads((Path(folder) / "history.json").read_text())["validation"]
        cvar = [r["rms_position_cvar90_m"] * 1e3 for r in hist]
        axes[0].semilogy([r["trajectories"] for r in hist], cvar, "o-", label=label)
        axes[1].semilogy([r.get("wall_s", 0.0) for r in hist], cvar, "o-", label=label)
    axes[0].set_xlabel("simulated training trajectories")
    axes[1].set_xlabel("optimiser wall time [s] (validations excluded)")
    for a in axes:
        a.set_ylabel("validation CVaR90 RMS error [mm]")
        a.grid(True, which="both", alpha=0.3)
        a.legend()
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())
    return path


def main(argv=None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m tuning.compare",
        description=__doc__.split("\n")[0].replace("``", ""),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--adam", type=Path, required=True, help="output folder of the Adam run")
    p.add_argument("--cmaes", type=Path, required=True, help="output folder of the CMA-ES run")
    p.add_argument("--out", type=Path, help="markdown file (default <adam>/comparison.md)")
    args = p.parse_args(argv)
    try:
        text, result = compare(args.adam, args.cmaes)
    except ValueError as err:
        p.error(str(err))
    out = args.out if args.out is not None else args.adam / "comparison.md"
    atomic_write_text(out, text)
    plot_comparison({"Adam": args.adam, "CMA-ES": args.cmaes}, out.with_suffix(".png"))
    atomic_write_text(out.with_suffix(".json"), json.dumps(result, indent=2) + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

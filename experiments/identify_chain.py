"""Logs -> model -> robust gains, end to end: ``python -m experiments.identify_chain``.

    python -m experiments.identify_chain [--out runs/identify_chain] [--steps 120]
        [--samples-val 4096] [--eval-seeds 64] [--duration 20] [--seed 0] [--table FILE]
        [--overwrite]

What a user with a machine that is not the shipped nominal would do, and what it is worth:

1. **The machine**: the bucket with the parameters of ``TRUE_FACTORS`` (a worn valve, soft
   oil, more Coulomb and less viscous friction, a heavier payload), unknown to the user.
2. **A log**: ``jh.estimation.simulate_log`` of 20 s of chirp + PRBS excitation (0.05 MPa pressure
   noise, 10 um quantisation), written as ``log.csv``.
3. **Three commands**, run here as subprocesses exactly as a user types them:
   ``python -m experiments.identify --axis bucket --log log.csv`` (fitted axis and
   uncertainty box), ``python -m tuning.optimize --axis-file fitted.toml --config
   uncertainty.toml`` (tuned on the identified model) and, for comparison, the default
   ``python -m tuning.optimize --axis bucket`` (tuned on the wrong, shipped nominal model).
4. **Tracking on the true machine** of four controllers, each with the nominal model it was
   designed for: tuned on the identified model, tuned on the nominal model, and the design-
   rule gains of each model. The paper's 20 s task, ``--eval-seeds`` pressure-noise seeds,
   the library's default integrator; RMS position error mean, p95 and max over the seeds.

Writes ``report.md`` (the table, the identified parameters against the truth, the tuners'
verdicts) and ``tracking.png`` into ``--out``; ``--table FILE`` writes the report there too
(e.g. ``benchmarks/results/identify_chain.md``). An existing ``--out`` is refused without
``--overwrite``.
"""

from __future__ import annotations

import argparse
import json
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path

# The machine the user has (factors on the shipped bucket's values), as in notebook 05.
TRUE_FACTORS = {
    "valve_flow_gain": 0.75,
    "bulk_modulus": 0.8,
    "coulomb_friction": 1.3,
    "viscous_friction": 0.7,
    "external_load": 1.2,
    "mass": 1.3,
}


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m experiments.identify_chain",
        description="Logs -> identified model -> robust gains, against gains tuned on the "
        "shipped nominal model, tracked on the true machine.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--out", type=Path, default=Path("runs/identify_chain"))
    p.add_argument("--steps", type=int, default=120, help="tuner steps (both tuning runs)")
    p.add_argument("--samples-val", type=int, default=4096, help="tuner validation plants")
    p.add_argument("--eval-seeds", type=int, default=64, help="noise seeds on the true plant")
    p.add_argument("--duration", type=float, default=20.0, help="excitation log length [s]")
    p.add_argument("--seed", type=int, default=0, help="log noise and tuner seed")
    p.add_argument("--table", type=Path, default=None, help="also write the report here")
    p.add_argument("--overwrite", action="store_true", help="replace an earlier --out")
    return p


def _command(args_list: list[str], log_path: Path) -> tuple[int, float]:
    """Run one user command (``python -m ...``), its output into ``log_path``."""
    t = time.perf_counter()
    with open(log_path, "w") as f:
        proc = subprocess.run(
            [sys.executable, "-m", *args_list], stdout=f, stderr=subprocess.STDOUT, check=False
        )
    return proc.returncode, time.perf_counter() - t


def main(argv: list[str] | None = None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)  # user errors: one line, exit 2 (parser.error)
    for name in ("steps", "samples_val", "eval_seeds"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')}: must be >= 1, got {getattr(args, name)}")
    if not 0 < args.duration <= 600:
        parser.error(f"--duration: must lie in (0, 600] s, got {args.duration:g}")
    from jaxhydro.io._files import OutputDir

    command = "python -m experiments.identify_chain " + shlex.join(
        sys.argv[1:] if argv is None else argv
    )
    try:  # checked before any work; the outputs are staged and moved into place as one set
        target = OutputDir(args.out, command, overwrite=args.overwrite)
    except ValueError as err:
        parser.error(str(err))
    with target:
        code = _chain(args, target.staging, args.out, command)
        if code == 0:
            target.commit()
        else:
            target.discard()
    return code


def _chain(args, out: Path, final: Path, command: str) -> int:
    """Run the chain with outputs in ``out`` (the staging directory of ``final``)."""
    import equinox as eqx
    import jax
    import numpy as np

    import jaxhydro as jh

    jax.config.update("jax_enable_x64", True)
    nominal = jh.load_axis("bucket")
    true_plant = eqx.tree_at(
        lambda p: [getattr(p, k) for k in TRUE_FACTORS],
        nominal,
        [getattr(nominal, k) * f for k, f in TRUE_FACTORS.items()],
    )
    # 2. the log
    dt = 0.002
    _, u = jh.estimation.excitation_signal("chirp+prbs", args.duration, dt, amplitude=2.0, f1=6.0)
    noise = jh.estimation.SensorNoise()
    log = jh.estimation.simulate_log(true_plant, u, dt, key=jax.random.key(args.seed), noise=noise)
    jh.io.write_log_csv(out / "log.csv", log)

    # 3. the user's three commands
    size = ["--steps", str(args.steps), "--samples-val", str(args.samples_val)]
    size += ["--seed", str(args.seed), "--no-progress", "--overwrite"]
    ident = out / "identify"
    commands = {
        "identify": ["experiments.identify", "--axis", "bucket", "--log", str(out / "log.csv")]
        + ["--out", str(ident), "--overwrite"],
        "tune identified": ["tuning.optimize", "--axis-file", str(ident / "fitted.toml")]
        + ["--config", str(ident / "uncertainty.toml"), "--out", str(out / "tune-identified")]
        + size,
        "tune nominal": ["tuning.optimize", "--axis", "bucket"]
        + ["--out", str(out / "tune-nominal")]
        + size,
    }
    ran = {}
    for name, cmd in commands.items():
        code, wall = _command(cmd, out / f"{name.replace(' ', '_')}.log")
        shown = "python -m " + shlex.join(cmd).replace(str(out), str(final))
        ran[name] = {"command": shown, "exit": code, "wall_s": wall}
        print(f"{name}: exit {code}, {wall:.0f} s", flush=True)
        if code not in (0, 3):  # 3: tuned gains not better everywhere (reported, not an error)
            log = out / f"{name.replace(' ', '_')}.log"
            print(f"error: {name} failed (exit {code}): {log.read_text()[-2000:]}", file=sys.stderr)
            return 1

    # 4. tracking on the true machine
    identified = jh.load_axis(ident / "fitted.toml")
    estimate = json.loads((ident / "estimate.json").read_text())
    controllers = {
        "tuned on the identified model": (
            jh.load_gains(out / "tune-identified" / "gains.json"),
            identified,
        ),
        "tuned on the nominal model": (jh.load_gains(out / "tune-nominal" / "gains.json"), nominal),
        "design rules, identified model": (jh.design_gains(identified), identified),
        "design rules, nominal model": (jh.design_gains(nominal), nominal),
    }
    options = jh.SimulationOptions()
    keys = jax.random.split(jax.random.key(args.seed + 7), args.eval_seeds)

    def track(gains, model_plant, key):
        return jh.simulate(
            true_plant,
            gains,
            jh.NominalModel.from_plant(model_plant),
            options=options,
            noise_key=key,
            save_trajectory=False,
        )

    rows, trajectories = {}, {}
    for name, (gains, model_plant) in controllers.items():
        res = jax.jit(jax.vmap(track, in_axes=(None, None, 0)))(gains, model_plant, keys)
        rms = np.asarray(res.metrics.rms_position_error_m)
        ok = np.asarray(res.status) == jh.RESULTS.ok
        rows[name] = {
            "mean": float(np.mean(rms[ok])) if ok.any() else float("nan"),
            "p95": float(np.percentile(rms[ok], 95)) if ok.any() else float("nan"),
            "max": float(np.max(rms[ok])) if ok.any() else float("nan"),
            "failed": int(np.sum(~ok)),
        }
        one = jh.simulate(
            true_plant,
            gains,
            jh.NominalModel.from_plant(model_plant),
            options=options,
            noise_key=keys[0],
        )
        trajectories[name] = one.trajectory

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 3.8))
    for name, tr in trajectories.items():
        err = (np.asarray(tr.position) - np.asarray(tr.reference)) * 1e3
        ax.plot(np.asarray(tr.t), err, lw=0.8, label=name)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("position error [mm]")
    ax.set_title("true machine: gains from the identified vs the shipped nominal model")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "tracking.png", dpi=110)
    plt.close(fig)

    verdicts = {}
    for name in ("tune identified", "tune nominal"):
        folder = out / name.replace(" ", "-")
        v = json.loads((folder / "validation.json").read_text())
        verdicts[name] = {
            "improved": v["improved"],
            "cvar90_before_mm": v["before"]["rms_position_error_m"]["cvar90"] * 1e3,
            "cvar90_after_mm": v["after"]["rms_position_error_m"]["cvar90"] * 1e3,
        }
    text = _report(args, command, true_plant, nominal, estimate, ran, rows, verdicts)
    (out / "report.md").write_text(text)
    if args.table is not None:  # the report and its figure beside it
        args.table.parent.mkdir(parents=True, exist_ok=True)
        figure = args.table.with_suffix(".png")
        shutil.copyfile(out / "tracking.png", figure)
        args.table.write_text(text.replace("(tracking.png)", f"({figure.name})"))
    print(text)
    return 0


def _report(args, cmd, true_plant, nominal, estimate, ran, rows, verdicts) -> str:
    lines = [
        "# From logs to tuned gains on a machine that is not the nominal one",
        "",
        f"Command: `{cmd}`",
        "",
        "The machine: the bucket with "
        + ", ".join(f"{k} x{v:g}" for k, v in TRUE_FACTORS.items())
        + f"; a {args.duration:g} s chirp + PRBS log (0.05 MPa pressure noise, 10 um "
        "quantisation). The user's commands and their exit codes (3: the tuner's verdict "
        "found the tuned gains worse than the design gains somewhere; see its report):",
        "",
    ]
    for name, r in ran.items():
        lines.append(f"- {name}: `{r['command']}` (exit {r['exit']}, {r['wall_s']:.0f} s)")
    lines += ["", "Identified parameters:", ""]
    lines.append("| parameter | nominal | truth | estimate | error | standard error |")
    lines.append("|---|---|---|---|---|---|")
    for name, e in estimate.get("parameters", {}).items():
        truth = float(getattr(true_plant, name))
        est = float(e["estimate"])
        lines.append(
            f"| `{name}` | {float(getattr(nominal, name)):.4g} | {truth:.4g} | {est:.4g} | "
            f"{100 * (est / truth - 1):+.2f} % | {e['stderr']:.3g} |"
        )
    lines += [
        "",
        f"Tracking on the true machine (paper task, 20 s, {args.eval_seeds} pressure-noise "
        "seeds, default integrator); each controller runs with the nominal model it was "
        "designed or tuned for:",
        "",
        "| controller | RMS error mean [mm] | p95 [mm] | max [mm] | failed |",
        "|---|---|---|---|---|",
    ]
    for name, r in rows.items():
        lines.append(
            f"| {name} | {r['mean'] * 1e3:.3f} | {r['p95'] * 1e3:.3f} | {r['max'] * 1e3:.3f} | "
            f"{r['failed']} |"
        )
    lines += ["", "The tuners' own validation (held-out plants of each one's box):", ""]
    for name, v in verdicts.items():
        lines.append(
            f"- {name}: CVaR90 {v['cvar90_before_mm']:.3f} -> {v['cvar90_after_mm']:.3f} mm, "
            f"improved = {str(v['improved']).lower()}"
        )
    lines += ["", "![tracking](tracking.png)", ""]
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())

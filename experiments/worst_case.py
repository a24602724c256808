"""Adversarial worst case of one axis: ``python -m experiments.worst_case --axis bucket``.

    python -m experiments.worst_case --axis {boom,stick,bucket} [--gains F] [--starts N]
        [--steps N] [--samples N] [--duration S] [--seed S] [--out DIR] [--dtype D]
        [--task {paper,point_to_point,digging,FILE}]

Searches the default uncertainty box (every uncertain quantity, the initial chamber pressures
included) for the plants that maximise the RMS position error of the given gains (default: the
design-rule gains; ``--gains`` a flat ``{name: value}`` file such as the tuner's
``gains.json``) by projected gradient ascent from ``--starts`` points at once
(:func:`jaxhydro.worst_case`), half of them random points of the box and half the worst of the
random screen, and compares the worst plant found with the worst of ``--samples`` (default
4096) random samples of the box over the same horizon. Writes to ``--out`` (default
``runs/worst_case/<axis>``): ``worst_case.json`` (the worst plant's parameters, the values of
both searches, the ascent history), ``worst_case.md`` and ``worst_case.png`` (the worst plant's
trajectory: error, valve command, pressures). ``--task``: each random plant runs its own task
drawn from that task distribution (``jaxhydro.sample_tasks``; default the paper's sinusoid),
and each ascent start keeps the task of the screen plant it came from, so the worst case is a
(plant, task) pair.

Exit codes: 0 done; 2 bad arguments or an unreadable gains file (one line on stderr).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings
from pathlib import Path


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m experiments.worst_case",
        description=__doc__.split("\n\n")[0].replace("``", ""),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--axis", choices=("boom", "stick", "bucket"), default="bucket")
    p.add_argument("--gains", type=Path, help="flat {name: value} gains file (default: design)")
    p.add_argument("--starts", type=int, default=16, help="ascent starts (half from the screen)")
    p.add_argument("--steps", type=int, default=30, help="projected Adam ascent steps")
    p.add_argument("--learning-rate", type=float, default=0.05, help="in box units")
    p.add_argument("--samples", type=int, default=4096, help="random samples to compare with")
    p.add_argument("--duration", type=float, default=4.0, help="horizon [s] (metric from 1 s)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--dtype", choices=("float32", "float64"), default="float64")
    p.add_argument("--out", type=Path, help="output directory")
    p.add_argument(
        "--task",
        default="paper",
        help="task distribution: paper, point_to_point, digging or a task TOML",
    )
    return p


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.starts < 2 or args.steps < 0 or args.samples < 1 or not args.duration > 1.0:
        parser.error("need --starts >= 2, --steps >= 0, --samples >= 1 and --duration > 1 s")
    import jaxhydro as jh

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        jh.configure_cpu(devices="auto")
    import jax
    import jax.numpy as jnp
    import numpy as np

    jax.config.update("jax_enable_x64", True)
    from jaxhydro.batch._worst_case import worst_case

    from ._plotting import save_figure

    nominal = jh.load_axis(args.axis)
    uncertainty = jh.default_uncertainty(args.axis)
    try:
        tasks = None
        if args.task != "paper":
            tasks = jh.load_task_distribution(args.task, axis=args.axis)
    except (OSError, ValueError) as err:
        print(f"error: --task: {err}", file=sys.stderr)
        return 2
    if args.gains is not None:
        try:
            gains = jh.load_gains(args.gains)
        except (OSError, ValueError) as err:
            print(f"error: {err}", file=sys.stderr)
            return 2
        label = str(args.gains)
    else:
        gains = jh.design_gains(nominal)
        label = "design-rule gains"
    dtype = jnp.dtype(args.dtype)
    options = jh.SimulationOptions(duration=args.duration, metric_start=1.0, unroll_substeps=False)
    model = jh.NominalModel.from_plant(nominal)
    key = jax.random.key(args.seed)
    t0 = time.perf_counter()
    # Random screen: the worst of --samples plants of the box.
    task = None
    if tasks is not None:
        k_task = jax.random.fold_in(key, 4)
        task = jh.sample_tasks(k_task, nominal, args.samples, tasks, args.duration)
    k_screen = jax.random.fold_in(key, 1)
    screen = jh.sample_scenarios(k_screen, nominal, args.samples, uncertainty, task=task)
    screen = screen.astype(dtype)
    cast = jax.tree.map(lambda x: jnp.asarray(x, dtype), gains)
    sweep = jh.run_sweep(screen, cast, model, options=options, sharded=len(jax.devices()) > 1)
    rms = np.where(sweep.ok, np.asarray(sweep.metrics.rms_position_error_m), -np.inf)
    i_rand = int(np.argmax(rms))
    t_screen = time.perf_counter() - t0
    # Ascent: half from random points, half from the screen's worst.
    from jaxhydro.batch._worst_case import box_from_scenarios

    half = args.starts // 2
    order = np.argsort(-rms)[:half]
    z_screen = box_from_scenarios(screen.take(order), uncertainty, nominal)
    z_random = np.asarray(
        jax.random.uniform(jax.random.fold_in(key, 2), (args.starts - half, z_screen.shape[1]))
    )
    z0 = np.concatenate([z_screen, z_random])
    keys = jnp.concatenate(
        [screen.noise_key[order], jax.random.split(jax.random.fold_in(key, 3), args.starts - half)]
    )
    start_task = None
    if task is not None:  # screen starts keep their tasks; random starts take random ones
        rng = np.random.default_rng(args.seed)
        picks = rng.choice(args.samples, args.starts - half, replace=args.samples < args.starts)
        start_task = screen.take(np.concatenate([order, picks])).task
    t1 = time.perf_counter()
    result = worst_case(
        cast,
        nominal,
        uncertainty,
        model,
        options=options,
        starts=args.starts,
        steps=args.steps,
        learning_rate=args.learning_rate,
        initial=(z0, keys),
        dtype=dtype,
        task=start_task,
    )
    t_search = time.perf_counter() - t1
    # Trajectory of the worst plant found and of the screen's worst.
    worst = result.scenarios.take(slice(0, 1))
    both = worst.concatenate(screen.take(np.array([i_rand])))
    traj = jax.jit(
        lambda s, g: jh.batch.simulate_scenarios(s, g, model, options=options, save_trajectory=True)
    )(both, cast)
    out = args.out if args.out is not None else Path("runs/worst_case") / args.axis
    out.mkdir(parents=True, exist_ok=True)
    random_worst = float(rms[i_rand])
    report = {
        "axis": args.axis,
        "gains": label,
        "horizon_s": args.duration,
        "dtype": args.dtype,
        "task": args.task,
        "random_samples": args.samples,
        "random_worst_rms_position_error_m": random_worst,
        "random_invalid": int((~sweep.ok).sum()),
        "random_worst_parameters": {
            k: float(v[i_rand]) for k, v in screen.values(uncertainty.names).items()
        },
        "search_starts": args.starts,
        "search_steps": args.steps,
        "search_worst_rms_position_error_m": result.worst,
        "search_worst_status": jh.loop.status_message(int(np.asarray(traj.status)[0])),
        "search_values": [float(v) for v in result.value],
        "search_start_values": [float(v) for v in result.start_value],
        "search_invalid_found": result.invalid_found,
        "search_evaluations": result.evaluations,
        "worst_parameters": result.parameters(0),
        "ratio_search_to_random": result.worst / random_worst if random_worst > 0 else None,
        "wall_s": {"screen": t_screen, "search": t_search},
    }
    (out / "worst_case.json").write_text(json.dumps(report, indent=2) + "\n")
    lines = [
        f"# Worst case, {args.axis} axis ({label}, {args.duration:g} s, task {args.task})",
        "",
        f"- Worst of {args.samples} random plants of the box: RMS position error "
        f"**{random_worst * 1e3:.4g} mm** ({report['random_invalid']} invalid runs).",
        f"- Projected gradient ascent, {args.starts} starts ({half} from the screen's worst, "
        f"{args.starts - half} random) x {args.steps} steps: **{result.worst * 1e3:.4g} mm** "
        f"({report['ratio_search_to_random']:.2f}x the random worst); "
        f"{result.invalid_found} visited points invalid.",
        "",
        "| quantity | worst found | worst random sample |",
        "|---|---|---|",
    ]
    for k, v in report["worst_parameters"].items():
        lines.append(f"| {k} | {v:.5g} | {report['random_worst_parameters'][k]:.5g} |")
    (out / "worst_case.md").write_text("\n".join(lines) + "\n")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
    for row, name in enumerate(("worst found (ascent)", "worst random sample")):
        tr = jax.tree.map(lambda x, row=row: np.asarray(x[row]), traj.trajectory)
        axes[0].plot(tr.t, (tr.position - tr.reference) * 1e3, lw=0.8, label=name)
        axes[1].plot(tr.t, tr.u, lw=0.5, label=name)
        axes[2].plot(tr.t, tr.p_cap / 1e6, lw=0.7, label=f"p1, {name}")
        axes[2].plot(tr.t, tr.p_rod / 1e6, lw=0.7, ls="--", label=f"p2, {name}")
    axes[0].set_ylabel("y - y_d [mm]")
    axes[1].set_ylabel("u [V]")
    axes[2].set_ylabel("pressure [MPa]")
    axes[2].set_xlabel("t [s]")
    for a in axes:
        a.grid(True, alpha=0.3)
        a.legend(fontsize=7)
    fig.suptitle(f"{args.axis}: worst case ({label})")
    fig.tight_layout()
    save_figure(fig, out / "worst_case.png")
    plt.close(fig)
    print(
        f"{args.axis}: worst of {args.samples} random plants {random_worst * 1e3:.4g} mm; "
        f"gradient search {result.worst * 1e3:.4g} mm; outputs in {out}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

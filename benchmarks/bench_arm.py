"""Cost of the coupled arm against one axis: ``python -m benchmarks.bench_arm``.

In one process, interleaved: ``--n`` mini arms (link masses and the pump's flow scaled by
independent uniform factors in [0.8, 1.2], seed 0) run through ``jax.vmap`` of
:func:`jaxhydro.arm.simulate_arm` with the design gains at the start pose, and ``--n`` boom
plants of the default uncertainty box through :func:`jaxhydro.run_sweep` with the boom's design
gains, both over ``--duration`` seconds of 2 ms control periods with RK4 x 6 (each with its
default: a substep loop for the arm, unrolled substeps for the axis's sweep), float64, without
trajectories. Reported: the compile time of each program
(``jax.monitoring``), the median wall time of ``--repeats`` calls after it, the cost per
sample-step, and the arm's cost per arm-step as a multiple of one axis's cost per step.

Writes markdown to ``--out`` (default ``runs/bench/arm.md``). ``--quick``: a smoke test.
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

from benchmarks._common import (
    check_out_file,
    default_out,
    fmt,
    markdown_table,
    positive_float,
    timed,
    write_report,
)
from jaxhydro.io._cli import HelpFormatter


def _arm_batch(n: int, seed: int):
    import equinox as eqx
    import jax

    from jaxhydro import arm

    plant = arm.load_arm_plant("mini")
    k1, k2 = jax.random.split(jax.random.key(seed))
    mass = jax.random.uniform(k1, (n, 3), minval=0.8, maxval=1.2) * plant.arm.link_mass
    pump = jax.random.uniform(k2, (n,), minval=0.8, maxval=1.2) * plant.supply.pump_flow

    def one(m, q):
        p = eqx.tree_at(lambda a: a.arm.link_mass, plant, m)
        return eqx.tree_at(lambda a: a.supply.pump_flow, p, q)

    return plant, jax.vmap(one)(mass, pump)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m benchmarks.bench_arm",
        description="Cost per arm-step of the coupled arm against one axis's cost per step.",
        formatter_class=HelpFormatter,
    )
    parser.add_argument("--n", type=int, default=256, help="arms and single-axis plants")
    parser.add_argument("--duration", type=float, default=2.0, help="simulated time [s]")
    parser.add_argument("--repeats", type=int, default=3, help="timed calls after the first")
    parser.add_argument("--out", type=Path, default=default_out("arm"), help="markdown table")
    parser.add_argument("--quick", action="store_true", help="tiny sizes: a smoke test")
    args = parser.parse_args(argv)
    if args.n < 1 or args.repeats < 1:
        parser.error("--n and --repeats must be >= 1")
    positive_float(parser, "--duration", args.duration)
    check_out_file(parser, args.out)
    if args.quick:
        args.n, args.duration, args.repeats = 4, 0.1, 1

    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    import jaxhydro as jh
    from jaxhydro import arm

    plant, arms = _arm_batch(args.n, 0)
    options = jh.SimulationOptions(duration=args.duration, metric_start=0.0)
    y0 = jh.arm.piston_positions(jnp.zeros(3), plant.arm.geometry)
    refs = [
        jh.loop.PointToPointReference([float(y), float(y) + d], [0.1], [0.5])
        for y, d in zip(y0, (0.02, -0.02, 0.02), strict=True)
    ]
    q0 = arm.initial_pose(plant, refs)
    control, model = arm.design_arm_control(plant, q0)

    def run_arm(p):
        r = arm.simulate_arm(p, control, model, refs, options=options, save_trajectory=False)
        return r.metrics.rms_position_error_m, r.status

    arm_fn = jax.jit(jax.vmap(run_arm))
    boom = jh.load_axis("boom")
    scenarios = jh.sample_scenarios(jax.random.key(0), boom, args.n)
    gains = jh.design_gains(boom)

    def run_axis():
        return jh.run_sweep(scenarios, gains, options=options).metrics.rms_position_error_m

    def block(f):
        return lambda: jax.block_until_ready(f())

    rows, walls = [], {}
    steps = options.num_steps
    for name, fn in (("arm", block(lambda: arm_fn(arms))), ("axis", block(run_axis))):
        first, wall, _, compile_s = timed(fn, args.repeats)
        walls[name] = statistics.median(wall)
        rows.append([name, fmt(compile_s, ".1f"), fmt(walls[name], ".3f")])
        rows[-1].append(fmt(walls[name] / (args.n * steps) * 1e6, ".3g"))
    ratio = walls["arm"] / walls["axis"]
    body = [
        f"{args.n} mini arms (link masses and pump flow x U(0.8, 1.2)) through `jax.vmap` of "
        f"`simulate_arm`, and {args.n} boom plants of the default box through `run_sweep`, "
        f"{args.duration:g} s ({steps} control periods), RK4 x 6 (each with its default substeps), "
        f"float64, one process; median of {args.repeats} calls after the first.",
        "",
        markdown_table(["run", "compile [s]", "wall [s]", "us per sample-step"], rows),
        "",
        f"Arm-step cost / single-axis step cost: **{ratio:.2f}**.",
    ]
    command = "python -m benchmarks.bench_arm " + " ".join(sys.argv[1:] if argv is None else argv)
    return write_report(args.out, "Arm against one axis", command.strip(), body)


if __name__ == "__main__":
    raise SystemExit(main())

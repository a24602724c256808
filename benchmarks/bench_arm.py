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

A second table splits one evaluation of the arm's vector field (``arm_vector_field``, 24 per
arm-step) into its mechanics (``joint_acceleration``: mass matrix, bias forces, solve) and its
kinematics (``piston_states``: cylinder lengths and moment arms), beside one axis's vector
field and three axes' (``plant_vector_field``), each jitted and vmapped over
:data:`FIELD_STATES` copies of one state (4 with ``--quick``), :data:`FIELD_CALLS`
evaluations per timed call.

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


FIELD_CALLS = 20  # evaluations per timed call of the field table (dispatch amortised)
FIELD_STATES = 4096  # states per evaluation in the field table


def _field_costs(plant, n: int, repeats: int) -> list[list[str]]:
    """Rows of the field table: name, ns per sample and evaluation, multiple of one axis's."""
    import equinox as eqx
    import jax
    import jax.numpy as jnp

    import jaxhydro as jh
    from jaxhydro import arm
    from jaxhydro.arm._dynamics import joint_acceleration
    from jaxhydro.arm._hydraulics import piston_states
    from jaxhydro.plant._cylinder import plant_vector_field

    def batch(tree, *shape):
        return jax.tree.map(
            lambda x: jnp.broadcast_to(jnp.asarray(x, float), (*shape, *jnp.shape(x))), tree
        )

    start = arm.holding_state(jnp.asarray([0.1, -0.3, 0.2]), plant)
    start = batch(eqx.tree_at(lambda s: s.qd, start, jnp.asarray([0.06, -0.12, 0.6])), n)
    axis = plant.axis(0)
    one = jh.plant.PlantState(*(jnp.full((n,), x) for x in (0.1, 0.05, 4e6, 3e6)))
    three = jax.tree.map(lambda x: jnp.stack([x] * 3, 1), one)
    cases = {
        "arm_vector_field": (
            jax.vmap(lambda s, u: arm.arm_vector_field(s, u, plant)),
            (start, jnp.ones((n, 3))),
        ),
        "of which joint_acceleration (mechanics)": (
            jax.vmap(lambda q, qd: joint_acceleration(q, qd, qd, plant.arm)),
            (start.q, start.qd),
        ),
        "of which piston_states (kinematics)": (
            jax.vmap(lambda q, qd: piston_states(q, qd, plant.arm)),
            (start.q, start.qd),
        ),
        "plant_vector_field, one axis": (
            jax.vmap(plant_vector_field),
            (one, jnp.ones(n), batch(axis, n)),
        ),
        "plant_vector_field, three axes": (
            jax.vmap(jax.vmap(plant_vector_field)),
            (three, jnp.ones((n, 3)), batch(axis, n, 3)),
        ),
    }
    costs = {}
    for name, (fn, fn_args) in cases.items():
        jitted = jax.jit(fn)

        def call(jitted=jitted, fn_args=fn_args):
            for _ in range(FIELD_CALLS):
                out = jitted(*fn_args)
            jax.block_until_ready(out)

        _, wall, _, _ = timed(call, repeats)
        costs[name] = statistics.median(wall) / (FIELD_CALLS * n) * 1e9
    unit = costs["plant_vector_field, one axis"]
    return [[k, fmt(v, ".3g"), fmt(v / unit, ".3g")] for k, v in costs.items()]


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
    field_states = 4 if args.quick else FIELD_STATES
    body = [
        f"{args.n} mini arms (link masses and pump flow x U(0.8, 1.2)) through `jax.vmap` of "
        f"`simulate_arm`, and {args.n} boom plants of the default box through `run_sweep`, "
        f"{args.duration:g} s ({steps} control periods), RK4 x 6 (each with its default substeps), "
        f"float64, one process; median of {args.repeats} calls after the first.",
        "",
        markdown_table(["run", "compile [s]", "wall [s]", "us per sample-step"], rows),
        "",
        f"Arm-step cost / single-axis step cost: **{ratio:.2f}**.",
        "",
        f"One evaluation of the vector field ({field_states} states, float64, median of "
        f"{args.repeats} timed calls of {FIELD_CALLS} evaluations):",
        "",
        markdown_table(
            ["function", "ns per sample", "x one axis's field"],
            _field_costs(plant, field_states, args.repeats),
        ),
    ]
    command = "python -m benchmarks.bench_arm " + " ".join(sys.argv[1:] if argv is None else argv)
    return write_report(args.out, "Arm against one axis", command.strip(), body)


if __name__ == "__main__":
    raise SystemExit(main())

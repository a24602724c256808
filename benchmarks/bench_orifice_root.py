"""Cost of the orifice root per formulation: ``python -m benchmarks.bench_orifice_root``.

The valve's signed, laminar-regularised root ``dp (dp^2 + p_tr^2)^(-1/4)``
(:func:`jaxhydro.plant.regularised_sqrt`, paper eq. 3) is evaluated four times per
right-hand side and twice more per control step by the controller's model. Written
``dp sqrt(1 / sqrt(s))`` or ``dp / sqrt(sqrt(s))`` (``s = dp^2 + p_tr^2``), XLA rewrites it into
a reciprocal square root, which on a CPU costs several times a square root and a division in
float64. jaxhydro evaluates ``dp r^3 / s`` with ``r = sqrt(sqrt(s))`` instead.

Two measurements, both in this run:

1. Micro: each formulation inside a ``lax.scan`` of ``--steps`` steps over a vector of
   ``--n`` pressure drops (the loop shape of a sweep: one fused elementwise body per step),
   nanoseconds per evaluation, and its largest relative error against 50-digit ``decimal``
   arithmetic over 13 decades of |dp|.
2. End to end: :func:`jaxhydro.run_sweep` (bucket, default box, default integrator, one
   device, XLA small-while-loop option) with jaxhydro's formulation and with the previous one
   (``dp sqrt(1 / sqrt(s))``, patched into the two modules that call it; in float32, whose
   plant field takes the root as a fraction ``(dp r^3, s)`` and divides once for both flows
   and chambers, as the fraction ``(previous root, 1)``), each in a fresh process,
   interleaved over ``--rounds``; the ratio is taken round by round.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
from pathlib import Path

from ._common import REPO, load_average, markdown_table, write_report
from .bench_throughput import _env

DEFAULT_OUT = Path("runs/bench/orifice_root.md")

FORMULATIONS = {
    "jaxhydro: dp r^3 / s, r = sqrt(sqrt(s))": "new",
    "previous: dp sqrt(1 / sqrt(s))": "old",
    "dp / sqrt(sqrt(s))": "div",
    "dp (s)^(-1/4) via power": "pow",
}

# Worker prelude: the previous evaluation of the root, and patching it into the two modules
# that call it.
_PREVIOUS_ROOT = r"""
def previous_root(dp, ptr):
    import jax.numpy as jnp

    return dp * jnp.sqrt(jnp.reciprocal(jnp.sqrt(dp * dp + ptr**2)))


def previous_root_fraction(dp, ptr):
    import jax.numpy as jnp

    return previous_root(dp, ptr), jnp.ones_like(dp)


def use_previous_root():
    import jaxhydro.control._gains
    import jaxhydro.plant._valve

    jaxhydro.plant._valve.regularised_sqrt = previous_root
    jaxhydro.control._gains.regularised_sqrt = previous_root
    # float32's plant field takes the root as a fraction (one division for both flows and
    # both chambers): the previous root over 1 there.
    jaxhydro.plant._valve.regularised_sqrt_fraction = previous_root_fraction
"""

_MICRO = (
    _PREVIOUS_ROOT
    + r"""
import json, sys, time
from decimal import Decimal, localcontext
import jax
jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
import numpy as np
n, steps = int(sys.argv[1]), int(sys.argv[2])
PTR = 2.0e5

import jaxhydro as jh

def div(d, c):
    return d / jnp.sqrt(jnp.sqrt(d * d + c * c))

def pw(d, c):
    return d * jnp.power(d * d + c * c, -0.25)

FUNCS = {"new": jh.plant.regularised_sqrt, "old": previous_root, "div": div, "pow": pw}
mags = np.logspace(-3, 10, 400)
grid = np.concatenate([-mags[::-1], mags])
with localcontext() as ctx:
    ctx.prec = 50
    out = []
    for dtype in (jnp.float32, jnp.float64):
        c = dtype(PTR)
        x = np.asarray(grid, dtype)
        p2 = Decimal(float(c)) ** 2
        want = np.array([float(Decimal(float(v)) / (Decimal(float(v)) ** 2 + p2).sqrt().sqrt())
                         for v in x])
        for name, f in FUNCS.items():
            got = np.asarray(jax.jit(f)(jnp.asarray(x), c), np.float64)
            rel = float(np.max(np.abs(got - want) / np.abs(want)) / np.finfo(dtype).eps)

            def body(carry, _):
                p1, p2_ = carry
                for _ in range(8):  # 8 dependent evaluations per step, 2 chambers
                    p1 = p1 + 1e-3 * (f(2.0e7 - p1, c) * 1e-3 - 1e-9 * p1)
                    p2_ = p2_ - 1e-3 * (f(p2_, c) * 1e-3 + 1e-9 * p2_)
                return (p1, p2_), None

            run = jax.jit(lambda a, b: jax.lax.scan(body, (a, b), None, length=steps)[0])
            a = jnp.linspace(1e5, 1.9e7, n, dtype=dtype)
            b = a[::-1]
            jax.block_until_ready(run(a, b))
            best = float("inf")
            for _ in range(3):
                t0 = time.perf_counter()
                jax.block_until_ready(run(a, b))
                best = min(best, time.perf_counter() - t0)
            out.append(dict(dtype=dtype.__name__, name=name, ns=best / (steps * 16 * n) * 1e9,
                            rel_eps=rel))
print(json.dumps(out))
"""
)

_SWEEP = (
    _PREVIOUS_ROOT
    + r"""
import json, sys, time
import jax
jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
import jaxhydro as jh
n, steps, dtype, variant = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3], sys.argv[4]
if variant == "old":
    use_previous_root()
plant = jh.load_axis("bucket")
gains = jh.design_gains(plant)
scen = jh.sample_scenarios(jax.random.key(0), plant, n).astype(jnp.dtype(dtype))
opts = jh.SimulationOptions(duration=steps * 0.002, metric_start=min(1.0, steps * 0.001))
r = jh.run_sweep(scen, gains, options=opts)
best = float("inf")
for _ in range(2):
    t0 = time.perf_counter()
    r = jh.run_sweep(scen, gains, options=opts)
    best = min(best, time.perf_counter() - t0)
ok = r.status == 0
import jaxhydro.plant._valve
print(json.dumps(dict(root=jaxhydro.plant._valve.regularised_sqrt.__name__,
                      msteps=n * steps / best / 1e6, ok=int(ok.sum()),
                      rms_mean=float(r.metrics.rms_position_error_m[ok].mean()))))
"""
)

# The tuner's jitted Adam update (default bucket setup: per-plant reverse-mode gradients of
# 16 plants x 20 s, split over the host devices as `python -m tuning.optimize` runs it).
_STEP = (
    _PREVIOUS_ROOT
    + r"""
import json, sys, time
import jaxhydro as jh
jh.configure_cpu(devices="auto")
import jax
jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
steps, variant, quick = int(sys.argv[1]), sys.argv[2], sys.argv[3] == "1"
if variant == "old":
    use_previous_root()
from tuning._config import TuningConfig
from tuning._run import make_optimizer, make_setup, make_update, replicate
extra = dict(batch=4, samples_train=8, samples_val=4, train_duration_s=0.4,
             train_metric_start_s=0.1, val_duration_s=0.5, val_metric_start_s=0.1) if quick else {}
setup = make_setup(TuningConfig(axis="bucket", **extra))
optimizer, _ = make_optimizer(setup.config)
trainable, fixed = setup.param.partition(setup.param.init(setup.dtype))
state = replicate(setup, (trainable, fixed, optimizer.init(trainable)))
pool = replicate(setup, setup.pool)
update = make_update(setup, optimizer)
one = jnp.asarray(1.0, setup.dtype)
times, losses = [], []
for k in range(steps + 1):
    t0 = time.perf_counter()
    out = update(*state, pool, jnp.asarray(k), one)
    jax.block_until_ready(out[0])
    times.append(time.perf_counter() - t0)
    state = (out[0], state[1], out[1])
    losses.append(float(out[2]["loss"]))
times = sorted(times[1:])
import jaxhydro.plant._valve
print(json.dumps(dict(root=jaxhydro.plant._valve.regularised_sqrt.__name__,
                      step_s=times[len(times) // 2], first_loss=losses[0])))
"""
)


def _check_root(row: dict, variant: str) -> None:
    """The worker ran the root it was asked for (the patch took effect, or none was made)."""
    want = "previous_root" if variant == "old" else "regularised_sqrt"
    if row["root"] != want:
        raise RuntimeError(f"worker for {variant!r} ran {row['root']!r}, expected {want!r}")


def _run(code: str, args: list[str], devices: int = 1) -> dict | list:
    """Run a worker in a fresh process; ``devices=1`` pins one host device (0: as it asks)."""
    env = _env()
    if devices == 1:
        flags = env.get("XLA_FLAGS", "")
        env["XLA_FLAGS"] = (flags + " --xla_force_host_platform_device_count=1").strip()
    proc = subprocess.run(
        [sys.executable, "-c", code, *args],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        check=False,
    )
    if proc.returncode != 0:
        raise RuntimeError(proc.stderr.strip().splitlines()[-1:])
    return json.loads(proc.stdout.strip().splitlines()[-1])


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m benchmarks.bench_orifice_root",
        description="Cost and accuracy of the orifice root's formulations, micro and end to end.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--n", type=int, default=2048, help="samples (vector length)")
    p.add_argument("--steps", type=int, default=2000, help="loop steps / control steps")
    p.add_argument("--rounds", type=int, default=2, help="interleaved end-to-end rounds")
    p.add_argument("--dtypes", default="float32,float64")
    p.add_argument("--out", type=Path, default=DEFAULT_OUT)
    p.add_argument(
        "--quick", action="store_true", help="tiny sizes, tuner step on one device (smoke test)"
    )
    return p


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    dtypes = args.dtypes.split(",")
    if not dtypes or not set(dtypes) <= {"float32", "float64"}:
        parser.error(f"--dtypes: choose from float32, float64, got {args.dtypes!r}")
    for name in ("n", "steps", "rounds"):
        if getattr(args, name) < 1:
            parser.error(f"--{name}: must be >= 1, got {getattr(args, name)}")
    if args.quick:
        args.n, args.steps, args.rounds = 16, 20, 1
    errors: list[str] = []
    load_before = load_average()
    micro = _run(_MICRO, [str(args.n), str(args.steps)])
    label = {v: k for k, v in FORMULATIONS.items()}
    base = {m["dtype"]: m["ns"] for m in micro if m["name"] == "new"}
    micro_rows = [
        [label[m["name"]], m["dtype"], f"{m['ns']:.3g}", f"{m['ns'] / base[m['dtype']]:.2f}"]
        + [f"{m['rel_eps']:.2f}"]
        for m in micro
        if m["dtype"] in dtypes
    ]
    sweep: dict[tuple[str, str], list[dict]] = {}
    for _ in range(args.rounds):
        for dtype in dtypes:
            for variant in ("new", "old"):
                row = _run(_SWEEP, [str(args.n), str(args.steps), dtype, variant])
                _check_root(row, variant)
                print(json.dumps({"dtype": dtype, "variant": variant, **row}), flush=True)
                sweep.setdefault((dtype, variant), []).append(row)
    step: dict[str, list[dict]] = {}
    for _ in range(args.rounds):
        for variant in ("new", "old"):
            # --quick: one host device (the sharded step's compile is most of a smoke run).
            step_args = [str(3 if not args.quick else 1), variant, str(int(args.quick))]
            row = _run(_STEP, step_args, 1 if args.quick else 0)
            _check_root(row, variant)
            print(json.dumps({"tuner step": variant, **row}), flush=True)
            step.setdefault(variant, []).append(row)
    step_ratio = statistics.median(
        b["step_s"] / a["step_s"] for a, b in zip(step["new"], step["old"], strict=True)
    )
    first_rel = abs(step["new"][0]["first_loss"] - step["old"][0]["first_loss"]) / abs(
        step["old"][0]["first_loss"]
    )
    sweep_rows = []
    for dtype in dtypes:
        new, old = sweep[(dtype, "new")], sweep[(dtype, "old")]
        ratio = statistics.median(a["msteps"] / b["msteps"] for a, b in zip(new, old, strict=True))
        ok_new, ok_old = new[-1]["ok"], old[-1]["ok"]
        rms_rel = abs(new[-1]["rms_mean"] - old[-1]["rms_mean"]) / abs(old[-1]["rms_mean"])
        if ok_new != ok_old:
            errors.append(f"{dtype}: {ok_new} ok samples against {ok_old} with the previous root")
        sweep_rows.append(
            [
                dtype,
                f"{statistics.median(r['msteps'] for r in new):.3g}",
                f"{statistics.median(r['msteps'] for r in old):.3g}",
                f"{ratio:.2f}",
                f"{ok_new} / {ok_old}",
                f"{rms_rel:.1e}",
            ]
        )
    body = [
        f"Micro: `lax.scan` of {args.steps} steps over {args.n} pressure drops, 16 dependent "
        "evaluations per step, best of 3 calls after compile; error: largest relative error "
        "against 50-digit decimal arithmetic over |dp| = 1e-3 .. 1e10 Pa (both signs), p_tr = "
        "2e5 Pa, in units of the dtype's eps.",
        "",
        markdown_table(
            ["formulation", "dtype", "ns / evaluation", "cost / jaxhydro's", "max rel. err [eps]"],
            micro_rows,
        ),
        "",
        f"End to end: `run_sweep`, bucket, default box (seed 0), N = {args.n}, {args.steps} "
        "control steps, default integrator, one device, XLA small-while-loop option; best of 2 "
        f"calls after compile per process, {args.rounds} interleaved round(s), ratio round by "
        "round then the median (above 1: jaxhydro's formulation faster). Load average before "
        f"{load_before}.",
        "",
        markdown_table(
            [
                "dtype",
                "M sample-steps/s, jaxhydro's root",
                "previous root",
                "ratio",
                "ok samples (new / previous)",
                "mean rms error, rel. diff",
            ],
            sweep_rows,
        ),
        "",
        "The tuner's update step (`python -m tuning.optimize --axis bucket`'s default setup, "
        "float64, per-plant reverse-mode gradients of 16 plants x 20 s split over the host "
        "devices, Adam), fresh process per variant, median of 3 steps after the compiling one, "
        f"{args.rounds} interleaved round(s):",
        "",
        markdown_table(
            ["root", "step [s] (median over rounds)", "previous / jaxhydro's", "first loss"],
            [
                [
                    "jaxhydro's",
                    f"{statistics.median(r['step_s'] for r in step['new']):.3g}",
                    f"{step_ratio:.2f}",
                    f"{step['new'][0]['first_loss']:.10g}",
                ],
                [
                    "previous",
                    f"{statistics.median(r['step_s'] for r in step['old']):.3g}",
                    "-",
                    f"{step['old'][0]['first_loss']:.10g} (rel. diff {first_rel:.1e})",
                ],
            ],
        ),
    ]
    command = f"python -m benchmarks.bench_orifice_root {' '.join(argv or sys.argv[1:])}".strip()
    return write_report(args.out, "Cost of the orifice root per formulation", command, body, errors)


if __name__ == "__main__":
    raise SystemExit(main())

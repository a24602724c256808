"""Robust gain tuning of one excavator axis: ``python -m tuning.optimize --axis bucket``.

    python -m tuning.optimize --axis {boom,stick,bucket} [--steps N] [--batch B]
        [--early-steps E] [--samples-val N] [--seed S] [--config F] [--out DIR] [--resume]
        [--method {adam,cmaes}] [--dtype {float32,float64}] [--samples-train N]

Minimises the robust loss (mean + lambda CVaR90 of a per-sample tracking/chattering/
saturation cost, :mod:`jaxhydro.batch._losses`) over minibatches of uncertain plants, by Adam on
the log-gains with reverse-mode gradients through the simulation (``--method adam``, the
default) or by CMA-ES at the same budget of simulated trajectories (``--method cmaes``).
Validates on held-out plants (another seed, the full 20 s task) at the start, every
``val_every`` steps and at the end. Writes to ``--out`` (default ``runs/tune/<axis>`` for adam,
``runs/tune/<axis>-cmaes`` for CMA-ES):

- ``gains.json``: ``{gain: value}``, loadable by :func:`jaxhydro.control.gains_from_dict` and the
  sweep CLI's ``--gains``;
- ``validation.json``: ``before`` (design-rule gains) and ``after`` (tuned), each in the sweep's
  ``summary.json`` form plus the robust loss, on the same held-out plants; the saturation and
  chattering limits; the eq. 19 sliding-condition check;
- ``history.json`` / ``history.csv`` / ``validation_history.csv``: loss, gradient norm, gains
  per step and every validation;
- ``report.md`` with ``loss_curve.png``, ``validation_distribution.png``,
  ``trajectories.png``;
- ``checkpoint.jhck`` every ``checkpoint_every`` steps (atomic, no pickle: ``tuning/_io.py``);
  ``--resume`` continues from it to the result an uninterrupted run gives.

An ``--out`` directory that holds another run's outputs is refused unless ``--resume``
(continue it) or ``--overwrite`` (delete its outputs first, then start afresh) is given.

Exit codes: 0 tuned gains not worse than the design gains; 2 an error (too many invalid
simulations, a refused ``--resume``; one line on stderr); 3 the run finished but the tuned
gains are worse than the design-rule gains on the validation CVaR90, the validation max, the
invalid-run count or the worst-case search, or their valve command chatters above the stated
limit (p95 total variation above ``chattering_limit_ratio`` x the design gains';
``validation.json``: ``"improved": false`` and the reasons; the outputs are written all the
same); argparse errors exit with 2 as well.
"""

from __future__ import annotations

import argparse
import shlex
import sys
import time
import warnings
from pathlib import Path

import jax

from ._config import TuningConfig, field_defaults, load_config
from ._config_checks import DTYPES, METHODS


class _HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Help with each option's default: the config's value (``TuningConfig``) for the options
    that override it (their own default is ``None``: "not given, keep the config's")."""

    def _get_help_string(self, action):
        text = action.help or ""
        default = _CONFIG_DEFAULTS.get(action.dest, action.default)
        if default is None or default is False or action.default is argparse.SUPPRESS:
            return text
        return f"{text} (default: {default})"


# The defaults from the dataclass fields, not from an instance: TuningConfig() validates
# itself, which starts JAX's backend, and the XLA CPU options of main() must come first.
_CONFIG_DEFAULTS = {
    name: default
    for name, default in field_defaults().items()
    if name
    in (
        "axis",
        "steps",
        "batch",
        "early_steps",
        "samples_val",
        "samples_train",
        "seed",
        "method",
        "dtype",
        "task",
    )
}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m tuning.optimize",
        description=__doc__.split("\n\n")[0].replace("``", ""),
        epilog="Every other setting: a [tuning] table in --config (the fields of "
        "tuning.TuningConfig; docs/tuning.md). Exit codes: 0 tuned gains not worse than the "
        "design-rule gains, 2 an error, 3 tuned gains worse than the design-rule gains somewhere "
        "or chattering above the limit (validation.json says where).",
        formatter_class=_HelpFormatter,
    )
    p.add_argument("--axis", choices=("boom", "stick", "bucket"), default=None, help="axis")
    p.add_argument(
        "--axis-file", type=Path, help="axis TOML (e.g. from experiments.identify) as the nominal"
    )
    p.add_argument("--steps", type=int, help="optimiser steps (CMA-ES: same trajectory budget)")
    p.add_argument("--batch", type=int, help="training plants per step")
    p.add_argument(
        "--early-steps",
        type=int,
        help="steps of the early phase's smaller minibatches (0: no early phase)",
    )
    p.add_argument("--samples-val", type=int, help="held-out validation plants")
    p.add_argument("--samples-train", type=int, help="training pool size")
    p.add_argument("--seed", type=int, help="seed of the training pool (validation: seed + offset)")
    p.add_argument(
        "--config", type=Path, help="TOML file with a [tuning] table (examples: tuning/configs/)"
    )
    p.add_argument(
        "--out",
        type=Path,
        help="output directory (runs/tune/<axis>, or <axis>-cmaes, if not given)",
    )
    p.add_argument("--resume", action="store_true", help="continue from the checkpoint in --out")
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="delete the outputs and checkpoint of an earlier run in --out, then start afresh",
    )
    p.add_argument("--method", choices=METHODS, default=None, help="optimiser")
    p.add_argument("--dtype", choices=DTYPES, default=None, help="floating-point precision")
    p.add_argument(
        "--task",
        default=None,
        help="task of the scenarios: paper, point_to_point, digging or a task TOML",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--no-compile-cache",
        action="store_true",
        help="do not use the persistent XLA compilation cache (default: on, in "
        "$JAXHYDRO_CACHE_DIR or ~/.cache/jaxhydro/xla; a later run with the same settings "
        "loads the compiled programs instead of compiling them again)",
    )
    # Stops after N steps of this invocation, as an interruption would (tests of --resume).
    p.add_argument("--stop-after", type=int, default=None, help=argparse.SUPPRESS)
    return p


def config_from_args(args, parser) -> TuningConfig:
    try:
        config = TuningConfig()
        if args.config is not None:
            config = load_config(args.config, config)
        changes = {}
        for attr, field in (
            ("axis", "axis"),
            ("steps", "steps"),
            ("batch", "batch"),
            ("samples_val", "samples_val"),
            ("samples_train", "samples_train"),
            ("seed", "seed"),
            ("method", "method"),
            ("dtype", "dtype"),
            ("task", "task"),
        ):
            value = getattr(args, attr)
            if value is not None:
                changes[field] = value
        if args.early_steps is not None:
            changes["early_steps"] = args.early_steps
            if args.early_steps == 0:
                changes["early_batch"] = 0
        if args.axis_file is not None:
            if args.axis is not None:
                raise ValueError("--axis and --axis-file are exclusive; give one")
            changes["axis"] = str(args.axis_file)  # TuningConfig.axis takes a file path
        return config.replace(**changes)
    except ValueError as err:
        parser.error(str(err))


def main(argv=None) -> int:
    t_main = time.perf_counter()
    parser = build_parser()
    args = parser.parse_args(argv)
    import jaxhydro as jh

    # XLA CPU options (whole scans as one kernel; one host device per core, which the
    # validation sweep shards over) must be set before JAX starts; when main() is called
    # in a process where JAX already runs (tests, notebooks), they can not change any more.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        jh.configure_cpu(devices="auto")
    # Compiled programs depend on shapes and settings, not on the plants or the seed: a later
    # run (another seed, --resume) loads them from disk (jaxhydro.io._cache).
    jh.io.configure_compilation_cache(enable=not args.no_compile_cache)
    # float64 must be available for --dtype float64 and for sampling (float32 runs sample in
    # float64 and cast, so both see the same plants).
    jax.config.update("jax_enable_x64", True)
    config = config_from_args(args, parser)

    from ._adam import run_adam
    from ._cmaes import run_cmaes
    from ._io import ResumeError, prepare_out_dir
    from ._report import write_outputs
    from ._setup import make_setup

    name = config.axis if config.axis in jh.AXES else Path(config.axis).stem
    if config.task != "paper":
        name = f"{name}-{Path(config.task).stem}"
    default_out = Path("runs/tune") / (
        name if config.method == "adam" else f"{name}-{config.method}"
    )
    out = args.out if args.out is not None else default_out
    if args.resume and args.overwrite:
        parser.error("--resume and --overwrite are exclusive")
    try:
        prepare_out_dir(out, resume=args.resume, overwrite=args.overwrite)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    if args.resume:  # a refused --resume fails before the setup's sampling and sweeps
        from ._checkpoint import check_checkpoint

        try:
            check_checkpoint(out, config)
        except ResumeError as err:
            print(f"error: {err}", file=sys.stderr)
            return 2
    command = "python -m tuning.optimize " + " ".join(
        shlex.quote(a) for a in (sys.argv[1:] if argv is None else argv)
    )
    setup = make_setup(config)
    runner = run_adam if config.method == "adam" else run_cmaes
    try:
        run = runner(
            setup,
            out,
            resume=args.resume,
            progress=not args.no_progress,
            stop_after=args.stop_after,
            # Compiles ahead and the worst-case searches on a worker thread (tuning._background).
            background=True,
        )
    except jh.batch.TooManyFailuresError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except ResumeError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    if run is None:
        print(f"stopped after {args.stop_after} step(s); checkpoint in {out} (use --resume)")
        return 0
    validation = write_outputs(out, setup, run, method=config.method, command=command)
    return _summarise(config, run, validation, out, time.perf_counter() - t_main)


def _summarise(config: TuningConfig, run, validation: dict, out: Path, wall_s: float) -> int:
    """Print the run's one-line summary (and, if not improved, why on stderr); return the
    exit code: 0, or :data:`tuning._checks.EXIT_NOT_IMPROVED` when the verdict is "not
    improved" (worse somewhere than the design gains, or chattering above the limit)."""
    from ._checks import EXIT_NOT_IMPROVED

    lim = validation["limits"]
    b = validation["before"]["rms_position_error_m"]["cvar90"]
    a = validation["after"]["rms_position_error_m"]["cvar90"]
    print(
        f"{config.axis} ({config.method}): validation CVaR90 RMS position error "
        f"{b * 1e3:.3f} mm -> {a * 1e3:.3f} mm ({lim['cvar90_rms_position_improvement']:.2f}x); "
        f"saturation {'ok' if lim['saturation_ok'] else 'EXCEEDED'}, chattering "
        f"{'ok' if lim['chattering_ok'] else 'EXCEEDED'}; {run.wall_s:.0f} s tuning and "
        f"validation, {wall_s:.0f} s in all; outputs in {out}"
    )
    if not validation["improved"]:
        print(
            "WARNING: the tuned gains are WORSE than the design-rule gains or above a stated "
            "limit: "
            + "; ".join(validation["reasons"])
            + f" (validation.json: improved = false; exit code {EXIT_NOT_IMPROVED})",
            file=sys.stderr,
        )
        return EXIT_NOT_IMPROVED
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

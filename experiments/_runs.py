"""Reading a finished tuning run (``python -m tuning.optimize``'s output folder) for the
experiment CLIs that rerun its plants (``gain_swap``, ``curve_failures``, ``pool_path``,
``sliding_demand``, ``modal_damping``), and writing their tables."""

from __future__ import annotations

import argparse
import json
import warnings
from pathlib import Path


def read_run_json(parser, folder: Path, name: str) -> dict:
    """``folder/name`` as JSON; a missing or unreadable file is ``parser.error`` (exit 2)."""
    path = folder / name
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        parser.error(f"{path}: not found (expected a tuning.optimize output folder)")
    except (OSError, json.JSONDecodeError) as err:
        parser.error(f"{path}: unreadable ({err})")
    raise AssertionError  # parser.error exits


def adam_run_parser(prog: str, doc: str, steps_help: str) -> argparse.ArgumentParser:
    """The parser of a tool that reads one Adam run's folder: ``--run`` and ``--steps``."""
    p = argparse.ArgumentParser(prog=prog, description=doc.split("\n\n")[0].replace("``", ""))
    p.add_argument("--run", type=Path, required=True, help="tuning output folder (Adam)")
    p.add_argument("--steps", help=steps_help)
    return p


def read_adam_run(parser, folder: Path) -> tuple[dict, dict]:
    """``(config.json, history.json)`` of an Adam run; a parser error if it has no steps."""
    config_dict = read_run_json(parser, folder, "config.json")
    history = read_run_json(parser, folder, "history.json")
    if not history.get("train"):
        parser.error(f"{folder / 'history.json'}: no training steps (not an Adam run?)")
    return config_dict, history


def start_jax() -> None:
    """JAX as the tuner's CLI runs it: one host device per core (the XLA CPU options of
    :func:`jaxhydro.configure_cpu`, which must come before JAX starts) and float64."""
    import jaxhydro as jh

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        jh.configure_cpu(devices="auto")
    import jax

    jax.config.update("jax_enable_x64", True)


def run_setup(parser, folder: Path, config_dict: dict):
    """``(config, setup)`` of the run in ``folder`` from its ``config.json`` contents: JAX on
    every host device in float64, the run's :class:`tuning._run.Setup` (the same seed: the
    same training pool, held-out plants and tasks). A config the tuner refuses is
    ``parser.error``."""
    start_jax()
    from tuning._config import config_from_dict
    from tuning._run import make_setup

    try:
        config = config_from_dict({k: v for k, v in config_dict.items() if v is not None})
    except ValueError as err:
        parser.error(f"{folder / 'config.json'}: {err}")
    return config, make_setup(config)


def step_gains(history: dict, step: int) -> dict[str, float] | None:
    """The gains after training step ``step`` (``history["train"]``), or ``None``."""
    for rec in history["train"]:
        if rec["step"] == step:
            return {k[5:]: float(v) for k, v in rec.items() if k.startswith("gain_")}
    return None


def int_list(parser, flag: str, text: str | None) -> list[int] | None:
    """``--flag 1,2,3`` as integers >= 0 (``None`` if not given); bad text is
    ``parser.error`` naming the flag (exit 2)."""
    if text is None:
        return None
    try:
        values = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        parser.error(f"{flag}: expected comma-separated integers, got {text!r}")
    if not values or min(values) < 0:
        parser.error(f"{flag}: expected integers >= 0, got {text!r}")
    return values


def emit_table(lines: list[str], out: Path | None, record: dict) -> None:
    """Print the markdown table ``lines``; with ``out``, also write it there and ``record``
    (the unrounded values) as JSON beside it (``out`` with ``.json``), both atomically."""
    text = "\n".join(lines) + "\n"
    print(text)
    if out is not None:
        from jaxhydro.io._files import atomic_write_json, atomic_write_text

        out.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(out, text)
        atomic_write_json(out.with_suffix(".json"), record)

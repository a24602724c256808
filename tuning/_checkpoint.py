"""The state of a tuning run in its checkpoint (:mod:`tuning._io` writes the files).

Reproducibility and ``--resume``: the training pool, the validation set and every minibatch
are functions of the seed and the step index only (``fold_in(key, step)``), and a checkpoint
holds the optimiser state (Adam moments and step count; for CMA-ES the losses it was told, from
which the strategy is rebuilt by replaying its ask/tell sequence from the seed, checked
against digests of the candidates) and the history, with no pickle. A resumed run therefore
repeats the computation an uninterrupted run would do, bit for bit.
"""

from __future__ import annotations

import json
from pathlib import Path

from ._config import TuningConfig, dotted, flat_fields
from ._io import ResumeError, read_checkpoint_payload, save_checkpoint


def check_resume(payload: dict, config: TuningConfig, out_dir: Path):
    """Raise :class:`tuning._io.ResumeError` (naming up to four differing fields by their full
    names, ``budget.steps``) unless the checkpoint ``payload`` was written with ``config``
    (compared field by field: a checkpoint that holds the config flat, as before the groups,
    with the same values is the same run)."""
    saved = payload.get("config")
    saved = flat_fields(saved) if isinstance(saved, dict) else {}
    current = flat_fields(json.loads(json.dumps(config_key(config))))  # as the checkpoint has it
    if saved != current:
        keys = set(saved) | set(current)
        differ = sorted((dotted(k), k) for k in keys if saved.get(k) != current.get(k))
        detail = "; ".join(
            f"{name}: checkpoint {saved.get(k)!r}, now {current.get(k)!r}" for name, k in differ[:4]
        )
        raise ResumeError(
            f"--resume: the checkpoint in {out_dir} was written with another configuration "
            f"({detail}{'; ...' if len(differ) > 4 else ''}); resume with the same arguments "
            "and config file, or start afresh without --resume"
        )


def check_checkpoint(out_dir: Path, config: TuningConfig) -> None:
    """Raise :class:`tuning._io.ResumeError` unless ``out_dir`` holds a sound checkpoint
    written with ``config`` (:func:`check_resume`; no checkpoint, a legacy pickle, a corrupted
    or truncated file, another format version, another configuration). The CLI runs it before
    it builds the run's setup, so that a refused ``--resume`` costs no simulation."""
    check_resume(read_checkpoint_payload(out_dir), config, out_dir)


def config_key(config: TuningConfig) -> dict:
    """The configuration as a checkpoint records it (:meth:`TuningConfig.to_dict`)."""
    return config.to_dict()


def save_state(out_dir, config, step, history, before, arrays, on_checkpoint, extra=None):
    """Write the checkpoint of step ``step`` (JSON payload: config, step, history, the design
    gains' validation ``before`` and ``extra``; ``arrays``: the optimiser state), then call
    ``on_checkpoint(step)`` if given."""
    payload = {"config": config_key(config), "step": step, "history": history, "before": before}
    if extra:
        payload.update(extra)
    save_checkpoint(out_dir, payload, arrays)
    if on_checkpoint is not None:
        on_checkpoint(step)

"""Whether a saved CMA-ES run can stand for a new one (:func:`reusable_cmaes`): the tuner
options that a CMA-ES run never reads, and those it reads only through the trajectory budget."""

from __future__ import annotations

import json
from pathlib import Path

from ._config import TuningConfig, config_from_dict, dotted, flat_fields, load_config
from ._config_groups import REMOVED_FIELDS

# Fields by name (unique across the groups; tuning._config.dotted gives the full name).
# Tuner options that only the Adam run reads (tuning/_steps.py: make_optimizer; tuning/_adam.py:
# run_adam): a CMA-ES run saved before one of them existed ran exactly as it would now.
ADAM_ONLY_FIELDS = frozenset(
    {
        "adam_b1",
        "adam_b2",
        "clip_norm",
        "final_lr_fraction",
        "learning_rate",
        "val_steps",
        "warmup_steps",
    }
)

# Options that the CMA-ES run reads only through Adam's trajectory budget
# (BudgetConfig.train_trajectories, the budget CMA-ES gets): they may differ where the budget
# is the same.
BUDGET_FIELDS = frozenset({"early_batch", "early_steps", "steps"})


# Options added to the tuner since, with the value that runs exactly as before they existed:
# a CMA-ES run saved without one ran as this command does when it asks for that value.
NEUTRAL_DEFAULTS = {"barrier_light_modal_scale": 0.0, "sliding_weight": 0.0, "sliding_onset": 1.0}


def reusable_cmaes(axis: str, seed: int, config: Path | None, source: Path) -> str | None:
    """Why the CMA-ES run ``source/AXIS-SEED/cmaes`` can not stand for this command's, or
    ``None`` if it can: it finished, and its ``config.json`` is the configuration this command
    would run (every field it holds equal but those of :data:`ADAM_ONLY_FIELDS`, which the
    CMA-ES run never reads; a field it lacks must be one of them, or asked for at its value of
    :data:`NEUTRAL_DEFAULTS`: added to the tuner since; those of :data:`BUDGET_FIELDS` may
    differ where the trajectory budget is the same; a removed option,
    :data:`tuning._config_groups.REMOVED_FIELDS`, must have been off)."""
    run = source / f"{axis}-{seed}" / "cmaes"
    if not (run / "validation.json").exists() or not (run / "config.json").exists():
        return f"{run}: no finished CMA-ES run"
    base = load_config(config) if config is not None else TuningConfig()
    wanted = base.replace(axis=axis, seed=seed, method="cmaes").to_dict()
    want = flat_fields(json.loads(json.dumps(wanted)))
    # The saved config.json: nested by group, or flat (a run saved before the groups).
    have = flat_fields(json.loads((run / "config.json").read_text()))
    for key in sorted(set(want) | set(have)):
        if key not in want:
            if key in REMOVED_FIELDS and REMOVED_FIELDS[key] in (None, have[key]):
                continue  # a removed option the CMA-ES run did not use
            return f"{run}: field {key!r} is no longer a tuner option (at {have[key]!r})"
        if key in ADAM_ONLY_FIELDS or key in BUDGET_FIELDS:  # budget: compared below
            continue
        if key not in have:
            if key in NEUTRAL_DEFAULTS and want[key] == NEUTRAL_DEFAULTS[key]:
                continue
            return f"{run}: its configuration lacks {dotted(key)!r}, which the CMA-ES run reads"
        if have[key] != want[key]:
            return f"{run}: {dotted(key)} = {have[key]!r}, this command runs {want[key]!r}"
    # The saved run's own budget (a field it lacks: the default, i.e. no early phase).
    kept = {k: v for k, v in have.items() if v is not None and k not in REMOVED_FIELDS}
    have_budget = config_from_dict(kept)
    have_budget = have_budget.budget.train_trajectories
    if have_budget != base.budget.train_trajectories:
        return (
            f"{run}: a budget of {have_budget} trajectories, this command's is "
            f"{base.budget.train_trajectories}"
        )
    return None

"""``python -m experiments.early_curve``: the first steps of a tuning run, screened alone.

Its curve must be the whole run's (the same schedule, minibatches and curve plants), so that a
screen predicts the table's reach: checked against a full ``tuning.optimize`` run of the same
configuration, and its reach against CMA-ES's loss read off that run's own history."""

from __future__ import annotations

import json

import pytest
from test_tuning import TINY as TUNING_TINY

from experiments import early_curve
from tuning import optimize

# The tuner tests' tiny configuration (no early phase, every other step a curve point), run to
# step 6 so that the screen stops inside it.
TINY = {**TUNING_TINY, "steps": 6}


@pytest.mark.slow
def test_early_curve_is_the_full_runs_curve_and_reads_the_reach(tmp_path):
    config = tmp_path / "tiny.toml"
    config.write_text("[tuning]\n" + "".join(f"{k} = {json.dumps(v)}\n" for k, v in TINY.items()))
    full = tmp_path / "full"
    argv = ["--axis", "bucket", "--seed", "1", "--config", str(config), "--no-progress"]
    assert optimize.main([*argv, "--out", str(full)]) in (0, 3)
    history = json.loads((full / "history.json").read_text())
    curve = {r["step"]: r for r in history["validation"]}
    # CMA-ES's final curve loss set between the run's losses at steps 2 and 4: reached at
    # step 4 if the curve falls there, else at the first point below it.
    target = 0.5 * (curve[2]["loss"] + curve[4]["loss"])
    expected = next(curve[k]["trajectories"] for k in (2, 4) if curve[k]["loss"] <= target)
    bench = tmp_path / "bench" / "bucket-1"
    bench.mkdir(parents=True)
    # (The curve plants' loss is the target, as in tuning.compare; not the 4096 plants' one.)
    comparison = {"cmaes_curve_final_loss": target, "cmaes_final_validation_loss": 0.0}
    comparison["cmaes_trajectories"] = 96
    (bench / "comparison.json").write_text(json.dumps(comparison))
    out = tmp_path / "early.md"
    rc = early_curve.main(
        ["--axis", "bucket", "--seeds", "1", "--stop", "4", "--config", str(config)]
        + ["--compare", str(tmp_path / "bench"), "--out", str(out)]
    )
    assert rc == 0
    record = json.loads(out.with_suffix(".json").read_text())["seeds"]["1"]
    assert [p["step"] for p in record["curve"]] == [2, 4]
    for point in record["curve"]:
        assert point["loss"] == curve[point["step"]]["loss"]
        assert point["trajectories"] == curve[point["step"]]["trajectories"]
    assert record["train_loss"] == [r["loss"] for r in history["train"][:4]]
    assert record["gains_at_stop"]["K"] == history["train"][3]["gain_K"]
    assert record["reach_trajectories"] == expected
    text = out.read_text()
    assert f"{expected} ({96 / expected:.3g}x" in text

"""python -m experiments.gain_swap: the rebuilt plants are the tuning run's own."""

import json

import numpy as np

from benchmarks.bench_tuning import QUICK
from experiments import gain_swap
from tuning import optimize


def test_gain_swap_reruns_the_runs_own_plants_and_swaps_one_gain(tmp_path, capsys):
    config = tmp_path / "quick.toml"
    config.write_text("[tuning]\n" + "".join(f"{k} = {json.dumps(v)}\n" for k, v in QUICK.items()))
    run = tmp_path / "run"
    argv = ["--axis", "bucket", "--config", str(config), "--out", str(run), "--no-progress"]
    assert optimize.main(argv) in (0, 3)
    # Every validation plant as a "limit-cycle plant": the tool's rerun of the whole set must
    # give the tuner's own validation sweep (another program: chunked, sharded, the summary).
    path = run / "validation.json"
    validation = json.loads(path.read_text())
    n = validation["samples"]
    validation["limit_cycle_plants"]["plants"] = [{"index": i} for i in range(n)]
    path.write_text(json.dumps(validation))
    out = tmp_path / "swap.md"
    assert gain_swap.main(["--run", str(run), "--set", "L2=1000", "--out", str(out)]) == 0
    record = json.loads(out.with_suffix(".json").read_text())
    assert record["plants"] == list(range(n))
    for label, side in (("tuned", "after"), ("design rules", "before")):
        summary = validation[side]["rms_position_error_m"]
        rms = np.asarray(record[label]["rms_position_error_m"])
        np.testing.assert_allclose(rms.max(), summary["max"], rtol=1e-9)
        np.testing.assert_allclose(rms.mean(), summary["mean"], rtol=1e-9)
    swapped = record["tuned, L2 = 1000"]
    assert swapped["gains"]["L2"] == 1000.0
    assert {k: v for k, v in swapped["gains"].items() if k != "L2"} == {
        k: v for k, v in record["tuned"]["gains"].items() if k != "L2"
    }
    assert not np.allclose(swapped["rms_position_error_m"], record["tuned"]["rms_position_error_m"])
    assert "| tuned, L2 = 1000 |" in out.read_text()

"""python -m experiments.gain_swap: the rebuilt plants are the tuning run's own; and
python -m experiments.modal_damping on the same run."""

import json

import numpy as np
import pytest

import tuning
from benchmarks.bench_tuning import QUICK
from experiments import curve_failures, gain_swap, modal_damping
from tuning import optimize


def _quick_run(tmp_path, run, **changes):
    """A quick bucket tuning run (bench_tuning's QUICK table with ``changes``) into ``run``."""
    config = tmp_path / "quick.toml"
    table = dict(QUICK, **changes)
    config.write_text("[tuning]\n" + "".join(f"{k} = {json.dumps(v)}\n" for k, v in table.items()))
    argv = ["--axis", "bucket", "--config", str(config), "--out", str(run), "--no-progress"]
    assert optimize.main(argv) in (0, 3)
    return run


@pytest.mark.slow
def test_gain_swap_reruns_the_runs_own_plants_and_swaps_one_gain(tmp_path, capsys):
    run = _quick_run(tmp_path, tmp_path / "bucket-0" / "adam")  # bench_tuning's layout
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

    # curve_failures: plants 0 and 1 rerun with the gains of the last step (the tuned gains:
    # no monitor) and of step 0 (the design rules) are gain_swap's reruns of the same plants.
    history = json.loads((run / "history.json").read_text())
    last = history["train"][-1]["step"]
    out = tmp_path / "failures.md"
    argv = ["--run", str(run), "--steps", str(last), "--reference", "0", "--plants", "0,1"]
    assert curve_failures.main([*argv, "--out", str(out)]) == 0
    failures = json.loads(out.with_suffix(".json").read_text())
    assert [p["index"] for p in failures["plants"]] == [0, 1]
    swap = failures["swap"]
    for label, other in ((f"step {last}", "tuned"), ("step 0 (reference)", "design rules")):
        rms = swap[label]["rms_position_error_m"]
        np.testing.assert_allclose(rms, record[other]["rms_position_error_m"][:2], rtol=1e-12)
    # every gain that differs gives two swap rows; a swap changes the result
    changed = [k for k in record["tuned"]["gains"] if f"step {last}, {k} of step 0" in swap]
    assert changed and len(swap) == 2 + 2 * len(changed)
    assert any(
        swap[f"step {last}, {k} of step 0"]["rms_position_error_m"]
        != swap[f"step {last}"]["rms_position_error_m"]
        for k in changed
    )
    assert "| step 0 (reference) |" in out.read_text()

    # modal_damping: the run's tuned gains at the run's own box corner, beside its results
    out = tmp_path / "modal.md"
    assert modal_damping.main(["--dir", str(tmp_path), "--out", str(out)]) == 0
    rows = json.loads(out.with_suffix(".json").read_text())["rows"]
    assert [(r["axis"], r["method"]) for r in rows] == [("bucket", "adam"), ("bucket", "design")]
    import jaxhydro
    import jaxhydro as jh
    from tuning._config import config_from_dict
    from tuning._objective import make_barrier

    cfg = config_from_dict(
        {k: v for k, v in json.loads((run / "config.json").read_text()).items() if v is not None}
    )
    barrier = make_barrier(
        jh.load_axis("bucket"), cfg.uncertainty_model(), cfg.train_options(), modal_scale=0.1
    )
    tuned = jh.control.gains_from_dict(record["tuned"]["gains"])
    np.testing.assert_allclose(rows[0]["zeta_m"], float(barrier.modal_damping(tuned)), rtol=1e-9)
    assert rows[0]["zeta_m"] != rows[1]["zeta_m"]
    assert rows[0]["cvar90_m"] == validation["after"]["rms_position_error_m"]["cvar90"]

    def design_damping(mass_ratio, valve_ratio):
        """The design gains' linear damping at a corner of the default box (soft oil, least w)."""
        jac = jaxhydro.control.linearised_loop_matrix(
            jh.design_gains(jh.load_axis("bucket")),
            mass=barrier.mass,
            viscous_friction=barrier.viscous_friction,
            hydraulic_stiffness=barrier.hydraulic_stiffness,
            mass_ratio=mass_ratio,
            valve_ratio=valve_ratio,
            bulk_ratio=0.5,
            viscous_ratio=0.5,
        )
        return float(jaxhydro.control.modal_damping(jac))

    zeta_design = design_damping(2.0, 1.4)
    np.testing.assert_allclose(rows[1]["zeta_m"], zeta_design, rtol=1e-9)
    # curve_failures' heavy corner is modal_damping's corner, for the same gains
    damping = failures["damping"]
    np.testing.assert_allclose(damping[str(last)]["heavy corner"], rows[0]["zeta_m"], rtol=1e-9)
    np.testing.assert_allclose(damping["0"]["heavy corner"], rows[1]["zeta_m"], rtol=1e-9)
    # the light corner: the box's lightest mass, smallest valve gain, softest oil, least w
    np.testing.assert_allclose(damping["0"]["light corner"], design_damping(0.5, 0.6), rtol=1e-9)
    assert "| bucket | adam seed 0 |" in out.read_text()


@pytest.mark.slow
def test_sliding_demand_reruns_the_runs_plants_with_the_eq19_metric(tmp_path, capsys):
    """experiments.sliding_demand on a quick run: its sweep of the held-out plants gives the
    tuner's own validation RMS errors, and a plant's demand is the metric of the tuner's own
    vmapped simulate() of that plant (another program: unchunked, unsharded)."""
    import jax
    import jax.numpy as jnp

    import jaxhydro as jh
    from experiments import sliding_demand
    from experiments._runs import run_setup

    run = _quick_run(tmp_path, tmp_path / "run")
    out = tmp_path / "demand.md"
    argv = ["--run", str(run), "--plants", "val", "--threshold", "0.5", "--out", str(out)]
    assert sliding_demand.main(argv) == 0
    record = json.loads(out.with_suffix(".json").read_text())
    validation = json.loads((run / "validation.json").read_text())
    rms = np.asarray(record["tuned"]["rms_position_error_m"])
    np.testing.assert_allclose(
        rms.max(), validation["after"]["rms_position_error_m"]["max"], rtol=1e-9
    )
    _, setup = run_setup(
        sliding_demand.build_parser(), run, json.loads((run / "config.json").read_text())
    )
    gains = jh.control.gains_from_dict(record["tuned"]["gains"])
    gains = jax.tree.map(lambda x: jnp.asarray(x, setup.dtype), gains)
    metric = jh.loop.SlidingGainDemand(jh.NominalModel.from_plant(setup.nominal))
    single = tuning.simulate_batch(
        setup.val.take(jnp.asarray([0])), gains, setup.model, setup.val_options, (metric,)
    )
    demand = record["tuned"]["sliding_gain_demand_N_s"]
    np.testing.assert_allclose(
        demand[0], float(single.extra_metrics["sliding_gain_demand_N_s"][0]), rtol=1e-9
    )
    assert record["design rules"]["sliding_gain_demand_N_s"] != demand
    text = out.read_text()
    assert "| tuned |" in text and "D/K > 0.5" in text


@pytest.mark.slow
def test_pool_path_rebuilds_the_runs_pool_and_its_loss(tmp_path):
    """experiments.pool_path on a run whose minibatch is its whole pool (4 of 4 plants, no
    paired halves): the pool loss it computes at each step's gains is the loss the run's next
    step recorded for its minibatch at those gains (the same plants in another order)."""
    from experiments import pool_path

    run = _quick_run(tmp_path, tmp_path / "run", samples_train=4, batch=4, accept_factor=0.0)
    out = tmp_path / "path.md"
    assert pool_path.main(["--run", str(run), "--steps", "0,1,2", "--out", str(out)]) == 0
    rows = json.loads(out.with_suffix(".json").read_text())["rows"]
    assert [r["step"] for r in rows] == [0, 1, 2]
    for r in rows:
        np.testing.assert_allclose(r["pool_loss"], r["minibatch_loss"], rtol=1e-9)
    assert len({r["pool_loss"] for r in rows}) == 3  # the gains change, and so does the loss
    assert "| 2 |" in out.read_text()

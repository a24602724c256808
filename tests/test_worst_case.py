"""Adversarial worst case (jaxhydro/_worst_case.py) and its CLI (experiments/worst_case.py)."""

import json
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxhydro as jh
from jaxhydro.batch._worst_case import box_from_scenarios, scenarios_from_box, worst_case

# The CLI's options for --duration 1.2 (metric from 1 s), so that the tests share compilations.
SHORT = jh.SimulationOptions(duration=1.2, metric_start=1.0)


def test_box_coordinates_round_trip_every_uncertain_quantity():
    nominal = jh.load_axis("bucket")
    unc = jh.default_uncertainty("bucket")
    assert {"initial_pressure_cap", "initial_pressure_rod"} <= set(unc.names)
    s = jh.sample_scenarios(jax.random.key(3), nominal, 6, unc)
    z = box_from_scenarios(s, unc, nominal)
    assert z.shape == (6, len(unc.names)) and np.all((z >= 0) & (z <= 1))
    back = scenarios_from_box(jnp.asarray(z), nominal, unc, s.noise_key)
    for name, v in s.values(unc.names).items():
        np.testing.assert_allclose(back.values([name])[name], v, rtol=1e-9, err_msg=name)
    # The box corners are the ranges' ends (log-uniform mass: 0.5x and 2x).
    corners = scenarios_from_box(
        jnp.stack([jnp.zeros(len(unc.names)), jnp.ones(len(unc.names))]),
        nominal,
        unc,
        s.noise_key[:2],
    )
    np.testing.assert_allclose(
        np.asarray(corners.plant.mass), [0.5 * nominal.mass, 2.0 * nominal.mass]
    )


def test_projected_ascent_raises_the_error_and_stays_in_the_box():
    nominal = jh.load_axis("bucket")
    unc = jh.default_uncertainty("bucket")
    gains = jh.design_gains(nominal)
    res = worst_case(
        gains,
        nominal,
        unc,
        options=SHORT,
        starts=2,
        steps=4,
        learning_rate=0.05,
        key=jax.random.key(0),
    )
    assert res.z.shape == (2, len(unc.names)) and np.all((res.z >= 0) & (res.z <= 1))
    # Each start keeps the best point it visited: never below its start; sorted worst first.
    assert np.all(res.value >= res.start_value - 1e-15)
    assert np.all(np.diff(res.value) <= 0)
    assert res.value.max() > res.start_value.max()
    assert res.evaluations == 2 * 5 and res.history.shape == (5, 2)
    # The reported plant reproduces the reported value.
    one = res.scenarios.take(slice(0, 1))
    sim = jh.batch.simulate_scenarios(
        one, gains, jh.NominalModel.from_plant(nominal), options=SHORT
    )
    np.testing.assert_allclose(float(sim.metrics.rms_position_error_m[0]), res.worst, rtol=1e-9)
    params = res.parameters(0)
    assert set(params) == set(unc.names)
    with pytest.raises(ValueError, match="objective"):
        worst_case(gains, nominal, unc, options=SHORT, objective="nope")


@pytest.mark.slow
def test_worst_case_searches_each_start_under_its_own_task():
    """Starts carrying sampled digging tasks: each start's best value is the RMS error of an
    independent simulate of the returned scenario with its task (the task was used, and is
    returned with its plant), and differs from the same plant on the paper's sinusoid."""
    nominal = jh.load_axis("bucket")
    unc = jh.default_uncertainty("bucket")
    gains = jh.design_gains(nominal)
    dist = jh.loop.default_task_distribution("digging", axis="bucket")
    tasks = jh.sample_tasks(jax.random.key(5), nominal, 2, dist, SHORT.duration)
    res = worst_case(
        gains, nominal, unc, options=SHORT, starts=2, steps=1, key=jax.random.key(1), task=tasks
    )
    assert res.scenarios.task is not None
    for i in range(2):
        scen = res.scenarios.take(slice(i, i + 1))
        plant, p0, key, task = jax.tree.map(
            lambda a: a[0], (scen.plant, scen.initial_pressures, scen.noise_key, scen.task)
        )
        kwargs = dict(options=SHORT, initial_pressures=p0, noise_key=key, save_trajectory=False)
        model = jh.NominalModel.from_plant(nominal)
        with_task = jh.simulate(plant, gains, model, task=task, **kwargs)
        paper = jh.simulate(plant, gains, model, **kwargs)
        rms = float(with_task.metrics.rms_position_error_m)
        assert res.value[i] == pytest.approx(rms, rel=1e-9)
        assert rms != pytest.approx(float(paper.metrics.rms_position_error_m), rel=1e-3)
    # The returned tasks are the given ones, reordered with their starts.
    given = np.asarray(jax.tree.leaves(tasks)[0])
    got = np.asarray(jax.tree.leaves(res.scenarios.task)[0])
    assert sorted(got.tolist()) == sorted(given.tolist())
    with pytest.raises(ValueError, match="leading axis starts = 3"):
        worst_case(gains, nominal, unc, options=SHORT, starts=3, steps=0, task=tasks)


def _worst_case_cli_argv(out):
    return [
        "--axis",
        "bucket",
        "--samples",
        "8",
        "--starts",
        "2",
        "--steps",
        "1",
        "--duration",
        "1.2",
        "--out",
        str(out),
    ]


@pytest.mark.slow
def test_worst_case_cli_reports(tmp_path):
    from experiments import worst_case as cli

    out = tmp_path / "wc"
    argv = _worst_case_cli_argv(out)
    assert cli.main(argv) == 0
    report = json.loads((out / "worst_case.json").read_text())
    assert (
        report["search_worst_rms_position_error_m"]
        >= report["random_worst_rms_position_error_m"] - 1e-12
    )  # half the starts are the screen's worst, refined
    assert (out / "worst_case.png").exists() and (out / "worst_case.md").exists()
    assert set(report["worst_parameters"]) == set(jh.default_uncertainty("bucket").names)
    # With sampled digging tasks: the same comparison over (plant, task) pairs (the screen
    # alone, --steps 0: the ascent under tasks is tested above, without the CLI).
    dig_argv = [*argv[:-1], str(tmp_path / "dig"), "--task", "digging"]
    dig_argv[dig_argv.index("--steps") + 1] = "0"
    assert cli.main(dig_argv) == 0
    dig = json.loads((tmp_path / "dig" / "worst_case.json").read_text())
    assert dig["task"] == "digging"
    assert (
        dig["search_worst_rms_position_error_m"] >= dig["random_worst_rms_position_error_m"] - 1e-12
    )
    assert dig["random_worst_rms_position_error_m"] != report["random_worst_rms_position_error_m"]


def test_worst_case_cli_rejects_a_missing_task_and_a_bad_gains_file(tmp_path):
    from experiments import worst_case as cli

    argv = _worst_case_cli_argv(tmp_path / "wc")
    assert cli.main([*argv, "--task", str(tmp_path / "no-such-task.toml")]) == 2
    proc = subprocess.run(
        [sys.executable, "-m", "experiments.worst_case", "--gains", str(tmp_path / "none.json")],
        capture_output=True,
        text=True,
        check=False,
    )
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:") and "none.json" in lines[0]

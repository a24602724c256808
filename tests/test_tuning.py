"""Robust gain tuning (tuning/): parametrisation, gradients, compile-once, CLI, resume."""

import dataclasses
import json

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import jaxhydro as jh
import tuning
from tuning import optimize

# A tiny run: 4 Adam steps of 4 plants over 0.4 s, validated on 8 plants over 0.5 s.
TINY = {
    "steps": 4,
    "early_batch": 0,  # no early phase (the default's 30 steps exceed the run)
    "early_steps": 0,
    "batch": 4,
    "samples_train": 8,
    "samples_val": 8,
    "train_duration_s": 0.4,
    "train_metric_start_s": 0.1,
    "val_duration_s": 0.5,
    "val_metric_start_s": 0.1,
    "val_every": 2,
    "val_steps": [],  # every val_every steps
    "checkpoint_every": 1,
    "report_sliding_samples": 1,
    "cmaes_popsize": 4,
    "cmaes_batch": 2,
    "check_worst_case_starts": 2,
    "check_worst_case_steps": 2,
}


def _write_config(path, table):
    lines = ["[tuning]"]
    for k, v in table.items():
        lines.append(f"{k} = {json.dumps(v)}")
    path.write_text("\n".join(lines) + "\n")
    return path


# -- parametrisation ----------------------------------------------------------------------


def test_parametrisation_design_point_box_and_partition():
    design = jh.design_gains(jh.load_axis("bucket"))
    param = tuning.GainParametrisation(design, bounds={"K": (0.5, 2.0)})
    theta = param.init(jnp.float64)
    assert param.gains_dict(theta) == pytest.approx(jh.control.gains_to_dict(design), rel=1e-15)
    trainable, fixed = param.partition(theta)
    assert trainable.gamma is None and fixed.K is None and trainable.K is not None
    # Projection onto the box: K ratio clipped to [0.5, 2], others to the default [0.1, 10].
    big = jax.tree.map(lambda x: x + 5.0, trainable)
    projected = param.project(big)
    np.testing.assert_allclose(float(projected.K), np.log(2.0))
    np.testing.assert_allclose(float(projected.k_p), np.log(10.0))
    # M may not fall below its design value (the observer's sliding requirement).
    low = param.project(jax.tree.map(lambda x: x - 5.0, trainable))
    np.testing.assert_allclose(float(low.M), 0.0)
    np.testing.assert_allclose(float(low.k_v), np.log(0.1))
    gains = param.gains(eqx.combine(projected, fixed))
    np.testing.assert_allclose(float(gains.K), 2.0 * design.K)
    np.testing.assert_allclose(float(gains.gamma), design.gamma)
    with pytest.raises(ValueError, match="unknown gain"):
        tuning.GainParametrisation(design, trainable=("K", "zeta"))
    with pytest.raises(ValueError, match="tuning.bounds.K"):
        tuning.GainParametrisation(design, bounds={"K": (2.0, 3.0)})


def test_forward_value_and_grad_matches_analytic_gradient():
    def fun(p):
        value = jnp.sum(p["a"] ** 2 * jnp.sin(p["b"])) + p["b"][0] ** 3
        return value, {"aux": value * 2}

    p = {"a": jnp.asarray([1.0, 2.0]), "b": jnp.asarray([0.3, -0.7])}
    value, grad, aux = tuning.forward_value_and_grad(fun, p)
    a, b = np.asarray(p["a"]), np.asarray(p["b"])
    np.testing.assert_allclose(float(value), np.sum(a**2 * np.sin(b)) + b[0] ** 3)
    np.testing.assert_allclose(np.asarray(grad["a"]), 2 * a * np.sin(b))
    np.testing.assert_allclose(np.asarray(grad["b"]), a**2 * np.cos(b) + [3 * b[0] ** 2, 0.0])
    np.testing.assert_allclose(float(aux["aux"]), 2 * float(value))


class _DirectionalGains(eqx.Module):
    """A gains pytree other than jh.Gains: direction-dependent gains and a nested module."""

    k_p_extend: float
    k_p_retract: float
    M_extend: float
    inner: dict


def test_parametrisation_of_any_gains_pytree():
    design = _DirectionalGains(2.0, 3.0, 5.0, {"gamma": 1e-3, "L1": 7.0})
    param = tuning.GainParametrisation(design)
    assert param.names == ("k_p_extend", "k_p_retract", "M_extend", "inner.L1", "inner.gamma")
    # gamma (and names ending in .gamma) fixed by default; M_extend gets M's bound by prefix.
    assert "inner.gamma" not in param.trainable and "inner.L1" in param.trainable
    assert param.bounds["M_extend"] == (1.0, 10.0)
    assert param.bounds["k_p_extend"] == tuning.DEFAULT_BOUNDS
    theta = param.init(jnp.float64)
    gains = param.gains(theta)
    assert isinstance(gains, _DirectionalGains)
    np.testing.assert_allclose(float(gains.inner["L1"]), 7.0)
    trainable, fixed = param.partition(theta)
    low = param.project(jax.tree.map(lambda x: x - 5.0, trainable))
    assert float(low.M_extend) == 0.0 and float(low.k_p_retract) == pytest.approx(np.log(0.1))
    values = param.gains_dict(eqx.combine(low, fixed))
    assert values["k_p_retract"] == pytest.approx(0.3) and values["inner.gamma"] == 1e-3
    back = param.theta_from_dict(values)
    np.testing.assert_allclose(float(back.k_p_retract), np.log(0.1))
    # Trainable by names, by a filter pytree, by a callable; bounds by name prefix.
    by_name = tuning.GainParametrisation(design, trainable=["k_p_extend"], bounds={"k_p": (0.5, 2)})
    assert by_name.trainable == ("k_p_extend",) and by_name.bounds["k_p_retract"] == (0.5, 2.0)
    flags = _DirectionalGains(True, False, False, {"gamma": False, "L1": True})
    assert tuning.GainParametrisation(design, trainable=flags).trainable == (
        "k_p_extend",
        "inner.L1",
    )
    assert tuning.GainParametrisation(
        design, trainable=lambda n: n.startswith("k_p")
    ).trainable == ("k_p_extend", "k_p_retract")
    with pytest.raises(ValueError, match="unknown gain"):
        tuning.GainParametrisation(design, trainable=["K"])
    with pytest.raises(ValueError, match="gains.k_p_extend"):
        tuning.GainParametrisation(_DirectionalGains(-1.0, 3.0, 5.0, {"gamma": 1e-3, "L1": 7.0}))
    with pytest.raises(ValueError, match="missing"):
        param.gains_from_dict({"k_p_extend": 1.0})


def test_outlier_clipping_caps_each_plant_at_a_multiple_of_the_median():
    from tuning._gradients import clip_outliers

    g = {"a": jnp.asarray([[1.0, 0.0], [0.0, 2.0], [300.0, 400.0], [3.0, 0.0], [jnp.nan, 1.0]])}
    valid = jnp.asarray([True, True, True, True, False])
    out = np.asarray(clip_outliers(g, valid, 10.0)["a"])
    # Valid norms 1, 2, 500, 3: median 2.5, so the 500 row is scaled to norm 25.
    np.testing.assert_allclose(out[:2], [[1.0, 0.0], [0.0, 2.0]])
    np.testing.assert_allclose(out[2], [15.0, 20.0])
    np.testing.assert_allclose(out[3], [3.0, 0.0])
    np.testing.assert_allclose(np.asarray(clip_outliers(g, valid, 0.0)["a"])[2], [300, 400])


# -- gradients through the whole loss -------------------------------------------------------


def _without_wall_time(x):
    """A history without its wall-clock entries (time is measured, not computed)."""
    if isinstance(x, dict):
        return {k: _without_wall_time(v) for k, v in x.items() if not k.endswith("wall_s")}
    if isinstance(x, list):
        return [_without_wall_time(v) for v in x]
    return x


def _smooth_setup(chattering_limit=None, **changes):
    # Plants that neither chatter nor saturate (narrow box, no noise or spool lag, null initial
    # pressures), as the finite-difference comparison needs a smooth loss.
    table = dict(TINY, samples_train=5, **changes)  # the default precision (float64)
    table["uncertainty"] = {
        "valve_flow_gain": {"lo": 0.85, "hi": 1.15},
        "mass": {"lo": 0.8, "hi": 1.25},
        "coulomb_friction": {"lo": 0.7, "hi": 1.3},
    }
    table["loss"] = {"saturation_weight": 0.0}  # piecewise constant: no derivative to check
    if chattering_limit is not None:  # else the tuner's own, from the design gains
        table["loss"]["chattering_limit_V_per_s"] = chattering_limit
    config = tuning.config_from_dict(table)
    return tuning.make_setup(config)


@pytest.mark.slow
def test_gradient_matches_finite_differences_through_the_whole_loss():
    # The sliding-demand penalty active on every plant (onset 0.1, see the test below), so
    # that its gradient is checked with the rest of the loss's.
    setup = _smooth_setup(sliding_weight=2.0, sliding_onset=0.1)
    assert setup.config.dtype == tuning.TuningConfig().dtype == "float64"
    obj = setup.objective
    # Four smooth plants and one that fails (NaN mass): masked, counted, no NaN leak.
    pool = setup.pool
    batch = eqx.tree_at(lambda s: s.plant.mass, pool, pool.plant.mass.at[4].set(jnp.nan))
    theta = setup.param.init(jnp.float64)
    # A step in the parametrisation's (log) coordinates, away from the design point.
    step = jax.tree.unflatten(
        jax.tree.structure(theta), [0.05, -0.05, 0.1, 0.05, 0.0, 0.1, -0.1, 0.0]
    )
    theta = jax.tree.map(lambda x, d: x + d, theta, step)
    trainable, fixed = setup.param.partition(theta)

    fwd = jax.jit(lambda t: obj.value_and_grad(t, fixed, batch, "forward"))
    rev = jax.jit(lambda t: obj.value_and_grad(t, fixed, batch, "reverse"))
    loss_fn = jax.jit(lambda t: obj.split_loss(t, fixed, batch)[0])
    value, g_fwd, info = fwd(trainable)
    assert float(info.failed) == 1.0 and np.isfinite(float(value))
    # Reverse mode through the vmapped scan (this also guards a jax segfault, see _closed_loop).
    _, g_rev, _ = rev(trainable)
    vec, unravel = setup.param.flatten(trainable)
    gf = np.asarray(setup.param.flatten(g_fwd)[0])
    np.testing.assert_allclose(np.asarray(setup.param.flatten(g_rev)[0]), gf, rtol=1e-8)
    # h = 1e-4: the central difference's truncation error is O(h^2) (below 1e-8 relative here);
    # at h = 1e-6 the round-off of the loss (about 1e2, with the failed sample's failure cost)
    # over 2h swamps the smallest partial (d L / d log M ~ 6e-5): measured relative deviations
    # of M's partial 4e-6 / 3e-5 / 7e-4 / 5e-3 at h = 1e-4 / 1e-5 / 1e-6 / 1e-7, converging to
    # the forward-mode value as the step grows, not as it shrinks.
    h = 1e-4
    fd = []
    for i in range(vec.size):
        e = jnp.zeros_like(vec).at[i].set(h)
        fd.append((float(loss_fn(unravel(vec + e))) - float(loss_fn(unravel(vec - e)))) / (2 * h))
    np.testing.assert_allclose(gf, fd, rtol=2e-5, atol=1e-7 * np.max(np.abs(fd)))
    assert np.all(np.isfinite(gf)) and np.max(np.abs(gf)) > 0


def test_sliding_penalty_adds_relu_of_the_demand_ratio_to_each_sample_cost():
    # onset 0.1: every plant's demand D exceeds 0.1 K, so the term is active on all of them.
    # The chattering limit off: its hinge is test_chattering_limit_is_set_from_the_design_gains'.
    setup = _smooth_setup(0.0, sliding_weight=2.0, sliding_onset=0.1)
    plain = _smooth_setup(0.0, sliding_weight=0.0)
    obj, batch = setup.objective, setup.pool
    assert plain.objective.sliding is None and obj.sliding.weight == 2.0
    theta = setup.param.init(jnp.float64)
    trainable, fixed = setup.param.partition(theta)
    split = jax.jit(lambda t: obj.split_loss(t, fixed, batch))
    loss, info = split(trainable)
    # Independently: each plant's run with the demand metric, the cost by hand, mean + CVaR.
    gains = setup.param.gains(theta)
    metric = jh.loop.SlidingGainDemand(jh.NominalModel.from_plant(setup.nominal))
    run = tuning.simulate_batch(batch, gains, setup.model, obj.options, (metric,))
    demand = np.asarray(run.extra_metrics["sliding_gain_demand_N_s"])
    base = jh.batch.sample_costs(
        run.metrics, run.status, obj.loss_config, scored_time=obj.scored_time
    )
    q = demand / float(gains.K)
    assert np.all(q > 0.1) and np.all(np.asarray(base.valid))
    total = np.asarray(base.total) + 2.0 * (q - 0.1) ** 2
    expected, _ = jh.batch.aggregate(eqx.tree_at(lambda c: c.total, base, jnp.asarray(total)))
    expected = float(expected) + float(obj.penalty(theta))
    assert float(loss) == pytest.approx(expected, rel=1e-12)
    plain_loss, _ = plain.objective.split_loss(trainable, fixed, batch)
    assert float(loss) > float(plain_loss)
    # d/dK by a central difference (the program above, no gradient compiled here): a larger
    # K lowers q. The tuner's gradient of this loss: the test above checks it, forward and
    # reverse mode against central differences, with this penalty active on every plant.
    vec, unravel = setup.param.flatten(trainable)
    probe = jax.tree.map(jnp.zeros_like, trainable)
    probe = eqx.tree_at(lambda g: g.K, probe, jnp.ones_like(trainable.K))
    k = int(np.argmax(np.asarray(setup.param.flatten(probe)[0])))  # K's place in the vector
    h = 1e-4
    e = jnp.zeros_like(vec).at[k].set(h)
    fd = (float(split(unravel(vec + e))[0]) - float(split(unravel(vec - e))[0])) / (2 * h)
    assert fd < 0


def test_chattering_limit_is_set_from_the_design_gains():
    # TV_lim = 0.9 x chattering_limit_ratio x the p95 total variation rate of the design gains
    # on the first 512 pool plants (here the whole 5-plant pool), from the validation options;
    # [tuning.loss] chattering_limit_V_per_s replaces it.
    setup = _smooth_setup()
    config = setup.config
    options = config.val_options()
    gains = setup.param.gains(setup.param.init(jnp.float64))
    result = jh.run_sweep(setup.pool, gains, setup.model, options=options)
    assert np.all(np.asarray(result.status) == 0)
    tv = np.asarray(result.metrics.control_total_variation_V)
    scored = options.duration - options.metric_start
    ratio = config.report.chattering_limit_ratio
    expected = 0.9 * ratio * np.percentile(tv, 95) / scored
    # a traced value of the objective (an argument of the compiled steps), the config's off
    limit = float(setup.objective.chattering_limit)
    assert setup.objective.loss_config.chattering_limit_V_per_s == 0.0
    assert limit == pytest.approx(expected, rel=1e-9)
    # the hinge is active at the design gains for the plants above 1.125x the p95
    assert 0 < limit < np.max(tv) / scored * ratio
    for value in (0.0, 50.0):
        objective = _smooth_setup(value).objective
        assert objective.chattering_limit is None
        assert objective.loss_config.chattering_limit_V_per_s == value


# -- the CLI: outputs, compile once, resume, CMA-ES ----------------------------------------


@pytest.fixture(scope="module")
def tiny_config(tmp_path_factory):
    """TINY as a config file, without the final worst-case check: the default tier's CLI runs
    (the check's search compiles a gradient program of its own; tests/test_worst_case.py tests
    the search, the slow tier's CLI run, with :func:`tiny_checked_config`, the check in a run)."""
    table = dict(TINY, check_worst_case_starts=0)
    return _write_config(tmp_path_factory.mktemp("cfg") / "tiny.toml", table)


@pytest.fixture(scope="module")
def tiny_checked_config(tmp_path_factory):
    """TINY as a config file, with its final worst-case check."""
    return _write_config(tmp_path_factory.mktemp("cfg") / "tiny_checked.toml", TINY)


def _main(config_path, out, *extra):
    argv = ["--axis", "bucket", "--config", str(config_path), "--out", str(out), "--no-progress"]
    return optimize.main([*argv, *extra])


def test_cli_writes_its_outputs_and_refuses_a_changed_resume_or_a_taken_directory(
    tiny_config, tmp_path, capsys
):
    """One run of the CLI without the worst-case check (the slow tier's test below runs it
    with the check, and also interrupts and resumes it; the search itself:
    tests/test_worst_case.py)."""
    config = tiny_config
    full = tmp_path / "full"
    rc = _main(config, full)
    validation = json.loads((full / "validation.json").read_text())
    assert rc == (0 if validation["improved"] else tuning.EXIT_NOT_IMPROVED)
    assert validation["worst_case"] == {"searched": False}
    assert "## Verdict" in (full / "report.md").read_text()
    for name in ("gains.json", "history.json", "history.csv", "loss_curve.png", "checkpoint.jhck"):
        assert (full / name).exists(), name
    jh.control.gains_from_dict(json.loads((full / "gains.json").read_text()))
    for key in ("before", "after"):
        assert validation[key]["samples"] == TINY["samples_val"]
        assert set(validation[key]["rms_position_error_m"]) >= {"mean", "p95", "max", "cvar90"}
    history = json.loads((full / "history.json").read_text())
    assert [r["step"] for r in history["validation"]] == [0, 2, 4]
    assert "update step traced 1 time(s)" in (full / "report.md").read_text()
    capsys.readouterr()
    assert _main(config, full, "--resume", "--steps", "6") == 2
    assert "budget.steps: checkpoint 4, now 6" in capsys.readouterr().err
    before = (full / "gains.json").read_bytes()
    assert _main(config, full) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert (full / "gains.json").read_bytes() == before


@pytest.mark.slow
def test_cli_outputs_resume_and_single_compile(tiny_checked_config, tmp_path, capsys):
    full, split = tmp_path / "full", tmp_path / "split"
    rc = _main(tiny_checked_config, full)
    validation = json.loads((full / "validation.json").read_text())
    # Exit code 3 exactly when the tuned gains are worse than the design gains somewhere.
    assert rc == (0 if validation["improved"] else tuning.EXIT_NOT_IMPROVED)
    assert validation["worst_case"]["searched"] and "## Verdict" in (full / "report.md").read_text()
    for name in (
        "gains.json",
        "validation.json",
        "history.json",
        "history.csv",
        "report.md",
        "loss_curve.png",
        "validation_distribution.png",
        "trajectories.png",
        "checkpoint.jhck",
    ):
        assert (full / name).exists(), name
    gains = json.loads((full / "gains.json").read_text())
    jh.control.gains_from_dict(gains)  # loadable as the sweep CLI's --gains
    validation = json.loads((full / "validation.json").read_text())
    for key in ("before", "after"):
        summary = validation[key]
        assert summary["samples"] == TINY["samples_val"]
        for metric in ("rms_position_error_m", "rms_force_error_N", "saturation_fraction"):
            assert set(summary[metric]) >= {"mean", "p50", "p95", "p99", "max", "cvar90"}
    assert validation["before"] != validation["after"]
    wall = validation["wall_s"]
    assert set(wall) == {"optimiser", "validation", "worst_case_check", "report_checks"}
    assert all(v >= 0 for v in wall.values()) and wall["report_checks"] >= wall["worst_case_check"]
    history = json.loads((full / "history.json").read_text())
    assert [r["step"] for r in history["validation"]] == [0, 2, 4]
    assert "update step traced 1 time(s)" in (full / "report.md").read_text()

    # Interrupted after 3 steps, then resumed: the same result as the uninterrupted run.
    assert _main(tiny_checked_config, split, "--stop-after", "3") == 0
    assert not (split / "gains.json").exists()
    assert _main(tiny_checked_config, split, "--resume") == rc
    assert json.loads((split / "gains.json").read_text()) == gains
    resumed = json.loads((split / "validation.json").read_text())
    assert resumed["after"] == validation["after"]
    again = json.loads((split / "history.json").read_text())
    assert _without_wall_time(again) == _without_wall_time(history)
    # The update step compiled once for all three invocations (same config, one process).
    setup = tuning.make_setup(tuning.load_config(tiny_checked_config))
    counter, update, _ = tuning._setup.cached(setup, "adam_update", lambda: None)
    assert counter.count == 1 and update._cache_size() == 1

    # Resuming with another configuration is refused, naming the setting that differs.
    capsys.readouterr()
    assert _main(tiny_checked_config, split, "--resume", "--steps", "6") == 2
    assert "budget.steps: checkpoint 4, now 6" in capsys.readouterr().err
    # A second fresh run into the same --out is refused (nothing overwritten silently) ...
    before = (full / "gains.json").read_bytes()
    assert _main(tiny_checked_config, full) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert (full / "gains.json").read_bytes() == before
    # ... unless --overwrite: the old outputs go first, so none survives an interruption.
    assert _main(tiny_checked_config, full, "--overwrite", "--stop-after", "1") == 0
    assert not (full / "gains.json").exists() and (full / "checkpoint.jhck").exists()


@pytest.mark.slow
def test_cmaes_baseline_spends_the_same_budget_and_resumes(tiny_config, tmp_path):
    full, split = tmp_path / "cma", tmp_path / "cma_split"
    rc = _main(tiny_config, full, "--method", "cmaes")
    assert rc in (0, tuning.EXIT_NOT_IMPROVED)
    history = json.loads((full / "history.json").read_text())
    assert history["train"][-1]["trajectories"] == TINY["steps"] * TINY["batch"]
    gains = json.loads((full / "gains.json").read_text())
    design = jh.control.gains_to_dict(jh.design_gains(jh.load_axis("bucket")))
    # Inside the same box as Adam's (M >= its design value): the distribution mean is mapped
    # into the bounds (pycma's unbounded mean can lie outside).
    bounds = tuning.GainParametrisation(jh.design_gains(jh.load_axis("bucket"))).bounds
    for k in tuning.DEFAULT_TRAINABLE:
        lo, hi = bounds[k]
        assert lo * (1 - 1e-12) <= gains[k] / design[k] <= hi * (1 + 1e-12), k
    assert _main(tiny_config, split, "--method", "cmaes", "--stop-after", "1") == 0
    assert _main(tiny_config, split, "--method", "cmaes", "--resume") == rc
    assert json.loads((split / "gains.json").read_text()) == gains
    # The options only Adam reads (tuning._reuse.ADAM_ONLY_FIELDS: a benchmark reuses a CMA-ES
    # run across them) leave the CMA-ES run as it was, every one changed at once.
    from tuning._reuse import ADAM_ONLY_FIELDS, BUDGET_FIELDS

    adam_only = {
        "adam_b1": 0.5,
        "adam_b2": 0.9,
        "clip_norm": 0.1,
        "final_lr_fraction": 0.5,
        "learning_rate": 0.3,
        "val_steps": [1, 3],
        "warmup_steps": 1,
    }
    assert set(adam_only) == ADAM_ONLY_FIELDS
    default = tuning.TuningConfig()
    assert all(default.replace(**{k: v}) != default for k, v in adam_only.items())
    # ... and so do BUDGET_FIELDS where Adam's trajectory budget stays: 2 x 2 + 3 x 4 = 4 x 4.
    budget = {"early_batch": 2, "early_steps": 2, "steps": 5}
    assert set(budget) == BUDGET_FIELDS
    assert tuning.config_from_dict({**TINY, **budget}).budget.train_trajectories == 16
    base = {**TINY, "check_worst_case_starts": 0}  # as tiny_config
    other = _write_config(tmp_path / "adam_only.toml", {**base, **adam_only, **budget})
    assert _main(other, tmp_path / "cma_other", "--method", "cmaes") == rc
    assert json.loads((tmp_path / "cma_other" / "gains.json").read_text()) == gains


@pytest.mark.slow
def test_paired_acceptance_test_undoes_steps_that_fail_the_shared_plants(tmp_path):
    """A learning rate far too large (1 in log-gain units): steps that raise the shared half's
    cost above accept_factor x, or fail too many plants, are undone -- the gains go back to
    those before the previous step and the step size is halved -- instead of ending the run."""
    config = tuning.config_from_dict(dict(TINY, steps=5, learning_rate=1.0, warmup_steps=0))
    setup = tuning.make_setup(config)
    run = tuning.run_adam(setup, tmp_path, progress=False)
    train = run.history["train"]
    design = setup.param.gains_dict(setup.param.init(jnp.float64))
    names = [f"gain_{k}" for k in design]
    undone = [i for i, r in enumerate(train) if r["action"] != "accepted"]
    assert undone, "expected at least one undone step at this learning rate"
    for i in undone:
        back = train[i - 2] if i >= 2 else {f"gain_{k}": v for k, v in design.items()}
        assert [train[i][n] for n in names] == pytest.approx([back[n] for n in names], rel=1e-12)
        scale = train[i]["learning_rate"] / train[i - 1]["learning_rate"]
        assert scale < 0.75  # halved (the schedule itself changes by far less per step)
    assert all(r["paired_ratio"] is None or r["paired_ratio"] >= 0 for r in train)
    assert np.isfinite(run.after["rms_position_error_m"]["cvar90"])


@pytest.fixture(scope="module")
def early_curve_run(tmp_path_factory):
    """One Adam run with an early phase (early_batch = 2 for early_steps = 2, then batch = 4)
    and a learning curve on the first 4 of the 8 validation plants (val_curve_samples = 4)."""
    table = dict(TINY, steps=4, early_batch=2, early_steps=2, val_curve_samples=4)
    config = tuning.config_from_dict(table)
    assert config.budget.train_trajectories == 2 * 2 + 2 * 4
    setup = tuning.make_setup(config)
    return setup, tuning.run_adam(setup, tmp_path_factory.mktemp("early"), progress=False)


@pytest.mark.slow
def test_early_phase_takes_small_minibatches_then_the_full_size(early_curve_run):
    """early_batch = 2 for early_steps = 2, then batch = 4: the trajectory count grows by 2,
    2, then 4 per step (the budget train_trajectories), each step's minibatch loss is the
    objective's on that many plants of the step's draw, and each size compiles once."""
    setup, run = early_curve_run
    config = setup.config
    train = run.history["train"]
    assert [r["train_trajectories"] for r in train] == [2, 4, 8, 12]
    assert run.after["trajectories"]["train"] == 12
    assert run.trace_count == 2  # one program per minibatch size
    # The first step's loss: the design gains on the first 2-plant draw (not on 4 plants).
    key = jax.random.key(config.seed)
    paired = tuning._steps.uses_paired_test(setup)
    theta0 = setup.param.init(jnp.float64)
    for size, expect_equal in ((2, True), (4, False)):
        batch = tuning._steps.minibatch(setup.pool, key, jnp.asarray(0), size, overlap=paired)
        loss, _ = setup.objective.loss(theta0, batch)
        close = float(loss) == pytest.approx(train[0]["loss"], rel=1e-9)
        assert close == expect_equal, size


@pytest.mark.slow
def test_learning_curve_is_the_first_validation_plants_and_the_ends_the_whole_set(
    early_curve_run,
):
    """val_curve_samples: the curve's records are on the first 4 of 8 validation plants, each
    equal to an independent sweep of those 4 plants alone; the design and result summaries
    cover all 8, and the curve's end points come from the same sweeps."""
    setup, run = early_curve_run
    curve = run.history["validation"]
    assert [r["step"] for r in curve] == [0, 2, 4]
    assert [r["samples"] for r in curve] == [4, 4, 4]
    assert run.before["samples"] == run.after["samples"] == 8
    first = setup.val.take(slice(0, 4))
    for rec, theta in ((curve[0], setup.param.init(jnp.float64)), (curve[-1], run.theta)):
        alone, _ = tuning.evaluate(setup, theta, first)
        assert rec["loss"] == pytest.approx(alone["loss"]["loss"], rel=1e-12)
        cvar = alone["rms_position_error_m"]["cvar90"]
        assert rec["rms_position_cvar90_m"] == pytest.approx(cvar, rel=1e-12)
    # The whole-set summary is not the curve's (the other 4 plants count): its mean differs
    # from the first 4 plants' (a CVaR90 of 8 plants is about their worst one, which may be
    # among the first 4 and then equal to the curve's).
    whole = run.after["rms_position_error_m"]["mean"]
    assert whole != pytest.approx(alone["rms_position_error_m"]["mean"], rel=1e-9)


def test_limit_cycle_plants_are_named_with_their_place_in_the_box():
    from types import SimpleNamespace

    from tuning._checks import limit_cycle_plants

    setup = tuning.make_setup(tuning.config_from_dict(dict(TINY)))
    error = np.full(TINY["samples_val"], 1e-4)
    error[3] = 5e-3  # far above 5x the CVaR90 of the others
    status = np.zeros(TINY["samples_val"], np.int32)
    status[5] = 1  # an invalid plant is not a limit cycle, whatever its error
    error[5] = 1.0
    result = SimpleNamespace(metrics=SimpleNamespace(rms_position_error_m=error), status=status)
    summary = {"rms_position_error_m": {"cvar90": 2e-4}}
    cycles = limit_cycle_plants(setup, result, summary)
    assert cycles["count"] == 1 and cycles["plants"][0]["index"] == 3
    assert cycles["threshold_m"] == pytest.approx(1e-3)
    mass = float(setup.val.plant.mass[3]) / float(setup.nominal.mass)
    assert cycles["plants"][0]["quantities"]["mass"] == pytest.approx(mass, rel=1e-12)
    assert cycles["ranges"]["mass"] == pytest.approx([mass, mass])


def test_stability_barrier_margins_against_their_formulas():
    from tuning._barriers import make_barrier

    nominal = jh.load_axis("bucket")
    unc = jh.default_uncertainty()
    barrier = make_barrier(nominal, unc, jh.SimulationOptions())
    m, w = float(nominal.mass), float(nominal.viscous_friction)
    assert barrier.mass_max == pytest.approx(m * unc["mass"].hi)  # the heaviest plant
    r = unc["valve_flow_gain"].hi * unc["bulk_modulus"].hi
    g = jh.design_gains(nominal)
    q = {k: float(v) for k, v in barrier.ratios(g).items()}
    kp, kv, K, phi, L1 = (float(getattr(g, n)) for n in ("k_p", "k_v", "K", "phi", "L1"))
    assert q["force_loop"] == pytest.approx(K / phi * 0.002 * r / 2.0, rel=1e-12)
    assert q["observer"] == pytest.approx(1.5 * np.sqrt(kp / m) / (L1 + w / m), rel=1e-12)
    zeta = (kv + w) / (2 * np.sqrt(kp * 2 * m))
    assert zeta == pytest.approx(1.87, abs=0.01)  # the design rules' damping at 2x mass
    assert q["damping"] == pytest.approx(0.25 / zeta, rel=1e-12)
    assert float(barrier(g)) == 0.0  # the design gains sit far inside every edge
    # k_p x4, k_v x0.25: damping at the heaviest plant 0.23 < 0.25, past its edge
    low = dataclasses.replace(g, k_p=jnp.asarray(4 * kp), k_v=jnp.asarray(0.25 * kv))
    q_low = float(barrier.ratios(low)["damping"])
    assert q_low > 1.0
    onset = barrier.onset
    expected = barrier.weight * max(q_low - onset, 0) ** 2 / (1 - onset) ** 2
    others = {k: float(v) for k, v in barrier.ratios(low).items() if k != "damping"}
    expected += sum(
        barrier.weight * max(v - onset, 0) ** 2 / (1 - onset) ** 2 for v in others.values()
    )
    assert float(barrier(low)) == pytest.approx(expected, rel=1e-12)
    off = dataclasses.replace(barrier, edge_damping=0.0)
    assert "damping" not in off.ratios(low)


def test_too_many_failures_stop_the_run(tiny_config, tmp_path):
    setup = tuning.make_setup(tuning.load_config(tiny_config))
    pool = setup.pool
    bad = eqx.tree_at(lambda s: s.plant.mass, pool, jnp.full_like(pool.plant.mass, jnp.nan))
    broken = dataclasses.replace(setup, pool=bad)
    with pytest.raises(jh.batch.TooManyFailuresError, match="training step 0: 4 of 4"):
        tuning.run_adam(broken, tmp_path, progress=False)


def _default_config_file():
    from pathlib import Path

    return Path(__file__).resolve().parents[1] / "tuning" / "configs" / "default.toml"


def test_default_config_file_has_the_modal_barrier_on():
    """tuning/configs/default.toml writes out the default; the default setup's barrier has the
    modal-damping margin on."""
    from tuning._config import TuningConfig, load_config

    path = _default_config_file()
    assert load_config(path, TuningConfig()) == TuningConfig()
    assert TuningConfig().barrier.barrier_modal_scale > 0
    setup_barrier = tuning.make_setup(tuning.config_from_dict(TINY)).objective.barrier
    assert setup_barrier.modal_scale == TuningConfig().barrier.barrier_modal_scale


def test_default_config_file_has_the_light_corner_margin_on():
    """tuning/configs/default.toml's values are the default's, and the default setup's barrier
    has the light-corner margin on."""
    from tuning._config import TuningConfig, load_config

    path = _default_config_file()
    assert load_config(path, TuningConfig()) == TuningConfig()
    assert load_config(path) == TuningConfig()
    assert TuningConfig().barrier.barrier_light_modal_scale > 0
    setup_barrier = tuning.make_setup(tuning.config_from_dict(TINY)).objective.barrier
    assert setup_barrier.light_modal_scale == TuningConfig().barrier.barrier_light_modal_scale


def test_default_config_file_sets_the_peak_learning_rate():
    """tuning/configs/default.toml is the default, and the default optimiser peaks at its
    learning rate."""
    from tuning._config import TuningConfig, load_config

    path = _default_config_file()
    assert load_config(path) == TuningConfig()
    assert TuningConfig().optimiser.learning_rate == 0.08
    _, schedule = tuning.make_optimizer(TuningConfig())
    peak = max(float(schedule(k)) for k in range(TuningConfig().budget.steps))
    assert peak == pytest.approx(0.08, rel=1e-6)


def test_every_shipped_config_loads():
    """Each tuning/configs/*.toml is a valid config (load_config refuses unknown fields and
    bad values); compare.toml, the one tuning/compare.py names, keeps the equal-budget
    comparison's constant minibatch and no sliding-demand penalty."""
    from tuning._config import load_config

    root = _default_config_file().parent
    paths = sorted(root.glob("*.toml"))
    assert {"compare.toml", "default.toml"} <= {path.name for path in paths}
    for path in paths:
        load_config(path)
    compare = load_config(root / "compare.toml")
    assert (compare.budget.early_steps, compare.barrier.sliding_weight) == (0, 0.0)
    default = load_config(root / "default.toml")
    assert compare.budget.train_trajectories == default.budget.train_trajectories
    # default.toml spells these out: a changed default fails the tests comparing it with
    # TuningConfig().
    import tomllib

    written = tomllib.loads((root / "default.toml").read_text())["tuning"]
    assert set(written["budget"]) >= {"steps", "early_batch", "early_steps"}
    assert set(written["optimiser"]) >= {"learning_rate", "warmup_steps", "adam_b1", "adam_b2"}
    assert set(written["validation"]) >= {"val_steps"}
    assert set(written["barrier"]) >= {"sliding_weight", "barrier_modal_scale"}
    assert set(written["barrier"]) >= {"barrier_light_modal_scale"}


def test_default_config_file_has_the_momentum_early_phase_and_sliding_penalty():
    """tuning/configs/default.toml is the default: momentum 0.7, the early phase and the
    sliding-demand penalty on; the default setup's objective carries that penalty."""
    from tuning._config import TuningConfig, load_config

    assert load_config(_default_config_file()) == TuningConfig()
    assert TuningConfig().optimiser.adam_b1 == 0.7
    default = TuningConfig()
    assert (default.budget.early_batch, default.budget.early_steps) == (8, 30)
    assert default.barrier.sliding_weight == 1.0
    sliding = tuning.make_setup(tuning.config_from_dict(TINY)).objective.sliding
    assert sliding is not None and sliding.weight == 1.0 and sliding.onset == 1.0


def test_cli_early_steps_turns_the_early_phase_off_or_names_the_field(capsys):
    parser = optimize.build_parser()
    config = optimize.config_from_args(
        parser.parse_args(["--steps", "20", "--early-steps", "0"]), parser
    )
    assert (config.budget.steps, config.budget.early_steps, config.budget.early_batch) == (20, 0, 0)
    config = optimize.config_from_args(parser.parse_args(["--early-steps", "10"]), parser)
    assert (config.budget.early_steps, config.budget.early_batch) == (10, 8)
    # --steps at or below the default early phase: an error that says how to turn it off.
    with pytest.raises(SystemExit) as err:
        optimize.config_from_args(parser.parse_args(["--steps", "20"]), parser)
    assert err.value.code == 2
    message = capsys.readouterr().err
    assert "tuning.budget.early_steps" in message and "--early-steps 0" in message


def test_learning_curve_steps_dense_early_then_sparse():
    """The default curve: at 80, 160, ..., 640 trajectories, then every 320 (the points of
    120 steps x 16 validated every 5 steps to 40, then every 20, which the early phase's
    8-plant steps reach at steps 10, 20, 30); val_steps = () falls back to val_every; the
    last step is never a curve point."""
    config = tuning.TuningConfig()
    points = [k for k in range(config.budget.steps + 1) if config.validates_at(k)]
    assert points == [10, 20, 30, 35, 40, 45, 50, 55, 75, 95, 115]
    trajectories = [sum(config.budget.batch_at(j) for j in range(k)) for k in points]
    assert trajectories == [80, 160, 240, 320, 400, 480, 560, 640, 960, 1280, 1600]
    assert sum(config.budget.batch_at(j) for j in range(config.budget.steps)) == 1920
    plain = config.replace(val_steps=())
    assert [k for k in range(136) if plain.validates_at(k)] == list(range(10, 135, 10))
    short = config.replace(steps=40, val_steps=(5, 10, 15))
    assert [k for k in range(41) if short.validates_at(k)] == [5, 10, 15]


def test_config_errors_name_the_field(tmp_path):
    with pytest.raises(ValueError, match="unknown field"):
        tuning.config_from_dict({"stepz": 3})
    with pytest.raises(ValueError, match="tuning.budget.batch"):
        tuning.BudgetConfig(batch=0)
    with pytest.raises(ValueError, match="tuning.budget.batch"):
        tuning.TuningConfig().replace(batch=0)
    with pytest.raises(ValueError, match="tuning.loss: unknown field 'alpha'"):
        tuning.config_from_dict({"loss": {"alpha": 0.5}})
    bad = tmp_path / "bad.toml"
    bad.write_text("[tuning]\nsteps = 'many'\n")
    with pytest.raises(ValueError, match="bad.toml: tuning.budget.steps"):
        tuning.load_config(bad)
    bad.write_text("[tuning.budget]\nsteps = 'many'\n")
    with pytest.raises(ValueError, match="bad.toml: tuning.budget.steps: expected int"):
        tuning.load_config(bad)
    # Each of these used to pass validation and fail later with a traceback.
    for table, message in (
        ({"bounds": {"K": [2, 10]}}, "tuning.bounds.K: need 0 < lower <= 1 <= upper"),
        ({"bounds": {"K": ["a", 2]}}, "tuning.bounds.K: must be"),
        ({"trainable": ["Q"]}, "tuning.trainable: unknown gain"),
        ({"trainable": []}, "tuning.trainable: at least one"),
        ({"loss": {"cvar_weight": "x"}}, "tuning.loss.cvar_weight: must be a number"),
        ({"samples_val": 10**12}, "samples_val 1000000000000 .* GiB of memory"),
        ({"val_duration_s": 1e9}, "val_duration_s 1e\\+09 s needs about"),
        ({"val_steps": [10, 5]}, "tuning.validation.val_steps: must be increasing"),
        ({"val_steps": [0, 5]}, "tuning.validation.val_steps: must be increasing integers >= 1"),
        ({"val_steps": 5}, "tuning.validation.val_steps: must be a list"),
        ({"adam_b1": 1.0}, "tuning.optimiser.adam_b1: must be a number in \\[0, 1\\)"),
        ({"adam_b2": -0.1}, "tuning.optimiser.adam_b2: must be a number in \\[0, 1\\)"),
        (
            {"barrier_light_modal_scale": -0.25},
            "tuning.barrier.barrier_light_modal_scale: must be a",
        ),
        (
            {"early_batch": 8, "early_steps": 0},
            "tuning.budget.early_steps: early_batch and early_steps",
        ),
        ({"early_batch": 0}, "tuning.budget.early_steps: early_batch and early_steps are both 0"),
        ({"early_batch": 8, "early_steps": 135}, "tuning.budget.early_steps: .* less than steps"),
        (
            {"early_batch": 4096, "early_steps": 2},
            "tuning.budget.early_batch: .* exceeds samples_train",
        ),
        (
            {"early_batch": 3, "early_steps": 2},
            "tuning.budget.early_batch: the paired acceptance test",
        ),
        (
            {"early_batch": -1, "early_steps": 2},
            "tuning.budget.early_batch: must be an integer >= 0",
        ),
        (
            {"uncertainty": {"mass": {"mode": "relative", "lo": 0.0, "hi": 0.0}}},
            "tuning.uncertainty.mass.lo",
        ),
        (
            {"uncertainty": {"supply_pressure": {"mode": "relative", "lo": 0.0, "hi": 0.0}}},
            "tuning.uncertainty.supply_pressure",
        ),
    ):
        with pytest.raises(ValueError, match=message):
            tuning.config_from_dict(table)


GROUPS = ("budget", "optimiser", "barrier", "validation", "cmaes", "report")


def test_config_is_grouped_with_unique_field_names():
    """At most 25 top-level fields; every group's field names are unique across the groups
    and the top level (a flat name identifies its field)."""
    fields = dataclasses.fields(tuning.TuningConfig)
    assert len(fields) <= 25
    assert {f.name for f in fields} >= set(GROUPS)
    names = [f.name for f in fields if f.name not in GROUPS]
    for group in GROUPS:
        names += [f.name for f in dataclasses.fields(getattr(tuning.TuningConfig(), group))]
    assert len(names) == len(set(names))
    assert {"steps", "learning_rate", "barrier_weight", "val_steps", "cmaes_popsize"} <= set(names)


def test_config_tables_nested_by_group_or_flat_give_the_same_config(tmp_path):
    flat = tuning.config_from_dict(
        {"steps": 40, "learning_rate": 0.05, "val_steps": [5], "cmaes_popsize": 4, "seed": 3}
    )
    nested = tuning.config_from_dict(
        {
            "seed": 3,
            "budget": {"steps": 40},
            "optimiser": {"learning_rate": 0.05},
            "validation": {"val_steps": [5]},
            "cmaes": {"cmaes_popsize": 4},
        }
    )
    assert flat == nested and hash(flat) == hash(nested)
    got = (nested.seed, nested.budget.steps, nested.optimiser.learning_rate)
    assert got == (3, 40, 0.05)
    assert (nested.validation.val_steps, nested.cmaes.cmaes_popsize) == ((5,), 4)
    assert nested.barrier == tuning.BarrierConfig() and nested.budget.batch == 16
    # replace: a group's field by name (the rest of the group kept), or a whole group.
    longer = nested.replace(steps=50, batch=8)
    assert (longer.budget.steps, longer.budget.batch, longer.budget.early_steps) == (50, 8, 30)
    assert longer.optimiser == nested.optimiser
    assert nested.replace(budget=tuning.BudgetConfig(steps=50)).budget.batch == 16
    # to_dict is nested as a file is, and reads back.
    table = json.loads(json.dumps(nested.to_dict()))
    assert table["budget"]["steps"] == 40 and "steps" not in table
    assert table["validation"]["val_steps"] == [5] and table["seed"] == 3
    del table["uncertainty"]  # None: the axis's default box
    assert tuning.config_from_dict(table) == nested
    path = tmp_path / "nested.toml"
    path.write_text(
        "[tuning]\nseed = 3\n[tuning.budget]\nsteps = 40\n[tuning.optimiser]\n"
        "learning_rate = 0.05\n[tuning.validation]\nval_steps = [5]\n"
        "[tuning.cmaes]\ncmaes_popsize = 4\n"
    )
    assert tuning.load_config(path) == nested
    for table, message in (
        ({"budget": {"learning_rate": 0.1}}, r"tuning.budget: unknown field\(s\) learning_rate"),
        ({"budget": 5}, "tuning.budget: must be a table of BudgetConfig fields"),
        ({"steps": 40, "budget": {"steps": 50}}, "tuning.budget.steps: given twice"),
        ({"budget": {"steps": 0}}, "tuning.budget.steps: must be an integer >= 1, got 0"),
        ({"optimiser": {"learning_rate": "x"}}, "tuning.optimiser.learning_rate: expected float"),
        ({"cmaes": {"cmaes_popsize": 1}}, "tuning.cmaes.cmaes_popsize: must be >= 2"),
        ({"report": {"chattering_limit_ratio": 0.0}}, "tuning.report.chattering_limit_ratio"),
        # Options the tuner no longer has: named, with the note that says why.
        ({"adversarial": {"adversarial_every": 1}}, "tuning.adversarial: this option was removed"),
        ({"monitor_every": 5}, "tuning.monitor_every: this option was removed"),
        (
            {"budget": {"edge_fraction": 0.2}},
            "tuning.budget.edge_fraction: this option was removed",
        ),
    ):
        with pytest.raises(ValueError, match=message):
            tuning.config_from_dict(table)
    with pytest.raises(ValueError, match="tuning: unknown field 'stepz'"):
        tuning.TuningConfig().replace(stepz=3)
    with pytest.raises(ValueError, match="tuning.average_decay: this option was removed"):
        tuning.TuningConfig().replace(average_decay=0.5)
    with pytest.raises(ValueError, match="tuning.budget: must be a BudgetConfig"):
        tuning.TuningConfig(budget={"steps": 3})


def test_resume_check_names_the_dotted_field_and_reads_a_flat_checkpoint(tmp_path):
    """A checkpoint holds the nested config; one written before the groups (flat) with the
    same values is the same run; a difference is named by its dotted field."""
    from tuning._checkpoint import check_resume
    from tuning._io import ResumeError

    config = tuning.config_from_dict(TINY)
    saved = json.loads(json.dumps(config.to_dict()))
    flat = {k: v for k, v in saved.items() if k not in GROUPS}
    for group in GROUPS:
        flat.update(saved[group])
    assert flat["steps"] == 4 and "budget" not in flat
    check_resume({"config": saved}, config, tmp_path)
    check_resume({"config": flat}, config, tmp_path)
    with pytest.raises(ResumeError, match="budget.steps: checkpoint 4, now 6"):
        check_resume({"config": saved}, config.replace(steps=6), tmp_path)
    with pytest.raises(ResumeError, match="optimiser.learning_rate: checkpoint 0.08, now 0.1"):
        check_resume({"config": flat}, config.replace(learning_rate=0.1), tmp_path)


def test_tuning_code_has_no_function_over_80_lines_and_no_file_over_500():
    import ast
    from pathlib import Path

    root = Path(tuning.__file__).parent
    long = []
    for path in sorted(root.rglob("*.py")):
        text = path.read_text()
        if len(text.splitlines()) > 500:
            long.append(f"{path.name}: {len(text.splitlines())} lines")
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                size = node.end_lineno - node.lineno + 1
                if size > 80:
                    long.append(f"{path.name}:{node.lineno} {node.name}: {size} lines")
    assert not long, long


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    st.dictionaries(
        st.sampled_from(
            ["steps", "batch", "learning_rate", "dtype", "trainable", "bounds", "loss", "seed"]
            + ["samples_val", "train_duration_s", "method", "axis", "outlier_factor", "bogus"]
            + ["val_steps", "adam_b1", "adam_b2", "barrier_light_modal_scale", "accept_floor"]
            + ["budget", "optimiser"]
        ),
        st.one_of(
            st.integers(-5, 10**13),
            st.floats(allow_nan=True, allow_infinity=True),
            st.text(max_size=5),
            st.booleans(),
            st.lists(st.one_of(st.text(max_size=3), st.floats(-1, 20)), max_size=3),
            st.dictionaries(
                st.sampled_from(
                    ["K", "k_p", "cvar_weight", "Q", "steps", "batch", "learning_rate"]
                ),
                st.one_of(st.floats(-1, 20), st.text(max_size=2), st.lists(st.floats(0, 20))),
                max_size=2,
            ),
        ),
        max_size=4,
    )
)
def test_any_tuning_table_gives_a_config_or_a_value_error_naming_a_field(table):
    """Whatever a [tuning] table holds, the result is a valid config or a ValueError that
    names the offending field; never another exception."""
    try:
        tuning.config_from_dict(table)
    except ValueError as err:
        assert str(err).startswith("tuning"), str(err)


def _summary(cvar, mx, failed=0):
    return {
        "rms_position_error_m": {"cvar90": cvar, "max": mx, "p95": cvar, "mean": cvar / 2},
        "failed": {"count": failed, "reasons": {}},
    }


def test_verdict_names_every_way_the_tuned_gains_are_worse():
    limits = {"saturation_ok": False, "chattering_ok": True}
    worst = {
        "searched": True,
        "before": {"worst_rms_position_error_m": 2e-3, "invalid_found": 0},
        "after": {"worst_rms_position_error_m": 1e-3, "invalid_found": 0},
    }
    good = tuning.verdict(_summary(4e-3, 8e-3), _summary(1e-3, 2e-3), limits, worst)
    assert good["improved"] and not good["reasons"]
    assert good["improvements"]["rms_position_cvar90"] == pytest.approx(4.0)
    assert good["warnings"] == ["mean saturated share above its limit"]
    # Better everywhere, but the valve command chatters above the limit: not improved.
    chatter = dict(
        limits,
        chattering_ok=False,
        control_tv_p95_before_V=2029.0,
        control_tv_p95_after_V=3554.0,
        control_tv_limit_V=2536.25,
    )
    loud = tuning.verdict(_summary(4e-3, 8e-3), _summary(1e-3, 2e-3), chatter, worst)
    assert not loud["improved"] and len(loud["reasons"]) == 1
    assert "chattering" in loud["reasons"][0] and "2029 -> 3554 V" in loud["reasons"][0]
    assert "limit 2536 V" in loud["reasons"][0]
    assert loud["improvements"]["rms_position_cvar90"] == pytest.approx(4.0)
    worse_wc = {**worst, "after": {"worst_rms_position_error_m": 3e-3, "invalid_found": 2}}
    bad = tuning.verdict(_summary(4e-3, 8e-3), _summary(5e-3, 9e-3, failed=1), limits, worse_wc)
    assert not bad["improved"]
    text = " | ".join(bad["reasons"])
    for phrase in (
        "CVaR90",
        "max RMS",
        "invalid validation runs",
        "worst-case search error",
        "more invalid plants",
    ):
        assert phrase in text, phrase
    cycle = tuning.verdict(_summary(4e-3, 8e-3), _summary(1e-3, 6e-3), limits, worst)
    assert not cycle["improved"] and "limit cycle" in cycle["reasons"][0]


def test_cli_exits_3_and_says_so_when_the_tuned_gains_are_worse(
    tiny_config, tmp_path, capsys, monkeypatch
):
    import tuning._report as report

    def worse(*args):
        return {
            "improved": False,
            "reasons": ["validation CVaR90 got worse"],
            "warnings": [],
            "improvements": {},
        }

    monkeypatch.setattr(report, "verdict", worse)
    assert _main(tiny_config, tmp_path / "worse") == tuning.EXIT_NOT_IMPROVED == 3
    validation = json.loads((tmp_path / "worse" / "validation.json").read_text())
    assert validation["improved"] is False and validation["reasons"]
    err = capsys.readouterr().err
    assert "WORSE than the design-rule gains" in err and "exit code 3" in err
    assert "NOT improved" in (tmp_path / "worse" / "report.md").read_text()


def test_cli_exits_3_when_the_tuned_gains_chatter_above_the_limit(
    tiny_config, tmp_path, capsys, monkeypatch
):
    """The real verdict on limits whose chattering check failed (the p95 total variation of
    the valve command above chattering_limit_ratio x the design gains'): exit 3, the reason
    in validation.json, on stderr and in report.md."""
    import tuning._report as report

    real = report.limits_check

    def chattering(before, after, config):
        limits = real(before, after, config)
        limits["control_tv_limit_V"] = 0.5 * limits["control_tv_p95_after_V"]
        return dict(limits, chattering_ok=False)

    monkeypatch.setattr(report, "limits_check", chattering)
    assert _main(tiny_config, tmp_path / "loud") == tuning.EXIT_NOT_IMPROVED == 3
    validation = json.loads((tmp_path / "loud" / "validation.json").read_text())
    assert validation["improved"] is False
    assert any("chattering" in r for r in validation["reasons"]), validation["reasons"]
    err = capsys.readouterr().err
    assert "chattering" in err and "exit code 3" in err
    text = (tmp_path / "loud" / "report.md").read_text()
    assert "NOT improved" in text and "EXCEEDED" in text


def test_cli_error_paths_exit_2_with_one_line(tmp_path):
    import subprocess
    import sys

    proc = subprocess.run(
        [sys.executable, "-m", "tuning.optimize", "--config", str(tmp_path / "missing.toml")],
        capture_output=True,
        text=True,
        check=False,
    )
    assert proc.returncode == 2
    last = proc.stderr.strip().splitlines()[-1]
    assert "missing.toml: config file not found" in last


def test_tuning_over_sampled_digging_tasks_holds_out_tasks():
    from tuning import TuningConfig, make_setup

    config = tuning.config_from_dict(dict(TINY, task="digging", steps=1, samples_val=4))
    setup = make_setup(config)
    for scen, n in ((setup.pool, 8), (setup.val, 4)):
        assert scen.task is not None
        assert np.shape(scen.task.reference.waypoints)[0] == n
    # Held out: the validation tasks are other draws than the training tasks.
    assert not np.allclose(
        np.asarray(setup.pool.task.reference.waypoints[:4]),
        np.asarray(setup.val.task.reference.waypoints),
    )
    with pytest.raises(ValueError, match="tuning.task"):
        TuningConfig(task="swimming")


class _InterruptedError(Exception):
    pass


def _interrupted_at(step: int):
    """An ``on_checkpoint`` that stops the run after the checkpoint of ``step``."""

    def on_checkpoint(done: int) -> None:
        if done == step:
            raise _InterruptedError(done)

    return on_checkpoint


def _resumed(run_fn, setup, folder, step):
    """``run_fn`` stopped right after its checkpoint of ``step``, then resumed."""
    with pytest.raises(_InterruptedError):
        run_fn(setup, folder, progress=False, on_checkpoint=_interrupted_at(step))
    return run_fn(setup, folder, progress=False, resume=True)


@pytest.mark.slow
@pytest.mark.parametrize(
    ("method", "task"), [("adam", "paper"), ("cmaes", "paper"), ("adam", "digging")]
)
def test_a_run_killed_after_its_last_checkpoint_resumes_to_the_same_result(tmp_path, method, task):
    """Stopped after the checkpoint of its last step (before the result is taken), a run
    resumes to the same gains as an uninterrupted one: the Adam state from the checkpoint's
    arrays, CMA-ES's last mean from replaying its generations; over sampled tasks too, where
    the final worst-case check of the gains searches held-out tasks."""
    from tuning._checks import worst_case_check

    setup = tuning.make_setup(tuning.config_from_dict(dict(TINY, method=method, task=task)))
    run_fn = tuning.run_adam if method == "adam" else tuning.run_cmaes
    whole = run_fn(setup, tmp_path / "whole", progress=False)
    total = len(whole.history["train"])
    resumed = _resumed(run_fn, setup, tmp_path / "split", total)
    assert setup.param.gains_dict(resumed.theta) == setup.param.gains_dict(whole.theta)
    if task != "paper":
        check = worst_case_check(setup, setup.param.init(jnp.float64), whole.theta)
        assert check["tasks"] == "held-out validation tasks"
        assert np.isfinite(check["after"]["worst_rms_position_error_m"])


@pytest.mark.slow
def test_a_resumed_run_keeps_the_paired_tests_step_size(tmp_path):
    """At a learning rate that makes the paired test undo steps, a run stopped right after its
    first undone step (the learning-rate scale halved) and resumed has the same history and
    gains as an uninterrupted one."""
    table = dict(TINY, steps=5, learning_rate=1.0, warmup_steps=0)
    setup = tuning.make_setup(tuning.config_from_dict(table))
    whole = tuning.run_adam(setup, tmp_path / "whole", progress=False)
    rates = [r["learning_rate"] for r in whole.history["train"]]
    undone = [r["step"] for r in whole.history["train"] if r["action"] != "accepted"]
    assert undone and undone[0] < 5, rates  # stop right after the first undone step
    resumed = _resumed(tuning.run_adam, setup, tmp_path / "split", undone[0])
    assert [r["learning_rate"] for r in resumed.history["train"]] == rates
    assert setup.param.gains_dict(resumed.theta) == setup.param.gains_dict(whole.theta)


# -- background work (tuning._background): compiles ahead, worst-case searches ------------


def test_background_jobs_run_in_order_on_one_worker_or_on_demand():
    """One worker thread runs the jobs in submission order and hands back each value or
    exception; ``threads=0`` runs a job on the calling thread when its value is asked for
    (once), and never one that is not asked for; ``close`` drops the jobs not started."""
    import threading

    from tuning._background import Background

    calls = []

    def job(x):
        calls.append((x, threading.current_thread().name))
        return 2 * x

    def fail():
        raise RuntimeError("boom")

    worker = Background(1)
    worker.submit("a", job, 1)
    worker.submit("b", job, 2)
    worker.submit("f", fail)
    assert worker.result("b") == 4 and worker.result("a") == 2
    with pytest.raises(RuntimeError, match="boom"):
        worker.result("f")
    assert [x for x, _ in calls] == [1, 2]
    assert all(name.startswith("tuning-background") for _, name in calls)
    with pytest.raises(ValueError, match="'a'"):
        worker.submit("a", job, 3)
    started, gate = threading.Event(), threading.Event()

    def blocked():
        started.set()
        return gate.wait(10.0)

    worker.submit("blocked", blocked)
    worker.submit("dropped", job, 9)
    assert started.wait(10.0)
    threading.Timer(0.3, gate.set).start()
    worker.close()  # "dropped" is cancelled while "blocked" still runs
    assert [x for x, _ in calls] == [1, 2] and worker.done == ["a", "b", "blocked"]

    calls.clear()
    inline = Background(0)
    inline.submit("a", job, 5)
    inline.submit("never", job, 6)
    assert calls == [] and "a" in inline and "c" not in inline
    assert inline.result("a") == 10 and inline.result("a") == 10
    assert calls == [(5, threading.current_thread().name)]
    inline.close()
    assert calls == [(5, threading.current_thread().name)] and inline.done == ["a"]
    with pytest.raises(ValueError, match="threads"):
        Background(2)


def test_compile_ahead_leaves_the_program_for_the_later_call():
    """A program compiled ahead on another thread is the one a later call runs: the
    function is traced and compiled once (XLA's compile events), and the value is what
    the same program gives when it is compiled by the call itself."""
    import threading

    from tuning._background import compile_ahead

    traces, compiles = [], []

    def listen(event, duration, **kwargs):
        if event.endswith("backend_compile_duration") and kwargs.get("fun_name") == "jit(f)":
            compiles.append(duration)

    def f(x, k):
        traces.append(1)
        return jnp.sin(x) * k

    ahead = jax.jit(f)
    x = jnp.linspace(0.0, 1.0, 5)
    jax.monitoring.register_event_duration_secs_listener(listen)
    try:
        worker = threading.Thread(target=compile_ahead, args=(ahead, x, jnp.asarray(2.0)))
        worker.start()
        worker.join()
        assert len(traces) == 1 and len(compiles) == 1
        y = ahead(x + 1.0, jnp.asarray(3.0))
        assert len(traces) == 1 and len(compiles) == 1 and ahead._cache_size() == 1
    finally:
        jax.monitoring.unregister_event_duration_listener(listen)
    np.testing.assert_array_equal(np.asarray(y), np.asarray(jax.jit(f)(x + 1.0, jnp.asarray(3.0))))


@pytest.mark.slow
def test_background_run_gives_the_inline_runs_outputs_and_compiles_each_update_once(tmp_path):
    """A run with the background worker (the CLI's) writes the same gains, validation and
    worst-case check, bit for bit, as the same run with everything on the main thread; the
    worker compiled both update steps (traced once each), the report's trajectory program
    (compiled once) and ran both worst-case searches."""
    from tuning._checks import _report_trajectory_program
    from tuning._report import write_outputs

    table = dict(TINY, steps=4, early_batch=2, early_steps=2, seed=20251225)
    setup = tuning.make_setup(tuning.config_from_dict(table))
    threaded = tuning.run_adam(setup, tmp_path / "threaded", progress=False, background=True)
    assert threaded.trace_count == 2  # compiled ahead: no second trace at the first call
    out = {}
    for name, run in (("threaded", threaded), ("inline", None)):
        if run is None:
            run = tuning.run_adam(setup, tmp_path / name, progress=False)
            assert run.trace_count == 2  # the same programs, reused
        jobs = run.background
        out[name] = write_outputs(tmp_path / name, setup, run, method="adam", command="test")
        out[name]["gains"] = json.loads((tmp_path / name / "gains.json").read_text())
        out[name].pop("wall_s")
        if name == "threaded":
            assert jobs.done[:2] == ["compile_early_update", "compile_update"]
            assert {"worst_case_before", "worst_case_after"} <= set(jobs.done)
            assert "compile_report_trajectories" in jobs.done
        else:  # on demand: what the report asked for (the updates were compiled already)
            assert jobs.done == ["compile_report_trajectories", "worst_case_before"] + [
                "worst_case_after"
            ]
    assert _report_trajectory_program(setup)._cache_size() == 1
    assert out["threaded"] == out["inline"]
    assert out["threaded"]["worst_case"]["searched"]

"""Robust loss terms (jaxhydro/_losses.py) against direct NumPy computations."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxhydro as jh


def _metrics(rms, force=None, tv=None, sat=None):
    n = len(rms)
    rms = jnp.asarray(rms, jnp.float64)
    z = jnp.zeros(n, jnp.float64)
    return jh.loop.Metrics(
        rms_position_error_m=rms,
        max_position_error_m=2 * rms,
        rms_force_error_N=z if force is None else jnp.asarray(force, jnp.float64),
        steady_state_error_m=rms,
        saturation_fraction=z if sat is None else jnp.asarray(sat, jnp.float64),
        control_total_variation_V=z if tv is None else jnp.asarray(tv, jnp.float64),
    )


def _numpy_cvar(values, alpha):
    # Reference: mean of the k largest for integer k = (1 - alpha) n.
    v = np.sort(np.asarray(values))[::-1]
    k = int(round((1 - alpha) * v.size))
    return v[:k].mean()


@pytest.mark.parametrize("alpha", [0.0, 0.5, 0.75, 0.9])
def test_cvar_matches_mean_of_the_worst_share(alpha):
    rng = np.random.default_rng(0)
    values = rng.lognormal(size=40)
    got = float(jh.batch.cvar(jnp.asarray(values), alpha))
    np.testing.assert_allclose(got, _numpy_cvar(values, alpha), rtol=1e-12)


def test_cvar_fractional_tail_and_small_batches():
    values = jnp.asarray([3.0, 1.0, 7.0, 5.0, 2.0])
    # k = 0.3 * 5 = 1.5: the largest with weight 1, the next with weight 0.5, divided by 1.5.
    np.testing.assert_allclose(float(jh.batch.cvar(values, 0.7)), (7.0 + 0.5 * 5.0) / 1.5)
    # k < 1 is clamped to the single worst sample.
    assert float(jh.batch.cvar(values, 0.9)) == 7.0


def test_cvar_ignores_masked_samples_and_nan():
    values = jnp.asarray([1.0, jnp.nan, 4.0, 100.0, 2.0, 3.0])
    valid = jnp.asarray([True, False, True, False, True, True])
    got = float(jh.batch.cvar(values, 0.5, valid))
    np.testing.assert_allclose(got, _numpy_cvar([1.0, 4.0, 2.0, 3.0], 0.5))
    assert float(jh.batch.cvar(values, 0.5, jnp.zeros(6, bool))) == 0.0


def test_cvar_gradient_is_uniform_on_the_tail():
    values = jnp.asarray([0.5, 4.0, 1.0, 3.0, 2.0, 6.0, 0.1, 5.0, 0.2, 0.3])
    grad = np.asarray(jax.grad(lambda v: jh.batch.cvar(v, 0.7))(values))
    expected = np.where(np.isin(np.asarray(values), [6.0, 5.0, 4.0]), 1 / 3, 0.0)
    np.testing.assert_allclose(grad, expected, atol=1e-15)


def test_sample_costs_follow_the_definition():
    config = jh.LossConfig(
        position_scale_m=2e-3,
        force_weight=0.5,
        force_scale_N=100.0,
        chattering_weight=0.2,
        chattering_scale_V_per_s=50.0,
        saturation_weight=3.0,
    )
    m = _metrics([1e-3, 4e-3], force=[10.0, 300.0], tv=[20.0, 400.0], sat=[0.0, 0.25])
    costs = jh.batch.sample_costs(m, jnp.zeros(2, jnp.int32), config, scored_time=4.0)
    expected = [
        (0.5) ** 2 + 0.5 * 0.1**2 + 0.2 * (20.0 / 4.0) / 50.0 + 0.0,
        (2.0) ** 2 + 0.5 * 3.0**2 + 0.2 * (400.0 / 4.0) / 50.0 + 3.0 * 0.25,
    ]
    np.testing.assert_allclose(np.asarray(costs.total), expected, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(costs.position), [0.25, 4.0], rtol=1e-12)
    loss, info = jh.batch.aggregate(costs, config)
    # Two samples, alpha 0.9: CVaR is the worst sample.
    np.testing.assert_allclose(float(loss), np.mean(expected) + max(expected), rtol=1e-12)
    assert float(info.failed) == 0.0


def test_chattering_limit_adds_a_hinge_above_the_limit_only():
    # TV rates 5, 95 and 150 V/s (scored over 4 s) against a 100 V/s limit: only the third
    # sample is above it, by half; its hinge term is w_lim * 0.5.
    tv = jnp.asarray([20.0, 380.0, 600.0])
    base = jh.LossConfig(chattering_weight=0.2, chattering_scale_V_per_s=50.0)
    limited = jh.LossConfig(
        chattering_weight=0.2,
        chattering_scale_V_per_s=50.0,
        chattering_limit_V_per_s=100.0,
        chattering_limit_weight=3.0,
    )

    def chattering(config, tv):
        m = _metrics([1e-3] * 3, tv=tv)
        return jh.batch.sample_costs(m, jnp.zeros(3, jnp.int32), config, scored_time=4.0)

    rate = np.asarray(tv) / 4.0
    np.testing.assert_allclose(np.asarray(chattering(base, tv).chattering), 0.2 * rate / 50.0)
    expected = 0.2 * rate / 50.0 + 3.0 * np.maximum(rate / 100.0 - 1.0, 0.0)
    got = chattering(limited, tv)
    np.testing.assert_allclose(np.asarray(got.chattering), expected, rtol=1e-12)
    np.testing.assert_allclose(
        np.asarray(got.total) - np.asarray(chattering(base, tv).total), [0.0, 0.0, 1.5]
    )
    # d cost / d TV: w_TV / (T TV_ref) below the limit, plus w_lim / (T TV_lim) above it,
    # against central differences
    grad = np.asarray(jax.grad(lambda x: jnp.sum(chattering(limited, x).total))(tv))
    np.testing.assert_allclose(grad, [0.001, 0.001, 0.001 + 3.0 / 400.0], rtol=1e-12)
    for i in (0, 2):
        d = jnp.zeros(3).at[i].set(1e-3)
        fd = (
            jnp.sum(chattering(limited, tv + d).total) - jnp.sum(chattering(limited, tv - d).total)
        ) / 2e-3
        np.testing.assert_allclose(float(fd), grad[i], rtol=1e-8)


def test_failed_samples_are_masked_without_nan_in_gradients():
    rms = jnp.asarray([1e-3, jnp.nan, 2e-3, 3e-3, jnp.inf])
    status = jnp.asarray([0, 1, 0, 2, 0], jnp.int32)  # sample 3 finite but flagged

    config = jh.LossConfig(failure_cost=0.0)  # failed samples left out of mean and CVaR

    def loss(rms):
        return jh.robust_loss(_metrics(rms), status, config, scored_time=1.0)

    value, info = loss(rms)
    # Only samples 0 and 2 count: costs 1 and 4 -> mean 2.5, CVaR (k clamped to 1) 4.
    np.testing.assert_allclose(float(value), 2.5 + 4.0)
    assert float(info.failed) == 3.0 and float(info.samples) == 5.0
    grad = np.asarray(jax.grad(lambda r: loss(r)[0])(rms))
    assert np.all(np.isfinite(grad))
    np.testing.assert_allclose(grad[[1, 3, 4]], 0.0)
    # d/dr of (r/1mm)^2 / 2 (mean) = r / 1e-6 at sample 0; sample 2 also gets the CVaR term.
    np.testing.assert_allclose(grad[0], 1e-3 / 1e-6, rtol=1e-12)
    np.testing.assert_allclose(grad[2], 2e-3 / 1e-6 + 2 * 2e-3 / 1e-6, rtol=1e-12)
    # Forward mode too.
    _, tangent = jax.jvp(lambda r: loss(r)[0], (rms,), (jnp.ones(5),))
    assert np.isfinite(float(tangent))


def test_check_failures_threshold_and_message():
    config = jh.LossConfig(max_failure_fraction=0.25)
    status = jnp.asarray([0, 1, 0, 0], jnp.int32)
    _, info = jh.robust_loss(_metrics([1e-3] * 4), status, config, scored_time=1.0)
    jh.batch.check_failures(info, config)  # 1 of 4 = 0.25: tolerated
    _, info = jh.robust_loss(_metrics([1e-3] * 4), status.at[2].set(1), config, scored_time=1.0)
    with pytest.raises(jh.batch.TooManyFailuresError, match="2 of 4 simulations failed"):
        jh.batch.check_failures(info, config, "step 7")


@pytest.mark.parametrize(
    "field, value",
    [
        ("position_scale_m", 0.0),
        ("force_weight", -1.0),
        ("cvar_alpha", 1.0),
        ("chattering_limit_V_per_s", -1.0),
        ("chattering_limit_weight", float("nan")),
    ],
)
def test_loss_config_names_bad_field(field, value):
    with pytest.raises(ValueError, match=f"LossConfig.{field}"):
        jh.LossConfig(**{field: value})


def test_failed_samples_count_at_the_failure_cost_with_zero_gradient():
    # Every validity bit of the simulation marks a sample invalid, not only non-finite runs.
    bits = [
        jh.RESULTS.left_stroke,
        jh.RESULTS.observer_implausible,
        jh.RESULTS.pressure_pinned,
        jh.RESULTS.large_error,
    ]
    rms = jnp.asarray([1e-3, 2e-3, 5e-2, 5e-2, 5e-2, 5e-2])
    status = jnp.asarray([0, 0, *bits], jnp.int32)
    config = jh.LossConfig(failure_cost=100.0, cvar_alpha=0.5)

    def loss(r):
        return jh.robust_loss(_metrics(r), status, config, scored_time=1.0)

    value, info = loss(rms)
    costs = np.array([1.0, 4.0, 100.0, 100.0, 100.0, 100.0])
    # mean of all six, CVaR50 = mean of the worst three (all failures).
    np.testing.assert_allclose(float(value), costs.mean() + 100.0, rtol=1e-12)
    assert float(info.failed) == 4.0
    grad = np.asarray(jax.grad(lambda r: loss(r)[0])(rms))
    np.testing.assert_allclose(grad[2:], 0.0)
    np.testing.assert_allclose(grad[0], 2 * 1e-3 / 1e-6 / 6, rtol=1e-12)
    # A failure never scores better than a valid sample with a large error.
    worse, _ = jh.robust_loss(
        _metrics(rms), status.at[1].set(jh.RESULTS.large_error), config, scored_time=1.0
    )
    assert float(worse) > float(value)

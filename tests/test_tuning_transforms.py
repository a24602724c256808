"""The Adam run's step-shaping pieces (tuning._transforms) and acceptance tests
(tuning._acceptance), each against a hand computation; and the chain against the formulation
it replaced (Adam's update, then times the scale, then clipped), bit for bit."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from tuning._acceptance import halved, paired_ratio, recovered, undo_last_step
from tuning._config import TuningConfig
from tuning._config_groups import BudgetConfig, OptimiserConfig
from tuning._transforms import (
    LrScaleState,
    apply_and_project,
    make_optimizer,
    make_schedule,
    scale_by_lr_scale,
    set_lr_scale,
)


def _params():
    return {"a": jnp.asarray([0.1, -0.2, 0.3]), "b": jnp.asarray(-0.4)}


def _update(optimizer, grads, state, params):
    # optax raises a decay to an int32 count: standard promotion (the suite runs strict).
    with jax.numpy_dtype_promotion("standard"):
        return optimizer.update(grads, state, params)


# -- the learning-rate scale -----------------------------------------------------------------


def test_lr_scale_starts_at_one_multiplies_every_update_and_is_set_from_outside():
    t = scale_by_lr_scale()
    state = t.init(_params())
    assert isinstance(state, LrScaleState)
    assert state.lr_scale.dtype == jnp.float64 and float(state.lr_scale) == 1.0
    u = {"a": jnp.asarray([1.5, -2.0, 4.0]), "b": jnp.asarray(3.0)}
    state = set_lr_scale(state, 0.25)
    out, new_state = t.update(u, state)
    np.testing.assert_array_equal(out["a"], [0.375, -0.5, 1.0])  # exact: powers of two
    assert float(out["b"]) == 0.75
    assert float(new_state.lr_scale) == 0.25  # the update does not change it


def test_set_lr_scale_finds_the_piece_inside_a_chain_and_refuses_a_state_without_it():
    chain = optax.chain(optax.clip_by_global_norm(1.0), scale_by_lr_scale())
    state = set_lr_scale(chain.init(_params()), 0.5)
    assert float(state[1].lr_scale) == 0.5 and state[1].lr_scale.dtype == jnp.float64
    with pytest.raises(ValueError, match="lr_scale"):
        set_lr_scale(optax.sgd(0.1).init(_params()), 0.5)


# -- the chain -------------------------------------------------------------------------------


def _config(**changes):
    """Learning rate 0.2 without warm-up (lr(0) = 0.2), 10 steps, no early phase, clipping
    out of the way."""
    table = dict(learning_rate=0.2, warmup_steps=0, steps=10, clip_norm=1e3)
    return TuningConfig().replace(**dict(table, early_steps=0, early_batch=0, **changes))


def test_first_adam_step_is_scaled_by_the_lr_scale():
    """Adam's first step is -lr(0) s g / (|g| + eps) per element (bias-corrected moments ``g``
    and ``g^2``), s the learning-rate scale held in the state (0.5 here)."""
    optimizer, schedule = make_optimizer(_config())
    params = _params()
    grads = {"a": jnp.asarray([2.0, -3.0, 1e-12]), "b": jnp.asarray(-0.5)}
    state = set_lr_scale(optimizer.init(params), 0.5)
    updates, _ = _update(optimizer, grads, state, params)
    lr0, eps = float(schedule(0)), 1e-8
    assert lr0 == pytest.approx(0.2)

    def hand(g):
        return -lr0 * 0.5 * g / (abs(g) + eps)

    np.testing.assert_allclose(updates["a"], [hand(2.0), hand(-3.0), hand(1e-12)], rtol=1e-12)
    np.testing.assert_allclose(updates["b"], hand(-0.5), rtol=1e-12)
    # Without a scale set, the state's is 1: the plain Adam step.
    updates, _ = _update(optimizer, grads, optimizer.init(params), params)
    np.testing.assert_allclose(updates["b"], 2 * hand(-0.5), rtol=1e-12)


def _old_formulation(config, grads_seq, scales, params):
    """The update as it was written before the chain held the scale: clipping and Adam as an
    optax chain, then ``u * s``."""
    schedule = make_schedule(config)
    chain = optax.chain(
        optax.clip_by_global_norm(config.optimiser.clip_norm),
        optax.adam(schedule, b1=config.optimiser.adam_b1, b2=config.optimiser.adam_b2),
    )
    state, out = chain.init(params), []
    for g, s in zip(grads_seq, scales, strict=True):
        u, state = _update(chain, g, state, params)
        u = jax.tree.map(lambda x, s=s: x * jnp.asarray(s, x.dtype), u)
        params = optax.apply_updates(params, u)
        out.append(params)
    return out


def test_the_chain_reproduces_the_old_formulation_bit_for_bit():
    config = _config(clip_norm=0.7, steps=6, warmup_steps=2, learning_rate=0.08)
    optimizer, _ = make_optimizer(config)
    rng = np.random.default_rng(3)
    grads_seq = [
        {"a": jnp.asarray(rng.normal(size=3)), "b": jnp.asarray(rng.normal())} for _ in range(6)
    ]
    scales = [1.0, 0.5, 0.55, 0.605, 0.25, 1.0 / 3.0]
    params = _params()
    expected = _old_formulation(config, grads_seq, scales, params)
    state = optimizer.init(params)
    for g, s, want in zip(grads_seq, scales, expected, strict=True):
        state = set_lr_scale(state, jnp.asarray(s, jnp.float64))
        u, state = _update(optimizer, g, state, params)
        params = optax.apply_updates(params, u)
        for k in params:
            np.testing.assert_array_equal(params[k], want[k])


def test_apply_and_project_steps_then_projects_onto_the_box():
    params = {"a": jnp.asarray([0.0, 0.5, -0.5])}
    updates = {"a": jnp.asarray([0.25, 0.75, -0.75])}

    def project(p):
        return optax.projections.projection_box(p, {"a": -1.0}, {"a": 1.0})

    out = apply_and_project(params, updates, project)
    np.testing.assert_array_equal(out["a"], [0.25, 1.0, -1.0])  # 1.25 and -1.25 clipped


def test_schedule_warms_up_linearly_then_decays_by_a_cosine():
    config = TuningConfig(
        optimiser=OptimiserConfig(learning_rate=0.08, warmup_steps=10, final_lr_fraction=0.1),
        budget=BudgetConfig(steps=135),
    )
    s = make_schedule(config)
    lr, end = 0.08, 0.008
    assert float(s(0)) == pytest.approx(0.1 * lr, rel=1e-12)
    assert float(s(5)) == pytest.approx(0.1 * lr + 0.5 * 0.9 * lr, rel=1e-12)
    assert float(s(10)) == pytest.approx(lr, rel=1e-12)
    k = 72  # cosine: end + (peak - end) (1 + cos(pi t / T)) / 2, t = 62 of T = 125
    hand = end + (lr - end) * 0.5 * (1 + np.cos(np.pi * (k - 10) / 125))
    assert float(s(k)) == pytest.approx(hand, rel=1e-12)
    assert float(s(135)) == pytest.approx(end, rel=1e-12)


# -- the acceptance tests --------------------------------------------------------------------


def test_paired_ratio_is_the_largest_floored_ratio_and_non_finite_counts_as_infinite():
    # ratios: max(0.3, .1)/max(0.1, .1) = 3, 0.05 -> 0.01 both floored: 1, 2/1 = 2
    assert paired_ratio([0.3, 0.01, 2.0], [0.1, 0.05, 1.0], 0.1) == pytest.approx(3.0)
    assert paired_ratio([0.3, np.nan], [0.1, 1.0], 0.1) == np.inf
    assert paired_ratio([0.5, 0.5], [1.0, 2.0], 0.1) == pytest.approx(0.5)


def test_undo_last_step_only_when_there_is_one_and_it_was_worse_or_fails():
    assert undo_last_step(2.5, 2.0, True, False)
    assert not undo_last_step(2.0, 2.0, True, False)  # at the factor: kept
    assert undo_last_step(float("nan"), 2.0, True, False)  # NaN: worse
    assert not undo_last_step(None, 2.0, True, False)  # no comparison this step
    assert undo_last_step(None, 2.0, True, True)  # fails too many plants
    assert not undo_last_step(9.0, 2.0, False, True)  # nothing to undo


def test_lr_scale_halves_and_recovers_up_to_one():
    assert halved(0.5) == 0.25
    assert recovered(0.25, 1.1) == 0.25 * 1.1
    assert recovered(0.95, 1.1) == 1.0
    assert recovered(0.25, 2.0) == 0.5

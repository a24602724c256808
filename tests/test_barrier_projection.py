"""Adam's barrier projection (tuning/_objective.py, Objective.project_onto_barrier): an exact
Euclidean projection where the margin is log-linear (the force loop's K/phi), the same point
as an independent constrained solver (scipy SLSQP) where several margins are violated, the
identity where none is, and a training step that stays at the onset where, without it, the
same step goes past."""

import dataclasses
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.flatten_util import ravel_pytree
from scipy.optimize import minimize

import tuning
from tuning._setup import make_setup
from tuning._steps import make_optimizer, make_update

NAMES = ("damping", "force_loop", "modal", "modal_light", "observer")  # barrier_ratios, sorted


@pytest.fixture(scope="module")
def boom():
    config = tuning.config_from_dict(
        {
            "axis": "boom",
            "samples_train": 8,
            "samples_val": 4,
            "batch": 4,
            "train_duration_s": 0.4,
            "train_metric_start_s": 0.1,
            "val_duration_s": 0.5,
            "val_metric_start_s": 0.1,
        }
    )
    setup = make_setup(config)
    return setup, *setup.param.partition(setup.param.init(setup.dtype))


# Jitted update steps by (barrier_projection, barrier_step), shared by the tests below: a
# training step's program takes ~20 s to trace and compile, and the plain step (no
# projection, barrier_step = 0) is the same program in both tests. The learning rate is
# 0.2 in every one; a negligible step comes from the update's lr_scale argument instead.
_UPDATES: dict = {}


def _one_step(setup, start, fixed, *, projection=False, barrier_step=0.0, lr_scale=1.0):
    key = (id(setup), projection, barrier_step)  # setup: the module's one fixture
    if key not in _UPDATES:
        config = setup.config.replace(
            barrier_projection=projection,
            barrier_step=barrier_step,
            learning_rate=0.2,
            warmup_steps=0,
        )
        s = dataclasses.replace(setup, config=config)
        optimizer, _ = make_optimizer(config)
        _UPDATES[key] = (optimizer, make_update(s, optimizer))
    optimizer, update = _UPDATES[key]
    scale = jnp.asarray(lr_scale, setup.dtype)
    return update(start, fixed, optimizer.init(start), setup.pool, jnp.asarray(0), scale)


def _moved(trainable, **log_ratios):
    return eqx.tree_at(
        lambda t: [getattr(t, k) for k in log_ratios],
        trainable,
        [getattr(trainable, k) + v for k, v in log_ratios.items()],
    )


def test_force_loop_alone_is_projected_exactly_onto_its_plane(boom):
    setup, design, fixed = boom
    obj = setup.objective
    onset = obj.barrier.onset
    q0 = dict(zip(NAMES, np.asarray(obj.barrier_ratios(design, fixed)), strict=True))
    # K/phi up until q_F = 0.8: past the onset, every other ratio still inside.
    lift = math.log(0.8 / q0["force_loop"])
    point = _moved(design, K=0.5 * lift, phi=-0.5 * lift)
    q = dict(zip(NAMES, np.asarray(obj.barrier_ratios(point, fixed)), strict=True))
    assert q["force_loop"] == pytest.approx(0.8, rel=1e-12)
    assert all(q[k] < onset for k in NAMES if k != "force_loop")
    out = obj.project_onto_barrier(point, fixed, design)
    # q_F = c exp(theta_K - theta_phi): the feasible set is a half-space in log-gains, and its
    # projection moves K and phi by -/+ log(0.8 / onset) / 2, nothing else.
    # (To 1e-10: the Gram matrix carries a 1e-12 relative ridge.)
    delta = math.log(0.8 / onset)
    np.testing.assert_allclose(float(out.K), float(point.K) - delta / 2, rtol=0, atol=1e-10)
    np.testing.assert_allclose(float(out.phi), float(point.phi) + delta / 2, rtol=0, atol=1e-10)
    for name in ("k_p", "k_v", "L1", "L2", "M"):
        assert float(getattr(out, name)) == float(getattr(point, name))
    q_out = np.asarray(obj.barrier_ratios(out, fixed))
    assert q_out[NAMES.index("force_loop")] == pytest.approx(onset, rel=1e-10)


def test_inside_the_onset_the_projection_is_the_identity(boom):
    setup, design, fixed = boom
    point = _moved(design, K=0.3, k_p=0.2, L1=-0.2)
    assert np.all(np.asarray(setup.objective.barrier_ratios(point, fixed)) < 0.7)
    out = jax.jit(lambda a: setup.objective.project_onto_barrier(a, fixed, design))(point)
    for a, b in zip(jax.tree.leaves(out), jax.tree.leaves(point), strict=True):
        assert np.asarray(a).tobytes() == np.asarray(b).tobytes()


def test_several_violated_margins_meet_an_independent_constrained_solver(boom):
    """Force loop, damping and modal margins past the onset at once (K/phi up, k_p up, k_v and
    L1 down: the direction the boom's runs take); the Gauss-Newton projection and SLSQP's
    least-distance point under q <= onset agree."""
    setup, design, fixed = boom
    obj = setup.objective
    onset = obj.barrier.onset
    point = _moved(design, K=1.2, phi=-0.45, k_p=0.75, k_v=-0.55, L1=-0.45)
    q = np.asarray(obj.barrier_ratios(point, fixed))
    assert np.sum(q > onset) >= 3
    # A move of 0.6 in log-gains (the training steps' are ~0.05, which the default 6
    # iterations resolve): iterated to its fixed point.
    out = obj.project_onto_barrier(point, fixed, design, iterations=20)
    q_out = np.asarray(obj.barrier_ratios(out, fixed))
    assert np.all(q_out <= onset + 1e-9)
    assert np.any(q_out >= onset - 1e-9)  # on the boundary, not deep inside

    x0, unflatten = ravel_pytree(point)
    ratios = jax.jit(lambda v: obj.barrier_ratios(unflatten(v), fixed))
    jac = jax.jit(jax.jacrev(lambda v: obj.barrier_ratios(unflatten(v), fixed)))
    x0 = np.asarray(x0)
    ref = minimize(
        lambda x: float(np.sum((x - x0) ** 2)),
        x0,
        jac=lambda x: 2 * (x - x0),
        constraints=[
            {
                "type": "ineq",
                "fun": lambda x: onset - np.asarray(ratios(jnp.asarray(x))),
                "jac": lambda x: -np.asarray(jac(jnp.asarray(x))),
            }
        ],
        method="SLSQP",
        options={"ftol": 1e-14, "maxiter": 200},
    )
    assert ref.success, ref.message
    got = np.asarray(ravel_pytree(out)[0])
    dist_got, dist_ref = np.linalg.norm(got - x0), np.linalg.norm(ref.x - x0)
    # Not every exceeded ratio ends on its limit (here the damping margin is met by the
    # moves the others need): the least distance, not the least squares of the excesses.
    assert np.sum(np.abs(q_out - onset) < 1e-9) < np.sum(q > onset)
    # KKT at the result: the move is minus a non-negative combination of the active ratios'
    # gradients there.
    active = np.abs(q_out - onset) < 1e-9
    grads = np.asarray(jac(jnp.asarray(got)))[active]
    move = got - x0
    lam, *_ = np.linalg.lstsq(grads.T, -move, rcond=None)
    assert np.all(lam > 0)
    assert np.linalg.norm(grads.T @ lam + move) <= 1e-8 * np.linalg.norm(move)
    # SLSQP stops on its objective, the squared distance, so its point is less sharp than
    # its distance: the same distance to 1e-8, the same point to 1e-4 of it.
    np.testing.assert_allclose(dist_got, dist_ref, rtol=1e-8)
    np.testing.assert_allclose(got, ref.x, atol=1e-4 * dist_ref)


@pytest.mark.slow  # compiles two training steps; the projection itself: the tests above
def test_a_training_step_stays_at_the_onset_and_goes_past_without_the_projection(boom):
    setup, design, fixed = boom
    obj = setup.objective
    # Start just inside the force loop's onset, with a step size that crosses it.
    q0 = float(obj.barrier_ratios(design, fixed)[NAMES.index("force_loop")])
    lift = math.log(0.69 / q0)
    start = _moved(design, K=0.5 * lift, phi=-0.5 * lift)
    results = {}
    for projection in (True, False):
        new, _, _ = _one_step(setup, start, fixed, projection=projection)
        results[projection] = np.asarray(obj.barrier_ratios(new, fixed))
    onset = obj.barrier.onset
    assert np.max(results[False]) > onset + 0.01  # the plain step goes past the onset
    assert np.all(results[True] <= onset + 1e-9)


@pytest.mark.slow  # compiles three training steps; the relaxation math: tests above
def test_barrier_step_moves_that_fraction_back_and_keeps_the_penalty_out_of_adam(boom):
    """``barrier_step = a``: from past the force loop's onset (log-linear in the gains), one
    step of negligible size (lr_scale 1e-11) leaves ``log q_F`` at ``(1 - a) log q0 + a log
    onset`` (the straight line to the plane's projection); with a = 1 at the onset; and
    Adam's moments see the tracking gradient alone: the plain step's gradient (a = 0) minus
    the penalty's, computed here on its own."""
    setup, design, fixed = boom
    obj = setup.objective
    onset = obj.barrier.onset
    q0 = float(obj.barrier_ratios(design, fixed)[NAMES.index("force_loop")])
    lift = math.log(0.8 / q0)
    start = _moved(design, K=0.5 * lift, phi=-0.5 * lift)
    got = {}
    for a in (0.0, 0.5, 1.0):
        new, state, stats = _one_step(setup, start, fixed, barrier_step=a, lr_scale=1e-11)
        q_f = float(obj.barrier_ratios(new, fixed)[NAMES.index("force_loop")])
        got[a] = (q_f, state[1][0].mu, float(stats["grad_norm"]))
    assert got[0.0][0] == pytest.approx(0.8, rel=1e-9)  # the plain step: nowhere in one step
    assert got[0.5][0] == pytest.approx(math.sqrt(0.8 * onset), rel=1e-9)
    assert got[1.0][0] == pytest.approx(onset, rel=1e-9)
    # Adam's first moment after one step is (1 - b1) x the clipped gradient it was given.
    # The plain step's: the full gradient, whose norm its stats report; so the full gradient
    # is its moment / (1 - b1) / min(1, clip / norm).
    b1, clip = setup.config.optimiser.adam_b1, setup.config.optimiser.clip_norm
    mu0, norm0 = got[0.0][1], got[0.0][2]
    clipped0 = jax.tree.map(lambda x: x / (1 - b1), mu0)
    np.testing.assert_allclose(
        float(jnp.linalg.norm(ravel_pytree(clipped0)[0])), min(norm0, clip), rtol=1e-12
    )
    full = jax.tree.map(lambda x: x / min(1.0, clip / norm0), clipped0)
    g_pen = jax.grad(lambda t: obj.penalty(eqx.combine(t, fixed)))(start)
    assert float(jnp.linalg.norm(ravel_pytree(g_pen)[0])) > 1.0  # a steep penalty here
    tracking = jax.tree.map(jnp.subtract, full, g_pen)
    norm = float(jnp.linalg.norm(ravel_pytree(tracking)[0]))
    assert got[0.5][2] == pytest.approx(norm, rel=1e-9)  # the step's reported gradient
    expect = jax.tree.map(lambda x: (1 - b1) * x * min(1.0, clip / norm), tracking)
    np.testing.assert_allclose(
        ravel_pytree(got[0.5][1])[0], ravel_pytree(expect)[0], rtol=1e-9, atol=1e-15
    )

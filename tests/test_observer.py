"""Friction/velocity observer (eqs. 23-25): convergence on a known plant, error dynamics.

The plant is given in closed form: a piston moving forwards with y(t) known analytically,
constant (Coulomb + load) friction, and the force input F(t) that this motion needs; so the
true velocity and lumped friction are known exactly at every sample.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxhydro as jh

T = 0.002  # control period [s]


def _bucket():
    plant = jh.load_axis("bucket")
    return plant, jh.NominalModel.from_plant(plant), jh.design_gains(plant)


def _motion(plant, v0, a_wave, omega):
    """y = 0.1 + v0 t + a_wave sin(omega t), with v > 0: Coulomb friction stays at +F_c."""
    m, w = float(plant.mass), float(plant.viscous_friction)
    lumped = float(plant.coulomb_friction) + float(plant.external_load)  # what Ff_hat estimates

    def at(t):
        y = 0.1 + v0 * t + a_wave * jnp.sin(omega * t)
        v = v0 + a_wave * omega * jnp.cos(omega * t)
        acc = -a_wave * omega**2 * jnp.sin(omega * t)
        force = m * acc + w * v + lumped  # m v' = F - w v - F_c - F_ext
        return y, v, force

    return at, lumped


def _run_observer(gains, model, motion, n):
    """The closed loop's digital observer: one forward-Euler update per sample."""

    def step(obs, k):
        t = k * T
        y, v, force = motion(t)
        rate = jh.control.observer_vector_field(obs, y, force, gains, model)
        new = jax.tree.map(lambda x, dx: x + T * dx, obs, rate)
        return new, (t, v, obs.velocity_hat, obs.friction_hat)

    y0 = motion(0.0)[0]
    obs0 = jh.control.ObserverState(y0, jnp.asarray(0.0), model.external_load + 0.0 * y0)
    return jax.lax.scan(jax.jit(step), obs0, jnp.arange(n, dtype=float))[1]


def test_observer_converges_at_constant_velocity():
    plant, model, gains = _bucket()
    motion, lumped = _motion(plant, 0.03, 0.0, 1.0)
    t, v, v_hat, f_hat = (np.asarray(a) for a in _run_observer(gains, model, motion, 250))
    # Starts 0.03 m/s and 200 N off (v_hat = 0, Ff_hat = nominal load only).
    assert abs(v_hat[0] - 0.03) > 0.029 and abs(f_hat[0] - lumped) > 199
    # At constant velocity and force the Euler observer's fixed point is exact: v_hat = v,
    # Ff_hat = F - w v. Sliding-surface poles at -omega_o ~ -89 rad/s: after 0.4 s (~36
    # time constants) what is left is below 1e-6 of the initial errors.
    late = t >= 0.4
    assert np.max(np.abs(v_hat[late] - 0.03)) < 1e-7
    assert np.max(np.abs(f_hat[late] - lumped)) < 1e-3


def test_observer_tracks_accelerating_motion():
    plant, model, gains = _bucket()
    # 0.03 m/s forward with a +-0.02 m/s, 2 Hz velocity ripple: still always moving forwards.
    omega = 4 * math.pi
    motion, lumped = _motion(plant, 0.03, 0.02 / omega, omega)
    t, v, v_hat, f_hat = (np.asarray(a) for a in _run_observer(gains, model, motion, 400))
    late = t >= 0.3  # a few of the 11 ms observer time constants, plus the start transient
    assert np.min(v[late]) > 0.009
    # 1 % of the mean speed, and a few N of the 700 N lumped friction + load.
    assert np.max(np.abs(v_hat[late] - v[late])) < 0.01 * 0.03
    assert np.max(np.abs(f_hat[late] - lumped)) < 5.0
    # What is left is the forward-Euler update's half-sample lead, v_hat_k ~ v(t_k + T/2)
    # (T a_max / 2 = 2.5e-4 m/s here), not a bias: against v(t + T/2) it is 0.1 % or less.
    v_lead = np.asarray(motion(jnp.asarray(t + T / 2))[1])
    assert np.max(np.abs(v_hat[late] - v_lead[late])) < 0.001 * 0.03


def _error_matrix(gains, model):
    """Hand linearisation of the error dynamics inside the tanh boundary layer.

    e_y = y - y_hat, e_v = v - v_hat, e_F = (F_c + F_ext) - Ff_hat, sigma ~ (M/gamma) e_y:
        e_y' = e_v - sigma/m,  e_v' = (-w e_v - e_F - L1 sigma)/m,  e_F' = L2 sigma.
    """
    m, w = float(model.mass), float(model.viscous_friction)
    s = float(gains.M) / float(gains.gamma)  # d sigma / d e_y
    return np.array(
        [
            [-s / m, 1.0, 0.0],
            [-float(gains.L1) * s / m, -w / m, -1.0 / m],
            [float(gains.L2) * s, 0.0, 0.0],
        ]
    )


def _perturbed(gains, **scale):
    return jh.Gains(
        **{k: v * scale.get(k, 1.0) for k, v in jh.control.gains_to_dict(gains).items()}
    )


def _with(gains, **values):
    return jh.Gains(**{**jh.control.gains_to_dict(gains), **values})


@pytest.mark.parametrize("axis", jh.AXES)
def test_error_polynomial_matches_linearisation_and_is_hurwitz(axis):
    plant = jh.load_axis(axis)
    model = jh.NominalModel.from_plant(plant)
    gains = jh.design_gains(plant)
    a = _error_matrix(gains, model)
    coeffs = np.asarray(jh.control.observer_error_polynomial(gains, model))
    np.testing.assert_allclose(coeffs, np.poly(a), rtol=1e-10)
    np.testing.assert_allclose(
        np.asarray(jh.control.observer_error_matrix(gains, model)), a, rtol=1e-12
    )
    assert np.all(np.roots(coeffs).real < 0)
    # Sliding-surface dynamics s^2 + (w/m + L1) s + L2: the design puts a double pole there.
    m, w = float(model.mass), float(model.viscous_friction)
    roots = np.roots([1.0, w / m + float(gains.L1), float(gains.L2)])
    assert np.all(roots.real < 0)
    # Digital observer: Euler map I + T A, checked independently of the library's version.
    rho = np.max(np.abs(np.linalg.eigvals(np.eye(3) + T * a)))
    np.testing.assert_allclose(float(jh.control.observer_spectral_radius(gains, model, T)), rho)
    assert rho < 1.0


def test_hurwitz_needs_routh_condition_in_boundary_layer():
    """L1 > -w/m, L2 > 0 makes the 2nd-order sliding dynamics stable, but the 3rd-order
    boundary-layer dynamics also need (lam + w/m)(w/m + L1) > L2 (Routh-Hurwitz)."""
    plant, model, gains = _bucket()
    m, w = float(model.mass), float(model.viscous_friction)
    rng = np.random.default_rng(0)
    for _ in range(200):
        g = _perturbed(
            gains,
            L1=rng.uniform(-0.02, 3.0),
            L2=math.exp(rng.uniform(-3.0, 5.0)),
            M=math.exp(rng.uniform(-3.0, 1.0)),
        )
        lam = float(g.M) / (m * float(g.gamma))
        roots = np.roots(np.asarray(jh.control.observer_error_polynomial(g, model)))
        routh = (lam + w / m) * (w / m + float(g.L1)) > float(g.L2)
        assert bool(np.all(roots.real < 0)) == routh
    # A counterexample to "Hurwitz for any L1 > -w/m, L2 > 0": slow boundary layer, big L2.
    g = _perturbed(gains, M=0.01, L2=100.0)  # lam = 3.6 1/s, L2 = 8e5 1/s^2
    assert float(g.L1) > -w / m and float(g.L2) > 0
    assert np.max(np.roots(np.asarray(jh.control.observer_error_polynomial(g, model))).real) > 0


def test_spectral_radius_flags_a_too_fast_boundary_layer():
    plant, model, gains = _bucket()
    # Euler on a pole at -lam is unstable once lam T > 2: lam = M/(m gamma) = 1500 1/s.
    fast = _with(gains, M=1500.0 * 300.0 * float(gains.gamma))
    lam = float(fast.M) / (300.0 * float(fast.gamma))
    assert lam * T > 2.0
    assert float(jh.control.observer_spectral_radius(fast, model, T)) > 1.0
    # And the observer then does not converge on the constant-velocity plant: tanh bounds
    # the injection, so it locks into a limit cycle at the Nyquist frequency.
    motion, _ = _motion(plant, 0.03, 0.0, 1.0)
    _, _, v_hat, _ = _run_observer(fast, model, motion, 100)
    late = np.asarray(v_hat)[50:]
    assert np.min(np.abs(np.diff(late))) > 0.01

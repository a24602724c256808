"""Reverse-mode gradients of a tracking loss with respect to every gain, against central
finite differences in float64.

The loss is the mean squared position error over a 1.5 s run including the start-up
transient (metric_start = 0): then every gain, the observer's M and gamma included, moves
the loss by a measurable amount (relative sensitivities >= 1e-3). After the transient the
observer sits inside its linear boundary layer, M and gamma shift the loss by ~1e-5 of its
value, and finite differences of such a flat direction are rounding noise, not a check.
Both gain sets are smooth (no chattering: total variation of u of a few volts).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxhydro as jh

# 2 substeps: the gradients are checked against finite differences of the same discrete map,
# whatever its substep count (accuracy of the integrator is tests/test_integration_accuracy.py).
OPTIONS = jh.SimulationOptions(duration=1.5, metric_start=0.0, substeps=2)
FD_STEP = 1e-4  # relative to each gain's magnitude: truncation ~1e-8, rounding ~1e-8


@pytest.fixture(scope="module")
def setup():
    plant = jh.load_axis("bucket")
    model = jh.NominalModel.from_plant(plant)
    plant = jax.tree.map(lambda x: jnp.asarray(x, float), plant)

    def loss(gains):
        result = jh.simulate(plant, gains, model, options=OPTIONS, save_trajectory=False)
        # mean squared position error [um^2]
        return result.metrics.rms_position_error_m**2 * 1e12, result

    # Compiling the reverse pass dominates this file's time; the finite differences use a
    # forward-only function (a reverse run costs ~20 forward runs).
    value_and_grad = jax.jit(jax.value_and_grad(loss, has_aux=True))
    value = jax.jit(lambda g: loss(g)[0])
    return value_and_grad, value


def _gain_sets(plant):
    design = jh.design_gains(plant)
    d = jh.control.gains_to_dict(design)
    # A smooth off-design set: every gain moved, force-loop slope K/phi up 1.6x (still
    # (K/phi) T C_max/C_hat ~ 0.8 < 1, no chattering).
    factors = {"K": 1.3, "phi": 0.8, "k_p": 0.7, "k_v": 1.2, "L1": 0.9, "L2": 1.1}
    factors |= {"M": 1.2, "gamma": 1.5}
    perturbed = jh.Gains(**{k: v * factors[k] for k, v in d.items()})
    return {"design": design, "perturbed": perturbed}


def _as_arrays(gains):
    return jax.tree.map(lambda x: jnp.asarray(x, float), gains)


@pytest.mark.parametrize("which", ["design", "perturbed"])
def test_gain_gradient_matches_central_differences(setup, which):
    value_and_grad, value = setup
    gains = _as_arrays(_gain_sets(jh.load_axis("bucket"))[which])
    (base, result), g = value_and_grad(gains)
    assert int(result.status) == jh.RESULTS.ok
    assert float(result.metrics.control_total_variation_V) < 20.0  # smooth, not chattering
    base = float(base)
    for name in jh.control.GAIN_NAMES:
        x = float(getattr(gains, name))
        h = FD_STEP * abs(x)

        def at(delta, name=name, x=x):
            moved = jh.Gains(**{**jh.control.gains_to_dict(gains), name: x + delta})
            return float(value(_as_arrays(moved)))

        fd = (at(h) - at(-h)) / (2 * h)
        ad = float(getattr(g, name))
        assert np.isfinite(ad)
        # The direction matters: the loss responds to this gain by at least 1e-4 relative.
        assert abs(ad * x) > 1e-4 * base, (name, ad * x / base)
        np.testing.assert_allclose(ad, fd, rtol=1e-3, err_msg=name)

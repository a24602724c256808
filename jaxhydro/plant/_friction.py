"""Cylinder friction: viscous + smooth Coulomb (+ optional Stribeck) (docs/model.md, "Plant")."""

from __future__ import annotations

import jax.numpy as jnp

from ._params import fold_divisions


def friction_force(velocity, plant):
    """Friction force opposing motion, excluding the viscous ``w v`` term [N].

    ``F_f(v) = [F_c + (F_s - F_c) exp(-(v/v_s)^2)] tanh(v/v_eps)``, with ``F_s =
    stribeck_ratio F_c``; tanh replaces sign(v) so the force is differentiable.
    """
    fc = plant.coulomb_friction
    fs_excess = (plant.stribeck_ratio - 1.0) * fc
    if fold_divisions(velocity):  # products with reciprocals (plant_vector_field)
        stribeck = jnp.exp(-((velocity * (1.0 / plant.stribeck_velocity)) ** 2))
        smooth = jnp.tanh(velocity * (1.0 / plant.friction_smoothing_velocity))
    else:
        stribeck = jnp.exp(-((velocity / plant.stribeck_velocity) ** 2))
        smooth = jnp.tanh(velocity / plant.friction_smoothing_velocity)
    return (fc + fs_excess * stribeck) * smooth


def total_friction(velocity, plant):
    """Viscous plus nonlinear friction [N]."""
    return plant.viscous_friction * velocity + friction_force(velocity, plant)

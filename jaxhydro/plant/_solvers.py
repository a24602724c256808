"""Solver choices for the in-period integration: diffrax's explicit Runge-Kutta methods."""

from __future__ import annotations

from collections.abc import Callable
from typing import ClassVar

import diffrax
import numpy as np

_rk4_tableau = diffrax.ButcherTableau(
    a_lower=(np.array([0.5]), np.array([0.0, 0.5]), np.array([0.0, 0.0, 1.0])),
    b_sol=np.array([1 / 6, 1 / 3, 1 / 3, 1 / 6]),
    # Embedded 3/8-free error estimate is unused with fixed steps; zero keeps it consistent.
    b_error=np.zeros(4),
    c=np.array([0.5, 0.5, 1.0]),
)


class RK4(diffrax.AbstractERK):
    """The classical 4-stage, 4th-order Runge-Kutta method, on diffrax's ERK machinery.

    Fixed-step only (no embedded error estimate). Cheapest accurate choice per period:
    4 function evaluations per step against Tsit5's 6.
    """

    tableau: ClassVar[diffrax.ButcherTableau] = _rk4_tableau
    interpolation_cls: ClassVar[Callable[..., diffrax.ThirdOrderHermitePolynomialInterpolation]] = (
        diffrax.ThirdOrderHermitePolynomialInterpolation.from_k
    )

    def order(self, terms):
        del terms
        return 4


class ETDRK4:
    """Exponential RK4 (Cox-Matthews) with the laminar orifice modes as its linear part.

    Not a general-purpose diffrax solver: a name for ``SimulationOptions.solver`` that makes
    :func:`jaxhydro.plant.integrate_period` split the plant's vector field as ``L x + N(x)``, with
    ``L`` the diagonal pressure stiffness (:func:`~jaxhydro.plant.pressure_stiffness`),
    and integrate the stiff part exactly. Fixed steps only (``integrator="steps"``).
    """


SOLVERS = {
    "etdrk4": ETDRK4,
    "rk4": RK4,
    "tsit5": diffrax.Tsit5,
    "dopri5": diffrax.Dopri5,
    "dopri8": diffrax.Dopri8,
    "bosh3": diffrax.Bosh3,
    "heun": diffrax.Heun,
    "ralston": diffrax.Ralston,
    "midpoint": diffrax.Midpoint,
    "euler": diffrax.Euler,
}

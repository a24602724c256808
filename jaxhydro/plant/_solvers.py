"""Solver choices for the in-period integration: diffrax's explicit Runge-Kutta methods, and
names for the fixed-step methods that :func:`jaxhydro.plant.integrate_period` implements
itself (exponential RK4, stage projection)."""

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
    4 function evaluations per step against Tsit5's 6. ``"rk4p"``: the same with projected
    stages (:data:`PROJECTED_SOLVERS`, ``integrator="steps"`` only).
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
    ``"etdrk4p"``: the same with projected stages (:data:`PROJECTED_SOLVERS`).
    """


# Names whose step integrate_period implements itself (fixed steps, integrator="steps"
# only). A "p" name is the same method with projected stages: each stage state has its
# chamber pressures clipped to [0, relief] (as the step's result is) before the vector field
# is evaluated there. A stage that overshoots a pressure gate (a chamber emptied to 0 Pa by a
# valve step) otherwise evaluates the hydraulic force and the orifice flows at a negative
# pressure the gate then holds. Identical to the plain method wherever no stage leaves the
# bounds.
EXPONENTIAL_SOLVERS = ("etdrk4", "etdrk4p")
PROJECTED_SOLVERS = ("rk4p", "etdrk4p")
FIXED_STEP_ONLY = ("etdrk4", "etdrk4p", "rk4p")

SOLVERS = {
    "etdrk4": ETDRK4,
    "etdrk4p": ETDRK4,
    "rk4p": RK4,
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

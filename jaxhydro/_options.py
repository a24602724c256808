"""Static configuration of a closed-loop run (:class:`SimulationOptions`)."""

from __future__ import annotations

import equinox as eqx

from ._solvers import SOLVERS

INTEGRATORS = ("steps", "diffeqsolve", "adaptive")
FORCE_RATE_METHODS = ("model", "difference")


class SimulationOptions(eqx.Module):
    """Static configuration of a closed-loop run. Changing any field recompiles.

    - ``control_period``: controller sampling time T [s] (paper: 2 ms).
    - ``duration``: simulated horizon [s].
    - ``substeps``: fixed integration steps per control period.
    - ``solver``: name of the explicit Runge-Kutta method (``"rk4"``, ``"tsit5"``, ...).
    - ``integrator``: ``"steps"`` (default), ``"diffeqsolve"`` or ``"adaptive"``.
    - ``friction_compensation``: use the observer's friction estimate in eq. 21.
    - ``force_rate``: how eq. 20 gets F_d'. ``"model"`` differentiates eq. 21 analytically
      using the observer's acceleration estimate (no noise amplification); ``"difference"``
      is the paper's "by differentiation", a backward difference of sampled F_d over T.
    - ``metric_start``: metrics ignore samples before this time [s] (initial transient).
    - ``rtol``, ``atol``: tolerances of the ``"adaptive"`` integrator.
    """

    control_period: float = eqx.field(static=True, default=0.002)
    duration: float = eqx.field(static=True, default=20.0)
    substeps: int = eqx.field(static=True, default=2)
    solver: str = eqx.field(static=True, default="rk4")
    integrator: str = eqx.field(static=True, default="steps")
    friction_compensation: bool = eqx.field(static=True, default=True)
    force_rate: str = eqx.field(static=True, default="model")
    metric_start: float = eqx.field(static=True, default=1.0)
    rtol: float = eqx.field(static=True, default=1e-8)
    atol: float = eqx.field(static=True, default=1e-8)

    def __check_init__(self):
        def bad(field, why):
            raise ValueError(f"SimulationOptions.{field}: {why}")

        if not self.control_period > 0:
            bad("control_period", f"must be > 0 s, got {self.control_period!r}")
        if not self.duration >= self.control_period:
            bad("duration", f"must be >= control_period, got {self.duration!r}")
        if not (isinstance(self.substeps, int) and self.substeps >= 1):
            bad("substeps", f"must be an integer >= 1, got {self.substeps!r}")
        if self.solver not in SOLVERS:
            bad("solver", f"unknown solver {self.solver!r}; choose from {sorted(SOLVERS)}")
        if self.integrator not in INTEGRATORS:
            bad("integrator", f"unknown {self.integrator!r}; choose from {INTEGRATORS}")
        if self.integrator == "adaptive" and self.solver in ("rk4", "euler"):
            bad("solver", f"{self.solver!r} has no error estimate for the adaptive integrator")
        if self.force_rate not in FORCE_RATE_METHODS:
            bad("force_rate", f"unknown {self.force_rate!r}; choose from {FORCE_RATE_METHODS}")
        if not 0 <= self.metric_start < self.duration:
            bad("metric_start", f"must lie in [0, duration), got {self.metric_start!r}")

    @property
    def num_steps(self) -> int:
        return int(round(self.duration / self.control_period))

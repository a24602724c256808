"""Configuration of a closed-loop run (:class:`SimulationOptions`)."""

from __future__ import annotations

import math

import equinox as eqx

from .._util import all_concrete
from ..plant._solvers import FIXED_STEP_ONLY, SOLVERS

INTEGRATORS = ("steps", "diffeqsolve", "adaptive", "reference")
FORCE_RATE_METHODS = ("model", "difference")
# The fields that are only numbers: pytree leaves, not static (metric_start first).
_NUMBERS = (
    "metric_start",
    "rtol",
    "atol",
    "reference_rtol",
    "reference_atol",
    "stroke_tolerance",
    "max_rms_error_fraction",
    "observer_speed_factor",
    "max_pinned_time",
    "max_valve_variation_fraction",
)


class SimulationOptions(eqx.Module):
    """Configuration of a closed-loop run.

    Fields that fix the program (shapes, solvers, switches) are static: changing one
    compiles a new program. Fields that are only numbers (``metric_start``, the tolerances
    and the validity thresholds) are pytree leaves: :func:`~jaxhydro.run_sweep` passes them
    to its compiled program as arguments, so runs that differ only in them share one
    program; under a user's own ``jax.jit`` they may be traced.

    Static:

    - ``control_period``: controller sampling time T [s] (paper: 2 ms).
    - ``duration``: simulated horizon [s]; sets the number of steps.
    - ``substeps``: fixed integration steps per control period (h = T / substeps). The
      default 6 keeps RK4 stable on the laminar orifice mode everywhere in the default
      uncertainty box (see docs/design.md, "Integrator substeps").
    - ``unroll_substeps``: unroll the substeps of the ``"steps"`` integrator in the program
      (``True``: fastest batched sweeps) or run them in a ``fori_loop`` (``False``: a program
      ``substeps`` times smaller, faster to compile, especially under ``jax.grad``).
      ``None`` (default): unrolled in :func:`~jaxhydro.run_sweep`, a loop everywhere else.
    - ``solver``: ``"rk4"`` (default), another diffrax explicit RK name, ``"etdrk4"``
      (exponential RK4, stable on the orifice modes at any step), or ``"rk4p"`` /
      ``"etdrk4p"`` (the same with the stage pressures projected onto [0, relief]); these
      three need ``integrator="steps"``.
    - ``integrator``: ``"steps"`` (default), ``"diffeqsolve"``, ``"adaptive"`` or
      ``"reference"`` (adaptive, error-controlled, for checking the default).
    - ``friction_compensation``: use the observer's friction estimate in eq. 21.
    - ``force_rate``: how eq. 20 gets F_d'. ``"model"`` differentiates eq. 21 analytically
      using the observer's acceleration estimate (no noise amplification); ``"difference"``
      is the paper's "by differentiation", a backward difference of sampled F_d over T.
    - ``reference_solver``: the solver of ``integrator="reference"``: ``"tsit5"``
      (default), ``"dopri8"`` or ``"kvaerno5"``.

    Numbers (leaves):

    - ``metric_start``: metrics ignore samples before this time [s] (initial transient).
    - ``rtol``, ``atol``: tolerances of the ``"adaptive"`` integrator [-].
    - ``reference_rtol``, ``reference_atol``: tolerances of ``integrator="reference"``,
      relative to the stroke, 1 m/s and P_S [-].

    Physical validity (a run that breaks one of these is reported in ``status`` and counted
    as failed, like a non-finite one):

    - ``stroke_tolerance``: the piston may pass an end stop by this fraction of the stroke
      (end-stop compression) before the run counts as having left the stroke [-].
    - ``max_rms_error_fraction``: an RMS position error above this fraction of the stroke
      is not tracking [-].
    - ``observer_speed_factor``: the observer's speed estimate may exceed the valve's flow
      limit ``k_v u_max sqrt(P_S) / A2`` by this factor; its position estimate may leave the
      stroke by half a stroke [-]. (The true speed may pass the flow limit for a few
      milliseconds after an initial chamber-pressure imbalance; a diverged observer runs
      off to hundreds of m/s.)
    - ``max_pinned_time``: longest time a chamber pressure may sit at a clip bound (0 or
      relief) without interruption [s].
    - ``max_valve_variation_fraction``: the valve command's mean step |u_k - u_{k-1}| over
      the scored samples may be at most this fraction of the full swing 2 u_max; above it
      the run chatters (``RESULTS.chattering``). Bang-bang switching at every sample is 1 [-].

    Raises ``ValueError`` naming the field for an unknown name, a non-positive period,
    duration, tolerance or threshold, or ``metric_start`` outside [0, duration). Numbers
    given as traced arrays are not checked.
    """

    control_period: float = eqx.field(static=True, default=0.002)
    duration: float = eqx.field(static=True, default=20.0)
    substeps: int = eqx.field(static=True, default=6)
    unroll_substeps: bool | None = eqx.field(static=True, default=None)
    solver: str = eqx.field(static=True, default="rk4")
    integrator: str = eqx.field(static=True, default="steps")
    friction_compensation: bool = eqx.field(static=True, default=True)
    force_rate: str = eqx.field(static=True, default="model")
    metric_start: float = 1.0
    rtol: float = 1e-8
    atol: float = 1e-8
    reference_solver: str = eqx.field(static=True, default="tsit5")
    reference_rtol: float = 1e-10
    reference_atol: float = 1e-10
    stroke_tolerance: float = 0.02
    max_rms_error_fraction: float = 0.05
    observer_speed_factor: float = 5.0
    max_pinned_time: float = 0.5
    max_valve_variation_fraction: float = 0.4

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
        if self.integrator == "adaptive" and self.solver in ("rk4", "rk4p", "euler"):
            bad("solver", f"{self.solver!r} has no error estimate for the adaptive integrator")
        if self.solver in FIXED_STEP_ONLY and self.integrator != "steps":
            bad("solver", f"{self.solver!r} is a fixed-step method: use integrator='steps'")
        if self.reference_solver not in ("tsit5", "dopri8", "kvaerno5"):
            bad("reference_solver", f"unknown {self.reference_solver!r}")
        if self.force_rate not in FORCE_RATE_METHODS:
            bad("force_rate", f"unknown {self.force_rate!r}; choose from {FORCE_RATE_METHODS}")
        numbers = {name: getattr(self, name) for name in _NUMBERS}
        if not all_concrete(*numbers.values()):
            return  # traced numbers (inside a user's jit): checked where they were made
        if not 0 <= self.metric_start < self.duration:
            bad("metric_start", f"must lie in [0, duration), got {self.metric_start!r}")
        for name in _NUMBERS[1:]:
            v = numbers[name]
            try:
                ok = not isinstance(v, bool) and math.isfinite(float(v)) and float(v) > 0
            except (TypeError, ValueError):
                ok = False
            if not ok:
                bad(name, f"must be a finite number > 0, got {v!r}")

    @property
    def num_steps(self) -> int:
        return int(round(self.duration / self.control_period))

"""Static configuration of a closed-loop run (:class:`SimulationOptions`)."""

from __future__ import annotations

import equinox as eqx

from ..plant._solvers import SOLVERS

INTEGRATORS = ("steps", "diffeqsolve", "adaptive", "reference")
FORCE_RATE_METHODS = ("model", "difference")


class SimulationOptions(eqx.Module):
    """Static configuration of a closed-loop run. Changing any field recompiles.

    - ``control_period``: controller sampling time T [s] (paper: 2 ms).
    - ``duration``: simulated horizon [s].
    - ``substeps``: fixed integration steps per control period. Default 6 (h = T/6 =
      0.33 ms with RK4): the fewest that keep RK4 stable on the laminar orifice
      mode everywhere in the default uncertainty box (h lambda <= 2.23 < 2.785 at the boom's
      k_v x1.4, beta x1.2 corner) and within 0.1 % of stroke and of P_S of an independent
      reference through valve steps, end-stop impacts and resting, and 0 Pa starts
      (``benchmarks/results/integrators.md``). The earlier default of 2 was unstable on
      that mode (h lambda 4-6.7) and cost a third as much.
    - ``unroll_substeps``: unroll the substeps of the ``"steps"`` integrator in the program
      (``True``: fastest batched sweeps) or run them in a ``fori_loop`` (``False``: a program
      ``substeps`` times smaller, ~10x faster to compile, especially under ``jax.grad``).
      ``None`` (default): unrolled in :func:`~jaxhydro.run_sweep`, a loop everywhere else.
    - ``solver``: ``"rk4"`` (default), another diffrax explicit RK name, or ``"etdrk4"``
      (exponential RK4, stable on the orifice modes at any step; ``integrator="steps"``).
    - ``integrator``: ``"steps"`` (default), ``"diffeqsolve"``, ``"adaptive"`` or
      ``"reference"`` (adaptive, error-controlled, for checking the default).
    - ``friction_compensation``: use the observer's friction estimate in eq. 21.
    - ``force_rate``: how eq. 20 gets F_d'. ``"model"`` differentiates eq. 21 analytically
      using the observer's acceleration estimate (no noise amplification); ``"difference"``
      is the paper's "by differentiation", a backward difference of sampled F_d over T.
    - ``metric_start``: metrics ignore samples before this time [s] (initial transient).
    - ``rtol``, ``atol``: tolerances of the ``"adaptive"`` integrator.
    - ``reference_solver``, ``reference_rtol``, ``reference_atol``: the reference-accuracy
      mode ``integrator="reference"``: ``"tsit5"`` (default), ``"dopri8"`` or
      ``"kvaerno5"``, with tolerances relative to the stroke, 1 m/s and P_S (default 1e-10:
      at 1e-8 Tsit5 accepted a step across the relief gate, 1.3e-3 of P_S off).

    Physical validity (a run that breaks one of these is reported in ``status`` and counted
    as failed, like a non-finite one):

    - ``stroke_tolerance``: the piston may pass an end stop by this fraction of the stroke
      (end-stop compression) before the run counts as having left the stroke [-].
    - ``max_rms_error_fraction``: an RMS position error above this fraction of the stroke
      is not tracking [-].
    - ``observer_speed_factor``: the observer's speed estimate may exceed the valve's flow
      limit ``k_v u_max sqrt(P_S) / A2`` by this factor; its position estimate may leave the
      stroke by half a stroke [-]. (The true speed itself can pass the flow limit for a few
      milliseconds: an initial chamber-pressure imbalance accelerates a light axis to 2.4x it
      on the default box; a diverged observer runs off to hundreds of m/s.)
    - ``max_pinned_time``: longest time a chamber pressure may sit at a clip bound (0 or
      relief) without interruption [s].
    """

    control_period: float = eqx.field(static=True, default=0.002)
    duration: float = eqx.field(static=True, default=20.0)
    substeps: int = eqx.field(static=True, default=6)
    unroll_substeps: bool | None = eqx.field(static=True, default=None)
    solver: str = eqx.field(static=True, default="rk4")
    integrator: str = eqx.field(static=True, default="steps")
    friction_compensation: bool = eqx.field(static=True, default=True)
    force_rate: str = eqx.field(static=True, default="model")
    metric_start: float = eqx.field(static=True, default=1.0)
    rtol: float = eqx.field(static=True, default=1e-8)
    atol: float = eqx.field(static=True, default=1e-8)
    reference_solver: str = eqx.field(static=True, default="tsit5")
    reference_rtol: float = eqx.field(static=True, default=1e-10)
    reference_atol: float = eqx.field(static=True, default=1e-10)
    stroke_tolerance: float = eqx.field(static=True, default=0.02)
    max_rms_error_fraction: float = eqx.field(static=True, default=0.05)
    observer_speed_factor: float = eqx.field(static=True, default=5.0)
    max_pinned_time: float = eqx.field(static=True, default=0.5)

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
        if self.solver == "etdrk4" and self.integrator != "steps":
            bad("solver", "'etdrk4' is a fixed-step method: use integrator='steps'")
        if self.reference_solver not in ("tsit5", "dopri8", "kvaerno5"):
            bad("reference_solver", f"unknown {self.reference_solver!r}")
        if self.force_rate not in FORCE_RATE_METHODS:
            bad("force_rate", f"unknown {self.force_rate!r}; choose from {FORCE_RATE_METHODS}")
        if not 0 <= self.metric_start < self.duration:
            bad("metric_start", f"must lie in [0, duration), got {self.metric_start!r}")
        for name in (
            "stroke_tolerance",
            "max_rms_error_fraction",
            "observer_speed_factor",
            "max_pinned_time",
        ):
            v = getattr(self, name)
            if isinstance(v, bool) or not (isinstance(v, (int, float)) and v > 0):
                bad(name, f"must be a number > 0, got {v!r}")

    @property
    def num_steps(self) -> int:
        return int(round(self.duration / self.control_period))

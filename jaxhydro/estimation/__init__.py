"""Identification: fitting plant parameters to logs, with uncertainty from the fit.

:func:`estimate_parameters` fits chosen :class:`~jaxhydro.PlantParams` fields to one or more
logged experiments (:class:`~jaxhydro.io.Log`) by replaying the logged valve command through the
plant and integrator of the closed-loop simulation (command held over each sample interval,
exact spool lag): an open-loop output-error fit.

**Objective.** Weighted least squares of the position and both chamber pressures,
``sum_k [(y_k - y^_k)/s_y]^2 + [(p1_k - p1^_k)/s_p]^2 + [(p2_k - p2^_k)/s_p]^2``, with the
sensor standard deviations of :class:`SensorNoise` (position: ``s_y^2 = std^2 + q^2/12`` for
Gaussian noise ``std`` and quantisation step ``q``), plus a weak Gaussian prior ``z /
prior_sigma`` on the fitted coordinates (log units: a factor ``e`` by default) that bounds the
directions the data do not inform. Solved by ``optimistix.least_squares`` with
``optimistix.LevenbergMarquardt`` (forward-mode Jacobian, damped normal equations by
``lineax.Normal(lineax.Cholesky())``; see docs/design.md, estimation solver), jit-compiled.
Each segment's Jacobian is its own forward-mode pass of ``p + 4`` directions (a custom JVP)
instead of the ``p + 4 S`` of a dense Jacobian (``p`` parameters, ``S`` segments).
Termination: RMS norms, ``rtol = atol = 1e-4`` (see docs/design.md, estimation tolerances).

**Parametrisation.** Positive fields are fitted in log space relative to the start value,
``value = start exp(z)``; ``stribeck_ratio`` as ``1 + (start - 1) exp(z)``; ``external_load``
and ``tank_pressure`` (which may be zero) linearly, ``value = start + scale z``. Every ``z``
is O(1), as the identity damping of Levenberg-Marquardt needs.

**Segments** (multiple shooting without continuity constraints). Each log is cut into
segments of ``segment_duration`` (default 1 s); every segment starts from its own initial
state ``(y, v, p1, p2)``, a nuisance parameter initialised from the measurement at the segment
start (velocity from a local line fit of the position) and estimated with the physical
parameters. A dropped short tail (under a quarter segment) has no segment. See
docs/design.md, estimation segments.

**Uncertainty.** At the optimum, the Gauss-Newton information ``F = J^T W J`` (plus the
prior's diagonal) in the fitted coordinates gives the sandwich covariance ``F^-1 M F^-1``,
``M = sum_c s_c^2 kappa_c J_c^T W_c J_c`` over the channels ``c`` (y, p1, p2): ``s_c^2`` the
channel's residual variance (``r^T W r / (N - P)``; 1 when the noise model is right),
``kappa_c >= 1`` the long-run variance factor of its residuals' autocorrelation (Bartlett
window of ``max_lag`` samples). White residuals give ``M = F`` and the textbook ``s^2 F^-1``.
The block of the physical parameters (segment states marginalised) gives standard errors
(log-space standard errors are relative ones) and correlations. The identifiability report
uses the data-only information of the physical parameters (Schur complement over the segment
states) in relative units: its condition number and its eigen-directions whose standard error
exceeds ``max_relative_se``, named by their largest components. A parameter whose relative
standard error exceeds ``max_relative_se`` (default 0.25), or with a component of at least 0.5
in such a direction, is flagged ``identifiable = False``: its value in
:attr:`EstimationResult.plant` is the start value, not the fit.

**Noise assumptions.** Independent between channels; ``kappa`` covers correlation in time
within a channel. Unmodelled dynamics show as ``s^2`` and ``kappa`` well above 1 in the
pressure channels; the standard errors, though inflated, then describe a wrong model.
"""

from ._excitation import excitation_signal as excitation_signal
from ._export import fitted_axis_text as fitted_axis_text
from ._export import uncertainty_from_estimate as uncertainty_from_estimate
from ._export import uncertainty_toml_text as uncertainty_toml_text
from ._fit import EstimationResult as EstimationResult
from ._fit import estimate_parameters as estimate_parameters
from ._fit import residual_function as residual_function
from ._problem import ESTIMABLE as ESTIMABLE
from ._replay import simulate_log as simulate_log
from ._sensors import SensorNoise as SensorNoise

__all__ = [
    "ESTIMABLE",
    "estimate_parameters",
    "EstimationResult",
    "excitation_signal",
    "fitted_axis_text",
    "residual_function",
    "SensorNoise",
    "simulate_log",
    "uncertainty_from_estimate",
    "uncertainty_toml_text",
]

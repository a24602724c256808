"""Identification: fitting plant parameters to logs, with uncertainty from the fit."""

from ._estimation import ESTIMABLE as ESTIMABLE
from ._estimation import EstimationResult as EstimationResult
from ._estimation import SensorNoise as SensorNoise
from ._estimation import estimate_parameters as estimate_parameters
from ._estimation import excitation_signal as excitation_signal
from ._estimation import fitted_axis_text as fitted_axis_text
from ._estimation import residual_function as residual_function
from ._estimation import simulate_log as simulate_log
from ._estimation import uncertainty_from_estimate as uncertainty_from_estimate
from ._estimation import uncertainty_toml_text as uncertainty_toml_text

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

"""Batches of uncertain plants: the uncertainty model, sweeps, robust losses and the worst-case
search.
"""

from ._chunks import auto_chunk_size as auto_chunk_size
from ._losses import LossConfig as LossConfig
from ._losses import LossInfo as LossInfo
from ._losses import SampleCosts as SampleCosts
from ._losses import TooManyFailuresError as TooManyFailuresError
from ._losses import aggregate as aggregate
from ._losses import check_failures as check_failures
from ._losses import cvar as cvar
from ._losses import robust_loss as robust_loss
from ._losses import sample_costs as sample_costs
from ._losses import sample_valid as sample_valid
from ._losses import scored_time as scored_time
from ._scenarios import Scenarios as Scenarios
from ._scenarios import nominal_scenario as nominal_scenario
from ._scenarios import sample_scenarios as sample_scenarios
from ._summary import summarize as summarize
from ._sweep import SweepResult as SweepResult
from ._sweep import nominal_model as nominal_model
from ._sweep import run_sweep as run_sweep
from ._sweep import simulate_scenario as simulate_scenario
from ._sweep import simulate_scenarios as simulate_scenarios
from ._sweep import sweep_dtype as sweep_dtype
from ._uncertainty import UNCERTAIN_QUANTITIES as UNCERTAIN_QUANTITIES
from ._uncertainty import Uncertain as Uncertain
from ._uncertainty import UncertaintyModel as UncertaintyModel
from ._uncertainty import check_uncertainty_bounds as check_uncertainty_bounds
from ._uncertainty import default_uncertainty as default_uncertainty
from ._uncertainty import load_uncertainty as load_uncertainty
from ._uncertainty import uncertainty_from_dict as uncertainty_from_dict
from ._worst_case import WorstCaseResult as WorstCaseResult
from ._worst_case import box_from_scenarios as box_from_scenarios
from ._worst_case import scenarios_from_box as scenarios_from_box
from ._worst_case import worst_case as worst_case

__all__ = [
    "aggregate",
    "auto_chunk_size",
    "box_from_scenarios",
    "check_failures",
    "check_uncertainty_bounds",
    "cvar",
    "default_uncertainty",
    "load_uncertainty",
    "LossConfig",
    "LossInfo",
    "nominal_model",
    "nominal_scenario",
    "robust_loss",
    "run_sweep",
    "sample_costs",
    "sample_scenarios",
    "sample_valid",
    "SampleCosts",
    "Scenarios",
    "scenarios_from_box",
    "scored_time",
    "simulate_scenario",
    "simulate_scenarios",
    "summarize",
    "sweep_dtype",
    "SweepResult",
    "TooManyFailuresError",
    "Uncertain",
    "UNCERTAIN_QUANTITIES",
    "uncertainty_from_dict",
    "UncertaintyModel",
    "worst_case",
    "WorstCaseResult",
]

"""Robust gain tuning of the excavator axes (``python -m tuning.optimize --axis bucket``).

Gradient descent (Adam, gradients through the closed-loop simulation) or CMA-ES
on a robust loss over uncertain plants; see :mod:`tuning.optimize`.
"""

from ._adam import run_adam as run_adam
from ._barriers import StabilityBarrier as StabilityBarrier
from ._barriers import make_barrier as make_barrier
from ._checks import EXIT_NOT_IMPROVED as EXIT_NOT_IMPROVED
from ._checks import verdict as verdict
from ._checks import worst_case_check as worst_case_check
from ._cmaes import make_population_loss as make_population_loss
from ._cmaes import run_cmaes as run_cmaes
from ._config import TuningConfig as TuningConfig
from ._config import config_from_dict as config_from_dict
from ._config import load_config as load_config
from ._config_groups import BarrierConfig as BarrierConfig
from ._config_groups import BudgetConfig as BudgetConfig
from ._config_groups import CmaesConfig as CmaesConfig
from ._config_groups import OptimiserConfig as OptimiserConfig
from ._config_groups import ReportConfig as ReportConfig
from ._config_groups import ValidationConfig as ValidationConfig
from ._gains import DEFAULT_BOUNDS as DEFAULT_BOUNDS
from ._gains import DEFAULT_TRAINABLE as DEFAULT_TRAINABLE
from ._gains import GainParametrisation as GainParametrisation
from ._gradients import clip_outliers as clip_outliers
from ._gradients import forward_value_and_grad as forward_value_and_grad
from ._objective import Objective as Objective
from ._objective import simulate_batch as simulate_batch
from ._setup import RunResult as RunResult
from ._setup import Setup as Setup
from ._setup import make_setup as make_setup
from ._steps import make_optimizer as make_optimizer
from ._steps import make_update as make_update
from ._validate import evaluate as evaluate

__all__ = [
    "BarrierConfig",
    "BudgetConfig",
    "clip_outliers",
    "CmaesConfig",
    "config_from_dict",
    "DEFAULT_BOUNDS",
    "DEFAULT_TRAINABLE",
    "evaluate",
    "EXIT_NOT_IMPROVED",
    "forward_value_and_grad",
    "GainParametrisation",
    "load_config",
    "make_barrier",
    "make_optimizer",
    "make_population_loss",
    "make_setup",
    "make_update",
    "Objective",
    "OptimiserConfig",
    "ReportConfig",
    "run_adam",
    "run_cmaes",
    "RunResult",
    "Setup",
    "simulate_batch",
    "StabilityBarrier",
    "TuningConfig",
    "ValidationConfig",
    "verdict",
    "worst_case_check",
]

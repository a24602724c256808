"""Robust gain tuning of the excavator axes (``python -m tuning.optimize --axis bucket``).

Gradient descent (Adam, gradients through the closed-loop simulation) or CMA-ES
on a robust loss over uncertain plants; see :mod:`tuning.optimize`.
"""

from ._config import TuningConfig as TuningConfig
from ._config import config_from_dict as config_from_dict
from ._config import load_config as load_config
from ._gains import DEFAULT_BOUNDS as DEFAULT_BOUNDS
from ._gains import DEFAULT_FIXED as DEFAULT_FIXED
from ._gains import DEFAULT_TRAINABLE as DEFAULT_TRAINABLE
from ._gains import GainParametrisation as GainParametrisation
from ._gains import leaf_names as leaf_names
from ._objective import Objective as Objective
from ._objective import StabilityBarrier as StabilityBarrier
from ._objective import cast_floats as cast_floats
from ._objective import clip_outliers as clip_outliers
from ._objective import forward_value_and_grad as forward_value_and_grad
from ._objective import make_barrier as make_barrier
from ._objective import simulate_batch as simulate_batch
from ._objective import simulate_one as simulate_one
from ._report import EXIT_NOT_IMPROVED as EXIT_NOT_IMPROVED
from ._report import verdict as verdict
from ._report import worst_case_check as worst_case_check
from ._run import RunResult as RunResult
from ._run import Setup as Setup
from ._run import adversarial_search as adversarial_search
from ._run import cmaes_generations as cmaes_generations
from ._run import evaluate as evaluate
from ._run import make_optimizer as make_optimizer
from ._run import make_population_loss as make_population_loss
from ._run import make_setup as make_setup
from ._run import make_update as make_update
from ._run import monitor_pool as monitor_pool
from ._run import run_adam as run_adam
from ._run import run_cmaes as run_cmaes
from ._run import trajectories_to_reach as trajectories_to_reach

"""jaxhydro: differentiable simulation and tuning of electrohydraulic excavator axes.

The names here are the user-facing API. The layers below hold the rest, each a documented
sub-namespace: :mod:`jaxhydro.plant` (parameters, valve, friction, cylinder, solvers),
:mod:`jaxhydro.control` (gains, controllers, observer, design rules), :mod:`jaxhydro.loop`
(closed loop, references, tasks, sensors, metrics), :mod:`jaxhydro.batch` (uncertainty,
sweeps, losses, worst case), :mod:`jaxhydro.estimation` (identification from logs),
:mod:`jaxhydro.io` (files, logs, plots, CPU set-up) and :mod:`jaxhydro.arm` (the coupled
boom-stick-bucket arm: linkage, rigid-body dynamics, the three axes on one pump).
"""

from importlib.metadata import PackageNotFoundError, version

from . import arm as arm
from . import batch as batch
from . import control as control
from . import estimation as estimation
from . import io as io
from . import loop as loop
from . import plant as plant
from .batch._losses import LossConfig as LossConfig
from .batch._losses import robust_loss as robust_loss
from .batch._scenarios import Scenarios as Scenarios
from .batch._scenarios import sample_scenarios as sample_scenarios
from .batch._summary import summarize as summarize
from .batch._sweep import SweepResult as SweepResult
from .batch._sweep import run_sweep as run_sweep
from .batch._uncertainty import UncertaintyModel as UncertaintyModel
from .batch._uncertainty import default_uncertainty as default_uncertainty
from .batch._uncertainty import load_uncertainty as load_uncertainty
from .batch._worst_case import worst_case as worst_case
from .control._design import design_gains as design_gains
from .control._gains import Gains as Gains
from .control._gains import NominalModel as NominalModel
from .control._gains import load_gains as load_gains
from .control._systems import ControlSystem as ControlSystem
from .estimation._fit import estimate_parameters as estimate_parameters
from .io._cpu import configure_cpu as configure_cpu
from .io._logs import read_log_csv as read_log_csv
from .io._plotting import plot_sweep as plot_sweep
from .io._plotting import plot_trajectory as plot_trajectory
from .loop._closed_loop import RESULTS as RESULTS
from .loop._closed_loop import SimulationResult as SimulationResult
from .loop._closed_loop import Trajectory as Trajectory
from .loop._closed_loop import simulate as simulate
from .loop._options import SimulationOptions as SimulationOptions
from .loop._task_distribution import load_task_distribution as load_task_distribution
from .loop._task_sampling import sample_tasks as sample_tasks
from .loop._tasks import Task as Task
from .plant._params import AXES as AXES
from .plant._params import PlantParams as PlantParams
from .plant._params import load_axis as load_axis

__all__ = [
    "arm",
    "AXES",
    "batch",
    "configure_cpu",
    "control",
    "ControlSystem",
    "default_uncertainty",
    "design_gains",
    "estimate_parameters",
    "estimation",
    "Gains",
    "io",
    "load_axis",
    "load_gains",
    "load_task_distribution",
    "load_uncertainty",
    "loop",
    "LossConfig",
    "NominalModel",
    "plant",
    "PlantParams",
    "plot_sweep",
    "plot_trajectory",
    "read_log_csv",
    "RESULTS",
    "robust_loss",
    "run_sweep",
    "sample_scenarios",
    "sample_tasks",
    "Scenarios",
    "simulate",
    "SimulationOptions",
    "SimulationResult",
    "summarize",
    "SweepResult",
    "Task",
    "Trajectory",
    "UncertaintyModel",
    "worst_case",
]

try:
    __version__ = version("jaxhydro")
except PackageNotFoundError:  # pragma: no cover - running from a source tree, not installed
    __version__ = "0+unknown"

"""jaxhydro: differentiable simulation and tuning of electrohydraulic excavator axes.

The user-facing API is this namespace; the model's building blocks (vector fields, valve
and friction laws, the equations of the controller and observer) are in
:mod:`jaxhydro.blocks`.
"""

from importlib.metadata import PackageNotFoundError, version

from . import blocks as blocks
from ._closed_loop import STATUS_LARGE_ERROR as STATUS_LARGE_ERROR
from ._closed_loop import STATUS_LEFT_STROKE as STATUS_LEFT_STROKE
from ._closed_loop import STATUS_NONFINITE as STATUS_NONFINITE
from ._closed_loop import STATUS_NONFINITE_INPUT as STATUS_NONFINITE_INPUT
from ._closed_loop import STATUS_OBSERVER_IMPLAUSIBLE as STATUS_OBSERVER_IMPLAUSIBLE
from ._closed_loop import STATUS_OK as STATUS_OK
from ._closed_loop import STATUS_PRESSURE_PINNED as STATUS_PRESSURE_PINNED
from ._closed_loop import STATUS_SOLVER_FAILED as STATUS_SOLVER_FAILED
from ._closed_loop import SimulationResult as SimulationResult
from ._closed_loop import Trajectory as Trajectory
from ._closed_loop import simulate as simulate
from ._closed_loop import status_message as status_message
from ._control import AbstractController as AbstractController
from ._control import ControllerInput as ControllerInput
from ._control import ControlOutput as ControlOutput
from ._control import ControlSystem as ControlSystem
from ._control import DirectionalSlidingModeController as DirectionalSlidingModeController
from ._control import PIDController as PIDController
from ._control import SlidingModeController as SlidingModeController
from ._control import as_control_system as as_control_system
from ._controller import GAIN_NAMES as GAIN_NAMES
from ._controller import Gains as Gains
from ._controller import NominalModel as NominalModel
from ._controller import gains_from_dict as gains_from_dict
from ._controller import gains_to_dict as gains_to_dict
from ._controller import load_gains as load_gains
from ._cpu import configure_cpu as configure_cpu
from ._design import CONTROLLERS as CONTROLLERS
from ._design import DesignRules as DesignRules
from ._design import PIDRules as PIDRules
from ._design import SlidingConditionBox as SlidingConditionBox
from ._design import check_sliding_condition as check_sliding_condition
from ._design import design_control_system as design_control_system
from ._design import design_gains as design_gains
from ._design import design_pid as design_pid
from ._design import design_report as design_report
from ._design import sliding_gain_bound as sliding_gain_bound
from ._loads import AbstractLoad as AbstractLoad
from ._loads import ConstantLoad as ConstantLoad
from ._loads import LoadProfile as LoadProfile
from ._loads import NoLoad as NoLoad
from ._loads import SoilContactLoad as SoilContactLoad
from ._loads import SoilParams as SoilParams
from ._loads import StepLoad as StepLoad
from ._loads import SumLoad as SumLoad
from ._loads import load_soil as load_soil
from ._losses import COST_TERMS as COST_TERMS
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
from ._metrics import METRIC_NAMES as METRIC_NAMES
from ._metrics import AbstractMetric as AbstractMetric
from ._metrics import HydraulicEnergy as HydraulicEnergy
from ._metrics import Metrics as Metrics
from ._metrics import MotionRestError as MotionRestError
from ._metrics import PressureMetrics as PressureMetrics
from ._metrics import SettlingTime as SettlingTime
from ._metrics import StepSample as StepSample
from ._observer import AbstractObserver as AbstractObserver
from ._observer import ObserverEstimate as ObserverEstimate
from ._observer import SlidingObserver as SlidingObserver
from ._options import SimulationOptions as SimulationOptions
from ._params import AXES as AXES
from ._params import PLANT_FIELD_INFO as PLANT_FIELD_INFO
from ._params import PLANT_FIELDS as PLANT_FIELDS
from ._params import PLAUSIBLE as PLAUSIBLE
from ._params import PlantParams as PlantParams
from ._params import PlausibilityWarning as PlausibilityWarning
from ._params import axis_provenance as axis_provenance
from ._params import hydraulic_natural_frequency as hydraulic_natural_frequency
from ._params import load_axis as load_axis
from ._params import plant_from_dict as plant_from_dict
from ._params import read_axis_file as read_axis_file
from ._references import AbstractReference as AbstractReference
from ._references import PointToPointReference as PointToPointReference
from ._references import RecordedReference as RecordedReference
from ._references import SinusoidReference as SinusoidReference
from ._references import TrapezoidalReference as TrapezoidalReference
from ._references import check_reference as check_reference
from ._references import digging_reference as digging_reference
from ._references import paper_reference as paper_reference
from ._sensors import AbstractSensor as AbstractSensor
from ._sensors import Measurement as Measurement
from ._sensors import PressureNoiseSensor as PressureNoiseSensor
from ._sweep import SweepResult as SweepResult
from ._sweep import run_sweep as run_sweep
from ._sweep import simulate_scenario as simulate_scenario
from ._sweep import simulate_scenarios as simulate_scenarios
from ._sweep import summarize as summarize
from ._tasks import Task as Task
from ._tasks import TaskDistribution as TaskDistribution
from ._tasks import default_task_distribution as default_task_distribution
from ._tasks import digging_task as digging_task
from ._tasks import load_task_distribution as load_task_distribution
from ._tasks import paper_task as paper_task
from ._tasks import point_to_point_task as point_to_point_task
from ._tasks import sample_tasks as sample_tasks
from ._uncertainty import UNCERTAIN_QUANTITIES as UNCERTAIN_QUANTITIES
from ._uncertainty import Scenarios as Scenarios
from ._uncertainty import Uncertain as Uncertain
from ._uncertainty import UncertaintyModel as UncertaintyModel
from ._uncertainty import default_uncertainty as default_uncertainty
from ._uncertainty import load_uncertainty as load_uncertainty
from ._uncertainty import nominal_scenario as nominal_scenario
from ._uncertainty import sample_scenarios as sample_scenarios
from ._uncertainty import uncertainty_from_dict as uncertainty_from_dict
from ._worst_case import WorstCaseResult as WorstCaseResult
from ._worst_case import box_from_scenarios as box_from_scenarios
from ._worst_case import scenarios_from_box as scenarios_from_box
from ._worst_case import worst_case as worst_case

try:
    __version__ = version("jaxhydro")
except PackageNotFoundError:  # pragma: no cover - running from a source tree, not installed
    __version__ = "0+unknown"

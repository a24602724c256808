"""The closed loop: simulation options, references, tasks, sensors, metrics and :func:`simulate`."""

from ._closed_loop import RESULTS as RESULTS
from ._closed_loop import LoopState as LoopState
from ._closed_loop import SimulationResult as SimulationResult
from ._closed_loop import Trajectory as Trajectory
from ._closed_loop import simulate as simulate
from ._closed_loop import status_message as status_message
from ._digging import digging_reference as digging_reference
from ._digging import digging_task as digging_task
from ._metrics import METRIC_NAMES as METRIC_NAMES
from ._metrics import AbstractMetric as AbstractMetric
from ._metrics import HydraulicEnergy as HydraulicEnergy
from ._metrics import Metrics as Metrics
from ._metrics import MotionRestError as MotionRestError
from ._metrics import PressureMetrics as PressureMetrics
from ._metrics import SettlingTime as SettlingTime
from ._metrics import SlidingGainDemand as SlidingGainDemand
from ._metrics import StepSample as StepSample
from ._options import SimulationOptions as SimulationOptions
from ._recorded import RecordedReference as RecordedReference
from ._references import AbstractReference as AbstractReference
from ._references import PointToPointReference as PointToPointReference
from ._references import SinusoidReference as SinusoidReference
from ._references import TrapezoidalReference as TrapezoidalReference
from ._references import check_reference as check_reference
from ._references import paper_reference as paper_reference
from ._sensors import AbstractSensor as AbstractSensor
from ._sensors import PressureNoiseSensor as PressureNoiseSensor
from ._sensors import pressure_noise as pressure_noise
from ._task_distribution import Sampled as Sampled
from ._task_distribution import TaskDistribution as TaskDistribution
from ._task_distribution import default_task_distribution as default_task_distribution
from ._task_distribution import load_task_distribution as load_task_distribution
from ._task_sampling import sample_tasks as sample_tasks
from ._tasks import Task as Task
from ._tasks import paper_task as paper_task
from ._tasks import point_to_point_task as point_to_point_task

__all__ = [
    "AbstractMetric",
    "AbstractReference",
    "AbstractSensor",
    "check_reference",
    "default_task_distribution",
    "digging_reference",
    "digging_task",
    "HydraulicEnergy",
    "load_task_distribution",
    "LoopState",
    "METRIC_NAMES",
    "Metrics",
    "MotionRestError",
    "paper_reference",
    "paper_task",
    "point_to_point_task",
    "PointToPointReference",
    "pressure_noise",
    "PressureMetrics",
    "PressureNoiseSensor",
    "RecordedReference",
    "RESULTS",
    "sample_tasks",
    "Sampled",
    "SettlingTime",
    "simulate",
    "SimulationOptions",
    "SimulationResult",
    "SinusoidReference",
    "SlidingGainDemand",
    "status_message",
    "StepSample",
    "Task",
    "TaskDistribution",
    "Trajectory",
    "TrapezoidalReference",
]

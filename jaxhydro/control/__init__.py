"""Control: gains, the nominal model, controllers, the sliding observer, design rules and the
linearised loop.
"""

from ._design import CONTROLLERS as CONTROLLERS
from ._design import DesignRules as DesignRules
from ._design import PIDRules as PIDRules
from ._design import SlidingConditionBox as SlidingConditionBox
from ._design import check_sliding_condition as check_sliding_condition
from ._design import design_control_system as design_control_system
from ._design import design_gains as design_gains
from ._design import design_pid as design_pid
from ._design import design_report as design_report
from ._design import drift_uncertainty_bound as drift_uncertainty_bound
from ._design import sliding_gain_bound as sliding_gain_bound
from ._gains import GAIN_NAMES as GAIN_NAMES
from ._gains import Gains as Gains
from ._gains import NominalModel as NominalModel
from ._gains import SlidingModeOutput as SlidingModeOutput
from ._gains import desired_force as desired_force
from ._gains import desired_force_rate_model as desired_force_rate_model
from ._gains import force_drift as force_drift
from ._gains import gains_from_dict as gains_from_dict
from ._gains import gains_to_dict as gains_to_dict
from ._gains import load_gains as load_gains
from ._gains import sliding_mode_control as sliding_mode_control
from ._gains import valve_gain_factor as valve_gain_factor
from ._linear import linearised_loop_matrix as linearised_loop_matrix
from ._linear import modal_damping as modal_damping
from ._observer import AbstractObserver as AbstractObserver
from ._observer import ObserverEstimate as ObserverEstimate
from ._observer import ObserverState as ObserverState
from ._observer import SlidingObserver as SlidingObserver
from ._observer import observer_error_matrix as observer_error_matrix
from ._observer import observer_error_polynomial as observer_error_polynomial
from ._observer import observer_spectral_radius as observer_spectral_radius
from ._observer import observer_vector_field as observer_vector_field
from ._systems import AbstractController as AbstractController
from ._systems import ControllerInput as ControllerInput
from ._systems import ControlOutput as ControlOutput
from ._systems import ControlSystem as ControlSystem
from ._systems import DirectionalSlidingModeController as DirectionalSlidingModeController
from ._systems import Measurement as Measurement
from ._systems import PIDController as PIDController
from ._systems import SlidingModeController as SlidingModeController
from ._systems import as_control_system as as_control_system

__all__ = [
    "AbstractController",
    "AbstractObserver",
    "as_control_system",
    "check_sliding_condition",
    "ControllerInput",
    "CONTROLLERS",
    "ControlOutput",
    "ControlSystem",
    "design_control_system",
    "design_gains",
    "design_pid",
    "design_report",
    "DesignRules",
    "desired_force",
    "desired_force_rate_model",
    "DirectionalSlidingModeController",
    "drift_uncertainty_bound",
    "force_drift",
    "GAIN_NAMES",
    "Gains",
    "gains_from_dict",
    "gains_to_dict",
    "linearised_loop_matrix",
    "load_gains",
    "Measurement",
    "modal_damping",
    "NominalModel",
    "observer_error_matrix",
    "observer_error_polynomial",
    "observer_spectral_radius",
    "observer_vector_field",
    "ObserverEstimate",
    "ObserverState",
    "PIDController",
    "PIDRules",
    "sliding_gain_bound",
    "sliding_mode_control",
    "SlidingConditionBox",
    "SlidingModeController",
    "SlidingModeOutput",
    "SlidingObserver",
    "valve_gain_factor",
]

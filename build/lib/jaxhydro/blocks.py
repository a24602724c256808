"""Building blocks of jaxhydro's model, for research code that composes its own loop.

The user-facing API is the top-level ``jaxhydro`` namespace (simulate, sweeps, tuning-facing
losses, components). This sub-namespace holds the pieces those are made of, each a pure
function or module of the paper's equations:

- plant (eqs. 1-4): :class:`PlantState`, :func:`plant_vector_field`,
  :func:`chamber_volumes`, :func:`hydraulic_force`, :func:`null_pressures`,
  :func:`initial_plant_state`, :func:`end_stop_force`, :func:`clip_pressures`;
- valve (eq. 3): :func:`valve_flows`, :func:`regularised_sqrt`, :func:`spool_position`;
- friction: :func:`friction_force`, :func:`total_friction`;
- force controller (eqs. 5-21): :func:`force_drift`, :func:`valve_gain_factor`,
  :func:`sliding_mode_control` (-> :class:`SlidingModeOutput`), :func:`desired_force`,
  :func:`desired_force_rate_model`, :func:`drift_uncertainty_bound`;
- observer (eqs. 23-25): :class:`ObserverState`, :func:`observer_vector_field`,
  :func:`observer_error_matrix`, :func:`observer_error_polynomial`,
  :func:`observer_spectral_radius`;
- linear analysis: :func:`linearised_loop_matrix` (the whole loop at an off-nominal plant),
  :func:`modal_damping` (its smallest damping ratio);
- integration of one control period: :func:`integrate_period`, :class:`PeriodArgs`,
  :class:`RK4`, :class:`ETDRK4`, :data:`SOLVERS`, :func:`pressure_stiffness`; the loop's carry
  :class:`LoopState`;
- sensor noise: :func:`pressure_noise`; sweep internals: :func:`auto_chunk_size`,
  :func:`nominal_model`, :func:`sweep_dtype`.
"""

from ._closed_loop import LoopState as LoopState
from ._closed_loop import initial_loop_state as initial_loop_state
from ._controller import SlidingModeOutput as SlidingModeOutput
from ._controller import desired_force as desired_force
from ._controller import desired_force_rate_model as desired_force_rate_model
from ._controller import force_drift as force_drift
from ._controller import sliding_mode_control as sliding_mode_control
from ._controller import valve_gain_factor as valve_gain_factor
from ._design import drift_uncertainty_bound as drift_uncertainty_bound
from ._friction import friction_force as friction_force
from ._friction import total_friction as total_friction
from ._integrate import PeriodArgs as PeriodArgs
from ._integrate import integrate_period as integrate_period
from ._integrate import pressure_stiffness as pressure_stiffness
from ._linear import linearised_loop_matrix as linearised_loop_matrix
from ._linear import modal_damping as modal_damping
from ._metrics import MetricsAccumulator as MetricsAccumulator
from ._observer import ObserverState as ObserverState
from ._observer import observer_error_matrix as observer_error_matrix
from ._observer import observer_error_polynomial as observer_error_polynomial
from ._observer import observer_spectral_radius as observer_spectral_radius
from ._observer import observer_vector_field as observer_vector_field
from ._params import chamber_volumes as chamber_volumes
from ._params import hydraulic_force as hydraulic_force
from ._params import hydraulic_stiffness as hydraulic_stiffness
from ._plant import PlantState as PlantState
from ._plant import clip_pressures as clip_pressures
from ._plant import end_stop_force as end_stop_force
from ._plant import initial_plant_state as initial_plant_state
from ._plant import null_pressures as null_pressures
from ._plant import plant_vector_field as plant_vector_field
from ._sensors import pressure_noise as pressure_noise
from ._solvers import ETDRK4 as ETDRK4
from ._solvers import RK4 as RK4
from ._solvers import SOLVERS as SOLVERS
from ._sweep import auto_chunk_size as auto_chunk_size
from ._sweep import nominal_model as nominal_model
from ._sweep import sweep_dtype as sweep_dtype
from ._valve import regularised_sqrt as regularised_sqrt
from ._valve import spool_position as spool_position
from ._valve import valve_flows as valve_flows

"""The plant: one axis's parameters, valve, friction, cylinder vector field, loads, solvers and the
integration of one control period.
"""

from ._cylinder import PlantState as PlantState
from ._cylinder import clip_pressures as clip_pressures
from ._cylinder import end_stop_force as end_stop_force
from ._cylinder import initial_plant_state as initial_plant_state
from ._cylinder import null_pressures as null_pressures
from ._cylinder import plant_vector_field as plant_vector_field
from ._friction import friction_force as friction_force
from ._friction import total_friction as total_friction
from ._loads import AbstractLoad as AbstractLoad
from ._loads import ConstantLoad as ConstantLoad
from ._loads import LoadProfile as LoadProfile
from ._loads import NoLoad as NoLoad
from ._loads import SoilContactLoad as SoilContactLoad
from ._loads import SoilParams as SoilParams
from ._loads import StepLoad as StepLoad
from ._loads import SumLoad as SumLoad
from ._loads import load_soil as load_soil
from ._loads import soil_names as soil_names
from ._params import AXES as AXES
from ._params import PLANT_FIELD_INFO as PLANT_FIELD_INFO
from ._params import PLANT_FIELDS as PLANT_FIELDS
from ._params import PLAUSIBLE as PLAUSIBLE
from ._params import PlantParams as PlantParams
from ._params import PlausibilityWarning as PlausibilityWarning
from ._params import axis_provenance as axis_provenance
from ._params import chamber_volumes as chamber_volumes
from ._params import hydraulic_force as hydraulic_force
from ._params import hydraulic_natural_frequency as hydraulic_natural_frequency
from ._params import hydraulic_stiffness as hydraulic_stiffness
from ._params import load_axis as load_axis
from ._params import plant_from_dict as plant_from_dict
from ._params import read_axis_file as read_axis_file
from ._period import PeriodArgs as PeriodArgs
from ._period import integrate_period as integrate_period
from ._period import pressure_stiffness as pressure_stiffness
from ._solvers import ETDRK4 as ETDRK4
from ._solvers import RK4 as RK4
from ._solvers import SOLVERS as SOLVERS
from ._valve import regularised_sqrt as regularised_sqrt
from ._valve import spool_position as spool_position
from ._valve import valve_flows as valve_flows

__all__ = [
    "AbstractLoad",
    "AXES",
    "axis_provenance",
    "chamber_volumes",
    "clip_pressures",
    "ConstantLoad",
    "end_stop_force",
    "ETDRK4",
    "friction_force",
    "hydraulic_force",
    "hydraulic_natural_frequency",
    "hydraulic_stiffness",
    "initial_plant_state",
    "integrate_period",
    "load_axis",
    "load_soil",
    "LoadProfile",
    "NoLoad",
    "null_pressures",
    "PeriodArgs",
    "PLANT_FIELD_INFO",
    "PLANT_FIELDS",
    "plant_from_dict",
    "plant_vector_field",
    "PlantParams",
    "PlantState",
    "PlausibilityWarning",
    "PLAUSIBLE",
    "pressure_stiffness",
    "read_axis_file",
    "regularised_sqrt",
    "RK4",
    "soil_names",
    "SoilContactLoad",
    "SoilParams",
    "SOLVERS",
    "spool_position",
    "StepLoad",
    "SumLoad",
    "total_friction",
    "valve_flows",
]

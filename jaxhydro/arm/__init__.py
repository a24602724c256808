"""The arm: a planar boom-stick-bucket linkage, its kinematics (pins, bucket four-bar,
cylinder lengths and moment arms, joint limits), its rigid-body dynamics, and its hydraulics:
the three cylinder/valve axes on one pump and supply node, and the closed loop of the paper's
controller and observer on each axis (docs/arm.md).
"""

from ._closed_loop import ArmLoopState as ArmLoopState
from ._closed_loop import ArmSimulationResult as ArmSimulationResult
from ._closed_loop import ArmTrajectory as ArmTrajectory
from ._closed_loop import axis_models as axis_models
from ._closed_loop import design_arm_control as design_arm_control
from ._closed_loop import initial_pose as initial_pose
from ._closed_loop import pose_axes as pose_axes
from ._closed_loop import pose_models as pose_models
from ._closed_loop import simulate_arm as simulate_arm
from ._closed_loop import stack_control as stack_control
from ._closed_loop import stack_models as stack_models
from ._dynamics import arm_joint_acceleration as arm_joint_acceleration
from ._dynamics import bias_forces as bias_forces
from ._dynamics import coriolis_matrix as coriolis_matrix
from ._dynamics import gravity_loads as gravity_loads
from ._dynamics import gravity_torques as gravity_torques
from ._dynamics import joint_acceleration as joint_acceleration
from ._dynamics import kinetic_energy as kinetic_energy
from ._dynamics import link_com_positions as link_com_positions
from ._dynamics import mass_matrix as mass_matrix
from ._dynamics import potential_energy as potential_energy
from ._dynamics import reflected_masses as reflected_masses
from ._hydraulics import RELIEF_SHARPNESS as RELIEF_SHARPNESS
from ._hydraulics import SUPPLY_UNITS as SUPPLY_UNITS
from ._hydraulics import ArmPlant as ArmPlant
from ._hydraulics import ArmState as ArmState
from ._hydraulics import SupplyParams as SupplyParams
from ._hydraulics import arm_plant_provenance as arm_plant_provenance
from ._hydraulics import arm_vector_field as arm_vector_field
from ._hydraulics import default_supply as default_supply
from ._hydraulics import holding_state as holding_state
from ._hydraulics import load_arm_plant as load_arm_plant
from ._hydraulics import lock_joints as lock_joints
from ._hydraulics import piston_states as piston_states
from ._hydraulics import relief_flow as relief_flow
from ._hydraulics import relief_limit_pressure as relief_limit_pressure
from ._hydraulics import stack_axes as stack_axes
from ._hydraulics import supply_flows as supply_flows
from ._kinematics import arm_points as arm_points
from ._kinematics import axis_cylinder_length as axis_cylinder_length
from ._kinematics import check_arm as check_arm
from ._kinematics import check_pose as check_pose
from ._kinematics import cylinder_lengths as cylinder_lengths
from ._kinematics import cylinder_moment_arms as cylinder_moment_arms
from ._kinematics import four_bar as four_bar
from ._kinematics import joint_angle_from_length as joint_angle_from_length
from ._kinematics import joint_angles_from_lengths as joint_angles_from_lengths
from ._kinematics import joint_limits as joint_limits
from ._kinematics import joint_positions as joint_positions
from ._kinematics import link_angles as link_angles
from ._kinematics import linkage_margin as linkage_margin
from ._kinematics import piston_positions as piston_positions
from ._kinematics import rotate as rotate
from ._kinematics import tip_force_torques as tip_force_torques
from ._kinematics import tip_jacobian as tip_jacobian
from ._kinematics import tip_position as tip_position
from ._kinematics import within_strokes as within_strokes
from ._params import ARMS as ARMS
from ._params import AXES as AXES
from ._params import PARAMETER_UNITS as PARAMETER_UNITS
from ._params import PIN_NAMES as PIN_NAMES
from ._params import ArmGeometry as ArmGeometry
from ._params import ArmParams as ArmParams
from ._params import arm_from_reference_pose as arm_from_reference_pose
from ._params import arm_provenance as arm_provenance
from ._params import load_arm as load_arm
from ._params import read_arm_file as read_arm_file
from ._sweep import ArmSweepResult as ArmSweepResult
from ._sweep import arm_batch_size as arm_batch_size
from ._sweep import run_arm_sweep as run_arm_sweep
from ._tip_loads import SOIL_LEVER_RATIO as SOIL_LEVER_RATIO
from ._tip_loads import AbstractTipLoad as AbstractTipLoad
from ._tip_loads import ConstantTipForce as ConstantTipForce
from ._tip_loads import TipSoilLoad as TipSoilLoad
from ._tip_loads import tip_soil as tip_soil
from ._tip_path import DIG_CYCLE_DURATIONS as DIG_CYCLE_DURATIONS
from ._tip_path import DIG_CYCLE_PHASES as DIG_CYCLE_PHASES
from ._tip_path import TipPath as TipPath
from ._tip_path import TipPathReference as TipPathReference
from ._tip_path import check_tip_path as check_tip_path
from ._tip_path import dig_cycle_path as dig_cycle_path
from ._tip_path import tip_angle as tip_angle
from ._tip_path import tip_inverse_kinematics as tip_inverse_kinematics
from ._tip_path import tip_path_joint_angles as tip_path_joint_angles
from ._tip_path import tip_path_references as tip_path_references
from ._tip_path import wrist_position as wrist_position
from ._uncertainty import ARM_AXIS_QUANTITIES as ARM_AXIS_QUANTITIES
from ._uncertainty import MINI_PAYLOAD_MAX as MINI_PAYLOAD_MAX
from ._uncertainty import NOT_ON_ARM as NOT_ON_ARM
from ._uncertainty import ArmUncertainty as ArmUncertainty
from ._uncertainty import add_tip_payload as add_tip_payload
from ._uncertainty import sample_arms as sample_arms

__all__ = [
    "AbstractTipLoad",
    "add_tip_payload",
    "ARM_AXIS_QUANTITIES",
    "arm_batch_size",
    "arm_from_reference_pose",
    "arm_joint_acceleration",
    "arm_plant_provenance",
    "arm_points",
    "arm_provenance",
    "arm_vector_field",
    "ArmGeometry",
    "ArmLoopState",
    "ArmParams",
    "ArmPlant",
    "ARMS",
    "ArmSimulationResult",
    "ArmState",
    "ArmSweepResult",
    "ArmTrajectory",
    "ArmUncertainty",
    "AXES",
    "axis_cylinder_length",
    "axis_models",
    "bias_forces",
    "check_arm",
    "check_pose",
    "check_tip_path",
    "ConstantTipForce",
    "coriolis_matrix",
    "cylinder_lengths",
    "cylinder_moment_arms",
    "default_supply",
    "design_arm_control",
    "DIG_CYCLE_DURATIONS",
    "dig_cycle_path",
    "DIG_CYCLE_PHASES",
    "four_bar",
    "gravity_loads",
    "gravity_torques",
    "holding_state",
    "initial_pose",
    "joint_acceleration",
    "joint_angle_from_length",
    "joint_angles_from_lengths",
    "joint_limits",
    "joint_positions",
    "kinetic_energy",
    "link_angles",
    "link_com_positions",
    "linkage_margin",
    "load_arm",
    "load_arm_plant",
    "lock_joints",
    "mass_matrix",
    "MINI_PAYLOAD_MAX",
    "NOT_ON_ARM",
    "PARAMETER_UNITS",
    "PIN_NAMES",
    "piston_positions",
    "piston_states",
    "pose_axes",
    "pose_models",
    "potential_energy",
    "read_arm_file",
    "reflected_masses",
    "relief_flow",
    "relief_limit_pressure",
    "RELIEF_SHARPNESS",
    "rotate",
    "run_arm_sweep",
    "sample_arms",
    "simulate_arm",
    "SOIL_LEVER_RATIO",
    "stack_axes",
    "stack_control",
    "stack_models",
    "supply_flows",
    "SUPPLY_UNITS",
    "SupplyParams",
    "tip_angle",
    "tip_force_torques",
    "tip_inverse_kinematics",
    "tip_jacobian",
    "tip_path_joint_angles",
    "tip_path_references",
    "tip_position",
    "tip_soil",
    "TipPath",
    "TipPathReference",
    "TipSoilLoad",
    "within_strokes",
    "wrist_position",
]

"""Stewart-platform kinematics: geometry file, pose conventions, IK, FK, parameter vectors, error Jacobian.

Imports nothing else of the project. Units: mm and rad in code, mm and degrees in files.
"""

from kinematics.errors import FKError, GeometryError, KinematicsError, LimitError
from kinematics.fk import (
    DEFAULT_SETTINGS,
    FKBatchResult,
    FKSettings,
    forward_kinematics,
    forward_kinematics_batch,
    plausibility_envelope,
    raise_for_batch,
)
from kinematics.geometry import LEG_COUNT, Geometry, ParameterCovariance, Tolerance, default_geometry_path
from kinematics.geometry_file import (
    atomic_write_text,
    geometry_from_dict,
    geometry_to_toml,
    load_geometry,
    save_geometry,
)
from kinematics.ik import (
    IKResult,
    inverse_kinematics,
    lengths_from_readings,
    readings_for_pose,
    readings_from_poses,
)
from kinematics.jacobian import (
    characteristic_length,
    error_jacobian,
    leg_jacobian,
    leg_jacobians,
    scaled_condition,
)
from kinematics.parameters import (
    PARAMETER_COUNT,
    PARAMETER_NAMES,
    geometry_from_vector,
    parameter_indices,
    parameter_sigmas,
    parameter_vector,
    select_parameters,
)
from kinematics.pose import (
    Pose,
    Poses,
    euler_from_matrices,
    euler_from_matrix,
    euler_from_quaternion,
    pose_from_display,
    pose_to_display,
    quaternion_from_euler,
    quaternion_xyzw,
    rotation_matrices,
    rotation_matrix,
    transform_points,
)
from kinematics.warmup import warm_up

__all__ = [
    "DEFAULT_SETTINGS",
    "LEG_COUNT",
    "PARAMETER_COUNT",
    "PARAMETER_NAMES",
    "FKBatchResult",
    "FKError",
    "FKSettings",
    "Geometry",
    "GeometryError",
    "IKResult",
    "KinematicsError",
    "LimitError",
    "ParameterCovariance",
    "Pose",
    "Poses",
    "Tolerance",
    "atomic_write_text",
    "characteristic_length",
    "default_geometry_path",
    "error_jacobian",
    "euler_from_matrices",
    "euler_from_matrix",
    "euler_from_quaternion",
    "forward_kinematics",
    "forward_kinematics_batch",
    "geometry_from_dict",
    "geometry_from_vector",
    "geometry_to_toml",
    "inverse_kinematics",
    "leg_jacobian",
    "leg_jacobians",
    "lengths_from_readings",
    "load_geometry",
    "parameter_indices",
    "parameter_sigmas",
    "parameter_vector",
    "plausibility_envelope",
    "pose_from_display",
    "pose_to_display",
    "quaternion_from_euler",
    "quaternion_xyzw",
    "raise_for_batch",
    "readings_for_pose",
    "readings_from_poses",
    "rotation_matrices",
    "rotation_matrix",
    "save_geometry",
    "scaled_condition",
    "select_parameters",
    "transform_points",
    "warm_up",
]

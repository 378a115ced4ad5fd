"""Kinematic calibration: samples, frame fitting, identification (42 / 48 / any subset), uncertainty,
observability and pose selection, validation and the paper's §5.1 study. See docs/calibration.md.

Uses `kinematics` only. Units: mm and rad in code, mm and degrees in files and CLI output.
"""

from calibration.errors import CalibrationError, ConvergenceError, IdentifiabilityError, SampleFormatError
from calibration.frames import (
    FrameFit,
    FrameFits,
    cmm_to_base,
    fit_pose,
    fit_poses,
    measure_platform,
    pose_covariances,
    register_base,
)
from calibration.identify import DEFAULT_BALL_SIGMA_MM, CalibrationResult, Outlier, estimation_error, identify
from calibration.initial import inverse_identify
from calibration.model import ParameterModel, model_mask, parameter_units
from calibration.noise import NOISE_MODES, NoiseEstimate
from calibration.observability import (
    DESIGN_KINDS,
    INDEX_KINDS,
    Combination,
    Observability,
    PoseSetFigures,
    pose_set_figures,
)
from calibration.poses import (
    METHODS,
    coordinate_exchange,
    design_accuracy,
    factorial_poses,
    generate_poses,
    multistart_exchange,
    random_poses,
    stroke_margin,
    within_stroke,
    workspace_sample,
)
from calibration.report import parameter_table, summary, to_dict
from calibration.residuals import forward_jacobian, forward_residual, inverse_residual, pose_difference
from calibration.robust import ROBUST_LOSSES
from calibration.samples import (
    SampleSet,
    read_poses_csv,
    read_samples_csv,
    write_poses_csv,
    write_samples_csv,
)
from calibration.simulate import perturbed_geometry, simulate_samples
from calibration.validate import (
    CramerRao,
    ValidationReport,
    cramer_rao,
    cross_validate,
    error_row,
    pose_errors,
    rotation_angles,
)

__all__ = [
    "DEFAULT_BALL_SIGMA_MM",
    "DESIGN_KINDS",
    "INDEX_KINDS",
    "METHODS",
    "NOISE_MODES",
    "ROBUST_LOSSES",
    "CalibrationError",
    "CalibrationResult",
    "Combination",
    "ConvergenceError",
    "CramerRao",
    "FrameFit",
    "FrameFits",
    "IdentifiabilityError",
    "NoiseEstimate",
    "Observability",
    "Outlier",
    "ParameterModel",
    "PoseSetFigures",
    "SampleFormatError",
    "SampleSet",
    "ValidationReport",
    "cmm_to_base",
    "coordinate_exchange",
    "cramer_rao",
    "cross_validate",
    "design_accuracy",
    "error_row",
    "estimation_error",
    "factorial_poses",
    "fit_pose",
    "fit_poses",
    "forward_jacobian",
    "forward_residual",
    "generate_poses",
    "identify",
    "inverse_identify",
    "inverse_residual",
    "measure_platform",
    "model_mask",
    "multistart_exchange",
    "parameter_table",
    "parameter_units",
    "perturbed_geometry",
    "pose_covariances",
    "pose_difference",
    "pose_errors",
    "pose_set_figures",
    "random_poses",
    "read_poses_csv",
    "read_samples_csv",
    "register_base",
    "rotation_angles",
    "simulate_samples",
    "stroke_margin",
    "summary",
    "to_dict",
    "within_stroke",
    "workspace_sample",
    "write_poses_csv",
    "write_samples_csv",
]

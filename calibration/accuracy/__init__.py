"""Predicted pose accuracy over the workspace from a calibrated geometry's parameter covariance.

See docs/calibration.md, "Predicted accuracy". Uses `kinematics` and `calibration` only.
"""

from calibration.accuracy.predict import (
    INSIDE,
    OUTSIDE_STROKE,
    OUTSIDE_WORKSPACE,
    AccuracyMap,
    ball_probability,
    gaussian_radius,
    predict_accuracy,
)
from calibration.accuracy.workspace import (
    MAP_COLUMNS,
    accuracy_summary,
    map_table,
    workspace_grid,
    write_accuracy_csv,
)

__all__ = [
    "INSIDE",
    "MAP_COLUMNS",
    "OUTSIDE_STROKE",
    "OUTSIDE_WORKSPACE",
    "AccuracyMap",
    "accuracy_summary",
    "ball_probability",
    "gaussian_radius",
    "map_table",
    "predict_accuracy",
    "workspace_grid",
    "write_accuracy_csv",
]

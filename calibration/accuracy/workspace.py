"""Where the accuracy is asked for (a grid over the workspace box) and how a map is written and summed up.

The map CSV (mm, degrees, µm, arcsec): `x_mm,y_mm,z_mm,roll_deg,pitch_deg,yaw_deg,sigma_x_um,sigma_y_um,
sigma_z_um,sigma_pos_um,sigma_ori_arcsec,bound95_pos_um,bound95_ori_arcsec,status`; `status` is `inside`,
`outside workspace` or `outside stroke`, and an outside pose has its eight accuracy fields empty.
"""

from __future__ import annotations

import csv
import io
import itertools
import math
import os

import numpy as np
from numpy.typing import NDArray

from calibration.accuracy.predict import AccuracyMap
from calibration.errors import CalibrationError
from kinematics import Geometry, atomic_write_text

FloatArray = NDArray[np.float64]
MAP_COLUMNS = ("x_mm", "y_mm", "z_mm", "roll_deg", "pitch_deg", "yaw_deg", "sigma_x_um", "sigma_y_um",
               "sigma_z_um", "sigma_pos_um", "sigma_ori_arcsec", "bound95_pos_um", "bound95_ori_arcsec", "status")
MAX_GRID_POSES = 200_000
_TO_DISPLAY = np.array([1.0, 1.0, 1.0, 180 / math.pi, 180 / math.pi, 180 / math.pi])


def workspace_grid(geometry: Geometry, levels: int) -> FloatArray:
    """levels⁶ poses (mm, rad) on an even grid over the workspace box, ends included (1 level: home)."""
    if levels < 1 or levels**6 > MAX_GRID_POSES:
        raise CalibrationError(f"a grid of {levels} levels per axis is {levels**6} poses. Fix: give 1 to "
                               f"{int(MAX_GRID_POSES ** (1 / 6))} levels, or --random N")
    if levels == 1:
        return geometry.home[None, :].copy()
    axes = [np.linspace(lo, hi, levels) for lo, hi in zip(geometry.workspace_min, geometry.workspace_max, strict=True)]
    return np.array(list(itertools.product(*axes)))


def map_table(accuracy: AccuracyMap) -> FloatArray:
    """The map's numeric columns (N, 13): pose in mm and degrees, then the accuracy (NaN outside)."""
    return np.column_stack([accuracy.poses * _TO_DISPLAY, accuracy.sigma_axes_um, accuracy.sigma_position_um,
                            accuracy.sigma_orientation_arcsec, accuracy.bound95_position_um(),
                            accuracy.bound95_orientation_arcsec()])


def write_accuracy_csv(path: str | os.PathLike[str], accuracy: AccuracyMap) -> None:
    """Write the map as CSV (MAP_COLUMNS; outside poses with empty accuracy fields), atomically."""
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(MAP_COLUMNS)
    for row, status in zip(map_table(accuracy), accuracy.status, strict=True):
        pose = [repr(float(v)) for v in row[:6]]
        values = [f"{v:.6g}" if math.isfinite(v) else "" for v in row[6:]]
        writer.writerow([*pose, *values, status])
    atomic_write_text(path, out.getvalue())


def _where(pose: FloatArray) -> str:
    d = pose * _TO_DISPLAY
    return (f"x {d[0]:.4g}, y {d[1]:.4g}, z {d[2]:.6g} mm, roll {d[3]:.3g}, pitch {d[4]:.3g}, "
            f"yaw {d[5]:.3g} deg")


def accuracy_summary(accuracy: AccuracyMap) -> str:
    """Median and worst predicted σ and 95 % bound, and where the worst is (text, µm and arcsec)."""
    inside = accuracy.inside
    outside = int(np.sum(~inside))
    lines = [f"predicted pose error (1σ) at {len(inside)} poses"
             + (f"; {outside} outside the workspace or stroke, reported as outside, not predicted" if outside
                else "")]
    if not inside.any():
        return "\n".join(lines)
    for label, sigma, bound, unit in (
            ("position", accuracy.sigma_position_um, accuracy.bound95_position_um(), "µm"),
            ("orientation", accuracy.sigma_orientation_arcsec, accuracy.bound95_orientation_arcsec(), "arcsec")):
        s, b = sigma[inside], bound[inside]
        worst = int(np.flatnonzero(inside)[int(np.argmax(s))])
        lines.append(f"{label:<12} median {np.median(s):.4g} {unit}, worst {np.max(s):.4g} {unit} "
                     f"(95 % bound median {np.median(b):.4g}, worst {np.max(b):.4g} {unit}); worst at "
                     f"{_where(accuracy.poses[worst])}")
    return "\n".join(lines)

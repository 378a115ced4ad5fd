"""The predicted-accuracy figure of `stewart accuracy --figure`: slices through home, the worst poses marked."""

from __future__ import annotations

import os

import numpy as np
from numpy.typing import NDArray

from calibration.accuracy import AccuracyMap, predict_accuracy
from hil.view.figures import _pyplot, _save
from kinematics import Geometry

FloatArray = NDArray[np.float64]
SLICES = ((0, 1), (0, 2), (3, 4))  # x–y, x–z, roll–pitch planes through home
AXIS_LABELS = ("x, mm", "y, mm", "z, mm", "roll, deg", "pitch, deg", "yaw, deg")
SLICE_LEVELS = 41
WORST_MARKED = 5


def _display(values: FloatArray, axis: int) -> FloatArray:
    return np.degrees(values) if axis >= 3 else values


def slice_poses(geometry: Geometry, axes: tuple[int, int], levels: int = SLICE_LEVELS) -> tuple[FloatArray, ...]:
    """Poses (levels², 6) on the plane of two axes through home, and the two axis grids (mm, rad)."""
    a = np.linspace(geometry.workspace_min[axes[0]], geometry.workspace_max[axes[0]], levels)
    b = np.linspace(geometry.workspace_min[axes[1]], geometry.workspace_max[axes[1]], levels)
    ga, gb = np.meshgrid(a, b, indexing="xy")
    poses = np.tile(geometry.home, (ga.size, 1))
    poses[:, axes[0]], poses[:, axes[1]] = ga.reshape(-1), gb.reshape(-1)
    return poses, ga, gb


def plot_accuracy_map(path: str | os.PathLike[str], geometry: Geometry, accuracy: AccuracyMap) -> None:
    """Predicted 1σ position (µm) and orientation (arcsec) error on three slices through home, worst poses ×."""
    plt = _pyplot()
    fig, axes = plt.subplots(2, len(SLICES), figsize=(4.4 * len(SLICES), 7.4), squeeze=False)
    inside = np.flatnonzero(accuracy.inside)
    worst = {
        0: inside[np.argsort(accuracy.sigma_position_um[inside])[::-1][:WORST_MARKED]],
        1: inside[np.argsort(accuracy.sigma_orientation_arcsec[inside])[::-1][:WORST_MARKED]],
    }
    for column, plane in enumerate(SLICES):
        poses, ga, gb = slice_poses(geometry, plane)
        on_slice = predict_accuracy(geometry, poses)
        for row, (values, label) in enumerate(((on_slice.sigma_position_um, "σ position, µm"),
                                               (on_slice.sigma_orientation_arcsec, "σ orientation, arcsec"))):
            ax = axes[row, column]
            image = ax.pcolormesh(_display(ga, plane[0]), _display(gb, plane[1]), values.reshape(ga.shape),
                                  shading="auto", cmap="viridis")
            fig.colorbar(image, ax=ax, label=label)
            marked = accuracy.poses[worst[row]]
            if len(marked):
                ax.scatter(_display(marked[:, plane[0]], plane[0]), _display(marked[:, plane[1]], plane[1]),
                           marker="x", color="red", s=40, label=f"worst {len(marked)} of the map (projected)")
            ax.set_xlabel(AXIS_LABELS[plane[0]])
            ax.set_ylabel(AXIS_LABELS[plane[1]])
            if row == 0 and column == 0 and len(marked):
                ax.legend(fontsize=7, loc="upper right")
    fig.suptitle(f"predicted pose error (1σ) of {geometry.name}: slices through home; white = outside the stroke")
    fig.tight_layout()
    _save(fig, path)

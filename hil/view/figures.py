"""The figures people would rather look at than read: PNG files through matplotlib (Agg), written atomically.

- `plot_pose_errors`: pose error per pose for each model, the paper's Fig. 4 (mm, degrees);
- `plot_corrections`: the identified parameter corrections with ±σ;
- `plot_singular_values`: the singular values of the scaled error Jacobian (observability);
- `write_calibration_figures`: the three for one `stewart calibrate` run;
- `plot_scene`: a SceneUpdate of hil.view.scene drawn in 3D (the README's picture of the rig).
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from calibration import CalibrationResult, SampleSet, pose_errors

FloatArray = NDArray[np.float64]
TITLES = {"nominal": "nominal parameters", "42": "42 identified parameters", "48": "48 identified parameters"}
CALIBRATION_FIGURES = ("pose-errors.png", "corrections.png", "singular-values.png")


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig: Any, path: str | os.PathLike[str]) -> None:
    target = Path(path)
    temporary = target.with_name(f".{target.name}.tmp.png")
    fig.savefig(temporary, dpi=110)
    _pyplot().close(fig)
    temporary.replace(target)


def plot_pose_errors(path: str | os.PathLike[str], errors: Mapping[str, FloatArray], xlabel: str, title: str) -> None:
    """Pose errors (N, 6; mm, rad) per pose for each model, side by side: position above, orientation below."""
    plt = _pyplot()
    fig, axes = plt.subplots(2, len(errors), figsize=(4.2 * len(errors), 6.0), sharex=True, squeeze=False)
    position_limit = max(float(np.nanmax(np.abs(e[:, :3]))) for e in errors.values()) * 1.1
    angle_limit = max(float(np.nanmax(np.abs(np.degrees(e[:, 3:])))) for e in errors.values()) * 1.1
    for column, (name, e) in enumerate(errors.items()):
        index = np.arange(1, len(e) + 1)
        top, bottom = axes[0, column], axes[1, column]
        for k, axis in enumerate("xyz"):
            top.plot(index, e[:, k], marker="o", markersize=3, label=f"Δ{axis}")
        for k, axis in enumerate(("roll", "pitch", "yaw")):
            bottom.plot(index, np.degrees(e[:, 3 + k]), marker="o", markersize=3, label=f"Δ{axis}")
        top.set_title(TITLES.get(name, name))
        top.set_ylim(-position_limit, position_limit)
        bottom.set_ylim(-angle_limit, angle_limit)
        bottom.set_xlabel(xlabel)
        for ax in (top, bottom):
            ax.grid(True, alpha=0.3)
            ax.axhline(0.0, color="black", linewidth=0.5)
        if column == 0:
            top.set_ylabel("position error, mm")
            bottom.set_ylabel("orientation error, degrees")
            top.legend(fontsize=8)
            bottom.legend(fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    _save(fig, path)


def plot_corrections(path: str | os.PathLike[str], result: CalibrationResult) -> None:
    """Each identified parameter's correction (estimate − nominal) with its ±σ bar; scales in ppm, others mm."""
    plt = _pyplot()
    names = np.array(result.names)
    is_scale = np.char.endswith(names, ".scale")
    groups = [(~is_scale, "correction, mm", 1.0), (is_scale, "scale correction, ppm", 1e6)]
    groups = [g for g in groups if g[0].any()]
    fig, axes = plt.subplots(len(groups), 1, figsize=(max(8.0, 0.22 * len(names)), 3.2 * len(groups)), squeeze=False)
    for ax, (mask, label, factor) in zip(axes[:, 0], groups, strict=True):
        index = np.arange(int(mask.sum()))
        ax.errorbar(index, result.corrections[mask] * factor, yerr=result.sigma[mask] * factor, fmt="o",
                    markersize=3, capsize=2)
        ax.set_xticks(index, names[mask], rotation=90, fontsize=7)
        ax.axhline(0.0, color="black", linewidth=0.5)
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.3)
    axes[0, 0].set_title(f"identified corrections with ±1σ ({len(names)} parameters, χ²/dof "
                         f"{result.reduced_chi2:.3g})")
    fig.tight_layout()
    _save(fig, path)


def plot_singular_values(path: str | os.PathLike[str], result: CalibrationResult) -> None:
    """Singular values of the whitened, column-scaled error Jacobian of the fit, largest first (log scale)."""
    plt = _pyplot()
    values = np.asarray(result.observability.singular_values, dtype=np.float64)
    fig, ax = plt.subplots(figsize=(7.0, 3.6))
    ax.semilogy(np.arange(1, len(values) + 1), values, marker="o", markersize=3)
    ax.set_xlabel("index")
    ax.set_ylabel("singular value (per mm-equivalent)")
    ax.set_title(f"observability: rank {result.observability.rank}, condition {result.observability.condition:.3g}")
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    _save(fig, path)


def write_calibration_figures(folder: str | os.PathLike[str], result: CalibrationResult, samples: SampleSet) -> list[Path]:
    """pose-errors.png (at the samples, nominal vs identified), corrections.png, singular-values.png in `folder`."""
    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    identified = str(len(result.names)) if len(result.names) in (42, 48) else "identified"
    errors = {"nominal": pose_errors(result.nominal, samples.readings, samples.poses),
              identified: pose_errors(result.geometry, samples.readings, samples.poses)}
    plot_pose_errors(out / CALIBRATION_FIGURES[0], errors, "sample",
                     "FK pose error at the calibration samples (CMM-measured pose as reference)")
    plot_corrections(out / CALIBRATION_FIGURES[1], result)
    plot_singular_values(out / CALIBRATION_FIGURES[2], result)
    return [out / name for name in CALIBRATION_FIGURES]


def plot_scene(path: str | os.PathLike[str], update: Mapping[str, Any], title: str = "") -> None:
    """Render a foxglove.SceneUpdate of hil.view.scene (lines, spheres, labels; metres) in 3D, for people without Foxglove."""
    plt = _pyplot()
    fig = plt.figure(figsize=(7.5, 7.0))
    ax = fig.add_subplot(projection="3d")
    everything = []
    for entity in update["entities"]:
        for line in entity["lines"]:
            points = np.array([[p["x"], p["y"], p["z"]] for p in line["points"]])
            colours = [(c["r"], c["g"], c["b"], c["a"]) for c in line["colors"]] or \
                [tuple(line["color"].values())] * len(points)
            if line["type"] == 2:  # LINE_LIST: segments 0-1, 2-3, ...
                pairs = [(k, k + 1) for k in range(0, len(points) - 1, 2)]
            else:  # LINE_STRIP, or LINE_LOOP closed
                pairs = [(k, k + 1) for k in range(len(points) - 1)] + ([(len(points) - 1, 0)] if line["type"] == 1 else [])
            for a, b in pairs:
                ax.plot(*points[[a, b]].T, color=colours[a], linewidth=2.5 if entity["id"] == "legs" else 1.5)
            everything.append(points)
        if entity["spheres"]:
            centres = np.array([[s["pose"]["position"][k] for k in "xyz"] for s in entity["spheres"]])
            colour = tuple(entity["spheres"][0]["color"].values())
            ax.scatter(*centres.T, color=colour, s=18, depthshade=False, label=entity["id"])
            everything.append(centres)
        for text in entity["texts"]:
            where = text["pose"]["position"]
            ax.text(where["x"], where["y"], where["z"], text["text"], fontsize=7, color=tuple(text["color"].values()))
    cloud = np.vstack(everything)
    centre, half = cloud.mean(axis=0), float(np.ptp(cloud, axis=0).max()) / 2 * 1.05
    for setter, c in zip((ax.set_xlim, ax.set_ylim, ax.set_zlim), centre, strict=True):
        setter(c - half, c + half)
    ax.set_xlabel("x, m")
    ax.set_ylabel("y, m")
    ax.set_zlabel("z, m")
    ax.view_init(elev=18, azim=-60)
    ax.legend(fontsize=7, loc="upper left")
    ax.set_title(title or "the rig (foxglove.SceneUpdate on /scene)", fontsize=10)
    fig.tight_layout()
    _save(fig, path)

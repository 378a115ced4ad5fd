"""Views of the rig: the 3D scene, the Foxglove layout, the live viewer and the figures."""

from hil.view.accuracy_figure import plot_accuracy_map
from hil.view.figures import CALIBRATION_FIGURES, plot_pose_errors, plot_scene, write_calibration_figures
from hil.view.viewer import SCENE_RATE_HZ, LiveView, LiveViewError, LogFanout, ScenePublisher, open_live_view

__all__ = [
    "CALIBRATION_FIGURES",
    "SCENE_RATE_HZ",
    "LiveView",
    "LiveViewError",
    "LogFanout",
    "ScenePublisher",
    "open_live_view",
    "plot_accuracy_map",
    "plot_pose_errors",
    "plot_scene",
    "write_calibration_figures",
]

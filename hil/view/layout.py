"""The Foxglove layout for a run: the rig in 3D, leg readings against set-points, loop lateness, the tracking error
of `stewart follow`, state and events.

The panels are built with foxglove-sdk's layout API (so their settings use the app's own keys) and written in
the file format the app's "Import from file..." takes (`configById` and a split tree, like the example layouts
in foxglove-sdk). docs/foxglove-layout.json is the output of `python -m hil.view.layout`; a test keeps it so.
"""

from __future__ import annotations

import json
from typing import Any

from foxglove import layouts as fl

from hil.log import format as fmt

LEG_COLOURS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b")


def _legs_plot() -> fl.PlotPanel:
    series = []
    for leg, colour in enumerate(LEG_COLOURS):
        series.append(fl.PlotSeries(value=f"{fmt.TOPIC_READINGS}.readings_mm[{leg}]", label=f"leg {leg + 1} reading",
                                    color=colour, enabled=True, timestamp_method="receiveTime"))
        series.append(fl.PlotSeries(value=f"{fmt.TOPIC_SETPOINTS}.setpoints_mm[{leg}]", label=f"leg {leg + 1} set-point",
                                    color=colour, line_style="dashed", enabled=True, timestamp_method="receiveTime"))
    return fl.PlotPanel(title="leg readings (solid) and set-points (dashed), mm",
                        config=fl.PlotConfig(paths=series, show_legend=True, legend_display="left",
                                             y_axis_label="mm"))


def _timing_plot() -> fl.PlotPanel:
    series = [fl.PlotSeries(value=f"{fmt.TOPIC_TIMING}.lateness_ns", label="wake-up lateness, ns", enabled=True,
                            timestamp_method="receiveTime"),
              fl.PlotSeries(value=f"{fmt.TOPIC_TIMING}.work_ns", label="cycle work, ns", enabled=True,
                            timestamp_method="receiveTime")]
    return fl.PlotPanel(title="control loop timing", config=fl.PlotConfig(paths=series, show_legend=True,
                                                                          y_axis_label="ns"))


def _tracking_plot() -> fl.PlotPanel:
    """`stewart follow`: the tracking error, streamed - measured pose, per axis (mm and degrees)."""
    axes = ("x, mm", "y, mm", "z, mm", "roll, deg", "pitch, deg", "yaw, deg")
    series = [fl.PlotSeries(value=f"{fmt.TOPIC_FOLLOW}.error_mm_deg[{k}]", label=axis, color=colour, enabled=True,
                            timestamp_method="receiveTime") for k, (axis, colour) in enumerate(zip(axes, LEG_COLOURS,
                                                                                                  strict=True))]
    return fl.PlotPanel(title="follow: tracking error, streamed - measured (mm, deg)",
                        config=fl.PlotConfig(paths=series, show_legend=True, y_axis_label="mm, deg"))


def _scene() -> fl.ThreeDeePanel:
    topics: dict[str, fl.BaseRendererTopicSettings] = {
        fmt.TOPIC_SCENE: fl.BaseRendererSceneUpdateTopicSettings(visible=True),
        fmt.TOPIC_POSE: fl.BaseRendererPoseTopicSettings(visible=True),
        fmt.TOPIC_POSE_SETPOINT: fl.BaseRendererPoseTopicSettings(visible=False),
        fmt.TOPIC_FOLLOW_STREAM: fl.BaseRendererPoseTopicSettings(visible=True),
    }
    return fl.ThreeDeePanel(title="the rig (frame base, metres)",
                            config=fl.ThreeDeeConfig(fixed_frame=fmt.BASE_FRAME, follow_tf=fmt.BASE_FRAME,
                                                     follow_mode="follow-none", topics=topics))


def foxglove_layout() -> fl.Layout:
    """The layout: 3D on the left; legs, timing, tracking error (follow), controller state and events on the right."""
    right = fl.SplitContainer(direction="column", items=[
        fl.SplitItem(proportion=2, content=_legs_plot()),
        fl.SplitItem(proportion=1, content=_timing_plot()),
        fl.SplitItem(proportion=1, content=_tracking_plot()),
        fl.SplitItem(proportion=1, content=fl.StateTransitionsPanel(
            title="controller state", config=fl.StateTransitionsConfig(
                paths=[fl.StateTransitionsSeries(value=f"{fmt.TOPIC_STATE}.state", label="state")]))),
        fl.SplitItem(proportion=1, content=fl.LogPanel(title="events", config=fl.LogConfig(
            topic_to_render=fmt.TOPIC_EVENTS, show_level=True, show_time=True))),
    ])
    return fl.Layout(content=fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=3, content=_scene()), fl.SplitItem(proportion=2, content=right)]))


PANEL_IDS = {"ThreeDee": "3D", "Plot": "Plot", "StateTransitions": "StateTransitions", "Log": "RosOut"}


def _classic(content: dict[str, Any], config_by_id: dict[str, Any]) -> Any:
    """An SDK layout node as the app's split tree: panels by id, n-way splits as nested binary splits."""
    if content["type"] == "panel":
        panel_id = f"{PANEL_IDS[content['panelType']]}!{len(config_by_id) + 1:07d}"
        config_by_id[panel_id] = {**content["config"], **({"title": content["title"]} if "title" in content else {})}
        return panel_id
    items = content["items"]
    if len(items) == 1:
        return _classic(items[0]["content"], config_by_id)
    head, rest = items[0], items[1:]
    total = head["proportion"] + sum(i["proportion"] for i in rest)
    return {"direction": content["direction"], "first": _classic(head["content"], config_by_id),
            "second": _classic({**content, "items": rest}, config_by_id),
            "splitPercentage": round(100.0 * head["proportion"] / total, 3)}


def layout_json() -> str:
    """The layout file's text (indented JSON, newline at the end)."""
    config_by_id: dict[str, Any] = {}
    tree = _classic(json.loads(foxglove_layout().to_json())["content"], config_by_id)
    document = {"configById": config_by_id, "layout": tree, "globalVariables": {}, "userNodes": {},
                "playbackConfig": {"speed": 1}}
    return json.dumps(document, indent=2) + "\n"


if __name__ == "__main__":
    print(layout_json(), end="")

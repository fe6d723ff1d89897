"""``exo layout``: a Foxglove layout for exo session files (and the live view).

The layout is built with the Foxglove SDK's layout model (:mod:`foxglove.layouts`, the
format Foxglove imports with *Import from file*):

* a 3D panel with two URDF layers: the sensed arm (``/robot_description`` animated by
  ``/foxglove/joint_states``) and the semi-transparent adjusted reference
  (``/robot_description/adjusted`` by ``/foxglove/adjusted_joint_states``);
* per joint, a plot of the encoder angle, the ProMP reference, the adjusted reference
  and the safe band (deg);
* the grader's score s and weight w; the interaction torque of every joint;
* a timeline (state transitions) of unsafe score samples, MPC status and safety events,
  and the safety log (``/safety/log``).

Every topic named lies in a session file of ``exo run-session`` (tests check it).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal

#: The topics the layout shows (all in every session file).
LAYOUT_TOPICS = ("/robot_description", "/robot_description/adjusted", "/foxglove/joint_states",
                 "/foxglove/adjusted_joint_states", "/plan/reference",
                 "/plan/adjusted", "/plan/band", "/grader/score", "/robot/interaction_torque",
                 "/mpc/status", "/safety/events", "/safety/log")

def layout_dict(joint_names: Sequence[str]) -> dict[str, Any]:
    """The layout as a JSON-able dict.

    Parameters
    ----------
    joint_names : sequence of str, length n
        The plant's active joints, in the order of the per-joint arrays.

    Returns
    -------
    dict
        Foxglove layout (``{"version": 1, "content": ...}``).
    """
    import foxglove.layouts as fl

    def urdf(instance: str, label: str, topic: str, joints: str) -> Any:
        return fl.BaseRendererUrdfLayerSettings(
            instance_id=instance, layer_id="foxglove.Urdf", label=label, visible=True,
            source_type="topic", topic=topic, control_mode="jointStates",
            joint_states_topic=joints, display_mode="visual")

    three_d = fl.ThreeDeePanel(title="exo arm (solid: measured, transparent: adjusted)",
                               config=fl.ThreeDeeConfig(
        fixed_frame="base", follow_tf="base", follow_mode="follow-pose",
        layers={
            "exo-grid": fl.BaseRendererGridLayerSettings(
                instance_id="exo-grid", layer_id="foxglove.Grid", visible=True,
                frame_id="base", size=2.0, divisions=20, position=(0.0, 0.0, -0.8)),
            "exo-arm": urdf("exo-arm", "measured arm", "/robot_description",
                            "/foxglove/joint_states"),
            "exo-adjusted": urdf("exo-adjusted", "adjusted reference",
                                 "/robot_description/adjusted",
                                 "/foxglove/adjusted_joint_states"),
        }))

    def series(path: str, label: str, color: str,
               style: Literal["solid", "dashed", "dotted"] = "solid") -> Any:
        return fl.PlotSeries(value=path, label=label, color=color, line_style=style,
                             enabled=True, timestamp_method="receiveTime")

    joint_plots = []
    for i, name in enumerate(joint_names):
        joint_plots.append(fl.TabItem(title=str(name), content=fl.PlotPanel(
            title=f"{name}: angle (rad)", config=fl.PlotConfig(show_legend=True, paths=[
                series(f"/foxglove/joint_states.joints[{i}].position", "measured", "#1f77b4"),
                series(f"/plan/reference.position[{i}]", "ProMP reference", "#7f7f7f", "dashed"),
                series(f"/plan/adjusted.position[{i}]", "adjusted reference", "#2ca02c"),
                series(f"/plan/band.lower[{i}]", "band lower", "#d62728", "dotted"),
                series(f"/plan/band.upper[{i}]", "band upper", "#d62728", "dotted"),
            ]))))
    score = fl.PlotPanel(title="grader score s and weight w", config=fl.PlotConfig(
        show_legend=True, paths=[series("/grader/score.s", "score s", "#9467bd"),
                                 series("/grader/score.w", "weight w", "#ff7f0e")]))
    torque = fl.PlotPanel(title="interaction torque (Nm)", config=fl.PlotConfig(
        show_legend=True, paths=[series(f"/robot/interaction_torque.torque[{i}]", str(name),
                                     c) for i, (name, c) in enumerate(zip(
                                         joint_names, ("#1f77b4", "#2ca02c", "#d62728",
                                                       "#9467bd", "#8c564b") * 4,
                                         strict=False))]))
    timeline = fl.StateTransitionsPanel(title="timeline: unsafe score, MPC, safety events",
                                        config=fl.StateTransitionsConfig(paths=[
        fl.StateTransitionsSeries(value="/grader/score.safe", label="grader safe",
                                  timestamp_method="receiveTime"),
        fl.StateTransitionsSeries(value="/mpc/status.status", label="MPC",
                                  timestamp_method="receiveTime"),
        fl.StateTransitionsSeries(value="/safety/events.kind", label="safety event",
                                  timestamp_method="receiveTime"),
    ]))
    log = fl.LogPanel(title="safety log", config=fl.LogConfig(
        topic_to_render="/safety/log", show_level=True, show_time=True, show_name=False))
    layout = fl.Layout(content=fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=1, content=fl.SplitContainer(direction="column", items=[
            fl.SplitItem(proportion=2, content=three_d),
            fl.SplitItem(proportion=1, content=log)])),
        fl.SplitItem(proportion=1, content=fl.SplitContainer(direction="column", items=[
            fl.SplitItem(proportion=2, content=fl.TabContainer(tabs=joint_plots)),
            fl.SplitItem(proportion=1, content=score),
            fl.SplitItem(proportion=1, content=torque),
            fl.SplitItem(proportion=1, content=timeline)])),
    ]))
    return json.loads(layout.to_json())


def layout_topics(layout: Any) -> set[str]:
    """Every topic a layout dict names (message paths ``/topic.field`` and topic settings).

    Parameters
    ----------
    layout : dict
        A layout as from :func:`layout_dict` (or read back from its file).
    """
    found: set[str] = set()

    def walk(obj: Any, key: str = "") -> None:
        if isinstance(obj, dict):
            for k, v in obj.items():
                walk(v, k)
        elif isinstance(obj, list):
            for v in obj:
                walk(v, key)
        elif isinstance(obj, str) and obj.startswith("/") and key in (
                "value", "topic", "jointStatesTopic", "topicToRender"):
            found.add(obj.split(".", 1)[0])

    walk(layout)
    return found


def write_layout(output: str | Path, plant_path: str | Path | None = None) -> Path:
    """``exo layout``: write the layout for the plant's joints as JSON.

    Parameters
    ----------
    output : path
        The layout file (``exo-layout.json``).
    plant_path : path, optional
        Plant TOML (default: the packaged one); it gives the joint names.

    Returns
    -------
    Path
    """
    from exocli.mcapio import check_output_path
    from exocli.sim.params import load_plant

    out = check_output_path(output, [plant_path] if plant_path is not None else [])
    names = load_plant(plant_path).active_names
    text = json.dumps(layout_dict(names), indent=2, sort_keys=True) + "\n"
    tmp = out.with_name(out.name + ".partial")
    tmp.write_text(text, encoding="utf-8")
    tmp.replace(out)
    return out

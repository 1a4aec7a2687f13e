"""A recording against what Foxglove needs, checked by tools that are not the project's.

Foxglove cannot run here. So a recorded run is decoded with ``mcap-protobuf-support``
and every message of every channel is validated against Foxglove's published JSON
schemas (npm ``@foxglove/schemas``) or the JSON schema the file carries; the frame
tree, the URDF and the plot fields are checked as Foxglove's 3D and Plot panels use
them (see :mod:`foxglove_check`). A file with planted faults shows that the checks
find what they look for.
"""

from __future__ import annotations

import json
import math
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

import pytest
from foxglove_check import (
    Checked,
    check,
    foxglove_schemas_or_skip,
    plot_errors,
    tree_errors,
)

from app.recording.trial import record_headless
from app.recording.writer import CHANNELS


@pytest.fixture(scope="module")
def schemas() -> dict[str, Any]:
    return foxglove_schemas_or_skip()


@pytest.fixture(scope="module")
def found(tmp_path_factory: pytest.TempPathFactory, schemas: dict[str, Any]) -> Checked:
    """A 3 s headless run recorded, every message checked once."""
    out = tmp_path_factory.mktemp("foxglove")
    totals = record_headless(out, 3.0, seed=2)
    return check(Path(totals["files"][0]), schemas, keep_json=("/haptic", "/fuzzy", "/arm"))


def test_every_message_meets_foxglove_schemas(found: Checked, schemas: dict[str, Any]) -> None:
    assert found.errors == [], found.errors[:10]
    # Every channel of the table was there and checked.
    assert set(CHANNELS) - {"/recording"} <= set(found.counts), found.counts
    for topic, (name, encoding, message_encoding) in found.schemas.items():
        assert name == CHANNELS[topic][0], topic
        if name.startswith("foxglove."):
            assert (encoding, message_encoding) == ("protobuf", "protobuf"), topic
            assert name in schemas, name
        else:
            assert (encoding, message_encoding) == ("jsonschema", "json"), topic
    assert found.counts["/haptic"] == found.counts["/fuzzy"] == 3000


def test_the_urdf_is_on_the_topic_foxglove_loads_it_from(found: Checked) -> None:
    # The 3D panel loads /robot_description by its name, and lists std_msgs/String topics
    # as a URDF layer's source; either way the XML text is the message's ``data``.
    assert found.schemas["/robot_description"] == ("std_msgs/String", "jsonschema", "json")
    robot = ET.fromstring(found.urdf)
    assert robot.tag == "robot" and len(list(robot.iter("link"))) == 6


def test_frames_form_one_tree_that_the_scene_and_the_urdf_use(found: Checked) -> None:
    assert tree_errors(found) == []
    assert found.tf_parent == {
        "turret": "base",
        "upper_arm": "turret",
        "forearm": "upper_arm",
        "gripper": "forearm",
        "tip": "gripper",
    }
    locked = {e: f for (t, e), f in found.entity_frames.items() if e.startswith("arm/")}
    assert locked == {f"arm/{n}": n for n in ("base", "turret", "upper_arm", "forearm", "gripper")}
    assert found.joint_names == {"yaw", "shoulder", "elbow"}


def test_numeric_channels_are_plain_numbers_the_plot_panel_can_name(found: Checked) -> None:
    msgs = found.json_messages
    assert plot_errors(msgs["/haptic"], "/haptic", text_fields=("status",)) == []
    assert plot_errors(msgs["/fuzzy"], "/fuzzy") == []
    assert plot_errors(msgs["/arm"], "/arm") == []
    # The README's example paths are numbers in every message.
    for m in msgs["/haptic"]:
        for axis in "xyz":
            assert isinstance(m["force_sent_n"][axis], float)
            assert isinstance(m["device_position_m"][axis], float)
            for comp in ("upper_arm", "forearm", "gripper"):
                assert math.isfinite(m["component_force"][comp][axis])
    for m in msgs["/fuzzy"]:
        assert all(isinstance(m["spread_m"]["gripper"][a], float) for a in "xyz")


def test_the_checks_find_planted_faults(tmp_path: Path, schemas: dict[str, Any]) -> None:
    """A file written with foxglove-sdk, but wrong in each way the checks look for."""
    import foxglove
    from foxglove import channels as fc
    from foxglove.messages import (
        FrameTransform,
        FrameTransforms,
        Pose,
        Quaternion,
        SceneEntity,
        SceneUpdate,
        Vector3,
    )

    path = tmp_path / "bad.mcap"
    ctx = foxglove.Context()
    with foxglove.open_mcap(str(path), context=ctx):
        tf = fc.FrameTransformsChannel("/tf", context=ctx)
        tf.log(
            FrameTransforms(
                transforms=[
                    FrameTransform(parent_frame_id="base", child_frame_id="a"),
                    FrameTransform(parent_frame_id="b", child_frame_id="c"),  # cut off
                ]
            )
        )
        scene = fc.SceneUpdateChannel("/scene", context=ctx)
        nan_pose = Pose(position=Vector3(x=math.nan, y=0, z=0), orientation=Quaternion(w=1.0))
        scene.log(
            SceneUpdate(
                entities=[
                    SceneEntity(id="lost", frame_id="nowhere"),
                    SceneEntity(id="nan", frame_id="a", metadata=[], arrows=[]),
                ]
            )
        )
        from foxglove.messages import ArrowPrimitive

        scene.log(
            SceneUpdate(
                entities=[
                    SceneEntity(id="nan", frame_id="a", arrows=[ArrowPrimitive(pose=nan_pose)])
                ]
            )
        )
        schema = foxglove.Schema(
            name="fuzzyforce.Haptic",
            encoding="jsonschema",
            data=json.dumps({"type": "object", "properties": {"t_s": {"type": "number"}}}).encode(),
        )
        ch = foxglove.Channel("/haptic", schema=schema, message_encoding="json", context=ctx)
        ch.log(json.dumps({"t_s": "soon"}).encode())
        ch.log(json.dumps({"t_s": 1.0, "force-sent": {"x": "1"}}).encode())
        ch.log(json.dumps({"t_s": None}).encode())  # wrong past a channel's first message
        ch.log(json.dumps({"t_s": math.nan}).encode())  # not JSON, though Python reads it
        # JSON under a Foxglove name: Foxglove's schema applies, not the one carried.
        log_schema = foxglove.Schema(name="foxglove.Log", encoding="jsonschema", data=b"{}")
        log = foxglove.Channel("/log", schema=log_schema, message_encoding="json", context=ctx)
        log.log(json.dumps({"level": "loud", "message": "hello"}).encode())
    found = check(path, schemas, keep_json=("/haptic",))
    text = "\n".join(found.errors)
    assert "/scene #2: .entities[0].arrows[0].pose.position.x = nan (not finite)" in text
    assert "/log #1: : 'timestamp' is a required property" in text
    assert "/log #1: level: 'loud' is not valid under any of the given schemas" in text
    assert "/haptic #1: t_s: 'soon' is not of type 'number'" in text
    assert "/haptic #3: t_s: None is not of type 'number'" in text
    assert '/haptic #4: t_s: null is not of type "number" (jsonschema-rs)' in text
    assert not [e for e in found.errors if e.startswith("/haptic #2:")], found.errors
    tree = "\n".join(tree_errors(found))
    assert "c does not reach base (stops at b)" in tree
    assert "entity lost is in frame 'nowhere', not in /tf" in tree
    plots = "\n".join(plot_errors(found.json_messages["/haptic"], "/haptic"))
    assert "['force-sent'] cannot be named in a message path" in plots
    assert "force-sent.x = '1' is not a number" in plots


def _panels(node: Any) -> list[dict[str, Any]]:
    if node.get("type") == "panel":
        return [node]
    return [p for item in node.get("items", []) for p in _panels(item["content"])]


def test_the_layout_names_what_the_recording_holds(found: Checked, tmp_path: Path) -> None:
    from app.cli import main
    from app.recording.layout import layout_json

    out = tmp_path / "layout.json"
    assert main(["recording", "layout", "-o", str(out)]) == 0
    assert out.read_text(encoding="utf-8").strip() == layout_json()
    layout = json.loads(layout_json())
    panels = {p["panelType"]: p for p in _panels(layout["content"])}
    assert set(panels) == {"ThreeDee", "Plot", "Log"}
    three_d = panels["ThreeDee"]["config"]
    assert three_d["followTf"] in {"base", *found.tf_parent}
    assert set(three_d["topics"]) <= set(found.counts)
    assert panels["Log"]["config"]["topicToRender"] in found.counts
    paths = [
        s["value"]
        for p in _panels(layout["content"])
        if p["panelType"] == "Plot"
        for s in p["config"]["paths"]
    ]
    assert len(paths) == 18
    for path in paths:
        topic, *names = path.split(".")
        for msg in found.json_messages[topic]:
            value = msg
            for name in names:
                value = value[name]
            assert isinstance(value, float), (path, value)
    assert main(["recording", "layout", "-o", str(tmp_path / "no" / "such" / "dir.json")]) == 2

"""What Foxglove needs of a recording, checked message by message without Foxglove.

Foxglove itself cannot run here, so this checks what it relies on, with tools that
are not the project's:

* every message of a Foxglove-schema channel (written as protobuf by foxglove-sdk)
  is decoded by ``mcap-protobuf-support`` from the schema the file carries, turned
  into Foxglove's JSON form and validated against Foxglove's *published* JSON schema
  of that name (the npm package ``@foxglove/schemas``, fetched by
  ``scripts/foxglove_schemas``), and every number in it is finite;
* every message of a JSON channel is validated against the JSON schema the file
  itself carries for it (what Foxglove reads to list its fields), or against
  Foxglove's own when its schema bears a Foxglove name (both validations by
  ``jsonschema-rs``, a violation worded by ``jsonschema``: see :class:`Validator`);
* the frames: ``/tf`` must be one tree rooted at ``base``, and every frame that a
  scene entity, the URDF or ``/joint_states`` refers to must be in it;
* the numeric channels: every field name is a plain identifier (a Foxglove message
  path such as ``/haptic.force_sent_n.z`` can name it) and every leaf is a JSON
  number (or null for a value that was not finite), so the Plot panel can draw it.
"""

from __future__ import annotations

import base64
import json
import math
import os
import re
import shutil
import subprocess
import xml.etree.ElementTree as ET
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

#: The version of ``@foxglove/schemas`` that ``scripts/foxglove_schemas`` fetches.
SCHEMAS_VERSION = "2.1.0"

ROOT = Path(__file__).resolve().parents[1]

#: A field name a Foxglove message path can address without quoting.
IDENTIFIER = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


def schemas_dir() -> Path:
    """Where ``scripts/foxglove_schemas`` put Foxglove's JSON schemas (may not exist)."""
    env = os.environ.get("FUZZYFORCE_FOXGLOVE_SCHEMAS")
    if env:
        return Path(env)
    cache = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return cache / "fuzzyforce" / f"foxglove-schemas-{SCHEMAS_VERSION}"


def load_schemas(directory: Path) -> dict[str, Any]:
    """Foxglove's schemas by their name (``foxglove.SceneUpdate``: its JSON schema)."""
    out: dict[str, Any] = {}
    for p in sorted(directory.glob("*.json")):
        schema = json.loads(p.read_text(encoding="utf-8"))
        out[str(schema["title"])] = schema
    return out


def foxglove_schemas_or_skip() -> dict[str, Any]:
    """Foxglove's JSON schemas, fetched with ``scripts/foxglove_schemas`` if need be.

    Under ``CI=true`` (or ``FUZZYFORCE_REQUIRE=foxglove-schemas``) the run refuses to
    start without them (tests/conftest.py), so this skips only on a developer's
    machine without npm.
    """
    import pytest

    d = schemas_dir()
    if not (d / "SceneUpdate.json").exists() and shutil.which("npm") and shutil.which("node"):
        subprocess.run(
            ["bash", str(ROOT / "scripts" / "foxglove_schemas"), str(d)],
            check=False,
            capture_output=True,
            timeout=300,
        )
    if not (d / "SceneUpdate.json").exists():
        pytest.skip(f"Foxglove's JSON schemas are not in {d} (run scripts/foxglove_schemas)")
    return load_schemas(d)


def foxglove_json(msg: Any) -> Any:
    """A decoded protobuf message in Foxglove's JSON form.

    As Foxglove's JSON schemas define it: times and durations as ``{sec, nsec}``,
    enums as their numbers, bytes as base64, every field present.
    """
    name = msg.DESCRIPTOR.full_name
    if name in ("google.protobuf.Timestamp", "google.protobuf.Duration"):
        return {"sec": int(msg.seconds), "nsec": int(msg.nanos)}
    out: dict[str, Any] = {}
    for f in msg.DESCRIPTOR.fields:
        value = getattr(msg, f.name)
        if f.message_type is not None:
            conv: Any = foxglove_json
        elif f.type == f.TYPE_BYTES:
            conv = lambda b: base64.b64encode(b).decode()  # noqa: E731
        else:
            conv = lambda v: v  # noqa: E731
        out[f.name] = [conv(v) for v in value] if f.is_repeated else conv(value)
    return out


def leaves(value: Any, path: str = "") -> Iterator[tuple[str, Any]]:
    """(message path, value) of every leaf of a JSON value (lists indexed ``[i]``), in order."""
    out: list[tuple[str, Any]] = []
    _collect_leaves(value, path, out)
    return iter(out)


def _collect_leaves(value: Any, path: str, out: list[tuple[str, Any]]) -> None:
    # One list filled in depth-first order (nested generators cost a frame per level
    # for every leaf, and a recording has millions of leaves).
    if isinstance(value, dict):
        for k, v in value.items():
            _collect_leaves(v, f"{path}.{k}", out)
    elif isinstance(value, list):
        for i, v in enumerate(value):
            _collect_leaves(v, f"{path}[{i}]", out)
    else:
        out.append((path, value))


class Validator:
    """One JSON schema (Draft 2020-12), for every message of the channels that use it.

    Every message is validated by ``jsonschema-rs`` (compiled, some fifty times faster
    than ``jsonschema`` on these messages); one it rejects, and the first message
    whatever it says, are validated again by ``jsonschema``, whose words every
    violation is reported in. A rejection that ``jsonschema`` does not share (a value
    JSON cannot hold, such as NaN, is null to ``jsonschema-rs``) is reported in
    ``jsonschema-rs``'s own words: a message passes only if both accept it.
    """

    def __init__(self, schema: Any) -> None:
        import jsonschema
        import jsonschema_rs

        self._fast = jsonschema_rs.Draft202012Validator(schema)
        self._full = jsonschema.Draft202012Validator(schema)
        self._first = True

    def errors(self, value: Any) -> list[tuple[str, str]]:
        """(path, words) of each violation of the schema by ``value`` (none: it is valid)."""
        fast_ok = self._fast.is_valid(value)
        if fast_ok and not self._first:
            return []
        self._first = False
        found = [
            ("/".join(str(p) for p in err.absolute_path), str(err.message))
            for err in self._full.iter_errors(value)
        ]
        if not found and not fast_ok:
            found = [
                ("/".join(str(p) for p in err.instance_path), f"{err.message} (jsonschema-rs)")
                for err in self._fast.iter_errors(value)
            ]
        return found


@dataclass
class Checked:
    """What :func:`check` found in one file.

    Attributes:
        errors: every violation, in words (empty: Foxglove's schemas are all met).
        counts: topic -> messages checked.
        schemas: topic -> (schema name, schema encoding, message encoding).
        tf_parent: child frame -> parent frame, from ``/tf``.
        entity_frames: (topic, entity id) -> the frame it is drawn in.
        joint_names: the names in ``/joint_states``.
        urdf: the ``/robot_description`` text (the last one).
        json_messages: topic -> decoded messages of the JSON channels.
        scene_updates: ``/scene/static`` messages in Foxglove's JSON form, in order.
    """

    errors: list[str] = field(default_factory=list)
    counts: dict[str, int] = field(default_factory=dict)
    schemas: dict[str, tuple[str, str, str]] = field(default_factory=dict)
    tf_parent: dict[str, str] = field(default_factory=dict)
    entity_frames: dict[tuple[str, str], str] = field(default_factory=dict)
    joint_names: set[str] = field(default_factory=set)
    urdf: str = ""
    json_messages: dict[str, list[Any]] = field(default_factory=dict)
    scene_updates: list[Any] = field(default_factory=list)


def check(path: Path, foxglove_schemas: dict[str, Any], keep_json: tuple[str, ...] = ()) -> Checked:
    """Check every message of ``path`` (see the module's docstring)."""
    import jsonschema
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    out = Checked()
    validators: dict[int, Validator] = {}
    decoders: dict[int, Any] = {}
    factory = DecoderFactory()
    tf_parents: dict[str, set[str]] = {}
    with path.open("rb") as fh:
        reader = make_reader(fh)
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            topic = channel.topic
            assert schema is not None, topic
            out.counts[topic] = out.counts.get(topic, 0) + 1
            out.schemas.setdefault(topic, (schema.name, schema.encoding, channel.message_encoding))
            where = f"{topic} #{out.counts[topic]}"
            if channel.message_encoding == "protobuf":
                if schema.id not in decoders:
                    if schema.name not in foxglove_schemas:
                        out.errors.append(f"{topic}: {schema.name} is not a Foxglove schema")
                        decoders[schema.id] = None
                    else:
                        decoders[schema.id] = factory.decoder_for("protobuf", schema)
                        validators[schema.id] = Validator(foxglove_schemas[schema.name])
                if decoders[schema.id] is None:
                    continue
                value = foxglove_json(decoders[schema.id](message.data))
            elif channel.message_encoding == "json":
                if schema.id not in validators:
                    # A Foxglove name is read by Foxglove as its own schema, whatever
                    # the file carries; any other by the schema the file carries.
                    own = foxglove_schemas.get(schema.name)
                    embedded = own if own is not None else json.loads(schema.data)
                    jsonschema.Draft202012Validator.check_schema(embedded)
                    validators[schema.id] = Validator(embedded)
                value = json.loads(message.data)
            else:
                out.errors.append(f"{topic}: message encoding {channel.message_encoding!r}")
                continue
            for at, words in validators[schema.id].errors(value):
                out.errors.append(f"{where}: {at}: {words}"[:300])
            if channel.message_encoding == "protobuf":
                for p, v in leaves(value):
                    if isinstance(v, float) and not math.isfinite(v):
                        out.errors.append(f"{where}: {p} = {v} (not finite)")
            _frames(schema.name, topic, value, out, tf_parents)
            if topic in keep_json:
                out.json_messages.setdefault(topic, []).append(value)
            if topic == "/scene/static":
                out.scene_updates.append(value)
    for child, parents in tf_parents.items():
        if len(parents) > 1:
            out.errors.append(f"/tf: frame {child} has more than one parent: {sorted(parents)}")
        out.tf_parent[child] = sorted(parents)[0]
    return out


def _frames(
    schema: str, topic: str, value: Any, out: Checked, tf_parents: dict[str, set[str]]
) -> None:
    if schema == "foxglove.FrameTransforms":
        for t in value["transforms"]:
            tf_parents.setdefault(t["child_frame_id"], set()).add(t["parent_frame_id"])
    elif schema == "foxglove.SceneUpdate":
        for e in value["entities"]:
            out.entity_frames[(topic, e["id"])] = e["frame_id"]
    elif schema == "foxglove.JointStates":
        out.joint_names |= {j["name"] for j in value["joints"]}
    elif topic == "/robot_description":
        out.urdf = str(value.get("data", ""))


def tree_errors(found: Checked, root: str = "base") -> list[str]:
    """What keeps ``/tf`` from being one tree under ``root`` with every frame used in it."""
    errors: list[str] = []
    parent = found.tf_parent
    frames = {root, *parent}
    for child in parent:
        seen, f = {child}, child
        while f != root:
            if f not in parent:
                errors.append(f"/tf: {child} does not reach {root} (stops at {f})")
                break
            f = parent[f]
            if f in seen:
                errors.append(f"/tf: a cycle through {child}")
                break
            seen.add(f)
    for (topic, entity), frame in sorted(found.entity_frames.items()):
        if frame not in frames:
            errors.append(f"{topic}: entity {entity} is in frame {frame!r}, not in /tf")
    if found.urdf:
        robot = ET.fromstring(found.urdf)
        links = {e.get("name") for e in robot.iter("link")}
        for link in sorted(str(n) for n in links - frames):
            errors.append(f"/robot_description: link {link} is not a /tf frame")
        moving = {
            str(j.get("name"))
            for j in robot.iter("joint")
            if j.get("type") in ("revolute", "continuous", "prismatic")
        }
        if found.joint_names != moving:
            errors.append(
                f"/joint_states names {sorted(found.joint_names)} != URDF {sorted(moving)}"
            )
        for m in robot.iter("mesh"):
            errors.append(f"/robot_description: mesh {m.get('filename')} cannot be resolved")
    return errors


def plot_errors(messages: list[Any], topic: str, text_fields: tuple[str, ...] = ()) -> list[str]:
    """Leaves of a numeric channel that Foxglove's Plot panel could not address or draw."""
    errors: list[str] = []
    unnamable: dict[str, list[str]] = {}  # path -> its names a message path cannot hold
    for k, msg in enumerate(messages):
        for p, v in leaves(msg):
            if p.lstrip(".") in text_fields:
                continue
            bad = unnamable.get(p)
            if bad is None:
                names = [n for n in re.split(r"[.\[\]]", p) if n and not n.isdigit()]
                bad = unnamable[p] = [n for n in names if not IDENTIFIER.match(n)]
            if bad:
                errors.append(f"{topic} #{k}: {p}: {bad} cannot be named in a message path")
            if v is not None and (isinstance(v, bool) or not isinstance(v, int | float)):
                errors.append(f"{topic} #{k}: {p} = {v!r} is not a number")
        if len(errors) > 20:
            break
    return errors

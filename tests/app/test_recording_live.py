"""A live console session recorded through a real server: scene edits, a loop death, a restart.

``create_app`` with the recording loop factory (what ``fuzzyforce serve --record``
builds) runs under uvicorn on loopback with its 3D view. The scene is edited twice,
once by ``PUT /api/scene`` and once as a gizmo drag sends it; then the loop process
is SIGKILLed and ``POST /api/reset`` starts a fresh one. The first file must hold
both edits (the full scene, ``/scene/static`` redrawn) and the death; the second is a
fresh file of the fresh loop, on the scene that loop uses. Both are read with the
``mcap`` reader and checked against Foxglove's schemas.
"""

from __future__ import annotations

import copy
import json
import os
import signal
import threading
import time
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import httpx
import pytest
import uvicorn
from live import free_port
from mcap.reader import make_reader

from app.console.server import create_app
from app.console.settings import Settings
from app.recording.session import RecordedLoop

pytestmark = [pytest.mark.server, pytest.mark.slow]

#: The loop's timing watchdogs eased for a shared machine (tested elsewhere): a late
#: tick must not fault the loop, so that its status shows only what the test did.
EASED = {"overrun_ticks": 1_000_000, "haptic_timeout_s": 30.0, "arm_timeout_periods": 1e4}


def _wait(pred: Any, timeout_s: float, what: str) -> Any:
    deadline = time.monotonic() + timeout_s
    while True:
        got = pred()
        if got:
            return got
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.05)


def _read(path: Path) -> dict[str, Any]:
    """The file with the ``mcap`` reader: JSON messages by topic, schema names, attachments."""
    with path.open("rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        msgs: dict[str, list[Any]] = {}
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            if channel.message_encoding == "json":
                value: Any = json.loads(message.data)
            else:
                value = (schema.name if schema else "", message.data)
            msgs.setdefault(channel.topic, []).append(value)
        attachments = {a.name: bytes(a.data) for a in reader.iter_attachments()}
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    return {"summary": summary, "msgs": msgs, "attachments": attachments, "meta": meta}


def _positions(scene: Mapping[str, Any]) -> dict[str, list[float]]:
    return {o["name"]: [float(v) for v in o["position"]] for o in scene["obstacles"]}


@pytest.fixture(scope="module")
def live(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    out = tmp_path_factory.mktemp("live")
    # The demo scene: single-part obstacles, each with a gizmo.
    settings = Settings(port=free_port(), viser_port=free_port(), viser=True, scene="demo")

    def factory(options: Mapping[str, Any]) -> RecordedLoop:
        return RecordedLoop({**options, **EASED}, out)

    app = create_app(settings, loop_factory=factory)  # type: ignore[arg-type]
    server = uvicorn.Server(
        uvicorn.Config(app, host="127.0.0.1", port=settings.port, log_level="warning")
    )
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    got: dict[str, Any] = {"dir": out}
    try:
        _wait(lambda: server.started or not thread.is_alive(), 240.0, "the server")
        assert thread.is_alive(), "the server did not start"
        with httpx.Client(base_url=f"http://127.0.0.1:{settings.port}", timeout=30.0) as c:

            def t_s() -> float:  # -1 while the loop process still starts (no clock yet)
                return float(c.get("/api/state").json().get("t_s", -1.0))

            _wait(lambda: t_s() > 0.3, 60.0, "the loop's time")
            scene = c.get("/api/scene").json()
            edited = copy.deepcopy(scene)
            edited["obstacles"][0]["position"][1] += 0.01  # the block 1 cm along y
            put = c.put("/api/scene", json=edited)
            assert put.status_code == 200, put.text
            got["after_put"] = _positions(put.json())
            t_put = t_s()
            # As a gizmo drag sends it: the 3D view's edit thread puts the scene.
            name = scene["obstacles"][1]["name"]
            moved = [v for v in got["after_put"][name]]
            moved[1] -= 0.01
            app.state.scene3d.move_obstacle(name, moved)
            _wait(lambda: _positions(c.get("/api/scene").json())[name] == moved, 30, "the drag")
            got["after_drag"] = _positions(c.get("/api/scene").json())
            _wait(lambda: t_s() > t_put + 0.3, 60.0, "the loop's time")
            loop = app.state.loop
            first_path = loop.record_path
            os.kill(loop._proc.pid, signal.SIGKILL)
            dead = _wait(
                lambda: (s := c.get("/api/state").json())["status"] == "faulted" and s, 30, "fault"
            )
            got["fault"] = dead["fault"]
            # A reset stops the dead loop's writer, then starts a writer and a loop
            # process (each given a minute to start): no client timeout cuts it short.
            reset = c.post("/api/reset", timeout=300.0)
            assert reset.status_code == 200 and reset.json()["status"] == "running", reset.text
            _wait(lambda: c.get("/api/state").json()["status"] == "running", 60, "the fresh loop")
            _wait(lambda: 0.5 < t_s() < 100.0, 60.0, "the fresh loop's time")
            got["scene_after_restart"] = c.get("/api/scene").json()
            got["paths"] = (first_path, loop.record_path)
    finally:
        server.should_exit = True
        thread.join(30.0)
    yield got


def test_scene_edits_are_recorded_with_the_scene_in_full(live: dict[str, Any]) -> None:
    first, _ = live["paths"]
    f = _read(first)
    assert f["summary"] is not None  # closed properly at the restart
    edits = [e for e in f["msgs"]["/events"] if e["kind"] == "scene"]
    assert [e["data"]["scene_version"] for e in edits] == [2, 3], edits
    assert _positions(edits[0]["data"]["scene"]) == live["after_put"]
    assert _positions(edits[1]["data"]["scene"]) == live["after_drag"]
    assert all("scene edited" in e["message"] for e in edits)
    # /scene/static: the header's drawing, then one redrawing per edit (Foxglove's schema).
    static = f["msgs"]["/scene/static"]
    assert [name for name, _ in static] == ["foxglove.SceneUpdate"] * 3
    logs = [name for name, _ in f["msgs"]["/log"]]
    assert len(logs) == len(f["msgs"]["/events"])


def test_the_loops_death_is_in_the_first_file(live: dict[str, Any]) -> None:
    first, _ = live["paths"]
    f = _read(first)
    events = f["msgs"]["/events"]
    deaths = [e for e in events if e["kind"] == "fault"]
    assert len(deaths) == 1, events
    assert "control loop process died" in deaths[0]["message"]
    assert "SIGKILL" in deaths[0]["message"] and "SIGKILL" in live["fault"]
    assert deaths[0]["t_s"] >= max(e["t_s"] for e in events if e["kind"] == "scene")
    haptic = f["msgs"]["/haptic"]
    assert haptic[-1]["t_s"] <= deaths[0]["t_s"] + 0.1


def test_the_fresh_loop_gets_a_fresh_file_on_the_scene_it_uses(live: dict[str, Any]) -> None:
    first, second = live["paths"]
    assert second != first and second.exists()
    assert sorted(live["dir"].glob("*.mcap")) == sorted([first, second])
    f = _read(second)
    assert f["summary"] is not None  # closed at the server's stop
    assert f["meta"]["run"]["kind"] == "session"
    haptic = f["msgs"]["/haptic"]
    assert haptic[0]["t_s"] < 0.1  # the fresh loop's own time, from its start
    assert f["msgs"]["/rules"] and f["msgs"]["/robot_description"]
    # The scene in force in the file: its header's, or the last scene event's.
    scene = json.loads(f["attachments"]["scene.json"])
    edits = [e for e in f["msgs"].get("/events", []) if e["kind"] == "scene"]
    if edits:
        scene = edits[-1]["data"]["scene"]
    assert _positions(scene) == _positions(live["scene_after_restart"])
    assert not [e for e in f["msgs"].get("/events", []) if e["kind"] == "fault"]


def test_both_files_meet_foxglove_schemas(live: dict[str, Any]) -> None:
    from foxglove_check import check, foxglove_schemas_or_skip, tree_errors

    schemas = foxglove_schemas_or_skip()
    checked = [check(path, schemas) for path in live["paths"]]
    for path, found in zip(live["paths"], checked, strict=True):
        assert found.errors == [], (path.name, found.errors[:10])
        assert tree_errors(found) == [], path.name
    # The edits' redrawing replaced what was drawn before (a deletion of everything first).
    first, *redrawn = checked[0].scene_updates
    assert first["deletions"] == []
    assert [[d["type"] for d in u["deletions"]] for u in redrawn] == [[1], [1]]
    assert all({e["id"] for e in u["entities"]} >= {"obstacles", "field_shells"} for u in redrawn)

"""The 3D view follows the loop's scene, and a gizmo drag ends at its latest pose.

A :class:`Scene3D` on a real viser server, driven frame by frame (its threads are not
started) by a stand-in for the loop process that delivers what a swap sends in the
order the process does: the snapshot with the new ``scene_version`` first, the new
scene with the swap's acknowledgement after it.
"""

from __future__ import annotations

import socket
import threading
from collections.abc import Iterator
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from app.console.scene3d import Scene3D
from core.geometry import Scene
from core.kinematics import ArmGeometry


def _ball(z: float) -> dict[str, Any]:
    return {
        "name": "ball",
        "sigma_default_m": 0.01,
        "obstacles": [
            {"name": "ball", "shape": {"type": "sphere", "radius": 0.03}, "position": [0.2, 0, z]}
        ],
    }


class SwappingLoop:
    """The loop process's side of a swap, one message at a time.

    :meth:`swap` is the swap's snapshot arriving (its version, the old scene still);
    :meth:`acknowledge` is the acknowledgement that carries the new scene. A command
    (``ping``) is answered after every earlier acknowledgement, as the process's pipe
    delivers them in order.
    """

    def __init__(self, scene: dict[str, Any]) -> None:
        self._scene = scene
        self._pending: dict[str, Any] | None = None
        self.version = 1
        self.t_s = 0.0
        self.commands: list[str] = []
        self.then_elsewhere: dict[str, Any] | None = None

    def swap(self, scene: dict[str, Any]) -> None:
        self.version += 1
        self._pending = scene

    def acknowledge(self) -> None:
        if self._pending is not None:
            self._scene, self._pending = self._pending, None

    def command(self, kind: str, payload: Any = None) -> dict[str, Any]:
        self.commands.append(kind)
        self.acknowledge()
        if kind == "set_scene":
            self.version += 1
            self._scene = payload
            version = self.version
            if self.then_elsewhere is not None:  # another client's swap, right behind
                self.swap(self.then_elsewhere)
                self.acknowledge()
                self.then_elsewhere = None
            return {"scene_version": version}
        return {"status": "running"}

    def scene(self) -> dict[str, Any]:
        return self._scene

    def set_scene(self, data: dict[str, Any]) -> dict[str, Any]:
        self.command("set_scene", data)
        return self._scene

    def snapshot(self) -> dict[str, Any]:
        self.t_s += 0.033
        comp = {
            "position": [0.1, 0.0, 0.1],
            "spread": [0.01, 0.01, 0.01],
            "distance": [0.05, 0.05, 0.05],
            "velocity": [0.0, 0.0, 0.0],
            "force": [0.0, 0.0, 0.0],
            "segment": [[0.0, 0.0, 0.0], [0.1, 0.0, 0.1]],
        }
        return {
            "t_s": self.t_s,
            "scene_version": self.version,
            "params": {"delta_f": 0.1},
            "d_max_m": 0.1,
            "q_measured": [0.0, 0.0, 0.0],
            "q_predicted": [0.0, 0.0, 0.0],
            "force_in_base": [0.0, 0.0, 0.0],
            "components": [comp, comp, comp],
        }


@pytest.fixture
def view() -> Iterator[tuple[Scene3D, SwappingLoop]]:
    import viser

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    server = viser.ViserServer(host="127.0.0.1", port=port, verbose=False)
    first = Scene.builtin("corridor").to_dict()
    loop = SwappingLoop(first)
    scene3d = Scene3D(server, loop, Scene.from_dict(first), ArmGeometry.default(), 30.0)
    scene3d.scene_version = loop.version
    try:
        yield scene3d, loop
    finally:
        server.stop()


def _drawn(scene3d: Scene3D) -> set[str]:
    names = scene3d.server.scene._handle_from_node_name
    return {n.split("/")[2] for n in names if n.startswith("/obstacles/")}


def test_a_swap_is_drawn_with_its_own_scene_not_the_one_it_replaced(
    view: tuple[Scene3D, SwappingLoop],
) -> None:
    scene3d, loop = view
    scene3d.update(loop.snapshot())
    assert _drawn(scene3d) == {"left_wall", "right_wall"}
    loop.swap(_ball(0.1))
    # A frame between the swap's snapshot and its acknowledgement.
    scene3d.update(loop.snapshot())
    loop.acknowledge()
    for _ in range(3):
        scene3d.update(loop.snapshot())
    assert _drawn(scene3d) == {"ball"}, "the view kept the scene the swap replaced"
    assert not scene3d.server.scene._handle_from_node_name.get("/task/areas")
    assert scene3d.scene_version == loop.version
    assert np.allclose(scene3d._frames["ball"][0].position, (0.2, 0.0, 0.1))


def _client_moves(handle: Any, position: tuple[float, float, float]) -> None:
    """What viser does with a client's gizmo update before it runs the callbacks: the
    handle's pose is replaced (a new array, not written into the old one)."""
    handle._impl.position = np.array(position, dtype=np.float64)


class _Interrupted:
    """An obstacle frame whose first move lets another gizmo update through first:
    the handle moves on to ``then`` and that update's callback runs (on its own
    thread, as viser's pool runs them), before this move returns."""

    def __init__(self, handle: Any, then: tuple[float, float, float]) -> None:
        self.handle = handle
        self.then = then
        self.callback: Any = None
        self.position: Any = None
        self.wxyz: Any = None
        self.moves: list[Any] = []

    def __setattr__(self, key: str, value: Any) -> None:
        object.__setattr__(self, key, value)
        if key == "position" and value is not None:
            self.moves.append(value)
            if len(self.moves) == 1:
                _client_moves(self.handle, self.then)
                other = threading.Thread(
                    target=self.callback, args=(SimpleNamespace(target=self.handle),)
                )
                other.start()
                # The later update's callback finishes first, or waits on the first's
                # lock (then it runs when the first is done).
                other.join(1.0)
                self.other = other


def test_the_last_gizmo_callback_applies_the_drags_latest_pose(
    view: tuple[Scene3D, SwappingLoop],
) -> None:
    scene3d, loop = view
    loop.swap(_ball(0.1))
    loop.acknowledge()
    scene3d.update(loop.snapshot())
    scene3d.set_editing(True)
    gizmo = scene3d._gizmos["ball"]
    _client_moves(gizmo, (0.2, 0.0, 0.15))  # an update of the drag, its callback about to run
    frame = _Interrupted(gizmo, then=(0.2, 0.0, 0.3))  # the drag's next and last update
    callback = scene3d._on_gizmo("ball", frame)
    frame.callback = callback
    callback(SimpleNamespace(target=gizmo))
    frame.other.join(5.0)
    assert not frame.other.is_alive()
    position, _ = scene3d._edits["ball"]
    assert np.allclose(position, (0.2, 0.0, 0.3)), f"the drag ended at an older pose: {position}"
    assert np.allclose(frame.position, (0.2, 0.0, 0.3))


def test_a_swap_from_elsewhere_right_after_a_drags_edit_is_drawn(
    view: tuple[Scene3D, SwappingLoop],
) -> None:
    """The drag's edit is the view's own (not drawn again); a swap another client makes
    just after it is not mistaken for it, and is drawn."""
    scene3d, loop = view
    loop.swap(_ball(0.1))
    loop.acknowledge()
    scene3d.update(loop.snapshot())
    assert _drawn(scene3d) == {"ball"}
    loop.then_elsewhere = Scene.builtin("corridor").to_dict()
    scene3d._send_edits({"ball": (np.array([0.2, 0.0, 0.2]), np.array([1.0, 0.0, 0.0, 0.0]))})
    assert scene3d.last_edit_error == ""
    for _ in range(3):
        scene3d.update(loop.snapshot())
    assert _drawn(scene3d) == {"left_wall", "right_wall"}, "the other client's swap was not drawn"
    assert scene3d.scene_version == loop.version

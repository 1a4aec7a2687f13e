"""The 3D view's frame, two ways side by side: what each costs and what it sends.

* **full**: each frame poses both arms with ``ViserUrdf.update_cfg`` (yourdfpy's
  forward kinematics, every joint frame re-sent) and sets every live part, one
  message at a time, whether it moved or not;
* **delta**: :meth:`app.console.scene3d.Scene3D.update`, the console's own frame:
  one atomic batch, only parts that moved past their tolerance, the arms posed by
  turning their revolute joints, meshes never touched.

Both draw the same recorded snapshots (the served console's own ``/api/state``,
with its moving arm) on one viser server with one connected client that reads every
message, interleaved in blocks so the machine's load falls on both alike. A frame's
cost is the wall time of the call plus the messages it queued; the client's message
byte count says how much each frame sent.
"""

from __future__ import annotations

import contextlib
import io
import socket
import statistics
import threading
import time
from typing import Any

import numpy as np

from app.bench.console import WS_HZ


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


class _Recorded:
    """The loop's side of the view: recorded snapshots, the scene they came with."""

    def __init__(self, snaps: list[dict[str, Any]], scene: dict[str, Any]) -> None:
        self.snaps = snaps
        self._scene = scene

    def snapshot(self) -> dict[str, Any]:
        return self.snaps[0]

    def scene(self) -> dict[str, Any]:
        return self._scene

    def command(self, kind: str, payload: Any = None) -> dict[str, Any]:
        """The view's round trip to the loop (a ``ping`` before it reads a new scene)."""
        return {"status": str(self.snaps[0].get("status", "running"))}


def full_frame(view: Any, snap: dict[str, Any]) -> None:
    """Every live part sent, each on its own, the arms by full forward kinematics."""
    from app.console.scene3d import FORCE_ARROW_M_PER_UNIT, closeness_rgb
    from core.fields import threshold

    delta_f = float(snap["params"]["delta_f"])
    d_max = float(snap.get("d_max_m", 0.1))
    comps = snap["components"]
    view.urdf.update_cfg(np.asarray(snap["q_measured"], dtype=np.float64))
    if snap.get("q_predicted"):
        view.ghost.update_cfg(np.asarray(snap["q_predicted"], dtype=np.float64))
    arrows = np.zeros((len(comps), 2, 3), dtype=np.float32)
    for i, c in enumerate(comps):
        p = np.asarray(c["position"], dtype=np.float64)
        arrows[i, 0] = p
        arrows[i, 1] = p + FORCE_ARROW_M_PER_UNIT * np.asarray(c["force"]) + [0, 0, 1e-6]
    spreads = np.array([c["spread"] for c in comps], dtype=np.float64)
    view.fields.batched_positions = arrows[:, 0].copy()
    view.fields.batched_scales = np.maximum(threshold(spreads, delta_f), 1e-4).astype(np.float32)
    view.fields.batched_colors = np.array(
        [closeness_rgb(min(c["distance"]), d_max) for c in comps], dtype=np.uint8
    )
    view.arrows.points = arrows
    f = np.asarray(snap.get("force_in_base") or [0.0, 0.0, 0.0])
    tip = np.asarray(comps[-1]["segment"][1])
    view.total_arrow.points = np.array(
        [[tip, tip + FORCE_ARROW_M_PER_UNIT * f + 1e-6]], dtype=np.float32
    )


def record_snapshots(client: Any, seconds: float) -> list[dict[str, Any]]:
    """``/api/state`` at the page's rate for ``seconds`` (distinct loop times only)."""
    out: list[dict[str, Any]] = []
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        s = client.get("/api/state").json()
        if s.get("components") and (not out or s["t_s"] != out[-1]["t_s"]):
            out.append(s)
        time.sleep(1.0 / WS_HZ)
    return out


def view_frame_ab(
    snaps: list[dict[str, Any]], scene: dict[str, Any], blocks: int = 6
) -> dict[str, Any]:
    """Per-frame cost (ms) and bytes sent of the full and the delta frame, A/B in one run."""
    import viser
    from websockets.sync.client import connect
    from websockets.typing import Subprotocol

    from app.console.scene3d import Scene3D
    from core.geometry import Scene
    from core.kinematics import ArmGeometry

    with contextlib.redirect_stdout(io.StringIO()):  # viser's banner is not a figure
        server = viser.ViserServer(host="127.0.0.1", port=_free_port(), verbose=False)
    loop: Any = _Recorded(snaps, scene)
    view = Scene3D(server, loop, Scene.from_dict(scene), ArmGeometry.default(), WS_HZ)
    received = [0]  # bytes the client has read
    last_recv = [0.0]
    stop = threading.Event()

    def read() -> None:
        url = f"ws://127.0.0.1:{server.get_port()}"
        with connect(url, subprotocols=[Subprotocol(f"viser-v{viser.__version__}")]) as ws:
            while not stop.is_set():
                try:
                    msg = ws.recv(timeout=0.2)
                except TimeoutError:
                    continue
                received[0] += len(msg)
                last_recv[0] = time.perf_counter()

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    time.sleep(1.0)  # connected, the static scene delivered
    view.update(snaps[0])  # the shells for this δF, outside the figures

    def settle() -> int:
        # Until the client has read everything queued so far.
        last, quiet_since = received[0], time.monotonic()
        while time.monotonic() - quiet_since < 0.2:
            time.sleep(0.02)
            if received[0] != last:
                last, quiet_since = received[0], time.monotonic()
        return last

    costs: dict[str, list[float]] = {"full": [], "delta": []}
    sent_bytes: dict[str, list[float]] = {"full": [], "delta": []}
    try:
        for b in range(blocks):
            for mode in ("full", "delta") if b % 2 == 0 else ("delta", "full"):
                # The delta frame starts from nothing sent, as at start.
                view._sent.clear()
                view.arm_poser._sent_rad.clear()
                view.ghost_poser._sent_rad.clear()
                n0 = settle()
                t0 = time.perf_counter()
                for k, snap in enumerate(snaps):
                    if mode == "full":
                        full_frame(view, snap)
                    else:
                        view._last_t = -1.0 - k
                        view.update(snap)
                called = time.perf_counter()
                n1 = settle()
                # Until the client had the last message (the wait for quiet is not counted).
                elapsed = max(called, last_recv[0]) - t0
                costs[mode].append(1e3 * elapsed / len(snaps))
                sent_bytes[mode].append((n1 - n0) / len(snaps))
    finally:
        stop.set()
        reader.join(2.0)
        with contextlib.redirect_stdout(io.StringIO()):
            server.stop()
    full_ms, delta_ms = statistics.median(costs["full"]), statistics.median(costs["delta"])
    return {
        "view_frames": len(snaps),
        "view_blocks": blocks,
        "view_full_frame_ms": full_ms,
        "view_delta_frame_ms": delta_ms,
        "view_delta_over_full": delta_ms / full_ms,
        "view_full_bytes_per_frame": statistics.median(sent_bytes["full"]),
        "view_delta_bytes_per_frame": statistics.median(sent_bytes["delta"]),
    }

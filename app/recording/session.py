"""Recording a console session: one file per ``fuzzyforce serve --record DIR`` run.

:class:`RecordedLoop` is the console's :class:`app.console.loop.LoopProcess` with a
recording around it: it starts the writer process first (so an unwritable
directory is a clear error before anything else starts), hands the loop process
the ring's name (the loop's tap writes one row per tick into it), and listens to
the loop's events on the server side, where it turns state changes into events
(rule edits with the full rule base, scene edits with the full scene, parameter and
method changes, faults, resets, e-stops) and ``/state`` messages, so that nothing of
this runs in the loop process.
"""

from __future__ import annotations

import json
import logging
import sys
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from app.console.loop import LoopProcess
from app.recording.recorder import Recorder, check_writable
from app.recording.writer import RecordingError, SessionConfig, versions

log = logging.getLogger(__name__)

#: ``/state`` messages per second of loop time.
STATE_HZ = 5.0


def stamp() -> str:
    """A UTC time stamp for file names, e.g. ``20261217-145501``."""
    return time.strftime("%Y%m%d-%H%M%S", time.gmtime())


def session_config(
    path: Path, options: Mapping[str, Any], max_bytes: int | None = None
) -> SessionConfig:
    """The writer's settings for a console session with these loop options."""
    settings = {k: v for k, v in options.items() if k != "record_ring"}
    run = {
        "kind": "session",
        "scene": str(options.get("scene", "corridor")),
        "method": str(options.get("method", "dynamic")),
        "seed": "none (live operator)",
        "loop_hz": str(options.get("loop_hz", 1000.0)),
        "falcon": str(options.get("falcon", "sim")),
        "arm": str(options.get("arm", "sim")),
        "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    cfg = SessionConfig(
        path=str(path),
        scene=str(options.get("scene", "corridor")),
        metadata={
            "run": run,
            "versions": versions(),
            "settings": {"json": json.dumps(settings, default=str)},
        },
        loop_hz=float(options.get("loop_hz", 1000.0)),
    )
    if max_bytes is not None:
        cfg.max_bytes = int(max_bytes)
    return cfg


class SessionListener:
    """Turns the loop's event stream (snapshots, acks) into recorded events and states.

    Runs on the :class:`LoopProcess` reader thread; only queues (never blocks).
    """

    def __init__(self, recorder: Recorder, file_scene: Mapping[str, Any] | None = None) -> None:
        self.rec = recorder
        #: The scene the file's header drew (scene-file form), to compare with the loop's.
        self.file_scene = dict(file_scene) if file_scene is not None else None
        self.prev: dict[str, Any] | None = None
        self.t_s = 0.0
        self._next_state_t = 0.0
        self.lost = ""

    def __call__(self, msg: tuple[Any, ...]) -> None:
        kind = msg[0]
        if self.lost:
            return
        lost = self.rec.lost_writer()
        if lost:
            self.lost = lost
            log.error("recording stopped: %s; the loop goes on", lost)
            print(f"recording: stopped: {lost}; the loop goes on", file=sys.stderr, flush=True)
            return
        if kind == "ready":
            self._snapshot(msg[1]["snapshot"])
            scene = msg[1].get("scene")
            # A loop that starts on another scene than its options name (one kept
            # across a restart): the file follows the loop's.
            if (
                isinstance(scene, Mapping)
                and self.file_scene is not None
                and json.loads(json.dumps(scene)) != self.file_scene
            ):
                self._scene_event(scene, "the loop's scene at start")
            self.rec.event(
                "rules",
                self.t_s,
                "rule base at start",
                data={"rules": msg[1]["rules"], "version": 1},
            )
        elif kind == "snapshot":
            self._snapshot(msg[1])
        elif kind == "ack":
            ok, payload = msg[2], msg[3]
            if len(msg) > 4 and isinstance(msg[4], Mapping):
                self._snapshot(msg[4])  # the snapshot right after the edit
            if ok and isinstance(payload, Mapping) and isinstance(payload.get("scene"), Mapping):
                # The API's PUT /api/scene or a gizmo's move: the new scene in full.
                version = int(payload.get("scene_version", 0))
                self._scene_event(payload["scene"], f"scene edited (version {version})", version)
            if ok and isinstance(payload, Mapping) and "rules" in payload:
                version = int(payload.get("rules_version", 0))
                self.rec.event(
                    "rules",
                    self.t_s,
                    f"rule base edited (version {version})",
                    data={"rules": payload["rules"], "version": version},
                )
        elif kind == "fatal":
            self.rec.event("fatal", self.t_s, str(msg[1]), level="fatal")
        elif kind == "stopped":
            self.rec.event("stopped", self.t_s, "the loop stopped")

    def _scene_event(self, scene: Mapping[str, Any], what: str, version: int = 0) -> None:
        # A copy: the loop's client takes the scene out of the payload once this returns.
        data = json.loads(json.dumps(scene))
        names = ", ".join(str(o.get("name", "?")) for o in data.get("obstacles", []))
        self.rec.event(
            "scene",
            self.t_s,
            f"{what}: obstacles {names or 'none'}",
            data={"scene": data, "scene_version": version},
        )

    def _snapshot(self, snap: Mapping[str, Any]) -> None:
        t = float(snap.get("t_s", self.t_s))
        self.t_s = t
        prev = self.prev
        rec = self.rec
        if prev is not None:
            was, now = prev.get("status"), snap.get("status")
            if now != was:
                if now == "faulted":
                    rec.event("fault", t, str(snap.get("fault", "")), level="error")
                elif now == "estopped":
                    log = snap.get("fault_log") or [{}]
                    why = str(log[-1].get("reason", "emergency stop"))
                    rec.event("estop", t, why, level="warning")
                elif now == "running":
                    rec.event("reset", t, f"reset (was {was})")
            if snap.get("method") != prev.get("method"):
                rec.event("method", t, f"method {snap.get('method')}", data=_method(snap))
            if snap.get("params") != prev.get("params"):
                old = prev.get("params") or {}
                new = snap.get("params") or {}
                changed = {k: v for k, v in new.items() if old.get(k) != v}
                text = ", ".join(f"{k}={v:g}" for k, v in changed.items())
                rec.event("params", t, f"parameters: {text}", data={"params": dict(new)})
        self.prev = dict(snap)
        if t >= self._next_state_t or prev is None or snap.get("status") != prev.get("status"):
            self._next_state_t = t + 1.0 / STATE_HZ
            rec.state(
                {
                    "t_s": t,
                    **{
                        k: snap.get(k)
                        for k in (
                            "status",
                            "fault",
                            "fault_t_s",
                            "method",
                            "rules_version",
                            "params",
                            "loop",
                            "safety",
                            "devices",
                            "scene",
                            "d_max_m",
                            "notes",
                        )
                    },
                }
            )


def _method(snap: Mapping[str, Any]) -> dict[str, Any]:
    params = snap.get("params") or {}
    return {"method": snap.get("method"), "static_sigma_m": params.get("static_sigma_m")}


class RecordedLoop(LoopProcess):
    """The console's loop with a recording of the session into ``record_dir``.

    Args:
        options: the loop's options (:meth:`app.console.settings.Settings.loop_options`).
        record_dir: where the session's file goes (``session-<UTC stamp>.mcap``).
        max_bytes: roll over to a new file past this size (None: 1 GiB).
    """

    def __init__(
        self, options: Mapping[str, Any], record_dir: str | Path, max_bytes: int | None = None
    ) -> None:
        super().__init__(options)
        self.record_dir = check_writable(record_dir)
        self.record_path = _free_path(self.record_dir, f"session-{stamp()}")
        self.recorder: Recorder | None = None
        self.listener: SessionListener | None = None
        self._max_bytes = max_bytes
        self._starts = 0

    def start(self, timeout_s: float = 60.0) -> None:
        """Start the writer, then the loop; a fresh loop after a death gets a fresh file.

        Raises:
            RecordingError: the first file cannot be written (nothing started). After a
                death, a recording that cannot restart is logged and the loop starts
                without it.
        """
        self._starts += 1
        if self._starts > 1:
            self.record_path = _free_path(self.record_dir, f"session-{stamp()}")
        cfg = session_config(self.record_path, self.options, self._max_bytes)
        rec = Recorder(cfg)
        try:
            rec.start(timeout_s)
        except RecordingError as exc:
            if self._starts == 1:
                raise
            log.error("recording not restarted: %s; the loop goes on without it", exc)
            self.options["record_ring"] = None
            self.on_event = None
            super().start(timeout_s)
            return
        self.recorder = rec
        self.options["record_ring"] = rec.ring.spec
        self.listener = SessionListener(rec, _scene_form(cfg.scene))
        self.on_event = self.listener
        try:
            super().start(timeout_s)
        except Exception:
            rec.stop()
            self.recorder = None
            raise
        print(f"recording: {self.record_path}", file=sys.stderr, flush=True)

    def _on_death(self, proc: Any) -> None:
        super()._on_death(proc)
        rec, listener = self.recorder, self.listener
        if rec is not None and listener is not None:
            rec.event("fault", listener.t_s, self.died or "control loop process died", "error")

    def stop(self, timeout_s: float = 5.0) -> None:
        super().stop(timeout_s)
        rec, self.recorder = self.recorder, None
        if rec is not None:
            rec.stop()
            if rec.error:
                print(f"recording: stopped early: {rec.error}", file=sys.stderr)


def _scene_form(spec: str) -> dict[str, Any] | None:
    """The scene-file form of the scene ``spec`` names (as the loop reports it), or None."""
    from app.assemble import load_scene_spec

    try:
        data: dict[str, Any] = json.loads(json.dumps(load_scene_spec(spec).to_dict()))
    except Exception:  # the loop refuses it with its own message
        return None
    return data


def _free_path(directory: Path, stem: str) -> Path:
    """``directory/stem.mcap``, or ``stem-2.mcap``, ... when taken (never overwrite)."""
    path = directory / f"{stem}.mcap"
    n = 1
    while path.exists():
        n += 1
        path = directory / f"{stem}-{n}.mcap"
    return path


def recorded_loop_factory(record_dir: str | Path, max_bytes: int | None = None) -> Any:
    """A ``loop_factory`` for :func:`app.console.server.create_app` that records the session.

    Raises:
        RecordingError: the directory cannot be written (raised here, before the server).
    """
    check_writable(record_dir)

    def make(options: Mapping[str, Any]) -> LoopProcess:
        return RecordedLoop(options, record_dir, max_bytes)

    return make


__all__ = ["RecordedLoop", "RecordingError", "recorded_loop_factory", "session_config"]

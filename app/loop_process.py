"""The control loop in its own process, and the handle the server holds on it.

Why a process: the 1 kHz loop must not share a GIL with uvicorn, viser and the
JSON encoding of every browser's stream. :class:`LoopProcess` spawns a child
(multiprocessing ``spawn`` context, so nothing of the server's threads is
inherited) that assembles the devices, controller and spread sources from the
settings and runs a wall-clock, deadline-scheduled loop.

Two pipes connect them:

* commands, parent → child: ``(id, kind, payload)`` with ``kind`` one of
  :data:`COMMANDS`. The child polls this pipe once per tick and applies a command
  between two steps, so a step never sees half an edit. Each command is answered
  with an acknowledgement.
* events, child → parent: ``("ready", snapshot)``, ``("snapshot", snapshot)`` at
  ``snapshot_hz``, ``("ack", id, ok, payload_or_reason)``, ``("fatal", reason)``.
  A reader thread in the parent keeps only the latest snapshot.

Snapshots are JSON-ready dicts (lists and floats, SI units, base frame unless a
key says otherwise); see :func:`_snapshot` for the keys.

Edits are validated twice: in the parent (so the API can answer 422 at once
without touching the loop) and again in the child before anything is swapped, so
a rejected edit changes nothing either way.
"""

from __future__ import annotations

import contextlib
import itertools
import math
import multiprocessing
import multiprocessing.connection
import os
import signal
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from core.fuzzy import RuleBaseError, SpreadSystems

FloatArray = NDArray[np.float64]

#: Commands the child understands.
COMMANDS = ("set_rules", "set_method", "set_params", "estop", "reset", "ping")
METHODS = ("dynamic", "static")

# Tunables a client may change with set_params, and their valid ranges (inclusive
# bounds unless marked open). The step config's own fields keep their names.
PARAM_RANGES: dict[str, tuple[float, float, bool, bool]] = {
    # name: (lo, hi, lo_open, hi_open)
    "delta_f": (0.0, 1.0, True, True),
    "gain": (0.0, 100.0, False, False),
    "weight_floor_mps": (0.0, 10.0, True, False),
    "force_floor": (0.0, 1.0, False, True),
    "newtons_per_unit": (0.0, 50.0, False, False),
    "force_limit_n": (0.0, 8.9, False, False),
    "static_sigma_m": (0.0, 1.0, True, False),
}


class CommandError(ValueError):
    """A command was refused; ``field`` names what was wrong, the message says why."""

    def __init__(self, field: str, reason: str) -> None:
        self.field = field
        self.reason = reason
        super().__init__(f"{field}: {reason}" if field else reason)


class LoopUnavailableError(RuntimeError):
    """The loop process is not running or did not answer in time."""


# ------------------------------------------------------------------ validation


def validate_rules(data: Any) -> SpreadSystems:
    """Validate a rule base JSON form (optionally with ``overrides``) and compile it.

    Raises:
        CommandError: with the JSON path of the first problem.
    """
    if not isinstance(data, Mapping):
        raise CommandError("rules", f"must be a JSON object, got {type(data).__name__}")
    try:
        return SpreadSystems.from_dict(data)
    except RuleBaseError as exc:
        raise CommandError("rules", str(exc)) from None


def validate_params(data: Any) -> dict[str, float]:
    """Check a ``set_params`` payload: known names, finite numbers inside their ranges.

    Returns:
        The payload as floats.

    Raises:
        CommandError: naming the first bad field.
    """
    if not isinstance(data, Mapping) or not data:
        raise CommandError("params", "must be a non-empty object of name: number")
    out: dict[str, float] = {}
    for name, value in data.items():
        if name not in PARAM_RANGES:
            raise CommandError(str(name), f"unknown parameter (known: {', '.join(PARAM_RANGES)})")
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise CommandError(name, f"must be a number, got {value!r}")
        x = float(value)
        lo, hi, lo_open, hi_open = PARAM_RANGES[name]
        above = x > lo if lo_open else x >= lo
        below = x < hi if hi_open else x <= hi
        if not (math.isfinite(x) and above and below):
            left, right = "(" if lo_open else "[", ")" if hi_open else "]"
            raise CommandError(name, f"must be in {left}{lo:g}, {hi:g}{right}, got {value!r}")
        out[name] = x
    return out


def validate_method(method: Any) -> str:
    """Check a method name.

    Raises:
        CommandError: not one of :data:`METHODS`.
    """
    if method not in METHODS:
        raise CommandError("method", f"must be one of {', '.join(METHODS)}, got {method!r}")
    return str(method)


def load_rules_file(path: str | Path) -> SpreadSystems:
    """Read a rule base from a ``.json`` or ``.fis`` file.

    Raises:
        CommandError: unreadable file or invalid content (the message names the file).
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise CommandError("rules", f"{p}: cannot read ({exc.strerror})") from None
    try:
        if p.suffix.lower() == ".fis":
            from core.fis import from_fis

            return SpreadSystems.shared(from_fis(text))
        from core.fuzzy import parse_json

        return SpreadSystems.from_dict(parse_json(text))
    except RuleBaseError as exc:
        raise CommandError("rules", f"{p}: {exc}") from None


# ------------------------------------------------------------------ the child


@dataclass
class _LoopStats:
    """Timing of the last ~second of ticks (ring buffers), wall clock."""

    window: int
    step_s: FloatArray
    tick_t_s: FloatArray
    count: int = 0
    deadline_misses: int = 0

    @staticmethod
    def create(window: int) -> _LoopStats:
        return _LoopStats(window, np.zeros(window), np.zeros(window))

    def add(self, t_s: float, step_s: float) -> None:
        i = self.count % self.window
        self.step_s[i] = step_s
        self.tick_t_s[i] = t_s
        self.count += 1

    def summary(self) -> dict[str, float | int]:
        n = min(self.count, self.window)
        if n < 2:
            return {
                "rate_hz": 0.0,
                "step_us_p50": 0.0,
                "step_us_p99": 0.0,
                "deadline_misses": self.deadline_misses,
                "ticks": self.count,
            }
        steps = self.step_s[:n] if self.count < self.window else self.step_s
        ts = self.tick_t_s[:n] if self.count < self.window else self.tick_t_s
        span = float(ts.max() - ts.min())
        p50, p99 = np.percentile(steps, [50.0, 99.0]) * 1e6
        return {
            "rate_hz": (n - 1) / span if span > 0 else 0.0,
            "step_us_p50": float(p50),
            "step_us_p99": float(p99),
            "deadline_misses": self.deadline_misses,
            "ticks": self.count,
        }


class _Engine:
    """Everything the child owns: devices, controller, spread sources, state, statistics.

    Built with :func:`app.assemble.assemble`; the devices are chosen here from the
    ``falcon`` / ``arm`` options. The simulated Falcon is held by a scripted hand
    tracing a slow Lissajous figure, so the arm moves near the obstacles with nobody
    at the controls.
    """

    def __init__(self, options: Mapping[str, Any]) -> None:
        from app.assemble import Settings as AssemblySettings
        from app.assemble import assemble, motor_map_for
        from core.step import FuzzySpread, StaticSpread
        from drivers.sim_arm import SimArm
        from drivers.sim_falcon import ScriptedHand, SimFalcon, lissajous

        self.options = dict(options)
        sigma = options.get("static_sigma_m")
        self.asm = assemble(
            AssemblySettings(
                scene=str(options["scene"]),
                static_sigma_m=None if sigma is None else float(sigma),
            )
        )
        rules = options.get("rules")
        systems = load_rules_file(rules) if rules else self.asm.systems
        self._FuzzySpread = FuzzySpread
        self._StaticSpread = StaticSpread
        self.controller = self.asm.controller
        self.names = tuple(self.asm.arm.components)
        self.systems = systems
        self.dynamic = FuzzySpread(systems, self.names)
        static = self.asm.sources["static"]
        assert isinstance(static, StaticSpread)
        self.static = static
        self.method = validate_method(options.get("method", "dynamic"))
        self.rules_version = 1
        falcon_spec = str(options.get("falcon", "sim"))
        if falcon_spec == "sim":
            self.haptic: Any = SimFalcon(
                ScriptedHand(lissajous()),
                max_force_n=min(self.controller.config.force_limit_n, 8.9),
            )
        else:
            from drivers.falcon import FalconDevice, PyFtdiTransport

            self.haptic = FalconDevice(PyFtdiTransport, options.get("falcon_firmware"))
        arm_spec = str(options.get("arm", "sim"))
        if arm_spec == "sim":
            self.arm: Any = SimArm(motor_map_for(self.asm.arm))
        else:
            from drivers.nxt_arm import NxtArm

            self.arm = NxtArm(motor_map_for(self.asm.arm), arm_spec)
        self.haptic.open()
        try:
            self.arm.open()
        except Exception:
            self.haptic.close()
            raise
        self.notes: list[str] = []
        self.status = "running"
        self.fault = ""
        self.force_n = np.zeros(3)
        self.state = self.controller.initial_state()
        self.last: Any = None
        self.q_measured = np.asarray(self.asm.arm.q_home, dtype=np.float64)
        self.device_position = np.zeros(3)
        self.t_s = 0.0
        self.hz = float(options.get("loop_hz", 1000.0))
        self.stats = _LoopStats.create(max(2, int(self.hz)))

    @property
    def source(self) -> Any:
        return self.dynamic if self.method == "dynamic" else self.static

    def close(self) -> None:
        for dev in (self.haptic, self.arm):
            with contextlib.suppress(Exception):
                dev.close()

    # --------------------------------------------------------------- commands

    def apply(self, kind: str, payload: Any) -> Any:
        """Apply one command between two ticks; raises CommandError and changes nothing."""
        if kind == "ping":
            return {"status": self.status}
        if kind == "set_rules":
            systems = validate_rules(payload)
            self.dynamic = self._FuzzySpread(systems, self.names)
            self.systems = systems
            self.rules_version += 1
            return {"rules_version": self.rules_version}
        if kind == "set_method":
            if not isinstance(payload, Mapping):
                raise CommandError("method", "payload must be an object")
            method = validate_method(payload.get("method"))
            sigma = payload.get("static_sigma_m")
            new_static = self.static
            if sigma is not None:
                checked = validate_params({"static_sigma_m": sigma})
                new_static = self._StaticSpread(checked["static_sigma_m"])
            self.method, self.static = method, new_static
            return {"method": self.method, "static_sigma_m": self.static.sigma_m}
        if kind == "set_params":
            params = validate_params(payload)
            sigma = params.pop("static_sigma_m", None)
            cfg = replace(self.controller.config, **params) if params else self.controller.config
            new_controller = self.controller.with_config(cfg) if params else self.controller
            if sigma is not None:
                self.static = self._StaticSpread(sigma)
            self.controller = new_controller
            return self.params()
        if kind == "estop":
            self.status = "estopped"
            self.force_n = np.zeros(3)
            self.arm.brake()
            return {"status": self.status}
        if kind == "reset":
            self.status = "running"
            self.fault = ""
            self.force_n = np.zeros(3)
            self.state = self.controller.initial_state(self.q_measured)
            return {"status": self.status}
        raise CommandError("kind", f"unknown command {kind!r} (known: {', '.join(COMMANDS)})")

    def params(self) -> dict[str, float]:
        cfg = self.controller.config
        names = {f.name for f in fields(cfg)}
        out = {k: float(getattr(cfg, k)) for k in PARAM_RANGES if k in names}
        out["static_sigma_m"] = float(self.static.sigma_m)
        return out

    # --------------------------------------------------------------- one tick

    def tick(self, now_s: float, dt_s: float) -> None:
        """Exchange with the devices and run one control step (force zero unless running)."""
        self.t_s = now_s
        reading = self.haptic.exchange(self.force_n, now_s)
        arm_reading = self.arm.read(now_s)
        self.device_position = np.asarray(reading.position_m, dtype=np.float64)
        q_meas = None
        if arm_reading.fresh:
            q_meas = np.asarray(arm_reading.q_rad, dtype=np.float64)
            self.q_measured = q_meas
        if self.status == "faulted":
            self.force_n = np.zeros(3)
            return
        try:
            result, self.state = self.controller.step(
                self.state, self.device_position, dt_s, self.source, q_meas
            )
        except Exception as exc:  # a fault must zero the force, not kill the loop
            self.status = "faulted"
            self.fault = f"{type(exc).__name__}: {exc}"
            self.force_n = np.zeros(3)
            self.arm.brake()
            return
        self.last = result
        if self.status == "running":
            self.force_n = np.asarray(result.device_force_n, dtype=np.float64)
            self.arm.set_target(result.ik.q_rad, now_s)
        else:
            self.force_n = np.zeros(3)

    def snapshot(self) -> dict[str, Any]:
        return _snapshot(self)


def _snapshot(e: _Engine) -> dict[str, Any]:
    """The JSON-ready state (SI units; base frame unless the key says device).

    Keys: ``t_s``, ``status``, ``fault``, ``method``, ``rules_version``, ``params``,
    ``loop`` (rate_hz, step_us_p50, step_us_p99, deadline_misses, ticks), ``components``
    (name, position, velocity, distance, spread, force, segment (2x3), radius),
    ``device_force`` (N, device frame), ``device_position`` (m, device frame),
    ``force_in_base``, ``target``, ``q_measured``, ``q_predicted`` (rad), ``in_contact``,
    ``out_of_reach``, ``devices``, ``scene``, ``notes``.
    """
    r = e.last
    comps: list[dict[str, Any]] = []
    if r is not None:
        seg = r.pose.segments_in_base
        centres = 0.5 * (seg[:, 0, :] + seg[:, 1, :])
        for i, name in enumerate(e.names):
            comps.append(
                {
                    "name": name,
                    "position": centres[i].tolist(),
                    "velocity": r.velocity_mps[i].tolist(),
                    "distance": r.distance_m[i].tolist(),
                    "spread": r.spread_m[i].tolist(),
                    "force": r.component_force[i].tolist(),
                    "segment": seg[i].tolist(),
                    "radius": float(r.pose.radii_m[i]),
                }
            )
    devices = []
    for dev in (e.haptic, e.arm):
        info = dev.info
        devices.append(
            {"name": info.name, "kind": info.kind, "state": str(info.state), "detail": info.detail}
        )
    return {
        "t_s": e.t_s,
        "status": e.status,
        "fault": e.fault,
        "method": e.method,
        "rules_version": e.rules_version,
        "params": e.params(),
        "loop": e.stats.summary(),
        "components": comps,
        "device_force": e.force_n.tolist(),
        "device_position": e.device_position.tolist(),
        "force_in_base": [] if r is None else r.force_in_base.tolist(),
        "target": [] if r is None else r.target_in_base.tolist(),
        "q_measured": e.q_measured.tolist(),
        "q_predicted": [] if r is None else r.ik.q_rad.tolist(),
        "in_contact": False if r is None else bool(r.in_contact),
        "out_of_reach": False if r is None else bool(r.out_of_reach),
        "devices": devices,
        "scene": e.controller.scene.name,
        "d_max_m": float(e.controller.config.d_max_m),
        "notes": list(e.notes),
    }


def _raise_priority(nice: int) -> str:
    """Ask the OS to favour the loop over the server, browsers and viser; '' when done.

    A 1 kHz loop sharing a small machine with a software-rendering browser loses
    ticks to plain CPU contention; a lower nice value (needs privileges) fixes most
    of that. Without the privilege the loop runs at normal priority, and says so.
    """
    if nice >= 0 or not hasattr(os, "setpriority"):
        return ""
    try:
        os.setpriority(os.PRIO_PROCESS, 0, nice)
    except OSError as exc:
        return f"loop priority unchanged (nice {nice} refused: {exc.strerror})"
    return ""


def _child_main(
    options: dict[str, Any],
    commands: multiprocessing.connection.Connection,
    events: multiprocessing.connection.Connection,
    stop: Any,
) -> None:
    """Entry point of the loop process: assemble, announce, run until ``stop`` is set."""
    # Ctrl-C reaches the whole process group; the parent decides when the loop stops
    # (after zeroing the force), so the child ignores it instead of dying mid-tick.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    note = _raise_priority(int(options.get("loop_nice", -10)))
    try:
        engine = _Engine(options)
        rules = engine.systems.to_dict()
    except Exception as exc:
        events.send(("fatal", f"{type(exc).__name__}: {exc}"))
        return
    if note:
        engine.notes.append(note)
    events.send(("ready", {"snapshot": engine.snapshot(), "rules": rules}))
    period = 1.0 / engine.hz
    snap_every = max(1, round(engine.hz / float(options.get("snapshot_hz", 60.0))))
    t0 = time.perf_counter()
    deadline = t0
    prev = 0.0
    try:
        for n in itertools.count():
            if stop.is_set():
                break
            # Commands apply here, between two steps, never inside one.
            while commands.poll(0):
                cid, kind, payload = commands.recv()
                try:
                    result = engine.apply(kind, payload)
                    if kind == "set_rules":
                        result["rules"] = engine.systems.to_dict()
                    # A fresh snapshot first, so a read right after the ack sees the edit.
                    events.send(("snapshot", engine.snapshot()))
                    events.send(("ack", cid, True, result))
                except CommandError as exc:
                    events.send(("ack", cid, False, {"field": exc.field, "reason": exc.reason}))
                except Exception as exc:
                    events.send(("ack", cid, False, {"field": "", "reason": repr(exc)}))
            start = time.perf_counter()
            now = start - t0
            engine.tick(now, now - prev if n else period)
            prev = now
            end = time.perf_counter()
            engine.stats.add(start, end - start)
            if n % snap_every == 0:
                events.send(("snapshot", engine.snapshot()))
            deadline += period
            slack = deadline - time.perf_counter()
            if slack > 0:
                time.sleep(slack)
            elif slack < -period:
                # More than a whole tick late: count it and re-anchor instead of
                # bursting catch-up ticks (the devices take the real time as input).
                engine.stats.deadline_misses += 1
                deadline = time.perf_counter()
    except (BrokenPipeError, EOFError, OSError):
        pass  # the parent went away: fall through to zero the force
    finally:
        engine.force_n = np.zeros(3)
        engine.close()
        with contextlib.suppress(Exception):
            events.send(("stopped", {}))


# ------------------------------------------------------------------ the parent


class LoopProcess:
    """The server's handle on the control-loop child process.

    Thread-safe: API handlers and the scene updater may call it concurrently.

    Args:
        options: the picklable settings (:meth:`app.settings.Settings.loop_options`).
    """

    def __init__(self, options: Mapping[str, Any]) -> None:
        self.options = dict(options)
        self._ctx = multiprocessing.get_context("spawn")
        self._proc: Any = None
        self._cmd_parent: multiprocessing.connection.Connection | None = None
        self._evt_parent: multiprocessing.connection.Connection | None = None
        self._stop: Any = None
        self._reader: threading.Thread | None = None
        self._lock = threading.Lock()
        self._send_lock = threading.Lock()
        self._cond = threading.Condition(self._lock)
        self._snapshot: dict[str, Any] = {}
        self._rules: dict[str, Any] = {}
        self._acks: dict[int, tuple[bool, Any]] = {}
        self._ids = itertools.count(1)
        self._ready = False
        self._fatal = ""
        self._eof = False
        self._snapshots_seen = 0

    # ------------------------------------------------------------ lifecycle

    def start(self, timeout_s: float = 60.0) -> None:
        """Spawn the child and wait until it has assembled everything.

        Raises:
            LoopUnavailableError: the child failed to start (the reason is in the message).
        """
        self._eof = False
        self._fatal = ""
        cmd_child, self._cmd_parent = self._ctx.Pipe(duplex=False)
        self._evt_parent, evt_child = self._ctx.Pipe(duplex=False)
        self._stop = self._ctx.Event()
        self._proc = self._ctx.Process(
            target=_child_main,
            args=(self.options, cmd_child, evt_child, self._stop),
            name="fuzzyforce-loop",
            daemon=True,
        )
        self._proc.start()
        cmd_child.close()
        evt_child.close()
        self._reader = threading.Thread(target=self._read_events, name="loop-events", daemon=True)
        self._reader.start()
        with self._cond:
            ok = self._cond.wait_for(
                lambda: self._ready or bool(self._fatal) or self._eof, timeout_s
            )
        if self._fatal or self._eof or not ok:
            reason = self._fatal or (
                "the process exited" if self._eof else f"no answer within {timeout_s:g} s"
            )
            self.stop()
            raise LoopUnavailableError(f"control loop failed to start: {reason}")

    def stop(self, timeout_s: float = 5.0) -> None:
        """Ask the child to zero the force, close the devices and exit; kill it if it hangs."""
        if self._proc is None:
            return
        self._stop.set()
        self._proc.join(timeout_s)
        if self._proc.is_alive():
            self._proc.terminate()
            self._proc.join(1.0)
        for conn in (self._cmd_parent, self._evt_parent):
            if conn is not None:
                with contextlib.suppress(OSError):
                    conn.close()
        if self._reader is not None:
            self._reader.join(1.0)
        self._proc = None
        with self._cond:
            self._ready = False
            self._cond.notify_all()

    @property
    def alive(self) -> bool:
        return self._proc is not None and self._proc.is_alive() and self._ready

    def _read_events(self) -> None:
        conn = self._evt_parent
        assert conn is not None
        while True:
            try:
                msg = conn.recv()
            except (EOFError, OSError):
                break
            kind = msg[0]
            with self._cond:
                if kind == "snapshot":
                    self._snapshot = msg[1]
                    self._snapshots_seen += 1
                elif kind == "ack":
                    _, cid, ok, payload = msg
                    if ok and isinstance(payload, dict) and "rules" in payload:
                        self._rules = payload.pop("rules")
                    self._acks[cid] = (ok, payload)
                elif kind == "ready":
                    self._snapshot = msg[1]["snapshot"]
                    self._rules = msg[1]["rules"]
                    self._ready = True
                elif kind == "fatal":
                    self._fatal = msg[1]
                self._cond.notify_all()
        with self._cond:
            self._ready = False
            self._eof = True
            self._cond.notify_all()

    # ------------------------------------------------------------ queries

    def snapshot(self) -> dict[str, Any]:
        """The latest state (JSON-ready; see :func:`_snapshot`). Raises if not running."""
        with self._lock:
            if not self._ready:
                raise LoopUnavailableError(self._fatal or "control loop is not running")
            return self._snapshot

    def rules(self) -> dict[str, Any]:
        """The rule base the loop is using (JSON form)."""
        with self._lock:
            return self._rules

    def wait_snapshot(self, after: int, timeout_s: float = 1.0) -> dict[str, Any]:
        """Block until more than ``after`` snapshots have arrived; returns the latest."""
        with self._cond:
            self._cond.wait_for(lambda: self._snapshots_seen > after or not self._ready, timeout_s)
            return self._snapshot

    @property
    def snapshots_seen(self) -> int:
        return self._snapshots_seen

    # ------------------------------------------------------------ commands

    def command(self, kind: str, payload: Any = None, timeout_s: float = 5.0) -> Any:
        """Send a command, wait for the child's acknowledgement, return its result.

        Raises:
            CommandError: the child refused it (nothing changed).
            LoopUnavailableError: the loop is not running or did not answer in time.
        """
        if kind not in COMMANDS:
            raise CommandError("kind", f"unknown command {kind!r}")
        cid = next(self._ids)
        with self._send_lock:
            if not self.alive or self._cmd_parent is None:
                raise LoopUnavailableError(self._fatal or "control loop is not running")
            try:
                self._cmd_parent.send((cid, kind, payload))
            except (OSError, BrokenPipeError) as exc:
                raise LoopUnavailableError(f"control loop is gone: {exc}") from None
        with self._cond:
            got = self._cond.wait_for(lambda: cid in self._acks or not self._ready, timeout_s)
            if cid not in self._acks:
                reason = "loop stopped" if got else f"no acknowledgement within {timeout_s:g} s"
                raise LoopUnavailableError(f"{kind}: {reason}")
            ok, result = self._acks.pop(cid)
        if not ok:
            raise CommandError(str(result.get("field", "")), str(result.get("reason", "")))
        return result

    def set_rules(self, data: Mapping[str, Any]) -> dict[str, Any]:
        """Validate here, then in the child; returns the new rule base (JSON form)."""
        validate_rules(data)
        self.command("set_rules", dict(data))
        return self.rules()

    def set_method(self, method: str, static_sigma_m: float | None = None) -> Any:
        validate_method(method)
        if static_sigma_m is not None:
            validate_params({"static_sigma_m": static_sigma_m})
        return self.command("set_method", {"method": method, "static_sigma_m": static_sigma_m})

    def set_params(self, params: Mapping[str, Any]) -> Any:
        validate_params(params)
        return self.command("set_params", dict(params))

    def estop(self) -> Any:
        return self.command("estop")

    def reset(self) -> Any:
        return self.command("reset")

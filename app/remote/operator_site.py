"""The operator's site: the console's 1 kHz loop, rendering from its own model of the world.

Model-mediated rendering. The obstacles are known, so the operator's site keeps its
own replica of the world (the robot's scene, fetched from its queryable and fetched
again when the state's ``scene_revision`` changes) and computes the field every
millisecond from the arm pose *it predicts* from the grip (the console's control
step). No network delay sits inside the force loop; the network carries targets out
and measured joint angles back at the arm's rate.

Where the delayed robot pose enters: a drift-correction spring (:class:`DriftSpring`).
Each :class:`~app.remote.messages.JointState` echoes the target the robot was tracking;
the site knows which joint target it sent with that ``seq``, so it knows the robot's
*tracking error*: the tip of the measured pose minus the tip of that target, both at
the robot's (delayed) time. The spring pulls the grip by that error, mapped into the
device frame. Why the error and not the delayed pose itself: the delayed pose lags the
grip by the hand's speed times the round trip, and a spring toward it would drag on
every motion (and, with the loop closed through the delay, invite oscillation). The
error is zero while the robot follows, whatever the delay, and grows only when the
robot cannot follow (it holds a stale link, its guard clips the target, its world
refuses a pose): then the operator feels the arm is not where the model says. Why rate
limited: the error changes in steps when states arrive in bursts after loss or an
outage, and a step in a spring force puts energy into the hand; the slew limit makes
each change a ramp, a deadband ignores the servo's normal lag, and a cap bounds it.

The passivity controller (:class:`core.passivity.PassivityController`) sits around
the whole rendered force (field + spring): it observes the energy at the device port
and adds damping when the environment would give energy out, as it does when the scene
changes under the hand or the spring's reference jumps.

:class:`RemoteArm` is the console engine's arm: ``set_target`` sends
:class:`~app.remote.messages.ArmTarget` at the arm's rate; ``read`` gives the latest
delayed measurement. :class:`OperatorEngine` is the console engine with that arm, the
spring, the passivity controller, the link statistics in its snapshot, and e-stop and
reset forwarded to the robot.
"""

from __future__ import annotations

import contextlib
import math
import tempfile
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from app.console.loop.engine import Engine
from app.remote.clock import ClockSync
from app.remote.emulator import Impairment
from app.remote.messages import (
    ArmTarget,
    EStop,
    JointState,
    MessageError,
    Reset,
    RobotMessage,
    SceneReply,
    SetMethod,
    SetParams,
    SetRules,
    decode,
    encode,
)
from app.remote.replica import ArmReplica
from app.remote.robot_site import PoseCheck
from app.remote.transport import LinkConfig, OperatorEndpoint
from core.geometry import Scene
from core.kinematics import ArmGeometry
from core.mapping import DeviceMapping
from core.passivity import PassivityConfig, PassivityController
from drivers.base import ArmReading, DeviceInfo, FloatArray, LinkState


@dataclass(frozen=True)
class DriftConfig:
    """The drift-correction spring.

    Attributes:
        k_n_per_m: stiffness in the device frame, N/m.
        deadband_m: tracking error (device frame) below which it does not pull, metres.
        max_n: the largest force it adds, newtons.
        slew_n_per_s: how fast its force may change, N/s.
    """

    k_n_per_m: float = 60.0
    deadband_m: float = 0.004
    max_n: float = 1.5
    slew_n_per_s: float = 6.0


class DriftSpring:
    """A rate-limited spring from the grip toward where the robot really is (see module)."""

    def __init__(self, mapping: DeviceMapping, config: DriftConfig | None = None) -> None:
        self.mapping = mapping
        self.config = config if config is not None else DriftConfig()
        self.force_n = np.zeros(3)
        self.error_device_m = np.zeros(3)
        self._error_in: bytes | None = None
        self._error_mag = 0.0

    def set_error(self, error_in_base_m: FloatArray) -> None:
        """The robot's tracking error (measured tip minus target tip), base frame, metres."""
        e = np.asarray(error_in_base_m, dtype=np.float64)
        # The error changes only when a state arrives or a target leaves (tens of hertz);
        # the tick sets it every millisecond, so the same error is not mapped again.
        key = e.tobytes()  # bytes: -0.0 and 0.0 differ, as they may in the mapping's output
        if key == self._error_in:
            return
        if np.isfinite(e).all():
            self.error_device_m = self.mapping.vector_to_device(e) / self.mapping.scale
            self._error_mag = float(np.linalg.norm(self.error_device_m))
            self._error_in = key

    def step(self, dt_s: float) -> FloatArray:
        cfg = self.config
        e = self.error_device_m
        mag = self._error_mag
        if mag <= cfg.deadband_m and not self.force_n.any():
            # Inside the deadband with no force left to ramp down: the spring is idle
            # (what the full path gives then, a fresh +0.0 vector, without its arithmetic).
            self.force_n = np.zeros(3)
            return self.force_n
        want = np.zeros(3)
        if mag > cfg.deadband_m:
            want = e * (cfg.k_n_per_m * (mag - cfg.deadband_m) / mag)
            n = float(np.linalg.norm(want))
            if n > cfg.max_n:
                want *= cfg.max_n / n
        step = want - self.force_n
        room = cfg.slew_n_per_s * max(0.0, dt_s)
        n = float(np.linalg.norm(step))
        if n > room:
            step *= room / n
        self.force_n = self.force_n + step
        return self.force_n

    def reset(self) -> None:
        self.force_n = np.zeros(3)
        self.error_device_m = np.zeros(3)
        self._error_in = None
        self._error_mag = 0.0


class RemoteArm:
    """The console engine's arm when the arm is at the robot's site.

    ``read`` gives the model's pose of the arm (:class:`app.remote.replica.ArmReplica`:
    the servo replica fed with the targets sent, plus the model error the delayed
    measurements show), so the inverse kinematics' branch hint and the view follow the
    prediction; the reading is ``fresh`` when a new robot state arrived (so the
    console's arm watchdog still means "the robot's site is silent").

    Args:
        endpoint: the operator's side of the link.
        geom: the arm (for the tracking error's forward kinematics).
        period_s: the arm's servo period.
        sends_per_period: targets go out this many times per servo period (2: a lost
            or late target is covered by the next within half a period, so the robot's
            link-loss hold, which must come within 3 periods of the last fresh target,
            fires on a link that is lost, not on one whose jitter exceeds the period).
        clock: this site's clock (the loop's ``now_s`` is the loop's own time).
        replica: the model of the robot's arm; default: the simulated twin of the
            NXT arm over ``link`` (the arm's servo law and motor model).
        link: the robot arm's NXT link (``usb`` or ``bluetooth``) for the default replica.
    """

    def __init__(
        self,
        endpoint: OperatorEndpoint,
        geom: ArmGeometry,
        period_s: float = 0.02,
        clock: Any = time.monotonic,
        replica: ArmReplica | None = None,
        link: str = "usb",
        sends_per_period: int = 2,
    ) -> None:
        if sends_per_period < 1:
            raise ValueError(f"sends_per_period: must be >= 1, got {sends_per_period!r}")
        self.send_period_s = period_s / sends_per_period
        self.endpoint = endpoint
        self.geom = geom
        self.period_s = period_s
        self.clock = clock
        self.sync = ClockSync()
        if replica is None:
            from app.assemble import motor_map_for
            from drivers.sim.arm import SimArm

            replica = ArmReplica(geom, SimArm(motor_map_for(geom), link))
        self.replica = replica
        self.info = DeviceInfo(
            name="remote arm (Zenoh)",
            kind="arm",
            state=LinkState.DISCONNECTED,
            detail="waiting for the robot's site",
            rates_hz={"servo": 1.0 / period_s},
        )
        self.state: JointState | None = None
        self.state_arrived_s = -math.inf
        self.q_rad = np.asarray(geom.q_home, dtype=np.float64)
        self._fresh = False
        self._seq = 0
        self._last_sent_s = -math.inf
        self.tracking_error_m = np.zeros(3)
        self.first_seq = 0
        self.states_taken = 0
        self.states_reordered = 0
        self.bad = 0
        self.pending_scene_revision = 0

    def open(self) -> None:
        """Nothing to open: the link is the endpoint's."""

    def close(self) -> None:
        """The endpoint is closed by its owner."""

    def brake(self) -> None:
        """No targets go out while the engine is stopped: the robot's gate holds."""

    def poll(self) -> None:
        """Take the states that arrived (newest only counts; older ones are dropped)."""
        now = self.clock()
        for payload in self.endpoint.states.drain(now):
            try:
                msg = decode(payload, RobotMessage)
            except MessageError:
                self.bad += 1
                continue
            if not isinstance(msg, JointState):
                continue
            if msg.echo_seq > 0:
                self.sync.observe(msg.echo_t_s, msg.t_s, msg.echo_held_s, now)
            if self.state is not None and msg.seq <= self.state.seq:
                self.states_reordered += 1
                continue
            if self.first_seq == 0:
                self.first_seq = msg.seq
            self.states_taken += 1
            self.state = msg
            self.state_arrived_s = now
            self.q_rad = np.asarray(msg.q_rad, dtype=np.float64)
            self._fresh = True
            self.replica.measured(
                self.q_rad, msg.echo_seq, msg.echo_held_s, max(0.0, msg.t_s - msg.measured_t_s)
            )
        alive = self.endpoint.other_alive
        self.info.state = LinkState.CONNECTED if alive else LinkState.DISCONNECTED
        self.info.detail = "robot site present" if alive else "robot site gone"

    @property
    def targets_sent(self) -> int:
        """How many targets this arm has sent (the latest ``seq``)."""
        return self._seq

    def use_scene(self, scene: Scene, margin_m: float) -> None:
        """The robot's scene and refusal margin (its scene reply): the replica applies
        the robot site's own target check (:class:`app.remote.robot_site.PoseCheck`)."""
        self.replica.limit = PoseCheck(self.geom, scene, margin_m).limit

    @property
    def predicted_q_rad(self) -> FloatArray:
        """(3,) the model's pose of the arm now (see :mod:`app.remote.replica`)."""
        return self.replica.predicted_q_rad

    def read(self, now_s: float) -> ArmReading:
        self.replica.advance(self.clock())
        self.poll()
        self.tracking_error_m = self.replica.tip_error_m()
        fresh, self._fresh = self._fresh, False
        return ArmReading(self.replica.predicted_q_rad, now_s, fresh)

    def set_target(self, q_rad: FloatArray, now_s: float) -> None:
        now = self.clock()
        if now - self._last_sent_s < self.send_period_s * 0.95:
            return
        self._last_sent_s = now
        q = np.asarray(q_rad, dtype=np.float64)
        self._seq += 1
        st = self.state
        msg = ArmTarget(
            seq=self._seq,
            t_s=now,
            q_rad=(float(q[0]), float(q[1]), float(q[2])),
            echo_seq=0 if st is None else st.seq,
            echo_t_s=0.0 if st is None else st.t_s,
            echo_held_s=0.0 if st is None else max(0.0, now - self.state_arrived_s),
        )
        self.replica.sent(self._seq, q, now)
        self.endpoint.send_target(encode(msg))

    def link_stats(self) -> dict[str, Any]:
        """RTT, jitter, loss and the robot state's age, for the console."""
        now = self.clock()
        st = self.state
        expected = 0 if st is None else st.seq - self.first_seq + 1
        loss = 100.0 * (1.0 - self.states_taken / expected) if expected > 0 else 0.0
        age = math.inf if st is None else self.sync.age_s(st.t_s, now)
        rtt = self.sync.rtt_s
        return {
            "robot_alive": self.endpoint.other_alive,
            "rtt_ms": None if math.isnan(rtt) else rtt * 1e3,
            "jitter_ms": self.sync.rtt_jitter_s * 1e3,
            "loss_pct": max(0.0, loss),
            "state_age_ms": None if not math.isfinite(age) else age * 1e3,
            "robot_mode": "" if st is None else st.mode,
            "robot_reason": "" if st is None else st.reason,
            "states_reordered": self.states_reordered,
            "tracking_error_mm": float(np.linalg.norm(self.tracking_error_m) * 1e3),
        }


def scene_file(reply: SceneReply, directory: str | None = None) -> str:
    """Write a fetched scene to a JSON file the console can load; returns its path."""
    import json

    d = Path(directory or tempfile.mkdtemp(prefix="fuzzyforce-remote-"))
    p = d / f"robot-scene-r{reply.revision}.json"
    p.write_text(json.dumps(reply.scene), encoding="utf-8")
    return str(p)


#: Arm targets leave the operator's loop through a send thread (see :class:`OperatorEngine`).
TARGET_THREAD = False


class OperatorEngine(Engine):
    """The console's engine for the operator's site (the loop process builds it).

    Extra options (``options["remote"]``): ``link`` (a :class:`LinkConfig`),
    ``impairment`` (an :class:`Impairment` for the emulated robot → operator link, or
    None), ``seed``, ``wait_robot_s`` (how long to wait for the robot's scene, 10),
    ``drift`` (a :class:`DriftConfig`), ``passivity`` (bool, default True),
    ``link_timeout_s`` (no robot state for this long faults the operator's site, 1),
    ``target_thread`` (arm targets leave through the endpoint's send thread rather than
    being put inside the tick: :class:`app.remote.transport.SendThread`; default
    :data:`TARGET_THREAD`).
    """

    scene_is_local = False  # a replica of the robot's scene, fetched again at start

    def __init__(self, options: Mapping[str, Any], haptic: Any = None) -> None:
        remote = dict(options.get("remote") or {})
        link = remote.get("link")
        if not isinstance(link, LinkConfig):
            raise ValueError("remote.link: the operator's site needs a Zenoh link config")
        imp = remote.get("impairment")
        self.endpoint = OperatorEndpoint(
            link,
            impairment=imp if isinstance(imp, Impairment) else None,
            seed=int(remote.get("seed", 0)),
            target_thread=bool(remote.get("target_thread", TARGET_THREAD)),
        )
        try:
            opts = dict(options)
            self.scene_revision = 0
            self.scene_note = ""
            wait = float(remote.get("wait_robot_s", 10.0))
            end = time.monotonic() + wait
            reply = None
            while reply is None and time.monotonic() < end:
                if self.endpoint.other_alive:
                    raw = self.endpoint.fetch_scene(timeout_s=1.0)
                    reply = None if raw is None else decode(raw)
                else:
                    time.sleep(0.05)
            if isinstance(reply, SceneReply):
                opts["scene"] = scene_file(reply)
                self.scene_revision = reply.revision
            else:
                self.scene_note = "robot's scene not received yet: rendering the local scene"
            geom = ArmGeometry.default()
            period = float(remote.get("arm_period_s", 0.02))
            self.remote_arm = RemoteArm(
                self.endpoint, geom, period, link=str(remote.get("arm_link", "usb"))
            )
            if isinstance(reply, SceneReply):
                with contextlib.suppress(Exception):
                    self.remote_arm.use_scene(Scene.from_dict(reply.scene), reply.margin_m)
            timeout_s = float(remote.get("link_timeout_s", 1.0))
            opts.setdefault("arm_period_s", period)
            opts.setdefault("arm_timeout_periods", timeout_s / period)
            super().__init__(opts, haptic=haptic, arm=self.remote_arm)
        except Exception:
            self.endpoint.close()
            raise
        if self.scene_note:
            self.notes.append(self.scene_note)
        self.drift = DriftSpring(self.controller.mapping, remote.get("drift"))
        self.passivity = PassivityController(
            PassivityConfig(
                limit_n=float(self.controller.config.force_limit_n),
                enabled=bool(remote.get("passivity", True)),
            )
        )
        self._cmd_seq = 0
        self._pending_scene: SceneReply | None = None
        self._asking_scene = False
        self.robot_estop = ""

    # ------------------------------------------------------------ commands

    def _send(self, msg: Any) -> None:
        with contextlib.suppress(Exception):
            self.endpoint.send_command(encode(msg))

    def _next(self) -> int:
        self._cmd_seq += 1
        return self._cmd_seq

    def apply(self, kind: str, payload: Any) -> Any:
        result = super().apply(kind, payload)
        now = time.monotonic()
        if kind == "set_rules":
            self._send(SetRules(seq=self._next(), t_s=now, rules=self.systems.to_dict()))
        elif kind == "set_params":
            self._send(SetParams(seq=self._next(), t_s=now, params=self.params()))
        elif kind == "set_method":
            self._send(SetMethod(seq=self._next(), t_s=now, method=self.method))  # type: ignore[arg-type]
        return result

    def estop(self, why: str) -> None:
        super().estop(why)
        if not why.startswith("robot site"):
            self._send(EStop(seq=self._next(), t_s=time.monotonic(), reason=why))

    def trip(self, reason: str) -> None:
        first = self.status != "faulted"
        super().trip(reason)
        if first:
            self._send(
                EStop(seq=self._next(), t_s=time.monotonic(), reason=f"operator fault: {reason}")
            )

    def reset(self) -> dict[str, Any]:
        out = super().reset()
        if self.status == "running":
            self.robot_estop = ""
            self.drift.reset()
            self.passivity.reset()
            self._send(Reset(seq=self._next(), t_s=time.monotonic()))
        return out

    # ------------------------------------------------------------ the tick

    def _robot_events(self) -> None:
        for payload in self.endpoint.events.drain():
            try:
                msg = decode(payload, RobotMessage)
            except MessageError:
                continue
            if isinstance(msg, EStop):
                self.robot_estop = msg.reason or "emergency stop"
                self.estop(f"robot site: {self.robot_estop}")

    def _scene_updates(self) -> None:
        st = self.remote_arm.state
        if self._pending_scene is not None:
            reply, self._pending_scene = self._pending_scene, None
            self._swap_scene(reply)
        elif st is not None and st.scene_revision > self.scene_revision and not self._asking_scene:
            self._asking_scene = True

            def on_reply(r: Any) -> None:
                ok = r.ok
                if ok is not None:
                    with contextlib.suppress(MessageError):
                        msg = decode(bytes(ok.payload.to_bytes()))
                        if isinstance(msg, SceneReply):
                            self._pending_scene = msg
                self._asking_scene = False

            with contextlib.suppress(Exception):
                self.endpoint.session.get(self.endpoint.keys.scene, on_reply, timeout=2.0)

    def _swap_scene(self, reply: SceneReply) -> None:
        """The robot's scene changed: render the new one (the passivity controller
        takes out what the step change would give the hand)."""
        from core.step import Controller

        try:
            scene = Scene.from_dict(reply.scene)
            c = self.controller
            self.controller = Controller(c.arm, scene, c.mapping, c.config)
            self.remote_arm.use_scene(scene, reply.margin_m)
            self.state = self.controller.initial_state(self.q_measured)
            self.scene_revision = reply.revision
        except Exception as exc:
            self.notes.append(f"robot's scene revision {reply.revision} refused: {exc}")
            self.scene_revision = reply.revision

    def tick(self, now_s: float, dt_s: float) -> None:
        self._robot_events()
        self._scene_updates()
        super().tick(now_s, dt_s)
        if self.status != "running":
            self.drift.reset()
            self.passivity.reset()
            return
        self.drift.set_error(self.remote_arm.tracking_error_m)
        f = np.asarray(self.force_n, dtype=np.float64) + self.drift.step(dt_s)
        out = self.passivity.step(f, self.device_position, dt_s).force_n
        limit = float(self.controller.config.force_limit_n)
        n = float(np.linalg.norm(out))
        self.force_n = out * (limit / n) if n > limit else out

    def snapshot(self) -> dict[str, Any]:
        snap = super().snapshot()
        link = self.remote_arm.link_stats()
        robot_mode = link["robot_mode"]
        faulted = []
        if self.status == "faulted":
            faulted.append("operator")
        if robot_mode in ("faulted", "estopped") or not link["robot_alive"]:
            faulted.append("robot")
        snap["remote"] = {
            **link,
            "role": "operator",
            "energy_j": self.passivity.energy_j,
            "energy_min_j": self.passivity.min_energy_j,
            "dissipated_j": self.passivity.dissipated_j,
            "drift_force_n": float(np.linalg.norm(self.drift.force_n)),
            "scene_revision": self.scene_revision,
            "faulted_site": ",".join(faulted),
            "robot_estop": self.robot_estop,
        }
        return snap

    def close(self) -> None:
        super().close()
        self.endpoint.close()

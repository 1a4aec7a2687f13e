"""The robot's site: the arm, its servo, the collision world and a guard of its own.

:class:`RobotSite` runs one servo tick at a time (:meth:`RobotSite.tick`, time is an
argument, so tests run it on simulated time; :func:`run_site` paces it on the wall
clock):

1. commands from the operator (rules, parameters, method, e-stop, reset), each taken
   once (:meth:`app.remote.robot_gate.RobotGate.command_is_new`);
2. targets, through :class:`app.remote.robot_gate.RobotGate` (only newer, synchronised,
   fresh ones), which also decides whether the arm tracks or holds;
3. the guarded target is checked against the site's own collision world
   (:class:`PoseCheck`): the step from the last target sent is cut short where the
   arm would come closer than ``margin_m`` to an obstacle (counted in
   ``collision_refused``), so the arm stops at the margin;
4. the measured joint angles go back as a :class:`~app.remote.messages.JointState`
   with the site's mode and the echo of the newest target.

Rule, parameter and method commands are validated with the console's own validators
and kept as the robot site's copy of the field settings (the force is rendered at the
operator's site; the robot's safety does not depend on them).
"""

from __future__ import annotations

import contextlib
import math
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from app.remote.check_kernel import CompiledCheck
from app.remote.messages import (
    ArmTarget,
    EStop,
    JointState,
    MessageError,
    OperatorMessage,
    Reset,
    SceneReply,
    SetMethod,
    SetParams,
    SetRules,
    decode,
    encode,
)
from app.remote.robot_gate import GateConfig, RobotGate
from app.remote.transport import RobotEndpoint
from core.geometry import CollisionWorld, Scene
from core.kinematics import ArmGeometry, forward
from core.safety import ArmGuardConfig
from drivers.base import ArmDevice, FloatArray


@dataclass
class SiteStats:
    """Counters of the robot's site."""

    ticks: int = 0
    bad_messages: int = 0
    collision_refused: int = 0
    commands: int = 0
    last_bad: str = ""


class PoseCheck:
    """The robot site's own collision check of a target: no closer than ``margin_m``.

    :meth:`limit` takes the step from the last target sent to the arm to the new one
    and keeps as much of it as stays at least ``margin_m`` from every obstacle (halving
    the step: the largest fraction found in a few queries), so the arm stops at the
    margin, not a whole step short of it, and slides on when the targets turn away. A
    step that starts inside the margin (the scene changed under the arm) may only move
    away from the obstacle. The robot's site applies it to every target before the arm
    gets it; the operator's model of the arm (:class:`app.remote.replica.ArmReplica`)
    applies the same check to the targets it sends, so a stop it can foresee is no
    model error.

    Args:
        geom: the arm.
        scene: the obstacles.
        margin_m: the closest a target pose may bring the arm to an obstacle, metres, >= 0.
        halvings: how many times the step is halved to find where it meets the margin.
    """

    def __init__(self, geom: ArmGeometry, scene: Scene, margin_m: float, halvings: int = 6) -> None:
        if not (math.isfinite(margin_m) and margin_m >= 0.0):
            raise ValueError(f"margin_m: must be finite and >= 0 m, got {margin_m!r}")
        self.geom = geom
        self.world = CollisionWorld(scene)
        self.margin_m = float(margin_m)
        self.halvings = int(halvings)
        self._reach_m = self.margin_m + 1e-3
        self._compiled: CompiledCheck | None = None
        if self.world.compiled:
            self._compiled = CompiledCheck(geom, self.world, self._reach_m)
            home = np.asarray(geom.q_home, dtype=np.float64)
            # Compiles (or loads) the kernels now, not inside a tick.
            self.clearance_m(home)
            self.limit(home, home)

    def clearance_m(self, q_rad: FloatArray) -> float:
        """The arm's smallest signed distance to an obstacle at ``q_rad`` (inf: none near)."""
        compiled = self._compiled
        if compiled is not None:
            q = np.asarray(q_rad, dtype=np.float64)
            if q.shape == (3,) and math.isfinite(sum(q.tolist())):
                return compiled.clearance(q)  # the compiled pass (app.remote.check_kernel)
        pose = forward(self.geom, q_rad)
        prox = self.world.query(pose.segments_in_base, pose.radii_m, self._reach_m)
        return float(prox.signed_distance_m.min()) if len(prox) else math.inf

    def refuses(self, q_rad: FloatArray) -> bool:
        """True when the arm at ``q_rad`` would come closer than the margin to an obstacle."""
        return self.clearance_m(q_rad) < self.margin_m

    def limit(self, q_from_rad: FloatArray, q_to_rad: FloatArray) -> tuple[FloatArray, bool]:
        """The part of the step ``q_from -> q_to`` the arm may take; True when cut short."""
        q_to = np.asarray(q_to_rad, dtype=np.float64)
        compiled = self._compiled
        if compiled is not None:
            q_from = np.ascontiguousarray(q_from_rad, dtype=np.float64)
            if q_to.shape == (3,) == q_from.shape and math.isfinite(
                sum(q_to.tolist()) + sum(q_from.tolist())
            ):
                # The same steps as below in one compiled call (app.remote.check_kernel).
                code = compiled.limit(
                    q_from, np.ascontiguousarray(q_to), self.margin_m, self.halvings
                )
                if code == 0:
                    return q_to, False
                if code == 2:
                    return q_from, True
                return compiled.out.copy(), True
        c_to = self.clearance_m(q_to)
        if c_to >= self.margin_m:
            return q_to, False
        q_from = np.asarray(q_from_rad, dtype=np.float64)
        c_from = self.clearance_m(q_from)
        if c_from < self.margin_m:  # already inside: only away from the obstacle
            return (q_to, False) if c_to >= c_from else (q_from, True)
        lo, hi = 0.0, 1.0
        for _ in range(self.halvings):
            mid = 0.5 * (lo + hi)
            if self.clearance_m(q_from + mid * (q_to - q_from)) >= self.margin_m:
                lo = mid
            else:
                hi = mid
        return q_from + lo * (q_to - q_from), True


class RobotSite:
    """One robot site: gate, arm, world, link.

    Args:
        endpoint: the Zenoh link (its inboxes are read each tick).
        arm: the arm driver (opened here).
        scene: the obstacles, served to the operator and checked against here.
        gate_config: when to hold; its ``servo_period_s`` should be the arm's.
        margin_m: the closest a target pose may bring the arm to an obstacle, metres.
    """

    def __init__(
        self,
        endpoint: RobotEndpoint | None,
        arm: ArmDevice,
        scene: Scene,
        gate_config: GateConfig | None = None,
        margin_m: float = 0.0,
    ) -> None:
        self.geom = ArmGeometry.default()
        self.endpoint = endpoint
        self.arm = arm
        self.scene = scene
        self.scene_revision = 1
        self.margin_m = float(margin_m)
        self.check = PoseCheck(self.geom, scene, self.margin_m)
        self.arm.open()
        self.t_s = 0.0
        q0 = np.asarray(self.arm.read(0.0).q_rad, dtype=np.float64)
        self.q_measured = q0
        self.q_sent = q0.copy()
        self.gate = RobotGate(self.geom, ArmGuardConfig.for_arm(self.geom), q0, gate_config)
        self.stats = SiteStats()
        self.settings: dict[str, Any] = {}
        self._seq = 0
        self._event_seq = 0
        self._lock = threading.Lock()

    # ------------------------------------------------------------- the scene

    def scene_reply(self) -> bytes:
        """The scene queryable's answer (called on Zenoh's thread)."""
        with self._lock:
            self._seq += 1
            return encode(
                SceneReply(
                    seq=self._seq,
                    t_s=self.t_s,
                    revision=self.scene_revision,
                    scene=self.scene.to_dict(),
                    margin_m=self.margin_m,
                )
            )

    def set_scene(self, scene: Scene) -> None:
        """Change the robot's world (the operator re-fetches it on the new revision)."""
        check = PoseCheck(self.geom, scene, self.margin_m)
        with self._lock:
            self.scene, self.check = scene, check
            self.scene_revision += 1

    # ------------------------------------------------------------- inputs

    def estop(self, reason: str) -> None:
        """A local e-stop: the arm holds until a reset, and the operator is told."""
        self.gate.estop(reason)
        if self.endpoint is not None:
            self._event_seq += 1
            self.endpoint.publish_event(
                encode(EStop(seq=self._event_seq, t_s=self.t_s, reason=reason))
            )

    def _command(self, msg: Any) -> None:
        if not self.gate.command_is_new(msg.seq):
            return
        self.stats.commands += 1
        if isinstance(msg, EStop):
            self.gate.estop(f"operator: {msg.reason or 'emergency stop'}")
        elif isinstance(msg, Reset):
            self.gate.reset(self.q_measured)
        elif isinstance(msg, SetRules | SetParams | SetMethod):
            from app.console.loop.engine import (
                CommandError,
                validate_method,
                validate_params,
                validate_rules,
            )

            try:
                if isinstance(msg, SetRules):
                    validate_rules(msg.rules, backend="numpy")
                    self.settings["rules"] = msg.rules
                elif isinstance(msg, SetParams):
                    self.settings.setdefault("params", {}).update(validate_params(msg.params))
                else:
                    self.settings["method"] = validate_method(msg.method)
            except CommandError as exc:
                self._bad(f"{type(msg).__name__}: {exc}")

    def _bad(self, why: str) -> None:
        self.stats.bad_messages += 1
        self.stats.last_bad = why

    def offer(self, payload: bytes, now_s: float) -> None:
        """One payload from the operator (a target or a command), checked and applied."""
        try:
            msg = decode(payload, OperatorMessage)
        except MessageError as exc:
            self._bad(str(exc))
            return
        if isinstance(msg, ArmTarget):
            self.gate.offer(msg, now_s)
        else:
            self._command(msg)

    # ------------------------------------------------------------- the tick

    @property
    def world(self) -> CollisionWorld:
        """The site's collision world (its own copy of the scene)."""
        return self.check.world

    def tick(self, now_s: float, dt_s: float) -> JointState:
        """One servo tick at ``now_s`` (robot clock); returns the state it published."""
        self.t_s = now_s
        self.stats.ticks += 1
        ep = self.endpoint
        if ep is not None:
            for payload in ep.commands.drain(now_s):
                self.offer(payload, now_s)
            for payload in ep.targets.drain(now_s):
                self.offer(payload, now_s)
            self.gate.set_peer_alive(ep.other_alive)
        reading = self.arm.read(now_s)
        q = np.asarray(reading.q_rad, dtype=np.float64)
        self.q_measured = q
        decision = self.gate.tick(now_s, q, dt_s)
        if decision.brake:
            self.arm.brake()
            self.q_sent = q.copy()  # braked where it is: the next step starts there
        if decision.send and decision.q_rad is not None:
            q_safe, cut = self.check.limit(self.q_sent, decision.q_rad)
            if cut:
                self.stats.collision_refused += 1
            self.q_sent = q_safe
            self.arm.set_target(q_safe, now_s)
        latest = self.gate.latest_target
        self._seq += 1
        msg = JointState(
            seq=self._seq,
            t_s=now_s,
            q_rad=(float(q[0]), float(q[1]), float(q[2])),
            measured_t_s=float(reading.t_s),
            mode=decision.mode,
            reason=decision.reason,
            echo_seq=0 if latest is None else latest.seq,
            echo_t_s=0.0 if latest is None else latest.t_s,
            echo_held_s=0.0
            if latest is None
            else max(0.0, now_s - self.gate.latest_target_arrived_s),
            scene_revision=self.scene_revision,
        )
        if ep is not None:
            ep.publish_state(encode(msg))
        return msg

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.arm.brake()
        with contextlib.suppress(Exception):
            self.arm.close()
        if self.endpoint is not None:
            self.endpoint.close()


def arm_period_s(arm: ArmDevice) -> float:
    """The arm's servo period, seconds (its ``servo`` rate; 50 Hz when it does not say)."""
    hz = arm.info.rates_hz.get("servo", 50.0)
    return 1.0 / float(hz) if hz and math.isfinite(hz) and hz > 0 else 0.02


def run_site(site: RobotSite, stop: threading.Event, period_s: float) -> None:
    """Tick ``site`` every ``period_s`` on the monotonic clock until ``stop`` is set."""
    t0 = time.monotonic()
    next_t = t0
    last = t0
    while not stop.is_set():
        now = time.monotonic()
        site.tick(now, now - last if now > last else period_s)
        last = now
        next_t += period_s
        if next_t < now:  # late by more than a period: re-anchor instead of bursting
            next_t = now + period_s
        stop.wait(max(0.0, next_t - time.monotonic()))

"""The simulated NXT arm: :class:`drivers.base.ArmDevice` on simulated time.

The motors are :class:`drivers.nxt_model.NxtMotorModel`; the host side is the
same :class:`drivers.nxt_arm.JointServo` the real driver runs, ticking at the
link's rate. The link is modelled by two delays (a
:class:`~drivers.nxt_arm.LinkProfile`):

- measurement latency: a tick's tachos were sampled on the brick
  ``measure_latency_s`` before the host has them, so :meth:`SimArm.read`
  returns angles measured one latency ago;
- command latency: a tick's power commands act on the motors
  ``command_latency_s`` after the tick.

Time only moves when :meth:`SimArm.set_target` or :meth:`SimArm.read` is
called with a later ``now_s``; the first call sets the time origin. There is
no randomness, so runs are repeatable.
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass, field

from drivers.base import ArmReading, DeviceInfo, FloatArray, LinkState
from drivers.nxt_arm import (
    JointServo,
    LinkProfile,
    MotorCommand,
    ServoGains,
    check_target,
    link_profile,
)
from drivers.nxt_model import MotorMap, NxtMotorModel
from drivers.nxt_protocol import (
    MODE_BRAKE,
    MODE_ON,
    MODE_REGULATED,
    REG_SPEED,
    RUN_RUNNING,
    OutputState,
)

# Event kinds, in the order they run when they fall on the same instant.
_APPLY, _SAMPLE, _TICK = 0, 1, 2


def command_to_state(port: int, cmd: MotorCommand) -> OutputState:
    """The SETOUTPUTSTATE that nxt-python's ``run`` / ``brake`` send for a servo command."""
    if cmd.brake:
        return OutputState(
            port, 0, MODE_ON | MODE_BRAKE | MODE_REGULATED, REG_SPEED, 0, RUN_RUNNING, 0
        )
    mode = MODE_ON | MODE_REGULATED if cmd.regulated else MODE_ON
    return OutputState(port, cmd.power, mode, REG_SPEED, 0, RUN_RUNNING, 0)


@dataclass(order=True)
class _Event:
    t_s: float
    kind: int
    seq: int
    payload: object = field(compare=False, default=None)


class SimArm:
    """A simulated NXT arm servoed by the host law over a modelled link.

    Args:
        motor_map: joints ↔ ports, gears, limits and home pose.
        link: "usb", "bluetooth" or a :class:`~drivers.nxt_arm.LinkProfile`.
        gains: servo gains; default per link.
        model: the motor model (default: a fresh one at home, full battery).
    """

    def __init__(
        self,
        motor_map: MotorMap,
        link: str | LinkProfile = "usb",
        gains: ServoGains | None = None,
        model: NxtMotorModel | None = None,
    ) -> None:
        self.motor_map = motor_map
        self.link = link_profile(link)
        self.model = model if model is not None else NxtMotorModel(motor_map)
        self.servo = JointServo(motor_map, gains or ServoGains.for_link(self.link))
        self.info = DeviceInfo(
            name=f"simulated NXT arm ({self.link.name})",
            kind="arm",
            detail=f"simulated {self.link.name} link, {self.link.cycle_hz:g} Hz servo",
            rates_hz={"servo": self.link.cycle_hz},
        )
        self._events: list[_Event] = []
        self._seq = 0
        self._t0: float | None = None
        self._tick = 0
        self._target: FloatArray | None = None
        self._braked = True
        self._samples: dict[int, tuple[float, list[int]]] = {}
        self._latest: tuple[float, list[int]] = (0.0, [0, 0, 0])
        self._latest_seq = 0
        self._read_seq = 0
        self._refs = [0, 0, 0]

    # ------------------------------------------------------------ ArmDevice

    def open(self) -> None:
        """Reset the tacho references at the home pose (the arm is assumed there)."""
        for j in self.motor_map.joints:
            self.model.reset_motor_position(j.port_index, False)
            self.model.reset_motor_position(j.port_index, True)
        self._refs = [0, 0, 0]
        self._refs = self._counts()
        self.info.state = LinkState.CONNECTED

    def close(self) -> None:
        """Brake the motors at once. Safe to call twice."""
        for j in self.motor_map.joints:
            self.model.set_output_state(command_to_state(j.port_index, MotorCommand(0, True, True)))
        self._braked = True
        self.info.state = LinkState.DISCONNECTED

    def set_target(self, q_rad: FloatArray, now_s: float) -> None:
        """Advance to ``now_s``, then set the target (3,), radians; the next tick uses it."""
        q = check_target(q_rad)
        self._advance_to(now_s)
        self._target = q
        self._braked = False

    def read(self, now_s: float) -> ArmReading:
        """Advance to ``now_s``; return the angles the host last received (one latency old)."""
        self._advance_to(now_s)
        t_meas, counts = self._latest
        fresh = self._latest_seq != self._read_seq
        self._read_seq = self._latest_seq
        return ArmReading(self.motor_map.motor_deg_to_joint(counts), t_meas, fresh)

    def brake(self) -> None:
        """Brake every motor from the next tick on, holding where the arm is."""
        self._braked = True
        self._target = None

    @property
    def true_q_rad(self) -> FloatArray:
        """(3,) the model's true joint angles now, radians (for tests and views)."""
        return self.model.joint_angles_rad()

    # ------------------------------------------------------------ simulated time

    def _push(self, t_s: float, kind: int, payload: object = None) -> None:
        self._seq += 1
        heapq.heappush(self._events, _Event(t_s, kind, self._seq, payload))

    def _schedule_tick(self) -> None:
        assert self._t0 is not None
        t_tick = self._t0 + self._tick / self.link.cycle_hz
        self._push(t_tick - self.link.measure_latency_s, _SAMPLE, self._tick)
        self._push(t_tick, _TICK, self._tick)
        self._tick += 1

    def _advance_to(self, now_s: float) -> None:
        if not math.isfinite(now_s):
            raise ValueError(f"now_s: {now_s} is not finite")
        if self._t0 is None:
            self._t0 = now_s
            self.model.t_s = now_s - self.link.measure_latency_s
            self._schedule_tick()
        if now_s <= self.model.t_s:
            return  # time never runs backwards; an older now_s changes nothing
        while self._events and self._events[0].t_s <= now_s:
            ev = heapq.heappop(self._events)
            if ev.t_s > self.model.t_s:
                self.model.advance(ev.t_s - self.model.t_s)
            self._handle(ev)
        if now_s > self.model.t_s:
            self.model.advance(now_s - self.model.t_s)

    def _counts(self) -> list[int]:
        return [
            self.model.get_output_state(j.port_index).tacho_count - ref
            for j, ref in zip(self.motor_map.joints, self._refs, strict=True)
        ]

    def _handle(self, ev: _Event) -> None:
        if ev.kind == _SAMPLE:
            assert isinstance(ev.payload, int)
            self._samples[ev.payload] = (ev.t_s, self._counts())
        elif ev.kind == _TICK:
            assert isinstance(ev.payload, int)
            t_meas, counts = self._samples.pop(ev.payload)
            self._latest = (t_meas, counts)
            self._latest_seq += 1
            if self._braked:
                self.servo.hold(counts)
            elif self._target is not None:
                self.servo.set_target(self._target)
            commands = self.servo.update(counts, t_meas)
            if self._braked:
                commands = [MotorCommand(0, True, True)] * 3
            self._push(ev.t_s + self.link.command_latency_s, _APPLY, commands)
            self._schedule_tick()
        else:
            assert isinstance(ev.payload, list)
            for j, cmd in zip(self.motor_map.joints, ev.payload, strict=True):
                self.model.set_output_state(command_to_state(j.port_index, cmd))

"""The simulated NXT arm: :class:`drivers.base.ArmDevice` on simulated time.

The motors are :class:`drivers.sim.motors.NxtMotorModel`; the host side is the
servo law the real driver runs through :class:`drivers.nxt.servo.JointServo`
(:func:`drivers.nxt.servo_kernels.servo_set_target` /
:func:`~drivers.nxt.servo_kernels.servo_update`,
the one copy of it), ticking at the link's rate inside the compiled event loop
:func:`drivers.sim.motor_kernels.advance_arm`, with the events and the motor physics.
The link is modelled by two delays (a
:class:`~drivers.nxt.servo.LinkProfile`):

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

import math

import numpy as np

from drivers.base import ArmReading, DeviceInfo, FloatArray, LinkState
from drivers.nxt import servo_kernels as sk
from drivers.nxt.motor_map import MotorMap
from drivers.nxt.protocol import (
    MODE_BRAKE,
    MODE_ON,
    MODE_REGULATED,
    REG_SPEED,
    RUN_RUNNING,
    OutputState,
)
from drivers.nxt.servo import (
    LinkProfile,
    MotorCommand,
    ServoGains,
    check_target,
    link_profile,
    servo_joint_table,
)
from drivers.sim import motor_kernels as mk
from drivers.sim.motors import NxtMotorModel


def command_to_state(port: int, cmd: MotorCommand) -> OutputState:
    """The SETOUTPUTSTATE that nxt-python's ``run`` / ``brake`` send for a servo command."""
    if cmd.brake:
        return OutputState(
            port, 0, MODE_ON | MODE_BRAKE | MODE_REGULATED, REG_SPEED, 0, RUN_RUNNING, 0
        )
    mode = MODE_ON | MODE_REGULATED if cmd.regulated else MODE_ON
    return OutputState(port, cmd.power, mode, REG_SPEED, 0, RUN_RUNNING, 0)


class SimArm:
    """A simulated NXT arm servoed by the host law over a modelled link.

    The events (tacho samples, servo ticks, delayed commands) and the motors
    between them run in one compiled call per :meth:`read` / :meth:`set_target`
    (:func:`drivers.sim.motor_kernels.advance_arm`) that has an event due; its servo
    law is the compiled function :class:`drivers.nxt.servo.JointServo` calls, so the
    two agree float for float (tests/drivers/test_sim_arm.py also holds both to the
    law's earlier Python form). A call with no event due (most of them: the link has
    three per servo cycle) only hands the motors' advance to the model
    (:meth:`~drivers.sim.motors.NxtMotorModel.advance_later`), which runs it before
    its state is next used: the same floats as the kernel's own last step.

    Args:
        motor_map: joints ↔ ports, gears, limits and home pose.
        link: "usb", "bluetooth" or a :class:`~drivers.nxt.servo.LinkProfile`.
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
        self.gains = gains or ServoGains.for_link(self.link)
        self.info = DeviceInfo(
            name=f"simulated NXT arm ({self.link.name})",
            kind="arm",
            detail=f"simulated {self.link.name} link, {self.link.cycle_hz:g} Hz servo",
            rates_hz={"servo": self.link.cycle_hz},
        )
        self._t0: float | None = None
        self._read_seq = 0
        # The kernel's next event, seconds: before it, a call only moves the motors on.
        self._next_event_s = -math.inf
        self._build_state()
        # Compile (or load from numba's cache) now: nothing is due before +inf.
        self._run_kernel(self.model.t_s)

    def _build_state(self) -> None:
        g, link, mm = self.gains, self.link, self.motor_map
        af = np.zeros(mk.ARM_F.size, dtype=np.float64)
        af[mk.ARM_F.cycle_hz] = link.cycle_hz
        af[mk.ARM_F.measure_lat] = link.measure_latency_s
        af[mk.ARM_F.command_lat] = link.command_latency_s
        af[mk.ARM_F.t_sample] = af[mk.ARM_F.t_tick] = (
            math.inf
        )  # nothing scheduled before the origin
        af[mk.ARM_F.gains : mk.ARM_F.gains + sk.GAINS.size] = g.as_array()
        ai = np.zeros(mk.ARM_I.size, dtype=np.int64)
        ai[mk.ARM_I.braked] = 1
        jf = np.zeros((mk.JOINT_F.size, 3), dtype=np.float64)
        # JointServo's joint table (gearing, home, the clamp one motor degree inside the stops).
        jf[mk.JOINT_F.table : mk.JOINT_F.table + sk.JOINT_TABLE.size] = servo_joint_table(mm)
        jf[mk.JOINT_F.latest_q] = mm.motor_deg_to_joint([0, 0, 0])
        ji = np.zeros((mk.JOINT_I.size, 3), dtype=np.int64)
        ji[mk.JOINT_I.port] = [j.port_index for j in mm.joints]
        # Commands in flight: at most one per tick within a command latency, plus slack.
        cap = int(link.command_latency_s * link.cycle_hz) + 3
        self._af, self._ai, self._jf, self._ji = af, ai, jf, ji
        self._qt = np.zeros(cap, dtype=np.float64)
        self._qc = np.zeros((cap, 3, sk.COMMAND.size), dtype=np.int64)
        # Views of the rows the per-call methods read and write (no layout look-ups).
        self._latest_q = jf[mk.JOINT_F.latest_q]
        self._target_q = jf[mk.JOINT_F.target_q]

    # ------------------------------------------------------------ ArmDevice

    def open(self) -> None:
        """Reset the tacho references at the home pose (the arm is assumed there)."""
        for j in self.motor_map.joints:
            self.model.reset_motor_position(j.port_index, False)
            self.model.reset_motor_position(j.port_index, True)
        self._ji[mk.JOINT_I.ref] = 0
        self._ji[mk.JOINT_I.ref] = self._counts()
        self.info.state = LinkState.CONNECTED

    def close(self) -> None:
        """Brake the motors at once. Safe to call twice."""
        for j in self.motor_map.joints:
            self.model.set_output_state(command_to_state(j.port_index, MotorCommand(0, True, True)))
        self._ai[mk.ARM_I.braked] = 1
        self.info.state = LinkState.DISCONNECTED

    def set_target(self, q_rad: FloatArray, now_s: float) -> None:
        """Advance to ``now_s``, then set the target (3,), radians; the next tick uses it."""
        q = _checked_target(q_rad)
        self._advance_to(now_s)
        self._target_q[...] = q
        ai = self._ai
        ai[_HAS_TARGET] = 1
        ai[_BRAKED] = 0

    def read(self, now_s: float) -> ArmReading:
        """Advance to ``now_s``; return the angles the host last received (one latency old)."""
        self._advance_to(now_s)
        seq: int = self._ai.item(_LATEST_SEQ)
        fresh = seq != self._read_seq
        self._read_seq = seq
        return ArmReading(self._latest_q.copy(), self._af.item(_T_LATEST), fresh)

    def brake(self) -> None:
        """Brake every motor from the next tick on, holding where the arm is."""
        self._ai[mk.ARM_I.braked] = 1
        self._ai[mk.ARM_I.has_target] = 0

    @property
    def true_q_rad(self) -> FloatArray:
        """(3,) the model's true joint angles now, radians (for tests and views)."""
        return self.model.joint_angles_rad()

    # ------------------------------------------------------------ simulated time

    def _advance_to(self, now_s: float) -> None:
        if not math.isfinite(now_s):
            raise ValueError(f"now_s: {now_s} is not finite")
        model = self.model
        if self._t0 is None:
            self._t0 = now_s
            model.t_s = now_s - self.link.measure_latency_s
            af, ai = self._af, self._ai
            af[mk.ARM_F.t0] = now_s
            t_tick = now_s + 0 / self.link.cycle_hz  # tick 0, as the kernel schedules ticks
            af[mk.ARM_F.t_sample] = t_tick - self.link.measure_latency_s
            af[mk.ARM_F.t_tick] = t_tick
            ai[mk.ARM_I.sample_pending] = 1
            ai[mk.ARM_I.tick] = 1
            self._next_event_s = -math.inf  # events are scheduled now: ask the kernel
        t_model = float(model.t_s)
        if now_s <= t_model:
            return  # time never runs backwards; an older now_s changes nothing
        if now_s < self._next_event_s:
            # No event is due by now_s: all the kernel would do is move the motors on by
            # now_s - t_model (its last step), which the model does before anyone looks.
            model.refresh_params()
            dt = float(now_s) - t_model
            model.advance_later(dt)
            model.t_s = t_model + dt
            return
        self._run_kernel(now_s)

    def _run_kernel(self, now_s: float) -> None:
        model = self.model
        model.refresh_params()
        mf, mi, mp = model.kernel_arrays()
        t_s, status = mk.advance_arm(
            mf, mi, mp, self._af, self._ai, self._jf, self._ji, self._qt, self._qc,
            float(model.t_s), float(now_s),
        )  # fmt: skip
        model.t_s = t_s
        model.states_changed()
        if status != mk.ARM_OK:  # pragma: no cover - the capacity covers the latency
            raise RuntimeError(f"command queue: more than {self._qt.shape[0]} commands in flight")
        self._next_event_s = self._next_event()

    def _next_event(self) -> float:
        """When the kernel's next event is due, seconds (its own choice of the earliest)."""
        af, ai = self._af, self._ai
        t = af.item(_T_TICK)
        if ai.item(_SAMPLE_PENDING) != 0:
            t = min(t, af.item(_T_SAMPLE))
        if ai.item(_QUEUE_LEN) > 0:
            t = min(t, self._qt.item(ai.item(_QUEUE_HEAD)))
        return t

    def _counts(self) -> list[int]:
        return [
            self.model.get_output_state(j.port_index).tacho_count - int(ref)
            for j, ref in zip(self.motor_map.joints, self._ji[mk.JOINT_I.ref], strict=True)
        ]


# Offsets of the arm's flags and times that the per-call methods use.
_HAS_TARGET = mk.ARM_I.has_target
_BRAKED = mk.ARM_I.braked
_LATEST_SEQ = mk.ARM_I.latest_seq
_T_LATEST = mk.ARM_F.t_latest
_T_TICK = mk.ARM_F.t_tick
_T_SAMPLE = mk.ARM_F.t_sample
_SAMPLE_PENDING = mk.ARM_I.sample_pending
_QUEUE_LEN = mk.ARM_I.queue_len
_QUEUE_HEAD = mk.ARM_I.queue_head
# The native float64 dtype (any other, such as a byte-swapped one, takes check_target).
_FLOAT64 = np.dtype(np.float64)


def _checked_target(q_rad: FloatArray) -> FloatArray:
    """:func:`drivers.nxt.servo.check_target`, with a short path for a finite (3,) float64
    array (returned as it is: the caller only copies its values)."""
    if type(q_rad) is np.ndarray and q_rad.dtype is _FLOAT64 and q_rad.shape == (3,):
        a, b, c = q_rad.tolist()
        if math.isfinite(a) and math.isfinite(b) and math.isfinite(c):
            return q_rad
    return check_target(q_rad)

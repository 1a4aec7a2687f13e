"""A model of three LEGO NXT motors driving the arm's joints through gears.

Pure and stepped: ``advance(dt_s)`` moves simulated time forward; there is no
clock inside. The same model sits behind the in-process simulated arm
(:mod:`drivers.sim_arm`) and the TCP simulated brick (:mod:`drivers.nxt_sim_brick`).

What is modelled, per motor (motor frame: the motor shaft, degrees):

- first-order speed dynamics ``dω/dt = (ω_cmd - ω) / τ`` (τ ≈ 30 ms with
  the arm's gear train), integrated exactly on 1 ms sub-steps (the
  firmware's motor loop period);
- power ±100 maps to a no-load speed of ~170 rpm at a full 9 V battery,
  scaled by the battery voltage, with a friction dead band at low power;
- REGULATED speed mode: the firmware adjusts the duty cycle to hold
  ``power`` percent of the nominal full speed, so the speed no longer depends
  on battery or friction (up to what the battery can give);
- brake vs coast: with the BRAKE bit the H-bridge shorts the motor in the PWM
  off phase, so the speed follows the command both ways and power 0 stops
  quickly; without it (coast, or IDLE) the motor only slows by friction;
- tacho counters in whole motor degrees (quantised like the encoder):
  ``tacho_count``, ``block_tacho_count`` (reset by a relative position
  reset) and ``rotation_count`` (reset by an absolute reset, which also
  resets ``tacho_count`` in this model);
- ``tacho_limit`` with run states: RUNNING stops after ``tacho_limit`` degrees
  counted from where the command found the motor, then goes IDLE (braking if
  the BRAKE bit is set); RAMP_UP / RAMP_DOWN scale the power over the limit;
- per joint: gear ratio (motor degrees per joint degree), direction ±1 and
  joint limits that are hard mechanical stops: the joint stops dead there
  and the motor stalls while it pushes.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from drivers.nxt_protocol import (
    ALL_PORTS,
    MODE_BRAKE,
    MODE_ON,
    MODE_REGULATED,
    PORT_NAMES,
    PORTS,
    REG_IDLE,
    REG_SPEED,
    REG_SYNC,
    RUN_IDLE,
    RUN_RAMP_DOWN,
    RUN_RAMP_UP,
    RUN_RUNNING,
    OutputState,
    OutputStateReply,
    ProtocolError,
    Status,
)

FloatArray = NDArray[np.float64]

JOINT_NAMES = ("yaw", "shoulder", "elbow")
_SUBSTEP_S = 1e-3


class MotorMapError(ValueError):
    """A motor map field is invalid; the message names the field and the reason."""


@dataclass(frozen=True)
class JointDrive:
    """How one joint is driven by one NXT motor.

    Attributes:
        port: output port "A", "B" or "C".
        gear_ratio: motor degrees per joint degree (> 0), e.g. 5.0 for 8:40 gears.
        direction: +1 when a positive motor turn moves the joint positively, else -1.
        limits_rad: (low, high) joint angle hard stops, radians, low < high.
        home_rad: joint angle at the home pose, where the tacho references are reset.
    """

    port: str
    gear_ratio: float
    direction: int
    limits_rad: tuple[float, float]
    home_rad: float

    @property
    def port_index(self) -> int:
        """Port number, 0..2."""
        return PORT_NAMES.index(self.port)

    def motor_deg(self, q_rad: float) -> float:
        """Motor shaft angle relative to home for joint angle ``q_rad``, degrees."""
        return self.direction * self.gear_ratio * math.degrees(q_rad - self.home_rad)

    def joint_rad(self, motor_deg: float) -> float:
        """Joint angle for a motor shaft angle relative to home, radians."""
        return self.home_rad + math.radians(self.direction * motor_deg / self.gear_ratio)


@dataclass(frozen=True)
class MotorMap:
    """The three joints (yaw, shoulder, elbow), in order, and their motors."""

    joints: tuple[JointDrive, JointDrive, JointDrive]

    def __post_init__(self) -> None:
        if len(self.joints) != 3:
            raise MotorMapError(f"joints: need 3 (yaw, shoulder, elbow), got {len(self.joints)}")
        ports = [j.port for j in self.joints]
        for name, j in zip(JOINT_NAMES, self.joints, strict=True):
            where = f"joints.{name}"
            if j.port not in PORT_NAMES:
                raise MotorMapError(f"{where}.port: {j.port!r} is not 'A', 'B' or 'C'")
            if not (math.isfinite(j.gear_ratio) and j.gear_ratio > 0):
                raise MotorMapError(f"{where}.gear_ratio: {j.gear_ratio} must be finite and > 0")
            if j.direction not in (1, -1):
                raise MotorMapError(f"{where}.direction: {j.direction} must be +1 or -1")
            lo, hi = j.limits_rad
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise MotorMapError(f"{where}.limits_rad: {j.limits_rad} must be finite, low<high")
            if not (math.isfinite(j.home_rad) and lo <= j.home_rad <= hi):
                raise MotorMapError(f"{where}.home_rad: {j.home_rad} is outside {j.limits_rad}")
        if len(set(ports)) != 3:
            raise MotorMapError(f"joints.*.port: ports {ports} must be distinct")

    @staticmethod
    def default() -> MotorMap:
        """A placeholder arm: yaw on A (1:5), shoulder on B (1:5), elbow on C (1:3).

        The real numbers come from the arm geometry file once it is wired in.
        """
        return MotorMap(
            (
                JointDrive("A", 5.0, 1, (-2.6, 2.6), 0.0),
                JointDrive("B", 5.0, -1, (-0.35, 1.75), 0.0),
                JointDrive("C", 3.0, 1, (-2.4, 0.35), 0.0),
            )
        )

    @staticmethod
    def from_dict(data: Mapping[str, Any]) -> MotorMap:
        """Build from ``{"joints": {"yaw": {...}, "shoulder": {...}, "elbow": {...}}}``.

        Each joint has ``port``, ``gear_ratio``, ``direction``, ``limits_rad``
        (two numbers) and ``home_rad``.

        Raises:
            MotorMapError: naming the missing or invalid field.
        """
        joints_in = data.get("joints") if isinstance(data, Mapping) else None
        if not isinstance(joints_in, Mapping):
            raise MotorMapError("joints: missing or not a mapping of yaw/shoulder/elbow")
        drives: list[JointDrive] = []
        for name in JOINT_NAMES:
            j = joints_in.get(name)
            if not isinstance(j, Mapping):
                raise MotorMapError(f"joints.{name}: missing or not a mapping")
            try:
                limits = j["limits_rad"]
                if isinstance(limits, str | bytes) or len(limits) != 2:
                    raise MotorMapError(f"joints.{name}.limits_rad: need two numbers")
                drives.append(
                    JointDrive(
                        port=str(j["port"]),
                        gear_ratio=float(j["gear_ratio"]),
                        direction=int(j["direction"]),
                        limits_rad=(float(limits[0]), float(limits[1])),
                        home_rad=float(j["home_rad"]),
                    )
                )
            except KeyError as exc:
                raise MotorMapError(f"joints.{name}.{exc.args[0]}: missing") from None
            except (TypeError, ValueError) as exc:
                if isinstance(exc, MotorMapError):
                    raise
                raise MotorMapError(f"joints.{name}: {exc}") from None
        return MotorMap((drives[0], drives[1], drives[2]))

    def to_dict(self) -> dict[str, Any]:
        """The inverse of :meth:`from_dict`."""
        return {
            "joints": {
                name: {
                    "port": j.port,
                    "gear_ratio": j.gear_ratio,
                    "direction": j.direction,
                    "limits_rad": list(j.limits_rad),
                    "home_rad": j.home_rad,
                }
                for name, j in zip(JOINT_NAMES, self.joints, strict=True)
            }
        }

    @property
    def home_q_rad(self) -> FloatArray:
        """(3,) joint angles at the home pose, radians."""
        return np.array([j.home_rad for j in self.joints], dtype=np.float64)

    @property
    def lower_rad(self) -> FloatArray:
        """(3,) lower joint limits, radians."""
        return np.array([j.limits_rad[0] for j in self.joints], dtype=np.float64)

    @property
    def upper_rad(self) -> FloatArray:
        """(3,) upper joint limits, radians."""
        return np.array([j.limits_rad[1] for j in self.joints], dtype=np.float64)

    def joint_to_motor_deg(self, q_rad: ArrayLike) -> FloatArray:
        """(3,) joint angles, radians → (3,) motor angles relative to home, degrees."""
        q = np.asarray(q_rad, dtype=np.float64)
        return np.array([j.motor_deg(float(v)) for j, v in zip(self.joints, q, strict=True)])

    def motor_deg_to_joint(self, motor_deg: ArrayLike) -> FloatArray:
        """(3,) motor angles relative to home, degrees → (3,) joint angles, radians."""
        m = np.asarray(motor_deg, dtype=np.float64)
        return np.array([j.joint_rad(float(v)) for j, v in zip(self.joints, m, strict=True)])


@dataclass(frozen=True)
class MotorParams:
    """Physical constants of an NXT motor with the arm's gear load.

    Attributes:
        no_load_rpm: output shaft speed at power 100, unregulated, at ``nominal_mv``.
        nominal_mv: battery voltage for ``no_load_rpm`` (6 fresh AA cells), millivolts.
        tau_s: speed time constant while driven or braked, seconds.
        tau_brake_s: time constant of the speed decay when braking at power 0, seconds.
        tau_coast_s: time constant of the friction decay while coasting, seconds.
        dead_band_power: power below which friction holds the motor (unregulated), percent.
        ramp_time_s: duration of a RAMP_UP / RAMP_DOWN given with no tacho limit, seconds.
    """

    no_load_rpm: float = 170.0
    nominal_mv: float = 9000.0
    tau_s: float = 0.03
    tau_brake_s: float = 0.008
    tau_coast_s: float = 0.25
    dead_band_power: float = 6.0
    ramp_time_s: float = 0.25

    @property
    def no_load_dps(self) -> float:
        """No-load speed at ``nominal_mv``, motor degrees per second."""
        return self.no_load_rpm * 6.0


@dataclass
class _Motor:
    """State of one motor: settings as the firmware holds them, plus physics."""

    state: OutputState
    angle_deg: float = 0.0  # shaft angle since power-on, continuous
    speed_dps: float = 0.0
    tacho_ref: int = 0
    block_ref: int = 0
    rotation_ref: int = 0
    move_start_deg: float = 0.0  # where the current tacho-limited move started
    ramp_elapsed_s: float = 0.0
    low_deg: float = -math.inf  # hard stops in motor degrees since power-on
    high_deg: float = math.inf

    def encoder(self) -> int:
        # The encoder counts whole degrees; floor keeps the count monotonic in angle.
        return math.floor(self.angle_deg + 1e-9)


def _idle_state(port: int) -> OutputState:
    return OutputState(port, 0, 0, REG_IDLE, 0, RUN_IDLE, 0)


@dataclass
class NxtMotorModel:
    """Three NXT motors (ports A, B, C) and, through ``motor_map``, the arm's joints.

    At construction the arm stands at the map's home pose with every counter
    at zero. All methods validate their inputs and raise
    :class:`~drivers.nxt_protocol.ProtocolError` (a ``ValueError`` carrying
    the status code a brick would answer) without changing any state.

    Attributes:
        motor_map: joint ↔ motor mapping and hard stops.
        params: physical constants.
        battery_mv: battery voltage, millivolts (scales the unregulated speed).
    """

    motor_map: MotorMap = field(default_factory=MotorMap.default)
    params: MotorParams = field(default_factory=MotorParams)
    battery_mv: int = 9000
    t_s: float = 0.0
    _motors: list[_Motor] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if not 0 <= self.battery_mv <= 0xFFFF:
            raise ProtocolError(f"battery_mv: {self.battery_mv} outside [0, 65535]")
        self._motors = [_Motor(_idle_state(p)) for p in PORTS]
        for j in self.motor_map.joints:
            m = self._motors[j.port_index]
            a, b = j.motor_deg(j.limits_rad[0]), j.motor_deg(j.limits_rad[1])
            m.low_deg, m.high_deg = min(a, b), max(a, b)

    # ------------------------------------------------------------ commands

    def set_output_state(self, state: OutputState) -> None:
        """Apply a SETOUTPUTSTATE (port 0xFF applies it to all three motors)."""
        state.validate()
        ports = PORTS if state.port == ALL_PORTS else (state.port,)
        for p in ports:
            m = self._motors[p]
            m.state = replace(state, port=p)
            # A limited move counts from where the command finds the motor.
            m.move_start_deg = m.angle_deg
            m.ramp_elapsed_s = 0.0

    def get_output_state(self, port: int) -> OutputStateReply:
        """The GETOUTPUTSTATE content for ``port`` (0..2)."""
        m = self._motor(port)
        enc = m.encoder()
        return OutputStateReply(
            Status.SUCCESS, m.state, enc - m.tacho_ref, enc - m.block_ref, enc - m.rotation_ref
        )

    def reset_motor_position(self, port: int, relative: bool) -> None:
        """RESETMOTORPOSITION: relative resets ``block_tacho_count``, absolute the others."""
        m = self._motor(port)
        enc = m.encoder()
        if relative:
            m.block_ref = enc
        else:
            m.rotation_ref = enc
            m.tacho_ref = enc

    def _motor(self, port: int) -> _Motor:
        if port not in PORTS:
            raise ProtocolError(f"port: {port} is not 0, 1 or 2", Status.BAD_PORT)
        return self._motors[port]

    # ------------------------------------------------------------ truth, for tests and views

    def motor_angle_deg(self, port: int) -> float:
        """True (unquantised) shaft angle of ``port`` since power-on, motor degrees."""
        return self._motor(port).angle_deg

    def motor_speed_dps(self, port: int) -> float:
        """True shaft speed of ``port``, motor degrees per second."""
        return self._motor(port).speed_dps

    def joint_angles_rad(self) -> FloatArray:
        """(3,) true joint angles (yaw, shoulder, elbow), radians."""
        return np.array(
            [j.joint_rad(self._motors[j.port_index].angle_deg) for j in self.motor_map.joints]
        )

    # ------------------------------------------------------------ physics

    def advance(self, dt_s: float) -> None:
        """Move simulated time forward by ``dt_s`` seconds (≥ 0)."""
        if not (math.isfinite(dt_s) and dt_s >= 0.0):
            raise ValueError(f"dt_s: {dt_s} must be finite and >= 0")
        remaining = dt_s
        motors, step = self._motors, self._step_motor
        while remaining > 1e-12:
            h = min(_SUBSTEP_S, remaining)
            for m in motors:
                step(m, h)
            remaining -= h
        self.t_s += dt_s

    def _full_speed_dps(self) -> float:
        return self.params.no_load_dps * self.battery_mv / self.params.nominal_mv

    def _drive(self, m: _Motor, h: float) -> tuple[float, float, bool]:
        """(commanded speed dps, time constant s, coasting) for this sub-step."""
        p = self.params
        s = m.state
        braking = bool(s.mode & MODE_BRAKE)
        on = bool(s.mode & MODE_ON) and s.run_state != RUN_IDLE
        if not on:
            return 0.0, (p.tau_brake_s if braking else p.tau_coast_s), not braking
        power = float(s.power)
        fraction = self._ramp_fraction(m, h)
        if fraction is not None:
            power *= fraction
        regulated = bool(s.mode & MODE_REGULATED) and s.regulation_mode in (REG_SPEED, REG_SYNC)
        full = self._full_speed_dps()
        if regulated:
            # The firmware's speed loop holds power% of nominal full speed.
            target = power / 100.0 * p.no_load_dps
            target = max(-full, min(full, target))
        else:
            mag = max(0.0, abs(power) - p.dead_band_power) / (100.0 - p.dead_band_power)
            target = math.copysign(mag * full, power)
        if power == 0.0 and braking:
            return 0.0, p.tau_brake_s, False
        return target, p.tau_s, not braking

    def _ramp_fraction(self, m: _Motor, h: float) -> float | None:
        s = m.state
        if s.run_state not in (RUN_RAMP_UP, RUN_RAMP_DOWN):
            return None
        m.ramp_elapsed_s += h
        if s.tacho_limit > 0:
            progress = min(1.0, abs(m.angle_deg - m.move_start_deg) / s.tacho_limit)
        else:
            progress = min(1.0, m.ramp_elapsed_s / self.params.ramp_time_s)
        if s.run_state == RUN_RAMP_UP:
            # Start at a tenth of the power, or friction would never let it move.
            return 0.1 + 0.9 * progress
        return 1.0 - progress

    def _step_motor(self, m: _Motor, h: float) -> None:
        # The hot spot of a headless run: _drive and _check_limit's common case are
        # inlined here with their exact arithmetic (the same floats, in the same order).
        p = self.params
        s = m.state
        mode = s.mode
        braking = bool(mode & MODE_BRAKE)
        run_state = s.run_state
        if not (mode & MODE_ON) or run_state == RUN_IDLE:
            target, tau, coasting = 0.0, (p.tau_brake_s if braking else p.tau_coast_s), not braking
        else:
            power = float(s.power)
            if run_state in (RUN_RAMP_UP, RUN_RAMP_DOWN):
                fraction = self._ramp_fraction(m, h)
                if fraction is not None:
                    power *= fraction
            full = p.no_load_rpm * 6.0 * self.battery_mv / p.nominal_mv
            if mode & MODE_REGULATED and s.regulation_mode in (REG_SPEED, REG_SYNC):
                # The firmware's speed loop holds power% of nominal full speed.
                target = power / 100.0 * (p.no_load_rpm * 6.0)
                target = max(-full, min(full, target))
            else:
                mag = max(0.0, abs(power) - p.dead_band_power) / (100.0 - p.dead_band_power)
                target = math.copysign(mag * full, power)
            if power == 0.0 and braking:
                target, tau, coasting = 0.0, p.tau_brake_s, False
            else:
                tau, coasting = p.tau_s, not braking
        w = m.speed_dps
        if coasting and (target == 0.0 or (w * target >= 0.0 and abs(w) > abs(target))):
            # No brake in the PWM off phase: slowing down is friction only.
            tau = self.params.tau_coast_s
        if w == 0.0 and target == 0.0:
            return
        decay = math.exp(-h / tau)
        w_new = target + (w - target) * decay
        m.angle_deg += target * h + (w - target) * tau * (1.0 - decay)
        m.speed_dps = w_new
        if abs(m.speed_dps) < 1e-6 and target == 0.0:
            m.speed_dps = 0.0
        # Hard stops: the joint stops dead; the motor stalls while pushing.
        if m.angle_deg > m.high_deg:
            m.angle_deg = m.high_deg
            m.speed_dps = min(0.0, m.speed_dps)
        elif m.angle_deg < m.low_deg:
            m.angle_deg = m.low_deg
            m.speed_dps = max(0.0, m.speed_dps)
        s = m.state
        if s.tacho_limit == 0 and s.run_state == RUN_RUNNING:
            return  # what _check_limit does in this (the servo's) case: nothing
        self._check_limit(m)

    def _check_limit(self, m: _Motor) -> None:
        s = m.state
        if s.tacho_limit == 0 or s.run_state == RUN_IDLE:
            if s.run_state == RUN_RAMP_UP and s.tacho_limit == 0:
                if m.ramp_elapsed_s >= self.params.ramp_time_s:
                    m.state = replace(s, run_state=RUN_RUNNING)
            elif s.run_state == RUN_RAMP_DOWN and m.ramp_elapsed_s >= self.params.ramp_time_s:
                m.state = replace(s, power=0, run_state=RUN_IDLE)
            return
        if abs(m.angle_deg - m.move_start_deg) < s.tacho_limit:
            return
        if s.run_state == RUN_RAMP_UP:
            # Ramp done: keep running at the set power with no further limit.
            m.state = replace(s, run_state=RUN_RUNNING, tacho_limit=0)
        else:
            m.state = replace(s, power=0, run_state=RUN_IDLE)


def joint_counts(motor_map: MotorMap, counts: Sequence[int]) -> FloatArray:
    """(3,) joint angles from per-port tacho counts relative to home (whole degrees), radians.

    Args:
        motor_map: the arm's motor map.
        counts: (3,) counts indexed by port number (A, B, C).
    """
    return np.array([j.joint_rad(float(counts[j.port_index])) for j in motor_map.joints])

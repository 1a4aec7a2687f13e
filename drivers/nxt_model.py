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

from drivers import nxt_kernels as nk
from drivers.nxt_protocol import (
    ALL_PORTS,
    PORT_NAMES,
    PORTS,
    REG_IDLE,
    RUN_IDLE,
    OutputState,
    OutputStateReply,
    ProtocolError,
    Status,
)

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

JOINT_NAMES = ("yaw", "shoulder", "elbow")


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


def _idle_state(port: int) -> OutputState:
    return OutputState(port, 0, 0, REG_IDLE, 0, RUN_IDLE, 0)


@dataclass
class NxtMotorModel:
    """Three NXT motors (ports A, B, C) and, through ``motor_map``, the arm's joints.

    At construction the arm stands at the map's home pose with every counter
    at zero. All methods validate their inputs and raise
    :class:`~drivers.nxt_protocol.ProtocolError` (a ``ValueError`` carrying
    the status code a brick would answer) without changing any state.

    The motors' state lives in small arrays (layout in :mod:`drivers.nxt_kernels`)
    that the compiled physics kernel advances; the OutputState of each port is
    kept as a view rebuilt from them when the physics changed it.

    Attributes:
        motor_map: joint ↔ motor mapping and hard stops.
        params: physical constants.
        battery_mv: battery voltage, millivolts (scales the unregulated speed).
        t_s: simulated time, seconds.
    """

    motor_map: MotorMap = field(default_factory=MotorMap.default)
    params: MotorParams = field(default_factory=MotorParams)
    battery_mv: int = 9000
    t_s: float = 0.0
    _mf: FloatArray = field(init=False, repr=False)
    _mi: IntArray = field(init=False, repr=False)
    _mp: FloatArray = field(init=False, repr=False)
    _views: list[OutputState | None] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if not 0 <= self.battery_mv <= 0xFFFF:
            raise ProtocolError(f"battery_mv: {self.battery_mv} outside [0, 65535]")
        self._mf = np.zeros((3, nk.MF_SIZE), dtype=np.float64)
        self._mi = np.zeros((3, nk.MI_SIZE), dtype=np.int64)
        self._mp = np.zeros(nk.P_SIZE, dtype=np.float64)
        self._mf[:, nk.M_LOW] = -math.inf
        self._mf[:, nk.M_HIGH] = math.inf
        self._views = [None, None, None]
        for p in PORTS:
            self._write_state(_idle_state(p))
        for j in self.motor_map.joints:
            a, b = j.motor_deg(j.limits_rad[0]), j.motor_deg(j.limits_rad[1])
            self._mf[j.port_index, nk.M_LOW] = min(a, b)
            self._mf[j.port_index, nk.M_HIGH] = max(a, b)
        self.sync_params()
        # Compile (or load from numba's cache) now, never inside the loop.
        nk.advance_motors(self._mf, self._mi, self._mp, 0.0)

    # ------------------------------------------------------------ commands

    def set_output_state(self, state: OutputState) -> None:
        """Apply a SETOUTPUTSTATE (port 0xFF applies it to all three motors)."""
        state.validate()
        ports = PORTS if state.port == ALL_PORTS else (state.port,)
        for p in ports:
            self._write_state(replace(state, port=p))
            # A limited move counts from where the command finds the motor.
            self._mf[p, nk.M_MOVE_START] = self._mf[p, nk.M_ANGLE]
            self._mf[p, nk.M_RAMP_ELAPSED] = 0.0

    def get_output_state(self, port: int) -> OutputStateReply:
        """The GETOUTPUTSTATE content for ``port`` (0..2)."""
        self._check_port(port)
        enc = self._encoder(port)
        mi = self._mi[port]
        return OutputStateReply(
            Status.SUCCESS,
            self._state(port),
            enc - int(mi[nk.M_TACHO_REF]),
            enc - int(mi[nk.M_BLOCK_REF]),
            enc - int(mi[nk.M_ROT_REF]),
        )

    def reset_motor_position(self, port: int, relative: bool) -> None:
        """RESETMOTORPOSITION: relative resets ``block_tacho_count``, absolute the others."""
        self._check_port(port)
        enc = self._encoder(port)
        if relative:
            self._mi[port, nk.M_BLOCK_REF] = enc
        else:
            self._mi[port, nk.M_ROT_REF] = enc
            self._mi[port, nk.M_TACHO_REF] = enc

    def _check_port(self, port: int) -> None:
        if port not in PORTS:
            raise ProtocolError(f"port: {port} is not 0, 1 or 2", Status.BAD_PORT)

    def _encoder(self, port: int) -> int:
        # The encoder counts whole degrees; floor keeps the count monotonic in angle.
        return math.floor(float(self._mf[port, nk.M_ANGLE]) + 1e-9)

    def _write_state(self, s: OutputState) -> None:
        row = self._mi[s.port]
        row[nk.M_POWER] = s.power
        row[nk.M_MODE] = s.mode
        row[nk.M_REG] = s.regulation_mode
        row[nk.M_TURN] = s.turn_ratio
        row[nk.M_RUN] = s.run_state
        row[nk.M_LIMIT] = s.tacho_limit
        self._views[s.port] = s

    def _state(self, port: int) -> OutputState:
        view = self._views[port]
        if view is None:
            power, mode, reg, turn, run, limit = self._mi[port, : nk.M_LIMIT + 1].tolist()
            view = OutputState(port, power, mode, reg, turn, run, limit)
            self._views[port] = view
        return view

    # ------------------------------------------------------------ kernel access

    def kernel_arrays(self) -> tuple[FloatArray, IntArray, FloatArray]:
        """The state arrays ``(mf, mi, mp)`` the compiled kernels advance in place.

        Layouts are in :mod:`drivers.nxt_kernels`. Whoever writes them (the
        simulated arm's kernel) calls :meth:`states_changed` afterwards and keeps
        ``t_s`` up to date; :meth:`sync_params` refreshes ``mp`` from ``params``
        and ``battery_mv``.
        """
        return self._mf, self._mi, self._mp

    def states_changed(self) -> None:
        """Forget the OutputState views: the arrays were changed from outside."""
        self._views = [None, None, None]

    def sync_params(self) -> None:
        """Copy ``params`` and ``battery_mv`` into the kernels' parameter array."""
        p, mp = self.params, self._mp
        mp[nk.P_NO_LOAD_RPM] = p.no_load_rpm
        mp[nk.P_NOMINAL_MV] = p.nominal_mv
        mp[nk.P_TAU] = p.tau_s
        mp[nk.P_TAU_BRAKE] = p.tau_brake_s
        mp[nk.P_TAU_COAST] = p.tau_coast_s
        mp[nk.P_DEAD_BAND] = p.dead_band_power
        mp[nk.P_RAMP_TIME] = p.ramp_time_s
        mp[nk.P_BATTERY_MV] = self.battery_mv

    # ------------------------------------------------------------ truth, for tests and views

    def motor_angle_deg(self, port: int) -> float:
        """True (unquantised) shaft angle of ``port`` since power-on, motor degrees."""
        self._check_port(port)
        return float(self._mf[port, nk.M_ANGLE])

    def motor_speed_dps(self, port: int) -> float:
        """True shaft speed of ``port``, motor degrees per second."""
        self._check_port(port)
        return float(self._mf[port, nk.M_SPEED])

    def joint_angles_rad(self) -> FloatArray:
        """(3,) true joint angles (yaw, shoulder, elbow), radians."""
        angles = self._mf[:, nk.M_ANGLE].tolist()
        return np.array([j.joint_rad(angles[j.port_index]) for j in self.motor_map.joints])

    # ------------------------------------------------------------ physics

    def advance(self, dt_s: float) -> None:
        """Move simulated time forward by ``dt_s`` seconds (≥ 0) in 1 ms physics sub-steps."""
        if not (math.isfinite(dt_s) and dt_s >= 0.0):
            raise ValueError(f"dt_s: {dt_s} must be finite and >= 0")
        self.sync_params()
        changed = nk.advance_motors(self._mf, self._mi, self._mp, float(dt_s))
        if changed:
            for p in PORTS:
                if changed >> p & 1:
                    self._views[p] = None
        self.t_s += dt_s


def joint_counts(motor_map: MotorMap, counts: Sequence[int]) -> FloatArray:
    """(3,) joint angles from per-port tacho counts relative to home (whole degrees), radians.

    Args:
        motor_map: the arm's motor map.
        counts: (3,) counts indexed by port number (A, B, C).
    """
    return np.array([j.joint_rad(float(counts[j.port_index])) for j in motor_map.joints])

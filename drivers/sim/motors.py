"""A model of three LEGO NXT motors driving the arm's joints through gears.

Pure and stepped: ``advance(dt_s)`` moves simulated time forward; there is no
clock inside. The same model sits behind the in-process simulated arm
(:mod:`drivers.sim.arm`) and the TCP simulated brick (:mod:`drivers.nxt.sim_brick`).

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
from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import NDArray

from drivers.nxt.motor_map import MotorMap
from drivers.nxt.protocol import (
    ALL_PORTS,
    PORTS,
    REG_IDLE,
    RUN_IDLE,
    OutputState,
    OutputStateReply,
    ProtocolError,
    Status,
)
from drivers.sim import motor_kernels as mk

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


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


# At most this many intervals are held back (a bound on the catch-up's work).
_MAX_PENDING = 64


def _idle_state(port: int) -> OutputState:
    return OutputState(port, 0, 0, REG_IDLE, 0, RUN_IDLE, 0)


@dataclass
class NxtMotorModel:
    """Three NXT motors (ports A, B, C) and, through ``motor_map``, the arm's joints.

    At construction the arm stands at the map's home pose with every counter
    at zero. All methods validate their inputs and raise
    :class:`~drivers.nxt.protocol.ProtocolError` (a ``ValueError`` carrying
    the status code a brick would answer) without changing any state.

    The motors' state lives in small arrays (layouts ``MOTOR_F``, ``MOTOR_I`` and
    ``MOTOR_P`` of :mod:`drivers.sim.motor_kernels`) that the compiled physics kernel
    advances; the OutputState of each port is kept as a view rebuilt from them when
    the physics changed it.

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
    # What ``mp`` was last filled from: (params, battery_mv).
    _synced: tuple[MotorParams, float] | None = field(
        init=False, repr=False, compare=False, default=None
    )
    # Intervals (s) the motors still have to be advanced by, in order (advance_later):
    # the first _n_pending of _pending (preallocated: nothing is allocated per call).
    _pending: FloatArray = field(init=False, repr=False, compare=False)
    _n_pending: int = field(init=False, repr=False, compare=False, default=0)

    def __post_init__(self) -> None:
        if not 0 <= self.battery_mv <= 0xFFFF:
            raise ProtocolError(f"battery_mv: {self.battery_mv} outside [0, 65535]")
        self._mf = np.zeros((3, mk.MOTOR_F.size), dtype=np.float64)
        self._mi = np.zeros((3, mk.MOTOR_I.size), dtype=np.int64)
        self._mp = np.zeros(mk.MOTOR_P.size, dtype=np.float64)
        self._mf[:, mk.MOTOR_F.low] = -math.inf
        self._mf[:, mk.MOTOR_F.high] = math.inf
        self._views = [None, None, None]
        self._pending = np.empty(_MAX_PENDING, dtype=np.float64)
        for p in PORTS:
            self._write_state(_idle_state(p))
        for j in self.motor_map.joints:
            a, b = j.motor_deg(j.limits_rad[0]), j.motor_deg(j.limits_rad[1])
            self._mf[j.port_index, mk.MOTOR_F.low] = min(a, b)
            self._mf[j.port_index, mk.MOTOR_F.high] = max(a, b)
        self.sync_params()
        # Compile (or load from numba's cache) now, never inside the loop.
        mk.advance_motors(self._mf, self._mi, self._mp, 0.0)
        mk.advance_motors_each(self._mf, self._mi, self._mp, np.zeros(0))

    # ------------------------------------------------------------ commands

    def set_output_state(self, state: OutputState) -> None:
        """Apply a SETOUTPUTSTATE (port 0xFF applies it to all three motors)."""
        self._catch_up()
        state.validate()
        ports = PORTS if state.port == ALL_PORTS else (state.port,)
        for p in ports:
            self._write_state(replace(state, port=p))
            # A limited move counts from where the command finds the motor.
            self._mf[p, mk.MOTOR_F.move_start] = self._mf[p, mk.MOTOR_F.angle]
            self._mf[p, mk.MOTOR_F.ramp_elapsed] = 0.0

    def get_output_state(self, port: int) -> OutputStateReply:
        """The GETOUTPUTSTATE content for ``port`` (0..2)."""
        self._catch_up()
        self._check_port(port)
        enc = self._encoder(port)
        mi = self._mi[port]
        return OutputStateReply(
            Status.SUCCESS,
            self._state(port),
            enc - int(mi[mk.MOTOR_I.tacho_ref]),
            enc - int(mi[mk.MOTOR_I.block_ref]),
            enc - int(mi[mk.MOTOR_I.rot_ref]),
        )

    def reset_motor_position(self, port: int, relative: bool) -> None:
        """RESETMOTORPOSITION: relative resets ``block_tacho_count``, absolute the others."""
        self._catch_up()
        self._check_port(port)
        enc = self._encoder(port)
        if relative:
            self._mi[port, mk.MOTOR_I.block_ref] = enc
        else:
            self._mi[port, mk.MOTOR_I.rot_ref] = enc
            self._mi[port, mk.MOTOR_I.tacho_ref] = enc

    def _check_port(self, port: int) -> None:
        if port not in PORTS:
            raise ProtocolError(f"port: {port} is not 0, 1 or 2", Status.BAD_PORT)

    def _encoder(self, port: int) -> int:
        # The encoder counts whole degrees; floor keeps the count monotonic in angle.
        return math.floor(float(self._mf[port, mk.MOTOR_F.angle]) + 1e-9)

    def _write_state(self, s: OutputState) -> None:
        row = self._mi[s.port]
        row[mk.MOTOR_I.power] = s.power
        row[mk.MOTOR_I.mode] = s.mode
        row[mk.MOTOR_I.reg] = s.regulation_mode
        row[mk.MOTOR_I.turn] = s.turn_ratio
        row[mk.MOTOR_I.run] = s.run_state
        row[mk.MOTOR_I.limit] = s.tacho_limit
        self._views[s.port] = s

    def _state(self, port: int) -> OutputState:
        view = self._views[port]
        if view is None:
            fields = self._mi[port, mk.MOTOR_I.power : mk.MOTOR_I.limit + 1].tolist()
            power, mode, reg, turn, run, limit = fields
            view = OutputState(port, power, mode, reg, turn, run, limit)
            self._views[port] = view
        return view

    # ------------------------------------------------------------ kernel access

    def kernel_arrays(self) -> tuple[FloatArray, IntArray, FloatArray]:
        """The state arrays ``(mf, mi, mp)`` the compiled kernels advance in place.

        Their layouts are :mod:`drivers.sim.motor_kernels`' ``MOTOR_F``, ``MOTOR_I``
        and ``MOTOR_P``. Whoever writes them (the
        simulated arm's kernel) calls :meth:`states_changed` afterwards and keeps
        ``t_s`` up to date; :meth:`sync_params` refreshes ``mp`` from ``params``
        and ``battery_mv``.
        """
        self._catch_up()
        return self._mf, self._mi, self._mp

    def advance_later(self, dt_s: float) -> None:
        """Advance the motors by ``dt_s`` seconds (finite, > 0) before anything next looks
        at or changes them: the model's methods (and :meth:`kernel_arrays`) first run the
        intervals held back, each as its own :func:`~drivers.sim.motor_kernels.advance_motors`
        call, in order, so the floats are those of advancing at once.

        For a caller that would otherwise run the kernel every millisecond only to move
        the motors on (the simulated arm between its link's events). ``t_s`` is the
        caller's to keep, as with :meth:`kernel_arrays`.
        """
        n = self._n_pending
        self._pending[n] = dt_s
        self._n_pending = n + 1
        if n + 1 == _MAX_PENDING:
            self._catch_up()

    def _catch_up(self) -> None:
        """Run the intervals :meth:`advance_later` held back."""
        n = self._n_pending
        if n:
            self._n_pending = 0
            mk.advance_motors_each(self._mf, self._mi, self._mp, self._pending[:n])
            self._views = [None, None, None]

    def states_changed(self) -> None:
        """Forget the OutputState views: the arrays were changed from outside."""
        self._views = [None, None, None]

    def sync_params(self) -> None:
        """Copy ``params`` and ``battery_mv`` into the kernels' parameter array."""
        self._catch_up()  # the intervals already passed run on the constants they had
        p, mp = self.params, self._mp
        mp[mk.MOTOR_P.no_load_rpm] = p.no_load_rpm
        mp[mk.MOTOR_P.nominal_mv] = p.nominal_mv
        mp[mk.MOTOR_P.tau] = p.tau_s
        mp[mk.MOTOR_P.tau_brake] = p.tau_brake_s
        mp[mk.MOTOR_P.tau_coast] = p.tau_coast_s
        mp[mk.MOTOR_P.dead_band] = p.dead_band_power
        mp[mk.MOTOR_P.ramp_time] = p.ramp_time_s
        mp[mk.MOTOR_P.battery_mv] = self.battery_mv
        self._synced = (p, self.battery_mv)

    def refresh_params(self) -> None:
        """:meth:`sync_params` if ``params`` or ``battery_mv`` changed since it last ran.

        ``params`` is frozen, so an unchanged object means unchanged constants; the
        kernels only read ``mp``. This is what a caller that advances the kernels every
        millisecond runs instead of copying the eight numbers each time.
        """
        synced = self._synced
        if synced is None or synced[0] is not self.params or synced[1] != self.battery_mv:
            self.sync_params()

    # ------------------------------------------------------------ truth, for tests and views

    def motor_angle_deg(self, port: int) -> float:
        """True (unquantised) shaft angle of ``port`` since power-on, motor degrees."""
        self._catch_up()
        self._check_port(port)
        return float(self._mf[port, mk.MOTOR_F.angle])

    def motor_speed_dps(self, port: int) -> float:
        """True shaft speed of ``port``, motor degrees per second."""
        self._catch_up()
        self._check_port(port)
        return float(self._mf[port, mk.MOTOR_F.speed])

    def joint_angles_rad(self) -> FloatArray:
        """(3,) true joint angles (yaw, shoulder, elbow), radians."""
        self._catch_up()
        angles = self._mf[:, mk.MOTOR_F.angle].tolist()
        return np.array([j.joint_rad(angles[j.port_index]) for j in self.motor_map.joints])

    # ------------------------------------------------------------ physics

    def advance(self, dt_s: float) -> None:
        """Move simulated time forward by ``dt_s`` seconds (≥ 0) in 1 ms physics sub-steps."""
        if not (math.isfinite(dt_s) and dt_s >= 0.0):
            raise ValueError(f"dt_s: {dt_s} must be finite and >= 0")
        self.sync_params()  # (which catches up first)
        changed = mk.advance_motors(self._mf, self._mi, self._mp, float(dt_s))
        if changed:
            for p in PORTS:
                if changed >> p & 1:
                    self._views[p] = None
        self.t_s += dt_s

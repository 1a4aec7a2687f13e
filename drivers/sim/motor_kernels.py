"""Compiled hot loops of the simulated NXT motors and the simulated arm's link.

Plain Python over small numpy arrays, so that :func:`core.jit.compile_kernel` can
compile them unchanged (and so that, run uncompiled via ``.py_func``, they are
their own reference):

* :func:`advance_motors` moves the three motors of
  :class:`drivers.sim.motors.NxtMotorModel` over an interval in 1 ms physics
  sub-steps;
* :func:`advance_arm` runs :class:`drivers.sim.arm.SimArm`'s simulated time up to
  an instant: tacho samples, servo ticks (the host servo law of
  :mod:`drivers.nxt.servo_kernels`) and delayed command application, with the
  motors advanced in between.

They are written to give the very floats the per-object Python code gave before
them (same operations, same order; Python's ``min``/``max`` are spelled out as
comparisons so that signed zeros and ties resolve the same way).

Array layouts, each declared once with :func:`core.layout.layout` (a kernel reads
``mf[k, MOTOR_F.angle]``; numba takes the offsets as constants; the servo's own
``GAINS``, ``JOINT_TABLE``, ``SERVO`` and ``COMMAND`` are in
:mod:`drivers.nxt.servo_kernels`):

* motor floats ``mf`` (3, MOTOR_F.size), a row per port, :data:`MOTOR_F`: shaft angle
  since power-on and speed (motor degrees, degrees/second), the start angle of the
  current tacho-limited move, the elapsed ramp time (seconds) and the hard stops
  (motor degrees since power-on);
* motor ints ``mi`` (3, MOTOR_I.size), a row per port, :data:`MOTOR_I`: the
  OutputState fields and the three tacho references (whole motor degrees);
* motor params ``mp`` (MOTOR_P.size,), :data:`MOTOR_P`:
  :class:`drivers.sim.motors.MotorParams` and the battery voltage (millivolts);
* arm floats ``af`` (ARM_F.size,), :data:`ARM_F`, and ints ``ai`` (ARM_I.size,),
  :data:`ARM_I`: link timing, event times, flags and the servo gains;
* joint floats ``jf`` (JOINT_F.size, 3), rows :data:`JOINT_F`, and ints ``ji``
  (JOINT_I.size, 3), rows :data:`JOINT_I`, a column per joint (yaw, shoulder, elbow):
  the servo joint table, the target, the servo state and the latest measurement;
* the command queue: times ``qt`` (cap,) and commands ``qc`` (cap, 3, COMMAND.size)
  holding power, brake and regulated per joint.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from core.jit import compile_kernel
from core.layout import layout
from drivers.nxt.protocol import (
    MODE_BRAKE,
    MODE_ON,
    MODE_REGULATED,
    REG_SPEED,
    REG_SYNC,
    RUN_IDLE,
    RUN_RAMP_DOWN,
    RUN_RAMP_UP,
    RUN_RUNNING,
)
from drivers.nxt.servo_kernels import (
    _DEG_TO_RAD,
    COMMAND,
    GAINS,
    JOINT_TABLE,
    SERVO,
    servo_set_target,
    servo_update,
)

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

SUBSTEP_S = 1e-3  # the firmware's motor loop period, seconds

#: Motor floats, per port.
MOTOR_F = layout(
    "MotorFloats",
    (
        ("angle", 1),  # shaft angle since power-on, motor degrees
        ("speed", 1),  # degrees/second
        ("move_start", 1),  # the angle the current tacho-limited move started at
        ("ramp_elapsed", 1),  # time into the current ramp, s
        ("low", 1),  # the hard stops, motor degrees since power-on
        ("high", 1),
    ),
)

#: Motor ints, per port: the OutputState fields, then the tacho references.
MOTOR_I = layout(
    "MotorInts",
    (
        ("power", 1),
        ("mode", 1),
        ("reg", 1),
        ("turn", 1),
        ("run", 1),
        ("limit", 1),
        ("tacho_ref", 1),
        ("block_ref", 1),
        ("rot_ref", 1),
    ),
)

#: Motor params (MotorParams) and the battery.
MOTOR_P = layout(
    "MotorParamsArray",
    (
        ("no_load_rpm", 1),
        ("nominal_mv", 1),
        ("tau", 1),  # s
        ("tau_brake", 1),  # s
        ("tau_coast", 1),  # s
        ("dead_band", 1),  # power percent
        ("ramp_time", 1),  # s
        ("battery_mv", 1),
    ),
)

#: Arm floats: timing and events, then the servo gains as one contiguous block.
ARM_F = layout(
    "SimArmFloats",
    (
        ("t0", 1),  # the origin of the tick schedule, s
        ("cycle_hz", 1),
        ("measure_lat", 1),  # s
        ("command_lat", 1),  # s
        ("t_sample", 1),  # the next sample, s
        ("t_tick", 1),  # the next tick, s
        ("t_sampled", 1),  # when the pending counts were sampled, s
        ("t_latest", 1),  # when the latest measurement was taken, s
        ("prev_t", 1),  # the servo law's previous measurement time, s
        ("gains", GAINS.size),  # the servo gains (GAINS)
    ),
)

#: Arm ints: the tick count, flags and the command queue's ring.
ARM_I = layout(
    "SimArmInts",
    (
        ("tick", 1),
        ("sample_pending", 1),
        ("braked", 1),
        ("has_target", 1),
        ("has_prev", 1),
        ("latest_seq", 1),
        ("queue_head", 1),
        ("queue_len", 1),
    ),
)

#: Joint floats (rows), per joint (columns): the servo joint table, the target, the
#: servo state, the latest measurement.
JOINT_F = layout(
    "SimArmJointFloats",
    (
        ("table", JOINT_TABLE.size),  # the servo joint table (JOINT_TABLE)
        ("target_q", 1),  # the commanded joint angle, rad
        ("servo", SERVO.size),  # the servo state (SERVO)
        ("latest_q", 1),  # the latest measured joint angle, rad
    ),
)

#: Joint ints (rows), per joint (columns).
JOINT_I = layout(
    "SimArmJointInts",
    (
        ("port", 1),  # the motor port
        ("ref", 1),  # the tacho count at home
        ("sample_counts", 1),  # counts of the pending sample, relative to home
        ("latest_counts", 1),  # counts of the latest measurement
    ),
)

ARM_OK = 0
ARM_QUEUE_FULL = 1


def advance_motors(mf: FloatArray, mi: IntArray, mp: FloatArray, dt_s: float) -> int:
    """Advance the three motors by ``dt_s`` seconds in sub-steps of at most 1 ms.

    Args:
        mf: (3, MOTOR_F.size) motor floats, updated in place.
        mi: (3, MOTOR_I.size) motor ints, updated in place (run state, power, limit).
        mp: (MOTOR_P.size,) motor params and battery voltage.
        dt_s: interval, seconds, finite and >= 0 (validated by the caller).

    Returns:
        Bit mask of the ports (bit ``p``) whose OutputState fields changed.
    """
    no_load_rpm = mp[MOTOR_P.no_load_rpm]
    nominal_mv = mp[MOTOR_P.nominal_mv]
    tau_s = mp[MOTOR_P.tau]
    tau_brake_s = mp[MOTOR_P.tau_brake]
    tau_coast_s = mp[MOTOR_P.tau_coast]
    dead_band = mp[MOTOR_P.dead_band]
    ramp_time_s = mp[MOTOR_P.ramp_time]
    battery_mv = mp[MOTOR_P.battery_mv]
    changed = 0
    remaining = dt_s
    while remaining > 1e-12:
        h = remaining if remaining < SUBSTEP_S else SUBSTEP_S
        for k in range(3):
            mode = mi[k, MOTOR_I.mode]
            braking = (mode & MODE_BRAKE) != 0
            run_state = mi[k, MOTOR_I.run]
            if (mode & MODE_ON) == 0 or run_state == RUN_IDLE:
                target = 0.0
                tau = tau_brake_s if braking else tau_coast_s
                coasting = not braking
            else:
                power = float(mi[k, MOTOR_I.power])
                if run_state in (RUN_RAMP_UP, RUN_RAMP_DOWN):
                    mf[k, MOTOR_F.ramp_elapsed] += h
                    limit = mi[k, MOTOR_I.limit]
                    if limit > 0:
                        progress = abs(mf[k, MOTOR_F.angle] - mf[k, MOTOR_F.move_start]) / limit
                    else:
                        progress = mf[k, MOTOR_F.ramp_elapsed] / ramp_time_s
                    if not progress < 1.0:
                        progress = 1.0
                    if run_state == RUN_RAMP_UP:
                        # Start at a tenth of the power, or friction would never let it move.
                        power *= 0.1 + 0.9 * progress
                    else:
                        power *= 1.0 - progress
                full = no_load_rpm * 6.0 * battery_mv / nominal_mv
                reg = mi[k, MOTOR_I.reg]
                if (mode & MODE_REGULATED) != 0 and reg in (REG_SPEED, REG_SYNC):
                    # The firmware's speed loop holds power% of nominal full speed.
                    target = power / 100.0 * (no_load_rpm * 6.0)
                    if not target < full:
                        target = full
                    if not target > -full:
                        target = -full
                else:
                    excess = abs(power) - dead_band
                    if not excess > 0.0:
                        excess = 0.0
                    mag = excess / (100.0 - dead_band)
                    target = math.copysign(mag * full, power)
                if power == 0.0 and braking:
                    target = 0.0
                    tau = tau_brake_s
                    coasting = False
                else:
                    tau = tau_s
                    coasting = not braking
            w = mf[k, MOTOR_F.speed]
            if coasting and (target == 0.0 or (w * target >= 0.0 and abs(w) > abs(target))):
                # No brake in the PWM off phase: slowing down is friction only.
                tau = tau_coast_s
            if w == 0.0 and target == 0.0:
                continue
            decay = math.exp(-h / tau)
            speed = target + (w - target) * decay
            angle = mf[k, MOTOR_F.angle] + (target * h + (w - target) * tau * (1.0 - decay))
            if abs(speed) < 1e-6 and target == 0.0:
                speed = 0.0
            # Hard stops: the joint stops dead; the motor stalls while pushing.
            if angle > mf[k, MOTOR_F.high]:
                angle = mf[k, MOTOR_F.high]
                if not speed < 0.0:  # min(0.0, speed)
                    speed = 0.0
            elif angle < mf[k, MOTOR_F.low]:
                angle = mf[k, MOTOR_F.low]
                if not speed > 0.0:  # max(0.0, speed)
                    speed = 0.0
            mf[k, MOTOR_F.angle] = angle
            mf[k, MOTOR_F.speed] = speed
            limit = mi[k, MOTOR_I.limit]
            if limit == 0 and run_state == RUN_RUNNING:
                continue  # the servo's case: no limit to check
            if limit == 0 or run_state == RUN_IDLE:
                elapsed = mf[k, MOTOR_F.ramp_elapsed]
                if run_state == RUN_RAMP_UP and limit == 0:
                    if elapsed >= ramp_time_s:
                        mi[k, MOTOR_I.run] = RUN_RUNNING
                        changed |= 1 << k
                elif run_state == RUN_RAMP_DOWN and elapsed >= ramp_time_s:
                    mi[k, MOTOR_I.power] = 0
                    mi[k, MOTOR_I.run] = RUN_IDLE
                    changed |= 1 << k
                continue
            if abs(angle - mf[k, MOTOR_F.move_start]) < limit:
                continue
            if run_state == RUN_RAMP_UP:
                # Ramp done: keep running at the set power with no further limit.
                mi[k, MOTOR_I.run] = RUN_RUNNING
                mi[k, MOTOR_I.limit] = 0
            else:
                mi[k, MOTOR_I.power] = 0
                mi[k, MOTOR_I.run] = RUN_IDLE
            changed |= 1 << k
        remaining -= h
    return changed


advance_motors = compile_kernel(advance_motors)


def advance_motors_each(mf: FloatArray, mi: IntArray, mp: FloatArray, dts: FloatArray) -> int:
    """:func:`advance_motors` by each of ``dts`` in turn (seconds, finite, > 0): the same
    calls, in the same order, as one per interval.

    Returns:
        Bit mask of the ports whose OutputState fields changed in any of them.
    """
    changed = 0
    for k in range(dts.shape[0]):
        changed |= advance_motors(mf, mi, mp, dts[k])
    return changed


advance_motors_each = compile_kernel(advance_motors_each)


def advance_arm(
    mf: FloatArray,
    mi: IntArray,
    mp: FloatArray,
    af: FloatArray,
    ai: IntArray,
    jf: FloatArray,
    ji: IntArray,
    qt: FloatArray,
    qc: IntArray,
    t_model_s: float,
    now_s: float,
) -> tuple[float, int]:
    """Run the simulated arm's events due by ``now_s``, then the motors up to ``now_s``.

    Events, in time order and, on the same instant, command application before
    sampling before servo tick (then in the order they were scheduled):

    * sample: the tachos of the coming tick are read (one measure latency early);
    * tick: the host receives them, runs the servo law (hold, or clamp the
      target inside the stops; PD on counts with filtered speed; dead-zone
      brake) and queues its commands one command latency later;
    * apply: a queued tick's commands become the motors' output states.

    Args:
        mf, mi, mp: the motor model's arrays (see :func:`advance_motors`), updated.
        af, ai, jf, ji: arm state (module docstring layouts), updated.
        qt, qc: the command queue ring buffer, updated.
        t_model_s: the motor model's simulated time, seconds.
        now_s: advance to here, seconds (finite, > ``t_model_s``).

    Returns:
        (the model's new simulated time in seconds, ARM_OK or ARM_QUEUE_FULL).
    """
    cap = qt.shape[0]
    counts = np.empty(3, dtype=np.float64)  # a tick's counts, as the servo law takes them
    table = jf[JOINT_F.table : JOINT_F.table + JOINT_TABLE.size]  # the servo joint table
    while True:
        # The next event: the tick is always scheduled; ties go to the smaller kind.
        t_ev = af[ARM_F.t_tick]
        kind = 2
        if ai[ARM_I.sample_pending] != 0 and af[ARM_F.t_sample] <= t_ev:
            t_ev = af[ARM_F.t_sample]
            kind = 1
        head = ai[ARM_I.queue_head]
        if ai[ARM_I.queue_len] > 0 and qt[head] <= t_ev:
            t_ev = qt[head]
            kind = 0
        if t_ev > now_s:
            break
        if t_ev > t_model_s:
            dt = t_ev - t_model_s
            advance_motors(mf, mi, mp, dt)
            t_model_s += dt
        if kind == 1:
            af[ARM_F.t_sampled] = t_ev
            for j in range(3):
                port = ji[JOINT_I.port, j]
                enc = math.floor(mf[port, MOTOR_F.angle] + 1e-9)
                since_ref = enc - mi[port, MOTOR_I.tacho_ref]
                ji[JOINT_I.sample_counts, j] = since_ref - ji[JOINT_I.ref, j]
            ai[ARM_I.sample_pending] = 0
        elif kind == 2:
            t_meas = af[ARM_F.t_sampled]
            af[ARM_F.t_latest] = t_meas
            ai[ARM_I.latest_seq] += 1
            for j in range(3):
                count = ji[JOINT_I.sample_counts, j]
                ji[JOINT_I.latest_counts, j] = count
                home = table[JOINT_TABLE.home, j]
                motor_deg = table[JOINT_TABLE.direction, j] * float(count)
                jf[JOINT_F.latest_q, j] = (
                    home + (motor_deg / table[JOINT_TABLE.gear, j]) * _DEG_TO_RAD
                )
            if ai[ARM_I.queue_len] >= cap:
                return t_model_s, ARM_QUEUE_FULL
            braked = ai[ARM_I.braked] != 0
            for j in range(3):
                counts[j] = float(ji[JOINT_I.sample_counts, j])
            servo = jf[JOINT_F.servo : JOINT_F.servo + SERVO.size]
            # What the real driver does per tick: JointServo.hold / set_target, then update.
            if braked:
                for j in range(3):
                    servo[SERVO.target_deg, j] = counts[j]
            elif ai[ARM_I.has_target] != 0:
                servo_set_target(table, jf[JOINT_F.target_q], servo)
            slot = (head + ai[ARM_I.queue_len]) % cap
            qt[slot] = t_ev + af[ARM_F.command_lat]
            cmd = qc[slot]
            servo_update(
                af[ARM_F.gains : ARM_F.gains + GAINS.size], servo, counts, t_meas, af[ARM_F.prev_t],
                ai[ARM_I.has_prev] != 0, cmd,
            )  # fmt: skip
            af[ARM_F.prev_t] = t_meas
            ai[ARM_I.has_prev] = 1
            if braked:
                # NxtArm sends brake commands whatever the law said.
                for j in range(3):
                    cmd[j, COMMAND.power] = 0
                    cmd[j, COMMAND.brake] = 1
                    cmd[j, COMMAND.regulated] = 1
            ai[ARM_I.queue_len] += 1
            # Schedule the next tick and its sample.
            t_tick = af[ARM_F.t0] + ai[ARM_I.tick] / af[ARM_F.cycle_hz]
            af[ARM_F.t_sample] = t_tick - af[ARM_F.measure_lat]
            af[ARM_F.t_tick] = t_tick
            ai[ARM_I.sample_pending] = 1
            ai[ARM_I.tick] += 1
        else:
            for j in range(3):
                port = ji[JOINT_I.port, j]
                # drivers.sim.arm.command_to_state, then NxtMotorModel.set_output_state.
                if qc[head, j, COMMAND.brake] != 0:
                    mi[port, MOTOR_I.power] = 0
                    mi[port, MOTOR_I.mode] = MODE_ON | MODE_BRAKE | MODE_REGULATED
                else:
                    mi[port, MOTOR_I.power] = qc[head, j, COMMAND.power]
                    if qc[head, j, COMMAND.regulated] != 0:
                        mi[port, MOTOR_I.mode] = MODE_ON | MODE_REGULATED
                    else:
                        mi[port, MOTOR_I.mode] = MODE_ON
                mi[port, MOTOR_I.reg] = REG_SPEED
                mi[port, MOTOR_I.turn] = 0
                mi[port, MOTOR_I.run] = RUN_RUNNING
                mi[port, MOTOR_I.limit] = 0
                mf[port, MOTOR_F.move_start] = mf[port, MOTOR_F.angle]
                mf[port, MOTOR_F.ramp_elapsed] = 0.0
            ai[ARM_I.queue_head] = (head + 1) % cap
            ai[ARM_I.queue_len] -= 1
    if now_s > t_model_s:
        dt = now_s - t_model_s
        advance_motors(mf, mi, mp, dt)
        t_model_s += dt
    return t_model_s, ARM_OK


advance_arm = compile_kernel(advance_arm)

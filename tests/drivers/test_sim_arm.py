"""The in-process simulated arm: servo convergence, hold, latency, limits, determinism."""

from __future__ import annotations

import heapq
import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers.base import ArmDevice
from drivers.nxt import servo_kernels as sk
from drivers.nxt.motor_map import MotorMap
from drivers.nxt.servo import (
    BLUETOOTH,
    USB,
    CountsError,
    JointServo,
    LinkProfile,
    MotorCommand,
    ServoGains,
    TargetError,
)
from drivers.sim import motor_kernels as mk
from drivers.sim.arm import SimArm, command_to_state
from drivers.sim.motors import MotorParams, NxtMotorModel

TARGET = np.array([0.5, 0.8, -1.0])


def run_to(arm: SimArm, target: np.ndarray, t_end: float, dt: float = 0.01) -> list[np.ndarray]:
    """Command ``target`` from t=0 and record the true joint error every ``dt`` until t_end."""
    errors = []
    arm.set_target(target, 0.0)
    for k in range(1, round(t_end / dt) + 1):
        arm.read(k * dt)
        errors.append(arm.true_q_rad - target)
    return errors


@pytest.mark.parametrize(
    ("link", "settle_s", "tol_rad"),
    [("usb", 1.0, 0.01), ("bluetooth", 2.5, 0.02)],
)
def test_converges_within_tolerance_and_holds(link: str, settle_s: float, tol_rad: float) -> None:
    arm = SimArm(MotorMap.default(), link)
    arm.open()
    errors = np.array(run_to(arm, TARGET, settle_s + 2.0))
    after = errors[round(settle_s / 0.01) - 1 :]
    assert np.max(np.abs(after)) < tol_rad, np.max(np.abs(after), axis=0)
    # Before settling it really was moving (the test could fail).
    assert np.max(np.abs(errors[0])) > 0.4
    assert arm.read(settle_s + 2.0).q_rad == pytest.approx(TARGET, abs=tol_rad)


def test_read_returns_angles_one_latency_old() -> None:
    link = LinkProfile("usb", cycle_hz=50.0, command_latency_s=0.01, measure_latency_s=0.03)
    arm = SimArm(MotorMap.default(), link)
    arm.open()
    arm.set_target(TARGET, 0.0)
    for k in range(1, 40):
        now = k * 0.0125
        r = arm.read(now)
        # Measured one latency before the last tick the host has seen.
        last_tick = np.floor(now * 50.0 + 1e-9) / 50.0
        assert r.t_s == pytest.approx(last_tick - 0.03, abs=1e-9)
    # While moving, the reading lags the truth.
    assert np.all(np.abs(r.q_rad - TARGET) > np.abs(arm.true_q_rad - TARGET))


def test_fresh_only_after_a_new_measurement() -> None:
    arm = SimArm(MotorMap.default())
    arm.open()
    assert arm.read(0.0).fresh
    assert not arm.read(0.0).fresh
    assert not arm.read(0.005).fresh  # no tick between 0 and 5 ms at 50 Hz
    assert arm.read(0.021).fresh


def test_targets_beyond_the_limits_stop_inside_them() -> None:
    mm = MotorMap.default()
    arm = SimArm(mm)
    arm.open()
    run_to(arm, np.array([5.0, 5.0, -5.0]), 3.0)
    q = arm.true_q_rad
    # Inside the stops (the servo never pushes against them) but close: within the
    # one-motor-degree margin, the 1.5-degree dead zone and one count of quantisation.
    assert np.all(q < mm.upper_rad) and np.all(q > mm.lower_rad)
    limit = np.array([mm.upper_rad[0], mm.upper_rad[1], mm.lower_rad[2]])
    gears = np.array([j.gear_ratio for j in mm.joints])
    assert np.all(np.abs(q - limit) <= np.radians(3.5 / gears))


def test_brake_holds_where_the_arm_is() -> None:
    arm = SimArm(MotorMap.default())
    arm.open()
    arm.set_target(TARGET, 0.0)
    arm.read(0.15)
    arm.brake()
    arm.read(0.4)
    held = arm.true_q_rad
    assert np.all(np.abs(held - TARGET) > 0.05)  # stopped short of the target
    arm.read(2.0)
    np.testing.assert_allclose(arm.true_q_rad, held, atol=0.01)


def test_deterministic() -> None:
    a = np.array(run_to(SimArm(MotorMap.default(), "bluetooth"), TARGET, 1.0))
    b = np.array(run_to(SimArm(MotorMap.default(), "bluetooth"), TARGET, 1.0))
    assert np.array_equal(a, b)


def test_bad_targets_are_refused_and_change_nothing() -> None:
    arm = SimArm(MotorMap.default())
    arm.open()
    arm.set_target(TARGET, 0.0)
    for bad in (np.zeros(2), np.array([0.0, np.nan, 0.0]), "abc"):
        with pytest.raises(TargetError, match="q_rad"):
            arm.set_target(bad, 0.5)  # type: ignore[arg-type]
    arm.read(2.0)
    np.testing.assert_allclose(arm.true_q_rad, TARGET, atol=0.01)


def test_time_never_runs_backwards() -> None:
    arm = SimArm(MotorMap.default())
    arm.open()
    arm.set_target(TARGET, 0.0)
    arm.read(0.5)
    q = arm.true_q_rad
    arm.read(0.2)
    np.testing.assert_array_equal(arm.true_q_rad, q)


def test_is_an_arm_device_and_link_profiles() -> None:
    assert isinstance(SimArm(MotorMap.default()), ArmDevice)
    assert USB.cycle_hz == 50.0 and BLUETOOTH.cycle_hz < 15.0
    assert BLUETOOTH.command_latency_s + BLUETOOTH.measure_latency_s >= 0.06
    with pytest.raises(ValueError, match="cycle_hz"):
        LinkProfile("usb", 0.0, 0.01, 0.01)


def test_servo_law_signs_and_dead_zone() -> None:
    servo = JointServo(MotorMap.default(), ServoGains(kp_power_per_deg=0.5))
    servo.hold([0.0, 0.0, 0.0])
    cmds = servo.update([-40.0, 40.0, 1.0], 0.0)
    assert cmds[0].power == 20 and cmds[1].power == -20 and not cmds[0].brake
    assert cmds[2].brake and cmds[2].power == 0  # within the dead zone and still
    big = servo.update([-1000.0, 1000.0, 0.0], 0.02)
    assert big[0].power == 100 and big[1].power == -100  # clamped


class _PythonServo:
    """JointServo's law as it was written before it was compiled: the oracle for both users.

    JointServo and SimArm now run the one compiled copy in drivers.sim.motor_kernels, so
    comparing them with each other could not catch a change to that copy; this
    is the arithmetic it replaced (bit-identical to it when it was replaced).
    """

    def __init__(self, motor_map: MotorMap, gains: ServoGains | None = None) -> None:
        self.motor_map = motor_map
        self.gains = gains or ServoGains()
        self.target_deg = np.zeros(3)
        self.prev_counts: np.ndarray | None = None
        self.prev_t_s = 0.0
        self.speed_dps = np.zeros(3)

    def set_target(self, q_rad: np.ndarray) -> None:
        margin = np.array([math.radians(1.0 / j.gear_ratio) for j in self.motor_map.joints])
        q = np.clip(q_rad, self.motor_map.lower_rad + margin, self.motor_map.upper_rad - margin)
        self.target_deg = self.motor_map.joint_to_motor_deg(q)

    def hold(self, counts: Sequence[float]) -> None:
        self.target_deg = np.asarray(counts, dtype=np.float64).copy()

    def update(self, counts: Sequence[float], t_s: float) -> list[MotorCommand]:
        g = self.gains
        c = np.asarray(counts, dtype=np.float64)
        if self.prev_counts is not None and t_s > self.prev_t_s:
            raw = (c - self.prev_counts) / (t_s - self.prev_t_s)
            a = g.velocity_smoothing
            self.speed_dps = a * raw + (1.0 - a) * self.speed_dps
        self.prev_counts = c
        self.prev_t_s = t_s
        out: list[MotorCommand] = []
        for err, speed in zip(self.target_deg - c, self.speed_dps, strict=True):
            if abs(err) <= g.dead_zone_deg and abs(speed) < g.hold_speed_dps:
                out.append(MotorCommand(0, True, g.regulated))
                continue
            u = g.kp_power_per_deg * err - g.kd_power_per_dps * speed
            if not g.regulated:
                u += math.copysign(g.friction_power, err)
            u = max(-g.max_power, min(g.max_power, u))
            out.append(MotorCommand(round(u), False, g.regulated))
        return out


_GAINS = [
    ServoGains(),
    ServoGains.for_link("bluetooth"),
    ServoGains(kp_power_per_deg=0.4, friction_power=8.0, regulated=False),
    # No dead zone, integer errors: every odd error is a rounding tie (half to even).
    ServoGains(kp_power_per_deg=0.5, kd_power_per_dps=0.0, dead_zone_deg=0.0, hold_speed_dps=0.0),
    ServoGains(
        kp_power_per_deg=0.25,
        dead_zone_deg=2.0,
        max_power=60,
        friction_power=3.0,
        regulated=False,
        velocity_smoothing=1.0,
    ),
]

_STEP = st.tuples(
    st.sampled_from(["update", "update", "update", "set_target", "hold"]),
    st.lists(st.integers(-400, 400), min_size=3, max_size=3),
    st.sampled_from([0.0, 1e-6, 0.013, 0.02, 0.0833, -0.01]),
    st.lists(st.floats(-3.0, 3.0), min_size=3, max_size=3),
    st.booleans(),
)


@given(gains_index=st.integers(0, len(_GAINS) - 1), steps=st.lists(_STEP, max_size=40))
def test_joint_servo_is_its_python_form_bit_for_bit(
    gains_index: int, steps: list[tuple[str, list[int], float, list[float], bool]]
) -> None:
    mm = MotorMap.default()
    g = _GAINS[gains_index]
    servo, ref = JointServo(mm, g), _PythonServo(mm, g)
    t = 0.0
    for op, counts_i, dt, q, fractional in steps:
        # Counts near the target, so the dead zone, ties and the unclamped range all occur.
        counts = [
            ref.target_deg[j].round() + counts_i[j] / (7.0 if fractional else 8.0) for j in range(3)
        ]
        if op == "set_target":
            servo.set_target(np.array(q))
            ref.set_target(np.array(q))
        elif op == "hold":
            servo.hold(counts)
            ref.hold(counts)
        else:
            t += dt
            got, want = servo.update(counts, t), ref.update(counts, t)
            assert got == want
            for c in got:
                assert type(c.power) is int and type(c.brake) is bool
        assert servo.target_deg.tobytes() == ref.target_deg.tobytes()
        assert servo.speed_dps.tobytes() == ref.speed_dps.tobytes()


def test_compiled_servo_is_its_python_form_exactly() -> None:
    rng = np.random.default_rng(3)
    joints = np.array(
        [[16.0, 2.0, 2.0], [1.0, -1.0, 1.0], [0.0, 0.5, -0.5], [-2.0, -0.5, -2.0], [2, 1.5, 0.5]]
    )
    gains = ServoGains(friction_power=5.0, hold_speed_dps=5000.0, regulated=False).as_array()
    fast_s, slow_s = np.zeros((sk.SERVO.size, 3)), np.zeros((sk.SERVO.size, 3))
    fast_c, slow_c = (
        np.zeros((3, sk.COMMAND.size), np.int64),
        np.zeros((3, sk.COMMAND.size), np.int64),
    )
    py_update = sk.servo_update.py_func  # type: ignore[attr-defined]
    py_target = sk.servo_set_target.py_func  # type: ignore[attr-defined]
    braked = 0
    for k in range(300):
        q = rng.uniform(-3.0, 3.0, 3)
        sk.servo_set_target(joints, q, fast_s)
        py_target(joints, q, slow_s)
        counts = np.round(fast_s[sk.SERVO.target_deg]) + rng.integers(-200, 201, 3) / 4.0
        sk.servo_update(gains, fast_s, counts, k * 0.02, (k - 1) * 0.02, k > 0, fast_c)
        py_update(gains, slow_s, counts, k * 0.02, (k - 1) * 0.02, k > 0, slow_c)
        assert fast_s.tobytes() == slow_s.tobytes() and np.array_equal(fast_c, slow_c)
        braked += int(fast_c[:, sk.COMMAND.brake].sum())
    assert braked > 0  # the dead zone was reached too


def test_servo_rounds_half_to_even_and_compensates_friction() -> None:
    mm = MotorMap.default()
    tie = JointServo(mm, _GAINS[3])
    tie.hold([0.0, 0.0, 0.0])
    # Errors 1, 3, -5 degrees at 0.5 %/degree: 0.5 -> 0, 1.5 -> 2, -2.5 -> -2.
    assert [c.power for c in tie.update([-1.0, -3.0, 5.0], 0.0)] == [0, 2, -2]
    fr = JointServo(mm, _GAINS[4])
    fr.hold([0.0, 0.0, 0.0])
    cmds = fr.update([-10.0, 10.0, 2.0], 0.0)
    # 0.25 * 10 + 3 = 5.5 -> 6 (half to even); on the 2-degree dead zone's edge: brake.
    assert [c.power for c in cmds] == [6, -6, 0] and cmds[2].brake
    assert not any(c.regulated for c in cmds)
    assert fr.update([-1000.0, 0.0, 0.0], 1.0)[0].power == 60  # clamped to max_power


def test_bad_counts_are_refused_and_change_nothing() -> None:
    servo = JointServo(MotorMap.default())
    servo.hold([10.0, 0.0, 0.0])
    servo.update([0.0, 0.0, 0.0], 0.0)
    servo.update([5.0, 0.0, 0.0], 0.1)
    before = (servo.target_deg, servo.speed_dps)
    for bad in ([0.0, 0.0], [0.0, math.nan, 0.0], [math.inf, 0.0, 0.0], "abc", [[1.0, 2.0, 3.0]]):
        with pytest.raises(CountsError, match="counts"):
            servo.update(bad, 0.2)  # type: ignore[arg-type]
        with pytest.raises(CountsError, match="counts"):
            servo.hold(bad)  # type: ignore[arg-type]
    assert np.array_equal(servo.target_deg, before[0])
    assert np.array_equal(servo.speed_dps, before[1])
    # And the next good step still uses the last good time and counts.
    ref = _PythonServo(MotorMap.default())
    ref.hold([10.0, 0.0, 0.0])
    ref.update([0.0, 0.0, 0.0], 0.0)
    ref.update([5.0, 0.0, 0.0], 0.1)
    assert servo.update([6.0, 1.0, 0.0], 0.3) == ref.update([6.0, 1.0, 0.0], 0.3)
    assert servo.speed_dps.tobytes() == ref.speed_dps.tobytes()


class _ReferenceArm:
    """The event loop as it was written before the kernel: a heap of events and the old servo."""

    def __init__(self, mm: MotorMap, link: LinkProfile, gains: ServoGains) -> None:
        self.mm, self.link = mm, link
        self.model = NxtMotorModel(mm)
        self.servo = _PythonServo(mm, gains)
        self.events: list[tuple[float, int, int, object]] = []
        self.seq, self.tick = 0, 0
        self.t0: float | None = None
        self.target: np.ndarray | None = None
        self.braked = True
        self.samples: dict[int, tuple[float, list[int]]] = {}
        self.latest: tuple[float, list[int]] = (0.0, [0, 0, 0])
        for j in mm.joints:
            self.model.reset_motor_position(j.port_index, False)
            self.model.reset_motor_position(j.port_index, True)

    def counts(self) -> list[int]:
        return [self.model.get_output_state(j.port_index).tacho_count for j in self.mm.joints]

    def push(self, t: float, kind: int, payload: object) -> None:
        self.seq += 1
        heapq.heappush(self.events, (t, kind, self.seq, payload))

    def schedule(self) -> None:
        assert self.t0 is not None
        t_tick = self.t0 + self.tick / self.link.cycle_hz
        self.push(t_tick - self.link.measure_latency_s, 1, self.tick)
        self.push(t_tick, 2, self.tick)
        self.tick += 1

    def advance_to(self, now: float) -> None:
        if self.t0 is None:
            self.t0 = now
            self.model.t_s = now - self.link.measure_latency_s
            self.schedule()
        if now <= self.model.t_s:
            return
        while self.events and self.events[0][0] <= now:
            t, kind, _, payload = heapq.heappop(self.events)
            if t > self.model.t_s:
                self.model.advance(t - self.model.t_s)
            if kind == 1:
                self.samples[payload] = (t, self.counts())  # type: ignore[index]
            elif kind == 2:
                t_meas, counts = self.samples.pop(payload)  # type: ignore[call-overload]
                self.latest = (t_meas, counts)
                if self.braked:
                    self.servo.hold(counts)
                elif self.target is not None:
                    self.servo.set_target(self.target)
                cmds = self.servo.update(counts, t_meas)
                if self.braked:
                    cmds = [MotorCommand(0, True, True)] * 3
                self.push(t + self.link.command_latency_s, 0, cmds)
                self.schedule()
            else:
                for j, cmd in zip(self.mm.joints, payload, strict=True):  # type: ignore[call-overload]
                    self.model.set_output_state(command_to_state(j.port_index, cmd))
        if now > self.model.t_s:
            self.model.advance(now - self.model.t_s)

    def read(self, now: float) -> tuple[np.ndarray, float]:
        self.advance_to(now)
        return self.mm.motor_deg_to_joint(self.latest[1]), self.latest[0]


def _drive_both(arm: SimArm, other: SimArm | _ReferenceArm, seconds: float) -> int:
    """Drive two arms through the same varied script; assert equal floats; count readings."""
    rng = np.random.default_rng(5)
    mm = arm.motor_map
    arm.open()
    t, q, n = 0.0, TARGET.copy(), 0
    for k in range(round(seconds / 0.02)):
        t += 0.02 if k % 7 else 0.0131
        r = arm.read(t)
        if isinstance(other, _ReferenceArm):
            q_ref, t_ref = other.read(t)
        else:
            r_other = other.read(t)
            q_ref, t_ref = r_other.q_rad, r_other.t_s
            assert r_other.fresh == r.fresh
        assert np.array_equal(r.q_rad, q_ref) and r.t_s == t_ref, (k, r, q_ref, t_ref)
        assert np.array_equal(arm.true_q_rad, other.model.joint_angles_rad())
        n += 1
        if k % 40 == 25:
            arm.brake()
            if isinstance(other, _ReferenceArm):
                other.braked, other.target = True, None
            else:
                other.brake()
            continue
        if k % 5 == 0:
            q = rng.uniform(mm.lower_rad - 0.3, mm.upper_rad + 0.3)  # also beyond the stops
        arm.set_target(q, t)
        if isinstance(other, _ReferenceArm):
            other.advance_to(t)
            other.target, other.braked = q.copy(), False
        else:
            other.set_target(q, t)
    return n


@pytest.mark.parametrize(
    ("link", "gains"),
    [
        (USB, None),
        (BLUETOOTH, None),
        # Command latency over two servo periods (several commands in flight) and a
        # measure latency longer than one, unregulated with friction compensation.
        (
            LinkProfile("usb", cycle_hz=50.0, command_latency_s=0.05, measure_latency_s=0.03),
            ServoGains(kp_power_per_deg=0.4, friction_power=8.0, regulated=False),
        ),
    ],
)
def test_kernel_event_loop_is_the_heap_and_the_python_servo_float_for_float(
    link: LinkProfile, gains: ServoGains | None
) -> None:
    g = gains or ServoGains.for_link(link)
    mm = MotorMap.default()
    arm = SimArm(mm, link, g)
    assert _drive_both(arm, _ReferenceArm(mm, link, g), 2.0) == 100
    assert np.max(np.abs(arm.true_q_rad - mm.home_q_rad)) > 0.3  # it really moved


def test_compiled_arm_kernel_is_its_python_form_exactly(monkeypatch: pytest.MonkeyPatch) -> None:
    fast = SimArm(MotorMap.default(), "bluetooth")
    slow = SimArm(MotorMap.default(), "bluetooth")
    py_kernel: Callable[..., tuple[float, int]] = mk.advance_arm.py_func  # type: ignore[attr-defined]
    compiled: Callable[..., tuple[float, int]] = mk.advance_arm

    def switch(*args: Any) -> tuple[float, int]:
        # The arm under test is the one whose arrays are passed in.
        kernel = py_kernel if args[3] is slow._af else compiled
        return kernel(*args)

    monkeypatch.setattr(mk, "advance_arm", switch)
    # The Python form calls the servo law through the module too: make that Python as well
    # (the compiled kernel was compiled, with the compiled law, when ``fast`` was built).
    monkeypatch.setattr(mk, "servo_update", sk.servo_update.py_func)  # type: ignore[attr-defined]
    monkeypatch.setattr(mk, "servo_set_target", sk.servo_set_target.py_func)  # type: ignore[attr-defined]
    assert _drive_both(fast, slow, 1.0) == 50


def test_motor_constants_changed_mid_run_act_as_if_copied_every_call(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # The arm copies the motor constants into the kernel only when they changed; a run
    # that swaps params and the battery mid-way is the run that copies them every call.
    def run(swap: bool) -> bytes:
        arm = SimArm(MotorMap.default())
        arm.open()
        out = []
        for k in range(1500):
            t = k * 1e-3
            if swap and k == 400:
                arm.model.params = MotorParams(tau_s=0.06, no_load_rpm=120.0)
            if swap and k == 900:
                arm.model.battery_mv = 6500
            arm.set_target(TARGET * min(1.0, t), t)
            r = arm.read(t)
            out.append(np.concatenate([r.q_rad, [r.t_s, r.fresh], arm.true_q_rad]))
        return np.array(out).tobytes()

    lazy, lazy_fixed = run(True), run(False)
    monkeypatch.setattr(NxtMotorModel, "refresh_params", NxtMotorModel.sync_params)
    assert run(True) == lazy
    assert lazy != lazy_fixed  # the swaps did change the run


def test_calls_between_link_events_are_the_kernel_run_bit_for_bit(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # Between the link's events the arm only holds back the motors' advance; a run that
    # looks at the model at odd moments, brakes, closes and reopens, and swaps the motor
    # constants is the run that calls the kernel every time.
    rng = np.random.default_rng(11)
    gaps = rng.choice(
        [1e-3, 1e-3, 0.3e-3, 2.1e-3, 0.0, 0.05], size=4000, p=[0.6, 0.1, 0.1, 0.1, 0.05, 0.05]
    )

    def run() -> bytes:
        arm = SimArm(MotorMap.default(), "bluetooth")
        arm.open()
        out = []
        t = 0.0
        for k, gap in enumerate(gaps):
            t += float(gap)
            if k % 3:
                arm.set_target(TARGET * math.sin(0.002 * k), t)
            r = arm.read(t)
            out.append(np.concatenate([r.q_rad, [r.t_s, r.fresh, arm.model.t_s]]))
            if k % 37 == 0:
                out.append(arm.true_q_rad)
            if k % 53 == 0:
                s = arm.model.get_output_state(1)
                out.append(np.array([s.tacho_count, s.block_tacho_count, s.state.power]))
            if k % 89 == 0:
                out.append(np.array([arm.model.motor_speed_dps(2), arm.model.motor_angle_deg(0)]))
            if k == 1200:
                arm.brake()
            if k in (1700, 1703, 1708, 1714, 1721):  # some with motor advances held back
                arm.model.params = MotorParams(
                    tau_s=0.03 + 0.004 * (k % 7), no_load_rpm=150 + k % 9
                )
            if k == 2100:
                arm.close()
                arm.open()
            if k == 2600:
                arm.model.battery_mv = 7000
        out.append(arm.true_q_rad)
        return np.concatenate(out).tobytes()

    calls = []
    real = mk.advance_arm

    def counted(*args: Any) -> tuple[float, int]:
        calls.append(args[-1])
        return real(*args)

    monkeypatch.setattr(mk, "advance_arm", counted)
    lazy = run()
    lazy_calls = len(calls)
    monkeypatch.setattr(SimArm, "_next_event", lambda self: -math.inf)  # the kernel every call
    assert run() == lazy
    assert lazy_calls < 0.2 * (len(calls) - lazy_calls)  # it did skip most kernel calls

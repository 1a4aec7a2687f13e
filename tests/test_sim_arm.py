"""The in-process simulated arm: servo convergence, hold, latency, limits, determinism."""

from __future__ import annotations

import heapq
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from drivers import nxt_kernels as nk
from drivers.base import ArmDevice
from drivers.nxt_arm import (
    BLUETOOTH,
    USB,
    JointServo,
    LinkProfile,
    MotorCommand,
    ServoGains,
    TargetError,
)
from drivers.nxt_model import MotorMap, NxtMotorModel
from drivers.sim_arm import SimArm, command_to_state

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


class _ReferenceArm:
    """The event loop as it was written before the kernel: a heap of events and JointServo."""

    def __init__(self, mm: MotorMap, link: LinkProfile, gains: ServoGains) -> None:
        self.mm, self.link = mm, link
        self.model = NxtMotorModel(mm)
        self.servo = JointServo(mm, gains)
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
def test_kernel_event_loop_is_the_heap_and_joint_servo_float_for_float(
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
    py_kernel: Callable[..., tuple[float, int]] = nk.advance_arm.py_func  # type: ignore[attr-defined]
    compiled: Callable[..., tuple[float, int]] = nk.advance_arm

    def switch(*args: Any) -> tuple[float, int]:
        # The arm under test is the one whose arrays are passed in.
        kernel = py_kernel if args[3] is slow._af else compiled
        return kernel(*args)

    monkeypatch.setattr(nk, "advance_arm", switch)
    assert _drive_both(fast, slow, 1.0) == 50

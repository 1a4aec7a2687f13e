"""The in-process simulated arm: servo convergence, hold, latency, limits, determinism."""

from __future__ import annotations

import numpy as np
import pytest

from drivers.base import ArmDevice
from drivers.nxt_arm import BLUETOOTH, USB, JointServo, LinkProfile, ServoGains, TargetError
from drivers.nxt_model import MotorMap
from drivers.sim_arm import SimArm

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

"""The headless multi-rate runner and the wall-clock deadline loop."""

from __future__ import annotations

import numpy as np

from app.assemble import Settings, assemble, motor_map_for, sim_devices
from app.runner import HeadlessRunner
from core.kinematics import ArmGeometry, inverse
from drivers.sim_arm import SimArm
from drivers.sim_falcon import ScriptedHand


def test_sim_arm_converges_to_the_commanded_target() -> None:
    arm = ArmGeometry.default()
    dev = SimArm(motor_map_for(arm), "usb")
    dev.open()
    target = inverse(arm, np.array([0.26, 0.06, 0.05])).q_rad
    dev.set_target(target, 0.0)
    for k in range(1, 151):
        dev.read(k * 0.01)
    np.testing.assert_allclose(dev.true_q_rad, target, atol=0.01)
    assert np.max(np.abs(arm.q_home - target)) > 0.3  # it really had to move


def test_headless_runner_is_multi_rate_and_arm_follows_the_device() -> None:
    asm = assemble(Settings(scene="empty"))
    falcon, arm_dev = sim_devices(asm)
    goal = np.array([0.01, 0.0, 0.12])
    falcon.attach_operator(ScriptedHand(lambda _t: goal))
    runner = HeadlessRunner(asm.controller, asm.source("dynamic"), falcon, arm_dev)
    arm_times: list[float] = []
    summary = runner.run(2.0, on_arm=lambda t, _r: arm_times.append(t))
    assert summary.ticks == 2000
    assert summary.arm_ticks == 100  # USB link: 50 Hz
    np.testing.assert_allclose(np.diff(arm_times), 0.02, atol=1e-9)
    target_q = inverse(asm.arm, asm.mapping.to_base(goal)).q_rad
    np.testing.assert_allclose(arm_dev.true_q_rad, target_q, atol=0.02)

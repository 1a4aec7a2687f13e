"""The NXT motor model: speed dynamics, battery, regulation, brake/coast, tachos, gears, stops."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers.nxt_model import (
    JointDrive,
    MotorMap,
    MotorMapError,
    MotorParams,
    NxtMotorModel,
    _Motor,
)
from drivers.nxt_protocol import (
    MODE_BRAKE,
    MODE_ON,
    MODE_REGULATED,
    REG_IDLE,
    REG_SPEED,
    RUN_IDLE,
    RUN_RAMP_UP,
    RUN_RUNNING,
    OutputState,
    ProtocolError,
    Status,
)

FULL_DPS = 170.0 * 6.0  # 170 rpm at 9 V, motor degrees per second


def run_state(
    port: int, power: int, mode: int = MODE_ON | MODE_BRAKE, limit: int = 0
) -> OutputState:
    reg = REG_SPEED if mode & MODE_REGULATED else REG_IDLE
    return OutputState(port, power, mode, reg, 0, RUN_RUNNING, limit)


def free_map() -> MotorMap:
    """Wide limits so the stops stay out of the way."""
    wide = (-100.0, 100.0)
    return MotorMap(
        (JointDrive("A", 5.0, 1, wide, 0.0), JointDrive("B", 5.0, -1, wide, 0.0),
         JointDrive("C", 3.0, 1, wide, 0.0))
    )  # fmt: skip


def test_power_step_reaches_no_load_speed_with_the_time_constant() -> None:
    model = NxtMotorModel(free_map())
    tau = model.params.tau_s
    model.set_output_state(run_state(0, 100))
    model.advance(tau)
    assert model.motor_speed_dps(0) == pytest.approx(FULL_DPS * (1 - math.exp(-1)), rel=1e-3)
    model.advance(9 * tau)
    assert model.motor_speed_dps(0) == pytest.approx(FULL_DPS, rel=1e-3)
    # Position is the integral of the first-order response.
    t = 10 * tau
    expected = FULL_DPS * (t - tau * (1 - math.exp(-t / tau)))
    assert model.motor_angle_deg(0) == pytest.approx(expected, rel=1e-6)


def test_unregulated_speed_scales_with_battery_and_regulated_does_not() -> None:
    speeds = {}
    for mv in (9000, 7200):
        for regulated in (False, True):
            model = NxtMotorModel(free_map(), battery_mv=mv)
            mode = MODE_ON | MODE_BRAKE | (MODE_REGULATED if regulated else 0)
            model.set_output_state(run_state(0, 50, mode))
            model.advance(0.5)
            speeds[mv, regulated] = model.motor_speed_dps(0)
    assert speeds[7200, False] / speeds[9000, False] == pytest.approx(0.8, rel=1e-3)
    assert speeds[9000, True] == pytest.approx(0.5 * FULL_DPS, rel=1e-3)
    assert speeds[7200, True] == pytest.approx(speeds[9000, True], rel=1e-3)


def test_friction_dead_band_holds_the_motor_at_low_power() -> None:
    model = NxtMotorModel(free_map())
    model.set_output_state(run_state(0, 5))
    model.advance(0.5)
    assert model.motor_angle_deg(0) == 0.0
    model.set_output_state(run_state(0, 5, MODE_ON | MODE_REGULATED))
    model.advance(0.5)
    assert model.motor_angle_deg(0) > 10.0  # the firmware's regulation overcomes friction


def test_brake_stops_much_sooner_than_coast() -> None:
    travel = {}
    for mode in (MODE_ON | MODE_BRAKE, MODE_ON):
        model = NxtMotorModel(free_map())
        model.set_output_state(run_state(0, 100, mode))
        model.advance(0.3)
        start = model.motor_angle_deg(0)
        model.set_output_state(run_state(0, 0, mode))
        model.advance(1.5)
        travel[mode] = model.motor_angle_deg(0) - start
        assert abs(model.motor_speed_dps(0)) < 5.0
    # Braking: ~τ_brake · ω ≈ 8 degrees; coasting: ~τ_coast · ω ≈ 250 degrees.
    assert travel[MODE_ON | MODE_BRAKE] < 15.0
    assert travel[MODE_ON] > 150.0


def test_tacho_counts_are_whole_degrees_of_the_shaft() -> None:
    model = NxtMotorModel(free_map())
    model.set_output_state(run_state(0, 30))
    for _ in range(40):
        model.advance(0.0037)
        reply = model.get_output_state(0)
        assert isinstance(reply.tacho_count, int)
        assert reply.tacho_count == math.floor(model.motor_angle_deg(0) + 1e-9)
    assert model.get_output_state(0).tacho_count > 20


def test_reset_relative_and_absolute_counters() -> None:
    model = NxtMotorModel(free_map())
    model.set_output_state(run_state(1, 60))
    model.advance(0.2)
    model.reset_motor_position(1, relative=True)
    r = model.get_output_state(1)
    assert r.block_tacho_count == 0 and r.rotation_count == r.tacho_count > 0
    model.advance(0.1)
    model.reset_motor_position(1, relative=False)
    r = model.get_output_state(1)
    assert r.rotation_count == 0 and r.tacho_count == 0 and r.block_tacho_count > 0


def test_tacho_limit_stops_the_move_and_goes_idle() -> None:
    model = NxtMotorModel(free_map())
    model.set_output_state(run_state(2, 40, limit=90))
    model.advance(1.0)
    reply = model.get_output_state(2)
    assert reply.state.run_state == RUN_IDLE and reply.state.power == 0
    # It stops at the limit and brakes (BRAKE bit set): a small overshoot only.
    assert 90 <= reply.tacho_count <= 100
    model.advance(1.0)
    assert model.get_output_state(2).tacho_count == reply.tacho_count


def test_ramp_up_over_the_limit_then_runs_on() -> None:
    model = NxtMotorModel(free_map())
    model.set_output_state(OutputState(0, 80, MODE_ON | MODE_BRAKE, REG_IDLE, 0, RUN_RAMP_UP, 180))
    model.advance(0.05)
    early = model.motor_speed_dps(0)
    model.advance(1.0)
    reply = model.get_output_state(0)
    assert reply.state.run_state == RUN_RUNNING and reply.tacho_count > 180
    assert early < 0.5 * model.motor_speed_dps(0)


def test_gear_ratio_and_direction_map_motor_to_joint() -> None:
    model = NxtMotorModel(free_map())
    model.set_output_state(run_state(0xFF, 60))  # all three ports at once
    model.advance(0.4)
    q = model.joint_angles_rad()
    m = [model.motor_angle_deg(p) for p in range(3)]
    assert q[0] == pytest.approx(math.radians(m[0] / 5.0))
    assert q[1] == pytest.approx(-math.radians(m[1] / 5.0))  # direction -1
    assert q[2] == pytest.approx(math.radians(m[2] / 3.0))
    assert q[1] < 0 < q[0]


@given(
    st.lists(st.floats(-3.0, 3.0), min_size=3, max_size=3),
    st.sampled_from([1, -1]),
    st.floats(0.5, 60.0),
)
def test_joint_motor_round_trip(q: list[float], direction: int, gear: float) -> None:
    wide = (-10.0, 10.0)
    mm = MotorMap(
        (JointDrive("C", gear, direction, wide, 0.3), JointDrive("A", 2.0, 1, wide, -0.2),
         JointDrive("B", 7.0, -direction, wide, 0.0))
    )  # fmt: skip
    motor = mm.joint_to_motor_deg(q)
    assert motor[0] == pytest.approx(direction * gear * math.degrees(q[0] - 0.3), abs=1e-9)
    np.testing.assert_allclose(mm.motor_deg_to_joint(motor), q, atol=1e-12)


def test_hard_stop_holds_the_joint_at_its_limit() -> None:
    mm = MotorMap.default()
    model = NxtMotorModel(mm)
    shoulder = mm.joints[1]  # port B, direction -1: negative power raises the joint
    model.set_output_state(run_state(shoulder.port_index, -100))
    model.advance(3.0)
    assert model.joint_angles_rad()[1] == pytest.approx(shoulder.limits_rad[1], abs=1e-9)
    assert model.motor_speed_dps(shoulder.port_index) == 0.0
    # Reversing leaves the stop at once.
    model.set_output_state(run_state(shoulder.port_index, 100))
    model.advance(0.1)
    assert model.joint_angles_rad()[1] < shoulder.limits_rad[1] - 0.05


def test_bad_commands_name_the_field_and_change_nothing() -> None:
    model = NxtMotorModel(free_map())
    model.set_output_state(run_state(0, 50))
    before = model.get_output_state(0)
    with pytest.raises(ProtocolError, match="port") as bad_port:
        model.set_output_state(run_state(3, 50))
    assert bad_port.value.status == Status.BAD_PORT
    with pytest.raises(ProtocolError, match="power") as bad_power:
        model.set_output_state(run_state(0, 101))
    assert bad_power.value.status == Status.OUT_OF_RANGE
    with pytest.raises(ProtocolError, match="port"):
        model.get_output_state(-1)
    with pytest.raises(ValueError, match="dt_s"):
        model.advance(-0.1)
    assert model.get_output_state(0) == before


def test_motor_map_validation_and_dict_round_trip() -> None:
    mm = MotorMap.default()
    assert MotorMap.from_dict(mm.to_dict()) == mm
    d = mm.to_dict()
    d["joints"]["elbow"]["direction"] = 2
    with pytest.raises(MotorMapError, match=r"joints\.elbow\.direction"):
        MotorMap.from_dict(d)
    d = mm.to_dict()
    del d["joints"]["yaw"]["gear_ratio"]
    with pytest.raises(MotorMapError, match=r"joints\.yaw\.gear_ratio: missing"):
        MotorMap.from_dict(d)
    d = mm.to_dict()
    d["joints"]["shoulder"]["port"] = "A"
    with pytest.raises(MotorMapError, match="distinct"):
        MotorMap.from_dict(d)
    d = mm.to_dict()
    d["joints"]["yaw"]["home_rad"] = 9.0
    with pytest.raises(MotorMapError, match=r"joints\.yaw\.home_rad"):
        MotorMap.from_dict(d)


def test_params_speed_unit() -> None:
    assert MotorParams().no_load_dps == pytest.approx(FULL_DPS)


def _reference_step(model: NxtMotorModel, m: _Motor, h: float) -> None:
    """One motor sub-step written out from _drive and _check_limit (the unfused form)."""
    target, tau, coasting = model._drive(m, h)
    w = m.speed_dps
    if coasting and (target == 0.0 or (w * target >= 0.0 and abs(w) > abs(target))):
        tau = model.params.tau_coast_s
    if w == 0.0 and target == 0.0:
        return
    decay = math.exp(-h / tau)
    m.angle_deg += target * h + (w - target) * tau * (1.0 - decay)
    m.speed_dps = target + (w - target) * decay
    if abs(m.speed_dps) < 1e-6 and target == 0.0:
        m.speed_dps = 0.0
    if m.angle_deg > m.high_deg:
        m.angle_deg = m.high_deg
        m.speed_dps = min(0.0, m.speed_dps)
    elif m.angle_deg < m.low_deg:
        m.angle_deg = m.low_deg
        m.speed_dps = max(0.0, m.speed_dps)
    model._check_limit(m)


@pytest.mark.parametrize(
    ("mode", "power", "run", "limit"),
    [
        (MODE_ON | MODE_REGULATED, 60, RUN_RUNNING, 0),
        (MODE_ON | MODE_BRAKE | MODE_REGULATED, 0, RUN_RUNNING, 0),
        (MODE_ON, -40, RUN_RUNNING, 0),
        (MODE_ON, 4, RUN_RUNNING, 0),
        (MODE_ON | MODE_BRAKE, 80, RUN_RUNNING, 90),
        (MODE_ON | MODE_REGULATED, 70, RUN_RAMP_UP, 0),
        (MODE_ON | MODE_REGULATED, 70, RUN_RAMP_UP, 200),
        (0, 0, RUN_IDLE, 0),
    ],
)
def test_fused_motor_step_is_the_unfused_form_exactly(
    mode: int, power: int, run: int, limit: int
) -> None:
    # Two models in the same state: one advanced by advance(), one by the reference.
    fast, ref = NxtMotorModel(free_map()), NxtMotorModel(free_map())
    spin = OutputState(0, 100, MODE_ON, REG_IDLE, 0, RUN_RUNNING, 0)
    state = OutputState(0, power, mode, REG_SPEED, 0, run, limit)
    for model in (fast, ref):
        model.set_output_state(spin)
    for k in range(700):
        if k == 150:
            fast.set_output_state(state)
            ref.set_output_state(state)
        fast.advance(1e-3)
        for m in ref._motors:
            _reference_step(ref, m, 1e-3)
        ref.t_s += 1e-3
    for a, b in zip(fast._motors, ref._motors, strict=True):
        assert (a.angle_deg, a.speed_dps, a.state) == (b.angle_deg, b.speed_dps, b.state)
    assert fast.motor_speed_dps(0) != 0.0 or power == 0 or run == RUN_IDLE or limit > 0

"""The NXT motor model: speed dynamics, battery, regulation, brake/coast, tachos, gears, stops."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers.nxt.motor_map import JointDrive, MotorMap, MotorMapError
from drivers.nxt.protocol import (
    MODE_BRAKE,
    MODE_ON,
    MODE_REGULATED,
    REG_IDLE,
    REG_SPEED,
    RUN_IDLE,
    RUN_RAMP_DOWN,
    RUN_RAMP_UP,
    RUN_RUNNING,
    OutputState,
    ProtocolError,
    Status,
)
from drivers.sim import motor_kernels as nk
from drivers.sim.motors import MotorParams, NxtMotorModel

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


@pytest.mark.parametrize(
    ("mode", "power", "run", "limit", "changed"),
    [
        (MODE_ON | MODE_REGULATED, 60, RUN_RUNNING, 0, 0),
        (MODE_ON | MODE_BRAKE | MODE_REGULATED, 0, RUN_RUNNING, 0, 0),
        (MODE_ON, -40, RUN_RUNNING, 0, 0),
        (MODE_ON, 4, RUN_RUNNING, 0, 0),
        # Ports B and C sit at their hard stops, so only A covers a limited move.
        (MODE_ON | MODE_BRAKE, 80, RUN_RUNNING, 90, 0b001),
        (MODE_ON | MODE_REGULATED, 70, RUN_RAMP_UP, 0, 0b111),
        (MODE_ON | MODE_REGULATED, 70, RUN_RAMP_UP, 200, 0b001),
        (MODE_ON | MODE_BRAKE, -70, RUN_RAMP_DOWN, 0, 0b111),
        (MODE_ON, 90, RUN_RAMP_DOWN, 120, 0b001),
        (0, 0, RUN_IDLE, 0, 0),
    ],
)
def test_compiled_motor_kernel_is_its_python_form_exactly(
    mode: int, power: int, run: int, limit: int, changed: int
) -> None:
    # The same arrays advanced by the machine code and by the Python it was compiled from,
    # through partial sub-steps, the hard stop (default map) and the run-state changes.
    model = NxtMotorModel(MotorMap.default(), battery_mv=7700)
    model.set_output_state(OutputState(0xFF, 100, MODE_ON, REG_IDLE, 0, RUN_RUNNING, 0))
    model.advance(0.15)
    model.set_output_state(OutputState(0xFF, power, mode, REG_SPEED, 0, run, limit))
    mf, mi, mp = model.kernel_arrays()
    fast = (mf.copy(), mi.copy())
    slow = (mf.copy(), mi.copy())
    py_kernel = nk.advance_motors.py_func  # type: ignore[attr-defined]
    masks_fast, masks_slow = 0, 0
    for dt in (0.0, 0.0004, 0.001, 0.0123, 0.02, 0.3, 0.25, 1.5):
        masks_fast |= nk.advance_motors(fast[0], fast[1], mp, dt)
        masks_slow |= py_kernel(slow[0], slow[1], mp, dt)
    assert masks_fast == masks_slow == changed
    np.testing.assert_array_equal(fast[0], slow[0])
    np.testing.assert_array_equal(fast[1], slow[1])
    # It really moved (the comparison could fail).
    assert not np.array_equal(fast[0][:, nk.MOTOR_F.angle], mf[:, nk.MOTOR_F.angle])


def test_state_views_follow_the_physics_and_the_commands() -> None:
    model = NxtMotorModel(free_map())
    ramp = OutputState(1, -60, MODE_ON | MODE_BRAKE, REG_IDLE, 7, RUN_RAMP_DOWN, 0)
    model.set_output_state(ramp)
    assert model.get_output_state(1).state == ramp
    model.advance(0.1)
    assert model.get_output_state(1).state == ramp  # still ramping down
    model.advance(0.2)  # past ramp_time_s: the firmware drops power and goes idle
    assert model.get_output_state(1).state == OutputState(
        1, 0, MODE_ON | MODE_BRAKE, REG_IDLE, 7, RUN_IDLE, 0
    )
    assert model.get_output_state(0).state == OutputState(0, 0, 0, REG_IDLE, 0, RUN_IDLE, 0)
    # Views rebuilt from the arrays carry plain ints, as the protocol encoder expects.
    model.states_changed()
    assert all(type(v) is int for v in vars(model.get_output_state(1).state).values())


def test_advance_later_is_advance_once_looked_at() -> None:
    # Intervals held back run, in order, as soon as the model is looked at or changed:
    # the same floats as advancing at once.
    now, later = NxtMotorModel(), NxtMotorModel()
    for m in (now, later):
        m.set_output_state(
            OutputState(0, 60, MODE_ON | MODE_REGULATED, REG_SPEED, 0, RUN_RUNNING, 0)
        )
        m.set_output_state(OutputState(2, -35, MODE_ON, REG_IDLE, 0, RUN_RUNNING, 40))
    dts = [1e-3, 0.7e-3, 2.3e-3, 1e-3] * 40
    for k, dt in enumerate(dts):
        now.advance(dt)
        later.advance_later(dt)
        if k % 17 == 0:
            assert later.get_output_state(2) == now.get_output_state(2)
        if k == 90:
            for m in (now, later):
                m.params = MotorParams(tau_s=0.05)
                m.sync_params()
    assert later.motor_angle_deg(0) == now.motor_angle_deg(0)
    assert later.motor_speed_dps(2) == now.motor_speed_dps(2)
    assert later.joint_angles_rad().tobytes() == now.joint_angles_rad().tobytes()
    assert later.get_output_state(2).state.run_state == RUN_IDLE  # the limit was reached

"""Tests of the simulated Falcon and of the model of the operator holding it."""

from __future__ import annotations

import itertools
import math
from typing import Any

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers.base import DeviceError, HapticDevice, LinkState
from drivers.sim.falcon import (
    FALCON_CENTRE_IN_DEVICE,
    ScriptedHand,
    SimFalcon,
    SimFalconError,
    lissajous,
)
from drivers.sim.person import (
    TELEOPERATOR,
    OperatorModel,
    OperatorModelError,
    OperatorParams,
)

CENTRE = np.array(FALCON_CENTRE_IN_DEVICE)
# A short straight path along +x through the workspace centre, and quick, quiet settings,
# so each trial is a couple of simulated seconds.
PATH_X = np.array([[-0.02, 0.0, 0.125], [0.02, 0.0, 0.125]])
FAST = OperatorParams(cruise_speed_mps=0.04, ramp_time_s=0.5)
QUIET = OperatorParams(cruise_speed_mps=0.04, ramp_time_s=0.5, tremor_rms_m=0.0, drift_rms_m=0.0)


def run_until(
    op: OperatorModel,
    force_n: np.ndarray,
    t_max_s: float,
    *,
    see_tip: bool = True,
    until: str = "done",
) -> tuple[float, np.ndarray]:
    """Step at 1 ms, showing the hand as the tip; return (stop time, (T, 3) positions)."""
    xs = []
    t = 0.0
    dt = 1e-3
    while t < t_max_s:
        tip = op.position_in_device if see_tip else None
        xs.append(op.step(dt, force_n, tip))
        t += dt
        if (until == "done" and op.done) or (until == "intent" and op.intent_finished):
            break
    return t, np.array(xs)


# --- the operator model -----------------------------------------------------------


def test_nominal_duration_is_the_speed_profile() -> None:
    op = OperatorModel(PATH_X, FAST, seed=0)
    # 4 cm at 4 cm/s plus one ramp time (two half-ramps of average speed v/2).
    assert op.nominal_duration_s == pytest.approx(0.04 / 0.04 + 0.5)
    # Minimum-jerk-like: starts and ends at rest, smooth, cruise in between.
    assert op.nominal_speed_mps(0.0) == 0.0
    assert op.nominal_speed_mps(0.01) < 1e-4
    assert op.nominal_speed_mps(0.75) == pytest.approx(0.04)
    assert op.nominal_speed_mps(1.5) == 0.0
    # A path shorter than the two ramps lowers the peak so the ramps just fit.
    short = OperatorModel([[0, 0, 0.125], [0.01, 0, 0.125]], FAST, seed=0)
    assert short.nominal_duration_s == pytest.approx(2 * 0.5)


def test_free_hand_follows_path_and_arrives_on_time() -> None:
    op = OperatorModel(PATH_X, FAST, seed=3)
    t_done, xs = run_until(op, np.zeros(3), 5.0)
    assert op.done
    # The hand lags the intent by the damping time c/k = 50 ms and a few mm of reach.
    assert op.nominal_duration_s <= t_done < op.nominal_duration_s + 0.4
    # Off the line by no more than the aim's drift (2 mm RMS) can take it, corrected.
    lateral = np.hypot(xs[:, 1], xs[:, 2] - 0.125)
    assert lateral.max() < 2 * FAST.drift_rms_m
    assert np.linalg.norm(xs[-1] - PATH_X[-1]) <= FAST.done_tolerance_m
    # Progress is monotone along x, on average (tremor wiggles it by < 1 mm).
    assert np.all(np.diff(xs[::50, 0]) > -5e-4)


def test_follows_a_bent_path() -> None:
    path = np.array([[-0.03, -0.02, 0.125], [0.0, 0.02, 0.125], [0.03, -0.02, 0.13]])
    op = OperatorModel(path, FAST, seed=1)
    _, xs = run_until(op, np.zeros(3), 10.0)
    assert op.done
    # Every sample is within a few mm of the polyline (corners are cut a little).
    seg_a, seg_b = path[:-1], path[1:]
    d = seg_b - seg_a
    u = np.einsum("tsj,sj->ts", xs[:, None, :] - seg_a[None], d) / np.sum(d * d, axis=1)
    near = seg_a[None] + np.clip(u, 0, 1)[..., None] * d[None]
    dist = np.min(np.linalg.norm(xs[:, None, :] - near, axis=2), axis=1)
    assert dist.max() < 4e-3


def test_opposing_force_slows_progress_monotonically() -> None:
    arrivals = []
    progress_at_1s = []
    for f in (0.0, 0.5, 1.0, 2.0):
        op = OperatorModel(PATH_X, QUIET, seed=0)
        force = np.array([-f, 0.0, 0.0])  # against the motion (+x)
        t = 0.0
        while not op.intent_finished:
            op.step(1e-3, force)
            t += 1e-3
            if abs(t - 1.0) < 5e-4:
                progress_at_1s.append(op.progress)
        arrivals.append(t)
    assert all(a < b for a, b in itertools.pairwise(arrivals))
    assert all(a > b for a, b in itertools.pairwise(progress_at_1s))
    # The law: the progress clock runs at 1 / (1 + k F) once the felt force settled.
    k = QUIET.resist_gain_per_n
    for f, t in zip((0.5, 1.0, 2.0), arrivals[1:], strict=True):
        assert t == pytest.approx(1.5 * (1 + k * f), rel=0.03)


def test_force_along_motion_does_not_hurry() -> None:
    op = OperatorModel(PATH_X, QUIET, seed=0)
    t, _ = run_until(op, np.array([1.0, 0.0, 0.0]), 5.0, see_tip=False, until="intent")
    assert t == pytest.approx(op.nominal_duration_s, abs=2e-3)


@pytest.mark.parametrize("f_lat_n", [0.5, 1.0, -2.0])
def test_lateral_force_displaces_hand_by_f_over_k(f_lat_n: float) -> None:
    # Without a view of the tip the person does not correct: the hand is a spring.
    params = OperatorParams(
        cruise_speed_mps=0.04, ramp_time_s=0.5, tremor_rms_m=0.0, drift_rms_m=0.0
    )
    op = OperatorModel([[0.0, 0.0, 0.125]], params, seed=0)  # hold a point
    force = np.array([0.0, f_lat_n, 0.0])
    _, xs = run_until(op, force, 1.0, see_tip=False, until="never")
    expected = f_lat_n / params.hand_stiffness_n_per_m
    assert xs[-200:, 1].mean() == pytest.approx(expected, rel=0.02)
    assert np.abs(xs[-200:, [0, 2]] - [0.0, 0.125]).max() < 1e-9


def test_seen_deviation_is_corrected_after_the_reaction_delay() -> None:
    op = OperatorModel([[0.0, 0.0, 0.125]], QUIET, seed=0)
    force = np.array([0.0, 1.0, 0.0])
    _, xs = run_until(op, force, 4.0, see_tip=True, until="never")
    f_over_k = 1.0 / QUIET.hand_stiffness_n_per_m
    # Before the delay has passed the hand yields as a spring, then the aim is moved.
    assert xs[150, 1] > 0.7 * f_over_k
    assert abs(xs[-1, 1]) < 0.1 * f_over_k


def test_lateral_correction_while_moving_keeps_progress() -> None:
    force = np.array([0.0, 1.0, 0.0])  # a steady sideways push while travelling along +x
    blind = OperatorModel(PATH_X, QUIET, seed=0)
    _, xs_blind = run_until(blind, force, 1.4, see_tip=False, until="never")
    seeing = OperatorModel(PATH_X, QUIET, seed=0)
    _, xs_seeing = run_until(seeing, force, 1.4, see_tip=True, until="never")
    f_over_k = 1.0 / QUIET.hand_stiffness_n_per_m
    assert xs_blind[-1, 1] == pytest.approx(f_over_k, rel=0.05)
    # Seeing the tip stray, the person steers back (an integral correction, gain 2/s).
    assert xs_seeing[-1, 1] < 0.3 * f_over_k
    # Only sideways: progress along the path is the same (same force, same slowing).
    assert seeing.progress == pytest.approx(blind.progress, abs=1e-9)


def test_reaction_delay_line() -> None:
    op = OperatorModel([[0.0, 0.0, 0.125]], QUIET, seed=0)
    far_tip = np.array([0.0, 0.01, 0.125])
    intents = []
    for _ in range(400):
        op.step(1e-3, np.zeros(3), far_tip)
        intents.append(op.intent_in_device[1])
    i_first = int(np.argmax(np.abs(np.array(intents)) > 0))
    # The correction starts once the first sample is reaction_delay_s old.
    assert i_first == pytest.approx(QUIET.reaction_delay_s / 1e-3, abs=2)


def test_tremor_energy_is_in_the_8_to_12_hz_band() -> None:
    params = OperatorParams(drift_rms_m=0.0, tremor_rms_m=2e-4)
    op = OperatorModel([[0.0, 0.0, 0.125]], params, seed=7)
    _, xs = run_until(op, np.zeros(3), 4.5, see_tip=False, until="never")
    x = xs[500:] - xs[500:].mean(axis=0)  # drop the start-up transient
    window = np.hanning(x.shape[0])[:, None]
    power = np.abs(np.fft.rfft(x * window, axis=0)) ** 2
    freq = np.fft.rfftfreq(x.shape[0], d=1e-3)
    in_band = (freq >= 7.5) & (freq <= 12.5)
    assert power[in_band].sum() / power.sum() > 0.95
    # Sub-millimetre, and close to the configured RMS per axis. Over a few seconds the
    # beating of nearby frequencies makes a single axis vary; the mean over axes is close.
    rms = np.sqrt(np.mean(x**2, axis=0))
    assert np.all((rms > 1e-4) & (rms < 3e-4))
    assert np.sqrt(np.mean(x**2)) == pytest.approx(2e-4, rel=0.15)
    assert np.abs(x).max() < 1e-3


def test_operator_is_deterministic_per_seed() -> None:
    def trajectory(seed: int) -> np.ndarray:
        op = OperatorModel(PATH_X, FAST, seed=seed)
        return run_until(op, np.array([0.0, 0.3, -0.2]), 0.8, until="never")[1]

    a, b, c = trajectory(11), trajectory(11), trajectory(12)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)
    assert np.abs(a - c).max() > 1e-5


def test_operator_step_rejects_bad_input_and_keeps_state() -> None:
    op = OperatorModel(PATH_X, FAST, seed=0)
    op.step(1e-3, np.zeros(3))
    before = (op.t_s, op.position_in_device, op.progress)
    with pytest.raises(OperatorModelError, match="force_n"):
        op.step(1e-3, np.array([0.0, math.nan, 0.0]))
    with pytest.raises(OperatorModelError, match="dt_s"):
        op.step(-1e-3, np.zeros(3))
    with pytest.raises(OperatorModelError, match="seen_tip_in_device"):
        op.step(1e-3, np.zeros(3), [0.0, 0.0])
    assert op.t_s == before[0]
    assert np.array_equal(op.position_in_device, before[1])
    assert op.progress == before[2]


def test_params_validation_names_the_field() -> None:
    with pytest.raises(OperatorModelError, match="hand_stiffness_n_per_m"):
        OperatorParams(hand_stiffness_n_per_m=-1.0)
    with pytest.raises(OperatorModelError, match="hand_mass_kg"):
        OperatorParams(hand_mass_kg=1e-4)
    with pytest.raises(OperatorModelError, match="tremor_band_hz"):
        OperatorParams(tremor_band_hz=(12.0, 8.0))
    with pytest.raises(OperatorModelError, match="cruise_speed"):
        OperatorParams.from_dict({"cruise_speed": 0.02})
    with pytest.raises(OperatorModelError, match="reaction_delay_s"):
        OperatorParams.from_dict({"reaction_delay_s": "fast"})
    with pytest.raises(OperatorModelError, match="path_in_device"):
        OperatorModel(np.zeros((3, 2)))
    with pytest.raises(OperatorModelError, match="waypoint 1"):
        OperatorModel([[0, 0, 0.1], [math.inf, 0, 0.1]])
    p = OperatorParams(cruise_speed_mps=0.03, tremor_band_hz=(9.0, 11.0))
    assert OperatorParams.from_dict(p.to_dict()) == p


@given(
    along=st.floats(-8.0, 8.0),
    lateral=st.floats(0.0, 8.0),
    extra=st.floats(0.0, 4.0),
)
def test_slowing_law_is_bounded_and_monotone(along: float, lateral: float, extra: float) -> None:
    op = OperatorModel(PATH_X, FAST, seed=0)  # travel along +x at the start
    rate = op.resist_rate([along, lateral, 0.0])
    assert 0.0 < rate <= 1.0
    # More opposing force, or more sideways force, never speeds the person up.
    assert op.resist_rate([along - extra, lateral, 0.0]) <= rate
    assert op.resist_rate([along, lateral + extra, 0.0]) <= rate
    if lateral == 0.0 and along >= 0.0:
        assert rate == 1.0


# --- the simulated Falcon ------------------------------------------------------------


def open_falcon(hand: object = None, **kwargs: Any) -> SimFalcon:
    dev = SimFalcon(hand, **kwargs)  # type: ignore[arg-type]
    dev.open()
    return dev


def link_state(dev: SimFalcon) -> LinkState:
    return dev.info.state


def test_sim_falcon_is_a_haptic_device() -> None:
    dev = SimFalcon()
    assert isinstance(dev, HapticDevice)
    with pytest.raises(DeviceError, match="open"):
        dev.exchange(np.zeros(3), 0.0)
    dev.open()
    assert link_state(dev) is LinkState.CONNECTED
    reading = dev.exchange(np.zeros(3), 0.0)
    assert np.array_equal(reading.position_m, CENTRE)  # an unheld grip rests
    assert reading.homed and reading.t_s == 0.0
    dev.close()
    dev.close()
    assert link_state(dev) is LinkState.DISCONNECTED
    assert np.array_equal(dev.force_n, np.zeros(3))


def test_force_is_clamped_to_the_device_limit() -> None:
    dev = open_falcon()
    dev.exchange(np.array([20.0, -20.0, 0.0]), 0.0)
    f = dev.force_n
    assert np.linalg.norm(f) == pytest.approx(8.0)
    assert f[0] == pytest.approx(-f[1])  # direction kept
    assert dev.clamped_force_count == 1
    dev.exchange(np.array([1.0, 2.0, 3.0]), 0.001)
    assert np.array_equal(dev.force_n, [1.0, 2.0, 3.0])
    with pytest.raises(SimFalconError, match="max_force_n"):
        SimFalcon(max_force_n=9.5)
    weak = open_falcon(max_force_n=4.0)
    weak.exchange(np.full(3, 9.0), 0.0)
    assert np.allclose(weak.force_n, np.full(3, 4.0 / math.sqrt(3.0)))


def test_nan_force_is_zero_and_counted() -> None:
    op = OperatorModel([[0.0, 0.0, 0.125]], QUIET, seed=0)
    dev = open_falcon(op)
    dev.exchange(np.array([math.nan, 1.0, 0.0]), 0.0)
    assert dev.nan_force_count == 1
    assert np.array_equal(dev.force_n, np.zeros(3))
    r = dev.exchange(np.array([0.0, math.inf, 0.0]), 0.5)
    assert dev.nan_force_count == 2
    assert np.allclose(r.position_m, CENTRE, atol=1e-12)  # the zero force moved nothing


def test_exchange_applies_the_force_that_was_rendered() -> None:
    op = OperatorModel([[0.0, 0.0, 0.125]], QUIET, seed=0)
    dev = open_falcon(op)
    force = np.array([0.0, 0.0, 1.5])
    t = 0.0
    dev.exchange(force, t)
    for _ in range(1500):
        t += 1e-3
        r = dev.exchange(force, t)
    assert r.position_m[2] - 0.125 == pytest.approx(1.5 / QUIET.hand_stiffness_n_per_m, rel=0.02)
    assert dev.sim_time_s == pytest.approx(1.5)


def test_grip_is_clipped_at_the_workspace_limits() -> None:
    # A hand pushed hard into the +x and -y walls stops there, its motion into them absorbed.
    op = OperatorModel([[0.04, -0.04, 0.125]], QUIET, seed=0)
    dev = open_falcon(op)
    push = np.array([8.0, -8.0, 0.0])  # clamped to 8 N overall: ~2.8 cm of spring each way
    t = 0.0
    dev.exchange(push, t)
    for _ in range(500):
        t += 1e-3
        r = dev.exchange(push, t)
    assert np.allclose(r.position_m, [0.05, -0.05, 0.125])
    assert dev.clip_count > 0
    assert op.velocity_in_device[0] <= 0.0 <= op.velocity_in_device[1]
    # A script that leaves the box is held at the box.
    far = ScriptedHand(lambda t: CENTRE + np.array([0.2 * t, -0.2 * t, 0.0]))
    dev = open_falcon(far)
    dev.exchange(np.zeros(3), 0.0)
    r = dev.exchange(np.zeros(3), 1.0)
    assert np.allclose(r.position_m, CENTRE + np.array([0.05, -0.05, 0.0]))
    with pytest.raises(SimFalconError, match="waypoint 1"):
        SimFalcon(OperatorModel([[0, 0, 0.125], [0.2, 0, 0.125]]))


def test_lissajous_demo_stays_in_the_workspace() -> None:
    dev = open_falcon(ScriptedHand(lissajous()))
    xs = np.array([dev.exchange(np.zeros(3), 0.04 * i).position_m for i in range(0, 400)])
    assert np.all(np.abs(xs - CENTRE) <= 0.05)
    assert np.ptp(xs, axis=0).min() > 0.02  # it does move, on every axis
    assert dev.clip_count == 0


def test_sim_falcon_runs_are_deterministic_and_spacing_independent() -> None:
    def run(seed: int, period_s: float) -> np.ndarray:
        op = OperatorModel(PATH_X, FAST, seed=seed)
        dev = open_falcon(op)
        out = []
        for i in range(round(1.0 / period_s) + 1):
            r = dev.exchange(np.zeros(3), i * period_s)
            dev.observe_tip(r.position_m, i * period_s)
            out.append(r.position_m)
        return np.array(out)

    a, b, c = run(5, 1e-3), run(5, 1e-3), run(6, 1e-3)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)
    # With no force the grid of internal steps makes call spacing irrelevant, except
    # for when the tip is shown: a 4 ms view differs by tremor-scale amounts at most.
    d = run(5, 4e-3)
    assert np.abs(a[::4] - d).max() < 5e-4


def test_exchange_validation_leaves_state_unchanged() -> None:
    dev = open_falcon(OperatorModel(PATH_X, FAST, seed=0))
    dev.exchange(np.zeros(3), 1.0)
    dev.exchange(np.zeros(3), 1.1)
    pos = dev.position_in_device
    with pytest.raises(SimFalconError, match="now_s"):
        dev.exchange(np.zeros(3), 1.05)
    with pytest.raises(SimFalconError, match="force_n"):
        dev.exchange(np.zeros(2), 1.2)
    with pytest.raises(SimFalconError, match="tip_in_device"):
        dev.observe_tip([0.0, math.nan, 0.1], 1.2)
    with pytest.raises(SimFalconError, match="mask"):
        dev.set_leds(0x10)
    assert np.array_equal(dev.position_in_device, pos)
    assert dev.sim_time_s == pytest.approx(1.1)


class _GenericScript(ScriptedHand):
    """A scripted hand the Falcon drives through the generic Hand calls (a subclass
    does not take the float path, which is for ScriptedHand itself)."""


def test_scripted_hand_float_path_is_the_generic_hand_path_bit_for_bit() -> None:
    # The demo's path: a script that leaves the box (clipped), forces in and out of the
    # limit (and NaN), calls spaced irregularly, on the same instant, and past max_gap_s.
    def script(t: float) -> np.ndarray:
        return CENTRE + np.array([0.07 * math.sin(3.0 * t), 0.04 * math.cos(5.0 * t), -0.06 * t])

    trajectories = (lissajous(amplitude_m=(0.08, 0.02, 0.06)), script)
    rng = np.random.default_rng(3)
    gaps = rng.choice(
        [1e-3, 1e-3, 0.4e-3, 2.7e-3, 0.0, 0.3], size=3000, p=[0.5, 0.2, 0.1, 0.1, 0.08, 0.02]
    )
    forces = rng.normal(scale=4.0, size=(3000, 3))
    forces[::97, 1] = np.nan
    for trajectory in trajectories:
        fast = open_falcon(ScriptedHand(trajectory), max_gap_s=0.1)
        slow = open_falcon(_GenericScript(trajectory), max_gap_s=0.1)
        assert fast._scripted is not None and slow._scripted is None  # the two paths
        t = 0.0
        for gap, f in zip(gaps, forces, strict=True):
            t += float(gap)
            a, b = fast.exchange(f, t), slow.exchange(f, t)
            assert a.position_m.tobytes() == b.position_m.tobytes()
            assert (a.buttons, a.homed, a.t_s) == (b.buttons, b.homed, b.t_s)
        assert fast.clip_count == slow.clip_count > 100
        assert fast.skipped_s == slow.skipped_s > 0.0
        assert fast.force_n.tobytes() == slow.force_n.tobytes()
        assert fast.position_in_device.tobytes() == slow.position_in_device.tobytes()
        assert fast.hand.t_s == slow.hand.t_s  # type: ignore[union-attr]
        assert (fast.nan_force_count, fast.clamped_force_count) == (
            slow.nan_force_count,
            slow.clamped_force_count,
        )


def test_scripted_hand_float_step_is_step_then_constrain() -> None:
    lo, hi = (-0.01, -0.01, 0.12), (0.01, 0.01, 0.13)
    traj = lissajous(amplitude_m=(0.02, 0.005, 0.01))
    a, b = ScriptedHand(traj), ScriptedHand(traj)
    clips = 0
    for _ in range(2000):
        b.step(1e-3, np.zeros(3))
        clips += b.constrain(lo, hi)
    assert a.step_constrained(2000, 1e-3, lo, hi) == clips > 100
    assert a.position_floats() == tuple(b.position_in_device.tolist())
    assert a.t_s == b.t_s
    # A script that turns non-finite stops at that step, the steps before it kept.
    bad = ScriptedHand(lambda t: CENTRE if t < 0.0025 else np.array([0.0, math.inf, 0.1]))
    with pytest.raises(SimFalconError, match="trajectory"):
        bad.step_constrained(5, 1e-3, lo, hi)
    assert bad.t_s == pytest.approx(2e-3)


def test_a_long_pause_is_skipped_not_simulated() -> None:
    dev = open_falcon(OperatorModel(PATH_X, FAST, seed=0), max_gap_s=0.2)
    dev.exchange(np.zeros(3), 0.0)
    dev.exchange(np.zeros(3), 100.0)
    assert dev.skipped_s == pytest.approx(99.8)
    hand = dev.hand
    assert isinstance(hand, OperatorModel)
    assert hand.t_s == pytest.approx(0.2)
    dev.exchange(np.zeros(3), 100.001)  # and the time base moved on: one more step
    assert hand.t_s == pytest.approx(0.201)


# --- corridor widths: steering law and minimum intervention ---------------------

# A 4 cm path whose free width narrows from 4 cm to 1 cm halfway (a step, over 1 mm).
PATH_STEP = np.array(
    [[-0.02, 0.0, 0.125], [0.0, 0.0, 0.125], [0.001, 0.0, 0.125], [0.02, 0.0, 0.125]]
)
WIDTH_STEP = np.array([0.04, 0.04, 0.01, 0.01])


def test_steering_law_slows_the_intent_where_the_path_is_narrow() -> None:
    p = OperatorParams(cruise_speed_mps=0.02, ramp_time_s=0.2, steering_time_s=1.0)
    op = OperatorModel(PATH_STEP, p, seed=0, width_m=WIDTH_STEP)
    # Wide half: W / tau = 4 cm/s > cruise, so cruise; narrow half: 1 cm/s.
    # Effort length = 2 cm + 1.9 cm * 2 (twice the effort) + the 1 mm taper (~1.3 mm).
    assert op.effort_length_m == pytest.approx(0.02 + 0.019 * 2.0 + 0.0013, abs=3e-4)
    assert op.nominal_duration_s == pytest.approx(op.effort_length_m / 0.02 + 0.2)
    t_wide, t_narrow = 0.5, op.nominal_duration_s - 0.5
    assert op.nominal_speed_mps(t_wide) == pytest.approx(0.02, rel=1e-6)
    assert op.nominal_speed_mps(t_narrow) == pytest.approx(0.01, rel=1e-3)
    plain = OperatorModel(PATH_STEP, p, seed=0)
    assert plain.nominal_duration_s == pytest.approx(0.04 / 0.02 + 0.2)


def _corrected_offset(
    width_m: float, offset_m: float, up: tuple[float, float, float] | None
) -> float:
    """Show a tip held ``offset_m`` off the path along +y for 0.5 s; the aim's shift then."""
    p = OperatorParams(tremor_rms_m=0.0, drift_rms_m=0.0, tolerance_fraction=0.5)
    path = np.array([[0.0, 0.0, 0.125], [0.0, 0.0, 0.085]])
    op = OperatorModel(path, p, seed=0, width_m=[width_m, width_m], up_in_device=up)
    tip = np.array([0.0, offset_m, 0.125])
    for _ in range(500):
        op.step(1e-3, np.zeros(3), tip)
    return float(op._corr[1])


def test_dead_band_leaves_small_errors_alone_and_corrects_the_excess() -> None:
    # Width 2 cm: half-width 1 cm, dead band 5 mm. Sideways (x is horizontal here).
    assert _corrected_offset(0.02, 0.004, up=None) == 0.0
    # Outside the band only the 3 mm excess drives the correction: gain 2/s for the
    # 0.3 s after the 0.2 s reaction delay gives 1.8 mm (the whole 8 mm would give 4.8).
    assert _corrected_offset(0.02, 0.008, up=None) == pytest.approx(-0.0018, rel=0.02)
    # With y as the vertical the same error is a height error: always corrected in full.
    assert _corrected_offset(0.02, 0.004, up=(0.0, 1.0, 0.0)) == pytest.approx(-0.0024, rel=0.02)


def test_widths_are_validated() -> None:
    with pytest.raises(OperatorModelError, match="width_m"):
        OperatorModel(PATH_X, width_m=[0.01])
    with pytest.raises(OperatorModelError, match="width_m: waypoint 1"):
        OperatorModel(PATH_X, width_m=[0.01, 0.0])
    with pytest.raises(OperatorModelError, match="up_in_device"):
        OperatorModel(PATH_X, width_m=[0.01, 0.01], up_in_device=(0.0, 0.0, 0.0))
    with pytest.raises(OperatorModelError, match="tolerance_fraction"):
        OperatorParams(tolerance_fraction=1.0)


def test_precomputed_tremor_is_the_tremor_force() -> None:
    op = OperatorModel(PATH_X, OperatorParams(drift_rms_m=0.0), seed=4)
    block = op._tremor_block(0.5, 1e-3)  # one numpy evaluation of 1024 steps
    assert block.shape == (1024, 3)
    for k in (0, 1, 511, 1023):
        np.testing.assert_allclose(block[k], op.tremor_force_n(0.5 + k * 1e-3), atol=1e-12)


def test_tremor_blocks_are_consumed_in_order_across_refills() -> None:
    # No drift, no view, no force: the hand is the tremor filtered by its mechanics, so
    # it must match the same hand driven by a per-step evaluation of the sinusoids
    # (plain Python here) across two refills of the kernel's 1024-step block.
    p = OperatorParams(drift_rms_m=0.0, tremor_rms_m=2e-4)
    op = OperatorModel([[0.0, 0.0, 0.125]], p, seed=9)
    x, v, t = [0.0, 0.0, 0.125], [0.0, 0.0, 0.0], 0.0
    k_h, c_h, m_h = p.hand_stiffness_n_per_m, p.hand_damping_ns_per_m, p.hand_mass_kg
    for _ in range(2100):
        got = op.step(1e-3, np.zeros(3))
        t += 1e-3
        tr = op.tremor_force_n(t)
        for a in range(3):
            target = 0.125 if a == 2 else 0.0
            v[a] = v[a] + 1e-3 * (k_h * (target - x[a]) - c_h * v[a] + tr[a]) / m_h
            x[a] = x[a] + 1e-3 * v[a]
    np.testing.assert_allclose(got, x, rtol=0.0, atol=1e-12)
    assert np.abs(np.array(x) - [0.0, 0.0, 0.125]).max() > 1e-5  # it did tremble


def test_sim_falcon_matches_the_pre_kernel_model_bit_for_bit() -> None:
    # Pinned from the Python operator model and Falcon before the per-step arithmetic
    # was compiled (drivers/sim/person_kernels.py): TELEOPERATOR (tremor and drift, both
    # refilled), a narrow path with widths and a vertical, the tip shown every 20 ms,
    # irregular call spacing, and a box small enough to clip.
    op = OperatorModel(
        PATH_STEP, TELEOPERATOR, seed=3, width_m=WIDTH_STEP, up_in_device=(0.0, 1.0, 0.0)
    )
    dev = open_falcon(op, centre_in_device=(0.0, 0.012, 0.125), half_extent_m=0.021)
    t = 0.0
    for k in range(3000):
        t += 1e-3 if k % 7 else 2.5e-3
        if k % 20 == 0:
            dev.observe_tip(dev.position_in_device + np.array([0.0, 0.002, -0.001]), t)
        f = np.array([0.5 * np.sin(k * 3e-3), -3.0 if (k // 400) % 2 else 2.0, 0.2])
        r = dev.exchange(f, t)
    assert r.position_m.tolist() == [
        0.015867624853188166,
        -0.009000000000000001,
        0.12212102324855312,
    ]
    assert op.velocity_in_device.tolist() == [0.030623527715573542, 0.0, 0.008386054247993591]
    assert dev.clip_count == 1505
    assert op.progress == 0.7544109603569071
    assert op.t_s == 3.64099999999971


def test_validated_fast_path_is_step_then_constrain_exactly() -> None:
    # The Falcon's hot path must be the same arithmetic as the validated one: a
    # narrow-path, tremor-and-drift operator, a changing tip, forces that push the
    # hand through a small box (so it is clipped), in chunks of varying length.
    def make() -> OperatorModel:
        return OperatorModel(PATH_STEP, seed=7, width_m=WIDTH_STEP, up_in_device=(0.0, 1.0, 0.0))

    slow, fast = make(), make()
    lo, hi = (-0.03, -0.004, 0.12), (0.03, 0.004, 0.13)
    slow_clips = fast_clips = 0
    k = 0
    for chunk in itertools.cycle((1, 3, 20, 7)):
        if k >= 3000:
            break
        f = (0.0, 3.0 if (k // 400) % 2 else -0.5, 0.2)
        tip = (float(slow.position_in_device[0]), 0.002, 0.125 + 1e-6 * (k // 20))
        for _ in range(chunk):
            slow.step(1e-3, np.array(f), np.array(tip))
            slow_clips += slow.constrain(lo, hi)
        fast_clips += fast.step_validated(chunk, 1e-3, f, tip, lo, hi)
        k += chunk
    assert slow_clips > 0
    assert fast_clips == slow_clips
    assert fast.position_vec3 == tuple(slow.position_in_device.tolist())
    assert fast.velocity_in_device.tolist() == slow.velocity_in_device.tolist()
    assert fast.t_s == slow.t_s


def test_operator_step_matches_the_pre_optimisation_model_bit_for_bit() -> None:
    # Pinned from the operator model before its hot path was inlined (same seed, same
    # inputs): the inlining must not change a single bit of the trajectory.
    op = OperatorModel(PATH_STEP, seed=7, width_m=WIDTH_STEP, up_in_device=(0.0, 1.0, 0.0))
    for k in range(4000):
        f = np.array([-0.3, -0.8 if (k // 500) % 2 else 0.4, 0.1])
        tip = op.position_in_device + np.array([0.0, 0.003, -0.001]) if k % 20 == 0 else None
        op.step(1e-3, f, tip)
        op.constrain((-0.03, -0.004, 0.12), (0.03, 0.004, 0.13))
    assert op.position_in_device.tolist() == [0.014660072105779092, -0.004, 0.12563222807783933]
    assert op.velocity_in_device.tolist() == [0.005449297612985969, 0.0, 0.010764924908062419]
    assert op.progress == 0.9272368391934723

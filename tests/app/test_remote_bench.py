"""The remote bench's case runner: both sites over Zenoh on loopback through the emulator,
the simulated person on the corridor, on simulated time in lock step with Zenoh."""

from __future__ import annotations

import numpy as np

from app.bench.remote import _loop_figures, operator_lateness, oscillation, run_case


def test_a_short_case_crosses_zenoh_holds_after_the_outage_and_stays_passive() -> None:
    r = run_case(100.0, 20.0, 5.0, seed=1, task_s=1.0, outage_s=0.4)
    # Every message crossed the real Zenoh sessions (none timed out) ...
    assert r["zenoh_undelivered"] == 0 and r["zenoh_states"] > 100 and r["zenoh_targets"] > 200
    # ... and the targets that the emulated link kept moved the arm.
    assert r["robot_taken"] > 50
    assert r["replica_matched"] > 20  # the delayed states were matched to the replica
    assert r["energy_min_j"] >= -1e-3
    assert r["collisions"] == 0
    # The outage starts after the task: the gate holds within 3 servo periods.
    assert r["hold_after_loss_ms"] is not None
    assert r["hold_after_loss_ms"] <= 3 * r["servo_period_ms"] + 1e-6
    assert r["forces"].shape[1] == 3 and np.isfinite(r["forces"]).all()
    assert r["task_progress"] > 0.0  # the person walked the corridor


def test_oscillation_detector_sees_a_buzz_and_not_a_slow_push() -> None:
    t = np.arange(4000) * 0.001
    slow = np.stack([np.sin(2 * np.pi * 0.5 * t), 0 * t, 0 * t], axis=1)
    buzz = slow + np.stack([0.5 * np.sin(2 * np.pi * 80 * t), 0 * t, 0 * t], axis=1)
    assert not oscillation(slow)
    assert oscillation(buzz)


def test_a_peak_the_undelayed_run_has_too_is_the_hands() -> None:
    t = np.arange(4000) * 0.001
    slow = np.stack([np.sin(2 * np.pi * 0.5 * t), 0 * t, 0 * t], axis=1)
    buzz = slow + np.stack([0.5 * np.sin(2 * np.pi * 80 * t), 0 * t, 0 * t], axis=1)
    assert not oscillation(buzz, ref=buzz)  # the same buzz without the link
    assert oscillation(buzz, ref=slow)  # the link added it


def test_a_replayed_hand_gives_the_undelayed_run_back_and_ignores_the_force() -> None:
    ref = run_case(0.0, 0.0, 0.0, seed=2, task_s=0.6, outage_s=0.3)
    # Replaying a run's own grip positions over the same link is that run, to the bit.
    again = run_case(0.0, 0.0, 0.0, seed=2, task_s=0.6, outage_s=0.3, replay=ref["grips"])
    assert np.array_equal(again["grips"], ref["grips"])
    assert np.array_equal(again["forces"], ref["forces"])
    # Over a delayed link the grip still follows the replay, whatever the force does.
    late = run_case(100.0, 20.0, 5.0, seed=2, task_s=0.6, outage_s=0.3, replay=ref["grips"])
    n = len(ref["grips"])
    assert np.array_equal(late["grips"][:n], ref["grips"])
    assert late["task_progress"] == 0.0  # the person never took the grip


def test_the_lateness_run_drives_the_console_loop_over_zenoh_and_reads_its_figures() -> None:
    # The operator's engine in the console's own loop process, the robot site on the wall
    # clock, two links in one run (the second re-configures both legs). Only that the run
    # works and reads what it says is checked here; its timings are the bench's.
    rows = operator_lateness((0.0, 50.0), 20.0, 5.0, seed=0, run_s=0.6)
    assert len(rows) == 2
    for row in rows:
        assert row["operator_status"] == "running"
        assert row["robot_mode_seen"] == "tracking"
        assert row["operator_lateness_us_p99"] >= 0.0
        assert 0.0 < row["operator_rate_hz"] < 2000.0
        assert 0.0 <= row["operator_late_1ms_pct"] <= 100.0
        assert row["operator_tick_us_p99"] >= row["operator_tick_us_p50"] > 0.0
    assert rows[1]["rtt_ms_seen"] is not None and rows[1]["rtt_ms_seen"] > 20.0


def test_loop_figures_are_read_between_two_snapshots() -> None:
    def snap(t_s: float, ticks: int, late: int) -> dict:
        loop = {
            "ticks": ticks,
            "late_1ms_ticks": late,
            "lateness_us_p99_window": 120.0,
            "step_us_p50": 50.0,
            "step_us_p99": 300.0,
        }
        return {"t_s": t_s, "loop": loop}

    got = _loop_figures(snap(10.0, 5_000, 3), snap(12.0, 6_990, 5))
    assert got["rate_hz"] == 995.0
    assert got["late_1ms_pct"] == 100.0 * 2 / 1_990
    assert got["lateness_us_p99"] == 120.0
    assert (got["tick_us_p50"], got["tick_us_p99"]) == (50.0, 300.0)

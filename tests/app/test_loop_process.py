"""The loop process: start, commands applied at a tick boundary and acknowledged,
refusals from the child itself (bypassing the parent's check) changing nothing,
clean stop; the validators and the settings sources."""

from __future__ import annotations

import copy
import json
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from pydantic import ValidationError

from app.console.loop.engine import (
    PARAM_RANGES,
    CommandError,
    validate_method,
    validate_params,
    validate_rules,
)
from app.console.loop.process import LoopProcess, LoopUnavailableError
from app.console.settings import Settings, SettingsFileError
from core.fuzzy import RuleBase


@pytest.fixture(scope="module")
def loop() -> Iterator[LoopProcess]:
    lp = LoopProcess(Settings(viser=False).loop_options())
    lp.start()
    yield lp
    lp.stop()


def test_loop_runs_and_publishes(loop: LoopProcess) -> None:
    seen = loop.snapshots_seen
    snap = loop.wait_snapshot(seen + 5, timeout_s=2.0)
    assert loop.snapshots_seen > seen
    assert snap["status"] == "running"
    assert snap["scene"] == "corridor"
    assert len(snap["components"]) == 3
    t0 = snap["t_s"]
    time.sleep(0.2)
    assert loop.snapshot()["t_s"] > t0 + 0.1
    assert loop.command("ping") == {"status": "running"}


def test_the_lateness_histogram_counts_every_tick_between_two_reads(loop: LoopProcess) -> None:
    first = loop.command("lateness_histogram")
    time.sleep(0.2)
    second = loop.command("lateness_histogram")
    assert first["bin_us"] == 10.0 and first["size"] == 2001
    for reply in (first, second):
        assert sum(n for _, n in reply["bins"]) == reply["ticks"]
        assert all(0 <= k < reply["size"] and n > 0 for k, n in reply["bins"])
    assert second["ticks"] - first["ticks"] >= 100  # 0.2 s of ticks at 1 kHz, and more
    snap = loop.snapshot()["loop"]
    assert snap["ticks"] >= second["ticks"]


def test_rules_edit_is_acknowledged_and_seen_at_once(loop: LoopProcess) -> None:
    before = loop.snapshot()["rules_version"]
    rb = RuleBase.default().to_dict()
    rb["rules"]["high"]["high"] = "low"
    out = loop.set_rules(rb)
    assert out == rb
    assert loop.rules() == rb
    # The child sends a fresh snapshot before its ack: no stale read after an edit.
    assert loop.snapshot()["rules_version"] == before + 1
    loop.set_rules(RuleBase.default().to_dict())


def test_an_edits_version_never_shows_before_its_scene(loop: LoopProcess) -> None:
    """A reader that sees a scene swap's version in the snapshot then reads the scene
    gets the swapped-in scene, never the one it replaced (the snapshot and the scene
    arrive in one message, the acknowledgement)."""
    import threading

    from core.geometry import Scene

    start = loop.snapshot()["scene_version"]
    names: dict[int, str] = {start: loop.scene()["name"]}
    wrong: list[tuple[int, str, str]] = []
    stop = threading.Event()

    def read() -> None:
        while not stop.is_set():
            version = loop.snapshot()["scene_version"]
            name = loop.scene()["name"]
            want = names.get(version)
            if want is not None and name != want and version == max(names):
                wrong.append((version, name, want))

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        for i in range(12):
            scene = Scene.builtin("demo" if i % 2 == 0 else "corridor").to_dict()
            names[start + i + 1] = scene["name"]
            loop.set_scene(scene)
    finally:
        stop.set()
        reader.join(5.0)
    assert loop.snapshot()["scene_version"] == start + 12
    assert not wrong, wrong[:3]


def test_child_refuses_bad_rules_even_without_the_parent_check(loop: LoopProcess) -> None:
    before = (loop.rules(), loop.snapshot()["rules_version"])
    bad = copy.deepcopy(RuleBase.default().to_dict())
    bad["rules"]["low"]["low"] = "nope"
    with pytest.raises(CommandError) as info:
        loop.command("set_rules", bad)  # straight to the child
    assert "rules.low.low" in str(info.value)
    with pytest.raises(CommandError):
        loop.command("set_params", {"delta_f": float("nan")})
    with pytest.raises(CommandError):
        loop.command("set_method", {"method": "other"})
    assert (loop.rules(), loop.snapshot()["rules_version"]) == before


def test_params_are_all_or_nothing(loop: LoopProcess) -> None:
    before = loop.snapshot()["params"]
    with pytest.raises(CommandError) as info:
        loop.command("set_params", {"gain": 3.0, "force_limit_n": 99.0})
    assert info.value.field == "force_limit_n"
    assert loop.snapshot()["params"] == before
    out = loop.set_params({"gain": 3.0})
    assert out["gain"] == 3.0
    loop.set_params({"gain": before["gain"]})


def test_estop_zeroes_force_and_reset_resumes(loop: LoopProcess) -> None:
    assert loop.estop() == {"status": "estopped"}
    n = loop.snapshots_seen
    snap = loop.wait_snapshot(n + 3)
    assert snap["status"] == "estopped"
    assert snap["device_force"] == [0.0, 0.0, 0.0]
    assert loop.reset() == {"status": "running"}


def test_static_method_spreads_are_the_constant(loop: LoopProcess) -> None:
    loop.set_method("static", 0.031)
    time.sleep(0.05)
    snap = loop.snapshot()
    assert snap["method"] == "static"
    assert all(x == 0.031 for c in snap["components"] for x in c["spread"])
    loop.set_method("dynamic")


def test_stop_is_clean_and_commands_then_fail() -> None:
    lp = LoopProcess(Settings(viser=False, scene="demo").loop_options())
    lp.start()
    proc = lp._proc
    t0 = time.monotonic()
    lp.stop()
    assert time.monotonic() - t0 < 5.0
    assert proc.exitcode == 0  # exited by itself, not killed
    with pytest.raises(LoopUnavailableError):
        lp.snapshot()
    with pytest.raises(LoopUnavailableError):
        lp.estop()


def test_a_bad_scene_fails_start_with_the_reason() -> None:
    lp = LoopProcess(Settings(viser=False, scene="no_such_scene").loop_options())
    with pytest.raises(LoopUnavailableError, match="no_such_scene"):
        lp.start(timeout_s=30.0)


# ------------------------------------------------------------------ validators


@given(st.sampled_from(sorted(PARAM_RANGES)), st.floats(allow_nan=True, allow_infinity=True))
def test_validate_params_accepts_exactly_the_range(name: str, x: float) -> None:
    lo, hi, lo_open, hi_open = PARAM_RANGES[name]
    inside = (x > lo if lo_open else x >= lo) and (x < hi if hi_open else x <= hi)
    if inside:
        assert validate_params({name: x}) == {name: x}
    else:
        with pytest.raises(CommandError) as info:
            validate_params({name: x})
        assert info.value.field == name


def test_validators_name_the_field() -> None:
    bads: tuple[object, ...] = ({}, [], {"bogus": 1.0}, {"gain": True}, {"gain": "1"})
    for bad in bads:
        with pytest.raises(CommandError):
            validate_params(bad)
    with pytest.raises(CommandError, match="method"):
        validate_method("fast")
    with pytest.raises(CommandError, match="must be a JSON object"):
        validate_rules([1])
    assert validate_rules(RuleBase.default().to_dict()).to_dict() == RuleBase.default().to_dict()


# ------------------------------------------------------------------ settings


def test_settings_precedence_file_env_kwargs(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    cfg = tmp_path / "console.toml"
    cfg.write_text('port = 9001\nviser_port = 9002\nmethod = "static"\n', encoding="utf-8")
    s = Settings(config_file=cfg)
    assert (s.port, s.viser_port, s.method, s.host) == (9001, 9002, "static", "127.0.0.1")
    monkeypatch.setenv("FUZZYFORCE_PORT", "9100")
    assert Settings(config_file=cfg).port == 9100  # env beats the file
    assert Settings(config_file=cfg, port=9200).port == 9200  # flags beat env
    monkeypatch.setenv("FUZZYFORCE_CONFIG", str(cfg))
    assert Settings().viser_port == 9002


def test_settings_refuse_bad_values(tmp_path: Path) -> None:
    with pytest.raises(ValidationError, match="port"):
        Settings(port=70000)
    with pytest.raises(ValidationError, match="arm"):
        Settings(arm="robot")
    with pytest.raises(ValidationError, match="rules"):
        Settings(rules=tmp_path / "missing.json")
    bad = tmp_path / "c.json"
    bad.write_text(json.dumps({"prot": 1}), encoding="utf-8")
    with pytest.raises(ValidationError, match="prot"):
        Settings(config_file=bad)
    broken = tmp_path / "c.toml"
    broken.write_text("port = = 1", encoding="utf-8")
    with pytest.raises(SettingsFileError, match="invalid syntax"):
        Settings(config_file=broken)


def test_real_nxt_driver_over_a_simulated_brick() -> None:
    """``arm = socket:HOST:PORT``: the console's loop drives nxt-python's socket backend."""
    from drivers.nxt.sim_brick import SimBrickServer

    brick = SimBrickServer("127.0.0.1", 0)
    brick.start()
    try:
        lp = LoopProcess(Settings(viser=False, arm=f"socket:127.0.0.1:{brick.port}").loop_options())
        lp.start()
        try:
            time.sleep(0.5)
            snap = lp.snapshot()
            arm = next(d for d in snap["devices"] if d["kind"] == "arm")
            assert arm["state"] == "connected"
            assert "socket" in arm["name"] + arm["detail"]
            assert snap["status"] == "running"
        finally:
            lp.stop()
    finally:
        brick.stop()


def test_an_unreachable_brick_fails_start_with_the_reason() -> None:
    lp = LoopProcess(Settings(viser=False, arm="socket:127.0.0.1:1").loop_options())
    with pytest.raises(LoopUnavailableError, match="control loop failed to start"):
        lp.start(timeout_s=30.0)


@pytest.mark.parametrize("name", ["delta_f", "force_floor"])
@pytest.mark.parametrize("value", [0.0, 5e-324, 1e-7])
def test_log_threshold_params_refuse_values_that_would_overflow(name: str, value: float) -> None:
    # Both enter ln(1/x); 0 or a denormal would make the threshold and the query reach
    # infinite and fault the loop (found by the API fuzz).
    with pytest.raises(CommandError, match=name):
        validate_params({name: value})
    assert validate_params({name: 1e-6}) == {name: 1e-6}


# ------------------------------------------------------------------ per-tick fast paths

ODD = st.one_of(
    st.floats(-2.0, 2.0),
    st.sampled_from([1.0, -1.0, 1.0000001, float("nan"), float("inf"), -float("inf"), 0.0]),
)


@given(
    st.lists(st.tuples(st.lists(ODD, min_size=3, max_size=3), st.booleans()), max_size=30),
    st.sampled_from([1.0, 0.5, float("nan")]),
)
def test_watchdogs_fast_path_equals_the_generic_checks(
    readings: list[tuple[list[float], bool]], lim: float
) -> None:
    """Float64 (3,) readings take a quick accept; lists take numpy's checks: same answers."""
    from app.console.loop.watchdogs import WatchdogConfig, Watchdogs
    from core.kinematics import ArmGeometry
    from drivers.base import ArmReading, HapticReading

    geom = ArmGeometry.default()
    cfg = WatchdogConfig(max_device_position_m=lim, arm_q_margin_rad=0.5)
    lo, hi = np.array(geom.q_min_rad), np.array(geom.q_max_rad)
    fast, generic = Watchdogs(cfg, lo, hi), Watchdogs(cfg, lo, hi)
    for k, (x, fresh) in enumerate(readings):
        now = k * 1e-3
        h_fast = fast.check_haptic(HapticReading(np.array(x), 0, True, now), now)
        h_gen = generic.check_haptic(HapticReading(x, 0, True, now), now)  # type: ignore[arg-type]
        assert h_fast == h_gen
        q = (np.array(x) * 2.0).tolist()
        a_fast = fast.check_arm(ArmReading(np.array(q), now, fresh), now)
        a_gen = generic.check_arm(ArmReading(q, now, fresh), now)
        assert a_fast == a_gen
        assert fast.summary() == generic.summary() and fast.cause() == generic.cause()


def test_watchdog_messages_are_unchanged() -> None:
    from app.console.loop.watchdogs import WatchdogConfig, Watchdogs
    from drivers.base import ArmReading, HapticReading

    w = Watchdogs(WatchdogConfig(), np.zeros(3), np.ones(3))
    bad_p = HapticReading(np.array([0.0, np.nan, 0.1]), 0, True, 0.0)
    assert w.check_haptic(bad_p, 0.0) == "haptic device: non-finite position [0.0, nan, 0.1]"
    far = HapticReading(np.array([0.0, 1.5, 0.1]), 0, True, 0.0)
    assert w.check_haptic(far, 0.0) == (
        "haptic device: garbage reading (position [0.0, 1.5, 0.1] m beyond 1 m)"
    )
    assert w.check_haptic(HapticReading(np.zeros(3), 0x10, True, 0.0), 0.0) == (
        "haptic device: garbage reading (button mask 16)"
    )
    assert w.check_arm(ArmReading(np.array([0.5, 2.2, 0.5]), 0.0), 0.0) == (
        "arm: garbage measurement (joint angles [0.5, 2.2, 0.5] rad)"
    )
    assert w.check_arm(ArmReading(np.array([0.5, 1.9, 0.5]), 0.0), 0.0) == ""


def test_lissajous_floats_are_the_numpy_formula() -> None:
    """The demo trajectory in plain floats: the numbers of ``c + a * np.sin(w t + ph)``."""
    from drivers.sim.falcon import Lissajous, lissajous

    f = lissajous()
    assert isinstance(f, Lissajous)
    c, a = np.array([0.0, 0.0, 0.125]), np.array([0.03, 0.02, 0.015])
    w, ph = 2.0 * np.pi * np.array([0.10, 0.13, 0.07]), np.array([0.0, np.pi / 2.0, 0.0])
    t = np.linspace(0.0, 600.0, 2001)
    ours = np.array([f(float(x)) for x in t])
    assert ours.shape == (2001, 3) and ours.dtype == np.float64
    assert ours.tolist() == [list(f.floats(float(x))) for x in t]
    # numpy's own sin may differ from libm's by an ulp on some CPUs (SIMD kernels).
    np.testing.assert_array_max_ulp(ours, c + a * np.sin(w * t[:, None] + ph), maxulp=2)


def test_engine_demo_is_the_same_with_the_generic_trajectory_path() -> None:
    """The scripted hand's float path (a Lissajous) and its generic path (any f(t)) agree
    bit for bit through whole engine ticks: forces sent, arm targets, snapshots."""
    from app.assemble import motor_map_for
    from app.console.loop.engine import Engine
    from core.kinematics import ArmGeometry
    from drivers.faults import FaultyArm, FaultyHaptic
    from drivers.sim.arm import SimArm
    from drivers.sim.falcon import ScriptedHand, SimFalcon, lissajous

    runs = []
    for hand in (ScriptedHand(lissajous()), ScriptedHand(lambda t: lissajous()(t))):
        haptic = FaultyHaptic(SimFalcon(hand, max_force_n=8.0))
        arm = FaultyArm(SimArm(motor_map_for(ArmGeometry.default())))
        e = Engine({"scene": "corridor", "fade_in_s": 0.05}, haptic=haptic, arm=arm)
        for i in range(500):
            e.tick(i * 1e-3, 1e-3)
            e.after_tick(i * 1e-3, 1e-4, 0.0)
        snap = e.snapshot()
        runs.append((np.array(haptic.sent_n), np.array(arm.targets), snap))
    (f1, q1, s1), (f2, q2, s2) = runs
    assert f1.tobytes() == f2.tobytes() and q1.tobytes() == q2.tobytes()
    assert float(np.abs(f1).max()) > 0.1 and len(q1) > 400  # it did push and move
    assert json.dumps(s1, sort_keys=True) == json.dumps(s2, sort_keys=True)


def test_loop_priority_is_real_time_when_allowed_else_says_why() -> None:
    import subprocess
    import sys

    code = (
        "import os; from app.console.loop.process import _raise_priority; "
        "note = _raise_priority(-5, 7); "
        "policy = os.sched_getscheduler(0) & ~getattr(os, 'SCHED_RESET_ON_FORK', 0); "
        "print(policy == os.SCHED_FIFO, repr(note))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60
    ).stdout.split(maxsplit=1)
    fifo, note = out[0] == "True", out[1].strip()
    # Real-time and no note, or the normal scheduler and a note naming the refusal.
    assert (fifo and note == "''") or (not fifo and "real-time priority refused" in note)
    out0 = subprocess.run(
        [sys.executable, "-c", code.replace("(-5, 7)", "(0, 0)")],
        capture_output=True,
        text=True,
        check=True,
        timeout=60,
    ).stdout.split(maxsplit=1)
    assert out0[0] == "False" and out0[1].strip() == "''"  # both off: nothing asked


def test_engine_snapshot_explains_its_own_spreads() -> None:
    """The snapshot's rule viewer data is the inference behind that snapshot's spreads,
    per component and axis, from the system that serves each (shared or an override)."""
    from app.assemble import motor_map_for
    from app.console.loop.engine import Engine
    from core.fuzzy import RuleBase, SpreadModel
    from core.kinematics import ArmGeometry
    from drivers.sim.arm import SimArm
    from drivers.sim.falcon import ScriptedHand, SimFalcon, lissajous

    haptic = SimFalcon(ScriptedHand(lissajous()), max_force_n=8.0)
    arm = SimArm(motor_map_for(ArmGeometry.default()))
    e = Engine({"scene": "corridor", "fade_in_s": 0.05}, haptic=haptic, arm=arm)
    assert e.snapshot()["explain"] is None  # nothing stepped yet
    for i in range(300):
        e.tick(i * 1e-3, 1e-3)
    table1 = RuleBase.default().to_dict()
    wide = json.loads(json.dumps(table1))
    for t in wide["spread"]["terms"].values():
        t["mean"] = min(t["mean"] * 1.5, wide["spread"]["max"])
    e.apply("set_rules", {**table1, "overrides": {"forearm.y": wide}})
    e.tick(0.3, 1e-3)
    snap = e.snapshot()
    ex = snap["explain"]
    assert set(ex["systems"]) == {"shared", "forearm.y"}
    n_terms = (len(table1["distance"]["terms"]), len(table1["velocity"]["terms"]))
    for comp, shown in zip(snap["components"], ex["components"], strict=True):
        assert shown["name"] == comp["name"]
        for k, axis in enumerate(shown["axes"]):
            key = "forearm.y" if (comp["name"], axis["axis"]) == ("forearm", "y") else "shared"
            assert axis["system"] == key
            assert axis["distance_m"] == comp["distance"][k]
            assert axis["speed_mps"] == abs(comp["velocity"][k])
            assert axis["spread_m"] == pytest.approx(comp["spread"][k], abs=1e-12)
            rb = RuleBase.from_dict(wide if key != "shared" else table1)
            want = SpreadModel(rb, backend="numpy").spread(
                [axis["distance_m"]], [axis["speed_mps"]]
            )[0]
            assert axis["spread_m"] == pytest.approx(want, abs=1e-9)
            assert np.array(axis["firing"]).shape == n_terms
            assert len(axis["aggregated"]) == len(ex["systems"][key]["universe_m"])


def test_stop_waits_for_the_event_reader_before_closing_its_pipe(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A reader still busy with the loop's last events when the process exits is waited
    for before its pipe is closed: a pipe closed under a recv() breaks the read half-way
    (a TypeError from the closed handle, seen under load)."""
    import threading

    lp = LoopProcess(Settings(viser=False).loop_options())
    lp.start(120.0)
    held = threading.Event()

    def slow_listener(msg: tuple[object, ...]) -> None:
        if msg[0] == "stopped":  # the loop's last event: keep the reader busy a while
            held.set()
            time.sleep(0.3)

    lp.on_event = slow_listener
    conn = lp._evt_parent
    reader = lp._reader
    assert conn is not None and reader is not None
    reader_alive_at_close: list[bool] = []
    close = conn.close

    def recording_close() -> None:
        reader_alive_at_close.append(reader.is_alive())
        close()

    monkeypatch.setattr(conn, "close", recording_close)
    lp.stop()
    assert held.is_set()
    assert reader_alive_at_close == [False]

"""The loop process: start, commands applied at a tick boundary and acknowledged,
refusals from the child itself (bypassing the parent's check) changing nothing,
clean stop; the validators and the settings sources."""

from __future__ import annotations

import copy
import json
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st
from pydantic import ValidationError

from app.loop_process import (
    PARAM_RANGES,
    CommandError,
    LoopProcess,
    LoopUnavailableError,
    validate_method,
    validate_params,
    validate_rules,
)
from app.settings import Settings, SettingsFileError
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
    for bad in ({}, [], {"bogus": 1.0}, {"gain": True}, {"gain": "1"}):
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
    from drivers.nxt_sim_brick import SimBrickServer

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

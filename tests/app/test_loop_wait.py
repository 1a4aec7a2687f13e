"""The loop's wait between ticks (nap or sleep), its figures' quantiles, and the
housekeeping slot the fuzzy explanation gets of its own."""

from __future__ import annotations

import json
import os
import time

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from pydantic import ValidationError

from app.console.loop.engine import Engine, _quantile
from app.console.loop.process import wait_clock, wait_mode
from app.console.loop.watchdogs import WallClock, sleep_part
from app.console.settings import Settings


def test_sleep_mode_sleeps_all_but_the_spun_tail() -> None:
    assert sleep_part(1e-3, 0.0, None) == 1e-3  # plain sleep
    assert sleep_part(1e-3, 2e-4, None) == pytest.approx(8e-4)
    assert sleep_part(1e-4, 2e-4, None) == 0.0  # all spun
    assert sleep_part(-1e-4, 2e-4, None) == 0.0


def test_nap_mode_naps_first_and_never_into_the_spun_tail() -> None:
    assert sleep_part(9e-4, 2e-4, 1e-4) == 1e-4
    assert sleep_part(2.5e-4, 2e-4, 1e-4) == pytest.approx(5e-5)  # cut short
    assert sleep_part(1.5e-4, 2e-4, 1e-4) == 0.0
    assert sleep_part(9e-4, 0.0, 0.0) == 0.0  # a nap of 0: spin the whole wait


@given(st.floats(-1e-3, 2e-3), st.floats(0.0, 1e-3), st.none() | st.floats(0.0, 1e-3))
def test_the_slept_part_is_within_the_wait(dt: float, spin: float, nap: float | None) -> None:
    part = sleep_part(dt, spin, nap)
    assert 0.0 <= part <= max(dt, 0.0)
    if nap is not None:
        assert part <= nap


@pytest.mark.parametrize("nap", [None, 1e-4])
def test_the_wall_clock_waits_at_least_as_long_as_asked(nap: float | None) -> None:
    clock = WallClock(2e-4, nap_s=nap)
    for dt in (0.0, 5e-5, 3e-4, 1e-3):
        t0 = time.perf_counter()
        clock.sleep(dt)
        assert time.perf_counter() - t0 >= dt


def test_wall_clock_refuses_bad_waits() -> None:
    with pytest.raises(ValueError, match="nap_s"):
        WallClock(2e-4, nap_s=float("nan"))
    with pytest.raises(ValueError, match="spin_s"):
        WallClock(-1.0)


def test_auto_naps_with_two_cores_and_sleeps_on_one(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr("os.cpu_count", lambda: 2)
    assert wait_mode({}) == "nap"
    assert wait_clock({"loop_nap_us": 50.0}).nap_s == pytest.approx(5e-5)
    monkeypatch.setattr("os.cpu_count", lambda: 1)
    assert wait_mode({"loop_wait": "auto"}) == "sleep"
    assert wait_clock({}).nap_s is None
    assert wait_mode({"loop_wait": "nap"}) == "nap"
    monkeypatch.setattr("os.cpu_count", lambda: 2)
    # A real NXT's servo thread shares the interpreter lock: the loop sleeps.
    assert wait_mode({"arm": "socket:127.0.0.1:2000"}) == "sleep"
    assert wait_mode({"arm": "sim"}) == "nap"
    with pytest.raises(ValueError, match="loop_wait"):
        wait_mode({"loop_wait": "doze"})


def test_settings_name_the_wait_fields() -> None:
    opts = Settings(loop_wait="sleep", loop_nap_us=50.0).loop_options()
    assert (opts["loop_wait"], opts["loop_nap_us"]) == ("sleep", 50.0)
    with pytest.raises(ValidationError, match="loop_wait"):
        Settings(loop_wait="doze")  # type: ignore[arg-type]
    with pytest.raises(ValidationError, match="loop_nap_us"):
        Settings(loop_nap_us=-1.0)


@given(st.lists(st.floats(-1e3, 1e3), min_size=1, max_size=50), st.floats(0.0, 1.0))
def test_quantile_is_numpys_linear_percentile(values: list[float], q: float) -> None:
    a = np.array(values)
    assert _quantile(np.sort(a), q) == np.quantile(a, q)


def test_the_explanation_is_due_after_its_period_or_a_rule_edit() -> None:
    e = Engine({"scene": "corridor", "fade_in_s": 0.05})
    try:
        assert not e.explanation_due()  # nothing stepped yet
        for i in range(5):
            e.tick(i * 1e-3, 1e-3)
        assert e.explanation_due()
        first = e.explanation()
        assert first is not None and not e.explanation_due()
        assert e.snapshot()["explain"] is first  # the snapshot reuses it
        e.tick(0.05, 1e-3)
        assert not e.explanation_due()
        e.tick(0.2, 1e-3)
        assert e.explanation_due()
        e.explanation()
        rules = json.loads(json.dumps(e.systems.to_dict()))
        e.apply("set_rules", rules)
        assert e.explanation_due()
    finally:
        e.close()


def test_the_loops_other_threads_get_its_nice_value() -> None:
    """An NXT's servo thread (or a Zenoh callback's) serves the loop: it gets the loop's
    nice value, not the normal priority it was started with."""
    import subprocess
    import sys

    code = """
import os, threading, time
from app.console.loop.process import _raise_priority
ready = threading.Event()
tid = []
def work():
    tid.append(threading.get_native_id()); ready.set(); time.sleep(5)
threading.Thread(target=work, daemon=True).start()
ready.wait()
try:
    os.setpriority(os.PRIO_PROCESS, 0, os.getpriority(os.PRIO_PROCESS, 0))
    os.setpriority(os.PRIO_PROCESS, tid[0], -5)
    os.setpriority(os.PRIO_PROCESS, tid[0], 0)
except OSError:
    print("refused"); raise SystemExit
_raise_priority(-7, 0)
print(os.getpriority(os.PRIO_PROCESS, tid[0]), os.getpriority(os.PRIO_PROCESS, 0))
"""
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True
    ).stdout.split()
    if out == ["refused"]:
        pytest.skip("this user may not lower nice values")
    assert out == ["-7", "-7"]


@pytest.mark.parametrize(("wait", "latency"), [("nap", 7), ("sleep", "off")])
def test_a_loop_process_runs_with_either_wait(wait: str, latency: int | str) -> None:
    """The loop process ticks with the wait it was given, and says which in its state;
    it holds the CPU latency request it was given while it runs, and only then."""
    from app.console.loop.cpu_latency import DEVICE, current_limit_us
    from app.console.loop.process import LoopProcess

    before = current_limit_us()
    settable = os.access(DEVICE, os.W_OK)
    lp = LoopProcess(
        Settings(viser=False, loop_wait=wait, loop_cpu_latency_us=latency).loop_options()
    )
    lp.start()
    try:
        first = lp.snapshot()["loop"]["ticks"]
        time.sleep(0.5)
        snap = lp.snapshot()
        during = current_limit_us()
    finally:
        lp.stop()
    assert snap["status"] == "running"
    assert snap["loop"]["wait"] == wait
    assert snap["loop"]["ticks"] - first > 100
    refusals = [n for n in snap["notes"] if "CPU latency request refused" in n]
    if latency == "off":
        assert snap["loop"]["cpu_latency_us"] is None and not refusals
    elif settable:
        assert snap["loop"]["cpu_latency_us"] == 7 and not refusals
        if before is not None and before > 7:  # else another process asks for less
            assert during is not None and during <= 7
            assert current_limit_us() == before  # withdrawn with the loop
    else:
        assert snap["loop"]["cpu_latency_us"] is None and len(refusals) == 1

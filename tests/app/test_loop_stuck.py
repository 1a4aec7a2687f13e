"""A start or a restart of the loop process never waits for ever: not on a process killed
at the instant it checks whether to stop, not on one whose assembly is stuck while its
heartbeat goes on (given up, saying where it was, its stacks asked for, and killed)."""

from __future__ import annotations

import os
import signal
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from kills import killed_while_checking
from live import wait_until as _wait
from stuck_engine import SPEC as STUCK

from app.console.loop import LoopProcess, LoopUnavailableError
from app.console.settings import Settings

#: Stand-ins killed while they check the stop flag. A process killed inside a check
#: that takes a lock shared with the server (a multiprocessing Event's) leaves it held
#: about one time in three here, so a flag with such a lock is all but sure to be caught.
KILLS = 30


def _options(**extra: Any) -> dict[str, Any]:
    opts = Settings(viser=False).loop_options()
    opts.update(extra)
    return opts


@pytest.fixture()
def loop() -> Iterator[LoopProcess]:
    lp = LoopProcess(_options())
    lp.start(120.0)
    try:
        yield lp
    finally:
        lp.stop()


@pytest.mark.skipif(not hasattr(os, "fork"), reason="stand-ins are forked")
def test_a_loop_process_killed_while_it_checks_the_stop_flag_still_restarts(
    loop: LoopProcess,
) -> None:
    # The loop process checks the flag every tick; a SIGKILL may land inside the check.
    # Stand-ins with the same flag are killed inside it for sure, many times over.
    for _ in range(KILLS):
        killed_while_checking(loop._stop)
    pid = loop.pid
    assert pid is not None
    os.kill(pid, signal.SIGKILL)
    assert loop.wait_died(5.0) is not None
    # The reset stops what is left of the dead process (setting its flag) and starts a
    # fresh one: a couple of seconds, a minute at worst on a loaded machine.
    result: dict[str, Any] = {}
    resetting = threading.Thread(target=lambda: result.update(loop.reset()), daemon=True)
    resetting.start()
    resetting.join(240.0)
    assert not resetting.is_alive(), "the reset after the death never returned"
    assert result == {"status": "running"}
    assert loop.snapshot()["status"] == "running"


def test_a_first_start_stuck_in_assembly_is_given_up_and_killed(
    tmp_path: Path, capfd: pytest.CaptureFixture[str]
) -> None:
    # Its heartbeat repeats the report every second, so it is never silent; but its
    # assembly gets nowhere: given up once stuck for the bound, saying where it was.
    stuck = tmp_path / "stuck"
    lp = LoopProcess(_options(engine=STUCK, stuck=str(stuck)))
    lp.launch()
    proc = lp._proc
    try:
        # (The ordinary engine is built first: on a loaded machine with a stale numba
        # cache, for minutes.)
        _wait(stuck.exists)
        with pytest.raises(LoopUnavailableError) as caught:
            lp.wait_started(timeout_s=60.0, stall_s=3.0)
        reason = str(caught.value)
        assert "failed to start: stuck for 3 s while assembling" in reason, reason
        assert "only its heartbeat went on" in reason, reason
        assert "stacks were asked for" in reason, reason
        assert not lp.starting and lp._proc is None  # stopped, not left starting
        assert proc is not None and not proc.is_alive()
        # The stacks it wrote say where it was stuck.
        err = capfd.readouterr().err
        assert "in stuck_in_assembly" in err, err
    finally:
        lp.stop()


def test_a_restart_stuck_in_assembly_is_given_up_and_leaves_the_loop_faulted_saying_why(
    loop: LoopProcess,
) -> None:
    loop.options["engine"] = STUCK  # the next process built gets stuck
    loop.stall_s = 3.0
    pid = loop.pid
    assert pid is not None
    os.kill(pid, signal.SIGKILL)
    assert loop.wait_died(5.0) is not None
    with pytest.raises(LoopUnavailableError, match="stuck for 3 s while assembling"):
        loop.restart(timeout_s=60.0)
    assert loop.pid is None  # the stuck process was killed
    snap = loop.snapshot()
    assert snap["status"] == "faulted" and snap["device_force"] == [0.0, 0.0, 0.0]
    assert "killed by SIGKILL" in snap["fault"], snap["fault"]
    assert "a fresh loop process failed to start: " in snap["fault"], snap["fault"]
    assert "stuck for 3 s while assembling" in snap["fault"], snap["fault"]
    # Once what made it stick is gone, a reset starts a fresh loop.
    del loop.options["engine"]
    assert loop.reset() == {"status": "running"}
    assert loop.snapshot()["status"] == "running"


def test_a_slow_assembly_that_works_is_waited_for_past_the_stall_bound() -> None:
    # Beside its heartbeat, a start whose assembly uses CPU (compiling, say) shows it
    # is getting somewhere, however long it takes: never given up as stuck.
    # (Given 8 CPU seconds, it takes 8 s or more; 0.1 s of them within any 6 s is
    # enough to count as working, a share a loaded machine still gives it.)
    lp = LoopProcess(_options(engine="stuck_engine:BusyEngine", busy_s=8.0))
    try:
        lp.start(timeout_s=60.0, stall_s=6.0)
        assert lp.alive
    finally:
        lp.stop()


def test_a_reader_lagging_behind_a_restart_leaves_the_fresh_process_alone(
    loop: LoopProcess, monkeypatch: pytest.MonkeyPatch
) -> None:
    # The dead process's event reader is held up (in a listener) until the restart has
    # launched the fresh process; when it gets going again, the fresh start goes on.
    # (The restart gives the held reader SECURED_WAIT_S to secure the devices before it
    # launches anyway: 1 s here, not 10, since this reader is held until the launch.)
    import app.console.loop.process as loop_process

    monkeypatch.setattr(loop_process, "SECURED_WAIT_S", 1.0)
    armed, held, release = threading.Event(), threading.Event(), threading.Event()

    def listener(msg: tuple[Any, ...]) -> None:
        if msg[0] == "snapshot" and armed.is_set():
            armed.clear()
            held.set()
            release.wait(240.0)

    loop.on_event = listener
    armed.set()
    assert held.wait(60.0)
    old = loop._proc
    assert old is not None and old.pid is not None
    os.kill(old.pid, signal.SIGKILL)
    old.join(10.0)
    assert loop.snapshot()["status"] == "faulted"  # seen exited, its pipes not yet read
    outcome: list[Any] = []

    def reset() -> None:
        try:
            outcome.append(loop.reset())
        except Exception as exc:
            outcome.append(exc)

    resetting = threading.Thread(target=reset, daemon=True)
    resetting.start()
    try:
        _wait(lambda: loop._proc is not None and loop._proc is not old, 240.0)
    finally:
        release.set()
    resetting.join(240.0)
    assert outcome == [{"status": "running"}]
    assert loop.snapshot()["status"] == "running"

"""The loop process dies (a real SIGKILL): the server faults, zeroes the Falcon's force
and brakes the arm; the server dies: the loop stops safely by itself; a reset starts a
fresh loop process. (The 50 ms bound on noticing the death is timed where timings
belong, in ``fuzzyforce bench --soak-minutes N --chaos``: ``loop_death_noticed_ms``.)

The Falcon is a :class:`drivers.falcon.twin.FalconTwin` served from this test process
(:class:`drivers.falcon.twin_link.TwinHost`), so it outlives the loop process as a USB
device does and keeps rendering the last motor command it got; the arm is nxt-python
over the simulated brick on TCP, whose motors keep their last power likewise.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from app.console.loop.process import LoopProcess
from app.console.settings import Settings
from drivers.falcon.twin import FalconTwin
from drivers.falcon.twin_link import TwinHost
from drivers.nxt.protocol import (
    MODE_BRAKE,
    MODE_ON,
    RUN_RUNNING,
    Opcode,
    OutputState,
    encode_set_output_state,
)
from drivers.nxt.sim_brick import SimBrickServer
from drivers.sim.falcon import lissajous

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture()
def rig() -> Iterator[tuple[FalconTwin, TwinHost, SimBrickServer, dict[str, Any]]]:
    # A hand sweeping the grip through the workspace: the corridor's walls push back.
    twin = FalconTwin(firmware_loaded=True, hand_path=lissajous(amplitude_m=(0.03, 0.03, 0.03)))
    with TwinHost(twin) as host, SimBrickServer("127.0.0.1", 0) as brick:
        options = Settings(viser=False).loop_options()
        options.update(
            falcon=host.spec,
            falcon_twin_key=host.authkey.hex(),
            arm=f"socket:127.0.0.1:{brick.port}",
            # Each exchange is a round trip to the twin in this process: a fresh loop's
            # first ticks over it take 1-2 ms, which would trip the overrun watchdog
            # (10 in a row) before the reset under test is seen running. These tests
            # are about the loop's death, not its overruns (test_chaos has those).
            overrun_ticks=200,
        )
        yield twin, host, brick, options


def _wait_for_force(twin: FalconTwin, host: TwinHost, timeout_s: float = 20.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with host.lock:
            if any(twin.motor_command):
                return
        time.sleep(0.002)
    pytest.fail("the loop never sent a non-zero force to the twin")


def _braked(brick: SimBrickServer) -> list[bool]:
    with brick.lock:
        states = [brick.model.get_output_state(p).state for p in range(3)]
    return [s.power == 0 and bool(s.mode & MODE_BRAKE) for s in states]


def test_twin_keeps_rendering_the_last_command_after_its_host_lets_go() -> None:
    from drivers.falcon.usb import FalconDevice

    twin = FalconTwin(firmware_loaded=True)
    twin.place((0.0, 0.0, 0.125))
    dev = FalconDevice(lambda: twin)
    dev.open()
    dev.exchange([0.0, 0.0, 2.0], 0.0)
    held = twin.rendered_force_n
    assert held[2] == pytest.approx(2.0, abs=0.05)
    twin.close()  # the process holding the USB handle went away without a goodbye
    assert twin.motor_command == dev.last_motor_command != (0, 0, 0)
    assert twin.rendered_force_n.tolist() == held.tolist()


def test_sigkill_of_the_loop_faults_zeroes_the_force_brakes_and_reset_restarts(
    rig: tuple[FalconTwin, TwinHost, SimBrickServer, dict[str, Any]],
) -> None:
    twin, host, brick, options = rig
    lp = LoopProcess(options)
    lp.start()
    try:
        _wait_for_force(twin, host)
        pid = lp._proc.pid
        killed_s = time.monotonic()
        os.kill(pid, signal.SIGKILL)
        # The device first: whatever the server says, the Falcon must stop pushing.
        while time.monotonic() - killed_s < 20.0:  # a wait, not a bound
            with host.lock:
                if not any(twin.motor_command):
                    break
            time.sleep(0.001)
        with host.lock:
            assert twin.motor_command == (0, 0, 0), "the Falcon still renders the dead loop's force"
        assert lp.died, "the death went unnoticed"
        # Noticed, after the kill (how soon is a timing figure: the chaos soak's
        # loop_death_noticed_ms, held to 50 ms there).
        assert lp.died_at_s is not None and lp.died_at_s >= killed_s
        snap = lp.snapshot()
        assert snap["status"] == "faulted"
        assert "control loop process died" in snap["fault"]
        notes = lp.wait_secured(timeout_s=30.0)
        assert "SIGKILL" in lp.died
        assert "Falcon reopened and sent zero force" in notes
        with host.lock:
            assert twin.motor_command == (0, 0, 0)
            assert not any(twin.rendered_force_n)
        assert all(_braked(brick)), notes
        assert any("braked" in n and "not confirmed" not in n for n in notes), notes
        # Commands other than a reset are refused; the reset brings a fresh process.
        assert lp.estop()["status"] == "faulted"
        assert lp.reset() == {"status": "running"}
        assert lp._proc.pid != pid
        assert not lp.died
        n = lp.snapshots_seen
        assert lp.wait_snapshot(n + 3, timeout_s=5.0)["status"] == "running"
        _wait_for_force(twin, host)  # the fresh loop drives the Falcon again
    finally:
        lp.stop()


class _DyingProcess:
    """A loop process's stand-in whose exit status comes only when the test says so: its
    pipes are closed first, as a killed process's are a moment before the kernel can
    report how it ended."""

    def __init__(self) -> None:
        self._sentinel_r, self._sentinel_w = os.pipe()
        self.sentinel = self._sentinel_r
        self.exitcode: int | None = None
        self._exited = threading.Event()

    def close_pipes(self) -> None:
        os.close(self._sentinel_w)

    def exit(self, code: int) -> None:
        self.exitcode = code
        self._exited.set()

    def join(self, timeout: float | None = None) -> None:
        self._exited.wait(timeout)

    def is_alive(self) -> bool:
        return self.exitcode is None


@contextlib.contextmanager
def _dying_loop() -> Iterator[tuple[LoopProcess, _DyingProcess, Any]]:
    """A LoopProcess whose process is a :class:`_DyingProcess`, its event reader running;
    yields (the loop, the stand-in, the child's end of the event pipe)."""
    import multiprocessing

    lp = LoopProcess({"falcon": "sim", "arm": "sim"})
    proc = _DyingProcess()
    evt_parent, evt_child = multiprocessing.Pipe(duplex=False)
    lp._evt_parent, lp._proc, lp._ready = evt_parent, proc, True
    reader = threading.Thread(target=lp._read_events, daemon=True)
    reader.start()
    try:
        yield lp, proc, evt_child
    finally:
        proc.exit(-signal.SIGKILL)
        reader.join(10.0)
        evt_parent.close()
        os.close(proc.sentinel)


def test_the_reason_of_a_death_always_says_how_the_process_ended() -> None:
    """Between the dead process's pipes closing and its exit status there is a moment
    (under load, milliseconds): the console is faulted at once, and what it says then
    already names the signal instead of a bare 'died'."""
    got: dict[str, Any] = {}
    with _dying_loop() as (lp, proc, evt_child):
        readers = [
            threading.Thread(target=lambda: got.update(snapshot=lp.snapshot())),
            threading.Thread(target=lambda: got.update(died=lp.died)),
            threading.Thread(target=lambda: got.update(estop=lp.estop())),
        ]
        evt_child.close()
        proc.close_pipes()
        assert lp.wait_died(10.0) is not None, "the death went unnoticed"
        assert lp.available and not lp.alive  # faulted, not 'not running'
        for t in readers:
            t.start()
        time.sleep(0.05)  # the readers ask while the exit status is still unknown
        assert got == {}, "a reason was handed out before the process's exit status was known"
        proc.exit(-signal.SIGKILL)
        for t in readers:
            t.join(10.0)
        assert "killed by SIGKILL" in got["snapshot"]["fault"], got
        assert got["snapshot"]["status"] == "faulted"
        assert "killed by SIGKILL" in got["snapshot"]["fault_log"][-1]["reason"]
        assert got["died"] == got["snapshot"]["fault"] == got["estop"]["fault"]
        assert lp.wait_secured(10.0)


def test_a_process_that_exited_before_its_pipes_closed_is_faulted_not_gone() -> None:
    """The other order: the kernel reports the exit while the reader has not yet seen
    the pipes close. The console answers faulted from that moment (not 503 'not
    running'), and the reason names the signal once the pipes close."""
    got: dict[str, Any] = {}
    with _dying_loop() as (lp, proc, evt_child):
        lp._snapshot = {"t_s": 1.0, "status": "running", "fault_log": [], "notes": []}
        proc.exit(-signal.SIGKILL)  # exited; the pipes are still open
        assert lp.available and not lp.alive  # held as a fault, handed out
        asking = threading.Thread(target=lambda: got.update(snapshot=lp.snapshot()))
        asking.start()
        time.sleep(0.05)
        evt_child.close()
        proc.close_pipes()
        asking.join(10.0)
        assert got["snapshot"]["status"] == "faulted"
        assert "killed by SIGKILL" in got["snapshot"]["fault"], got
        assert lp.wait_secured(10.0)


PARENT = textwrap.dedent(
    """
    import json, sys, time
    from app.console.loop.process import LoopProcess

    if __name__ == "__main__":
        lp = LoopProcess(json.loads(sys.argv[1]))
        lp.start()
        print(lp._proc.pid, flush=True)
        time.sleep(600)
    """
)


def test_the_loop_stops_safely_when_the_server_dies(
    rig: tuple[FalconTwin, TwinHost, SimBrickServer, dict[str, Any]], tmp_path: Path
) -> None:
    import json

    twin, host, brick, options = rig
    script = tmp_path / "server.py"
    script.write_text(PARENT)
    server = subprocess.Popen(
        [sys.executable, str(script), json.dumps(options)],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        cwd=ROOT,
        text=True,
    )
    try:
        assert server.stdout is not None
        line = server.stdout.readline()
        assert line.strip().isdigit(), "the stand-in server did not start its loop"
        child = int(line)
        _wait_for_force(twin, host)
        server.kill()
        server.wait(5.0)
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline and _running(child):
            time.sleep(0.01)
        assert not _running(child), "the loop process outlived its server"
        with host.lock:
            assert twin.motor_command == (0, 0, 0)
        assert all(_braked(brick))
    finally:
        if server.poll() is None:
            server.kill()
            server.wait(5.0)
        if server.stdout is not None:
            server.stdout.close()


def _running(pid: int) -> bool:
    """True while ``pid`` exists and is not a zombie."""
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def test_a_late_telegram_of_the_dead_loop_is_braked_again() -> None:
    """The dead loop's last command can reach the brick after the server's brake (it was
    still in a socket or Bluetooth buffer): the brake reads every port back and brakes
    again the one set running, instead of leaving that motor driving."""
    from app.console.loop.devices import _brake_nxt

    with SimBrickServer("127.0.0.1", 0) as brick:
        handle = brick.handle
        late = [encode_set_output_state(OutputState(2, 60, MODE_ON, 0, 0, RUN_RUNNING, 0))]

        def handle_with_a_late_telegram(tgram: bytes) -> bytes | None:
            # The stale telegram lands once all three ports are braked, before a read.
            if tgram[1] == Opcode.GET_OUTPUT_STATE and late and all(_braked(brick)):
                handle(late.pop())
            return handle(tgram)

        brick.handle = handle_with_a_late_telegram  # type: ignore[method-assign]
        note = _brake_nxt(f"socket:127.0.0.1:{brick.port}")
        assert not late, "the stale telegram never landed"
        assert all(_braked(brick)), note
        assert "1 port brakes repeated" in note, note

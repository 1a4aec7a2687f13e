"""The loop's CPU latency request (Linux PM QoS): what it writes, when it is refused,
and that the kernel withdraws it when the holder goes, even killed."""

from __future__ import annotations

import multiprocessing
import os
import signal
import struct
import time
from pathlib import Path

import pytest
from live import wait_until
from pydantic import ValidationError

from app.console.loop.cpu_latency import DEVICE, CpuLatencyRequest, current_limit_us
from app.console.settings import Settings


def test_a_request_writes_the_binary_value_and_release_closes_it(tmp_path: Path) -> None:
    dev = tmp_path / "dev"
    dev.write_bytes(b"")

    def open_files() -> int:
        return len(os.listdir("/proc/self/fd"))

    req = CpuLatencyRequest(str(dev))
    assert not req.held and req.latency_us is None
    n = open_files()
    assert req.hold(25) == ""
    assert req.held and req.latency_us == 25
    assert dev.read_bytes() == struct.pack("i", 25)
    assert open_files() == n + 1
    assert req.hold(3) == ""  # a second request replaces the first
    assert open_files() == n + 1 and dev.read_bytes() == struct.pack("i", 3)
    assert req.latency_us == 3
    req.release()
    assert not req.held and req.latency_us is None and open_files() == n
    req.release()  # twice is harmless


def test_a_refused_request_holds_nothing_and_says_why(tmp_path: Path) -> None:
    req = CpuLatencyRequest(str(tmp_path / "missing"))
    note = req.hold(0)
    assert "CPU latency request refused" in note and "No such file" in note
    assert not req.held and req.latency_us is None
    note = CpuLatencyRequest(str(tmp_path)).hold(0)  # a directory: cannot be written
    assert "refused" in note


@pytest.mark.parametrize("bad", [True, 1.5, "0", None])
def test_a_request_must_be_whole_microseconds(bad: object) -> None:
    with pytest.raises(TypeError, match="loop_cpu_latency_us"):
        CpuLatencyRequest("/nonexistent").hold(bad)  # type: ignore[arg-type]


def test_a_negative_request_is_refused() -> None:
    with pytest.raises(ValueError, match="loop_cpu_latency_us"):
        CpuLatencyRequest("/nonexistent").hold(-1)


def test_settings_take_off_or_whole_microseconds() -> None:
    assert Settings().loop_cpu_latency_us == 0
    assert Settings().loop_options()["loop_cpu_latency_us"] == 0
    assert Settings(loop_cpu_latency_us="off").loop_cpu_latency_us == "off"
    assert Settings(loop_cpu_latency_us="25").loop_cpu_latency_us == 25  # type: ignore[arg-type]
    for bad in (-1, 1_000_001, 1.5, "soon", True, None):
        with pytest.raises(ValidationError, match="loop_cpu_latency_us"):
            Settings(loop_cpu_latency_us=bad)  # type: ignore[arg-type]


def test_settings_read_the_request_from_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("FUZZYFORCE_LOOP_CPU_LATENCY_US", "off")
    assert Settings().loop_cpu_latency_us == "off"
    monkeypatch.setenv("FUZZYFORCE_LOOP_CPU_LATENCY_US", "12")
    assert Settings().loop_cpu_latency_us == 12
    monkeypatch.setenv("FUZZYFORCE_LOOP_CPU_LATENCY_US", "-3")
    with pytest.raises(ValidationError, match="loop_cpu_latency_us"):
        Settings()


def _hold_and_wait(ready: object) -> None:
    req = CpuLatencyRequest()
    assert req.hold(5) == ""
    ready.set()  # type: ignore[attr-defined]
    time.sleep(60)


def test_the_kernel_withdraws_a_killed_holders_request() -> None:
    before = current_limit_us()
    if not os.access(DEVICE, os.W_OK) or before is None:
        pytest.skip(f"{DEVICE} cannot be written here")
    if before <= 5:
        pytest.skip(f"another process holds a request of {before} us")
    ctx = multiprocessing.get_context("spawn")
    ready = ctx.Event()
    child = ctx.Process(target=_hold_and_wait, args=(ready,), daemon=True)
    child.start()
    try:
        assert ready.wait(30.0)
        assert current_limit_us() == 5
        os.kill(child.pid, signal.SIGKILL)  # type: ignore[arg-type]
        child.join(10.0)
        wait_until(lambda: current_limit_us() == before, timeout_s=10.0)
    finally:
        if child.is_alive():
            child.kill()
            child.join(5.0)

"""End to end as a user would run it: `fuzzyforce sim-brick` and `fuzzyforce serve --nxt socket:`.

Two real processes started from the command line: the simulated brick speaks the
NXT protocol over TCP, the console's loop drives it through the unmodified
nxt-python client, and the arm's measured joint angles (tachos read back over
the socket) follow the console's demo hand.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from live import free_port

pytestmark = [pytest.mark.server, pytest.mark.slow]

ROOT = Path(__file__).resolve().parents[2]


def _start(*args: str, preexec_fn: Any = None) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        [sys.executable, "-m", "app.cli", *args],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
        preexec_fn=preexec_fn,
    )


def _stop(proc: subprocess.Popen[bytes]) -> str:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(20.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5.0)
    out = ""
    if proc.stdout is not None:
        out = proc.stdout.read().decode(errors="replace")
        proc.stdout.close()
    return out


@pytest.fixture
def brick_port() -> Iterator[int]:
    port = free_port()
    proc = _start("sim-brick", "--host", "127.0.0.1", "--port", str(port))
    deadline = time.monotonic() + 30.0
    while True:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.5) as s:
                s.sendall(b"\x99")  # the socket backend's "close" byte
            break
        except OSError:
            if proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError("sim-brick did not start:\n" + _stop(proc)) from None
            time.sleep(0.1)
    yield port
    _stop(proc)


def _state(base: str, timeout_s: float = 60.0) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            r = httpx.get(base + "/api/state", timeout=2.0)
            if r.status_code == 200:
                data: dict[str, Any] = r.json()
                if data.get("status") != "starting":  # the console answers before its loop runs
                    return data
        except httpx.HTTPError:
            pass
        if time.monotonic() > deadline:
            raise RuntimeError("console did not answer")
        time.sleep(0.2)


def test_console_drives_the_simulated_brick_through_nxt_python(brick_port: int) -> None:
    port = free_port()
    serve = _start(
        "serve",
        "--port",
        str(port),
        "--viser-port",
        str(free_port()),
        "--no-viser",
        "--nxt",
        f"socket:127.0.0.1:{brick_port}",
    )
    base = f"http://127.0.0.1:{port}"
    try:
        first = _state(base)
        arm = next(d for d in first["devices"] if d["kind"] == "arm")
        assert arm["state"] == "connected", arm
        assert first["status"] == "running"
        # The demo hand keeps moving, so the arm's measured angles (read back over
        # the socket from the brick's tachos) change within a few seconds; the console
        # shows each device's measured rate: the NXT driver's servo loop.
        q0 = first["q_measured"]

        def moved(s: dict[str, Any]) -> float:
            return max(abs(a - b) for a, b in zip(s["q_measured"], q0, strict=True))

        def servo_hz(s: dict[str, Any]) -> float:
            arm = next(d for d in s["devices"] if d["kind"] == "arm")
            return float(arm["rates_hz"].get("servo", 0.0))

        deadline = time.monotonic() + 30.0
        later = _state(base)
        while time.monotonic() < deadline and not (
            moved(later) > 0.01 and later["loop"]["rate_hz"] > 100.0 and servo_hz(later) > 10.0
        ):
            time.sleep(0.2)
            later = _state(base)
        assert moved(later) > 0.01, (q0, later["q_measured"])
        assert later["loop"]["rate_hz"] > 100.0
        assert servo_hz(later) > 10.0, later["devices"]
    finally:
        out = _stop(serve)
    assert serve.returncode == 0, out
    assert out.count("http://") == 1, out  # one URL printed


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_sim_brick_stops_on_ctrl_c_or_sigterm_even_where_sigint_was_ignored(signum: int) -> None:
    # A shell's background job starts with SIGINT ignored, and Python then raises no
    # KeyboardInterrupt; the command must still stop on Ctrl-C (and on SIGTERM, what
    # a process manager sends), cleanly, with its closing line.
    proc = _start(
        "sim-brick",
        "--host",
        "127.0.0.1",
        "--port",
        str(free_port()),
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN),
    )
    try:
        assert proc.stdout is not None
        first = proc.stdout.readline().decode()
        assert "Ctrl-C stops" in first, first
        t0 = time.monotonic()
        proc.send_signal(signum)
        code = proc.wait(10.0)
        assert time.monotonic() - t0 < 5.0
    finally:
        rest = _stop(proc)  # the rest of its output (it has exited unless a check failed)
    assert code == 0
    assert "sim-brick: stopped after 0 client(s)" in rest, rest

"""Liveness without a token: the container's own health probe against a console bound
off loopback (``0.0.0.0``, as the image runs it, so every other route needs the token).

The probe is read from ``docker/compose.yaml`` and run as it is, with only the port
moved to this test's free port: it passes while the loop runs and fails once the loop
has faulted (a real SIGKILL of the loop process), until ``POST /api/reset``.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
import yaml
from live import ServerThread, free_port, poll_until
from pydantic import SecretStr

from app.console.settings import Settings

pytestmark = pytest.mark.server

ROOT = Path(__file__).resolve().parents[2]
TOKEN = "healthz-token-0123456789abcdef"
COMPOSE_URL = "http://127.0.0.1:8000/"


def compose_probe() -> list[str]:
    """The health check's command in docker/compose.yaml (``CMD`` form)."""
    spec = yaml.safe_load((ROOT / "docker" / "compose.yaml").read_text())
    test = spec["services"]["console"]["healthcheck"]["test"]
    assert test[0] == "CMD", test
    return list(test[1:])


def run_probe(cmd: list[str], port: int) -> subprocess.CompletedProcess[str]:
    # The same command; only the port is this test's, and ``python`` the one on hand.
    [code] = [c for c in cmd if COMPOSE_URL in c]
    argv = [c.replace(COMPOSE_URL, f"http://127.0.0.1:{port}/") for c in cmd]
    if argv[0] == "python" and shutil.which("python") is None:
        argv[0] = sys.executable
    assert code.count(COMPOSE_URL) == 1
    return subprocess.run(argv, capture_output=True, text=True, timeout=30)


@pytest.fixture(scope="module")
def console() -> Iterator[ServerThread]:
    settings = Settings(
        host="0.0.0.0", port=free_port(), viser=False, token=SecretStr(TOKEN), scene="corridor"
    )
    assert settings.auth == "auto"  # off loopback: the token is required
    with ServerThread(settings) as srv:
        yield srv


def _wait(pred: Any, timeout_s: float = 10.0) -> bool:
    return bool(poll_until(pred, timeout_s))


def test_the_compose_probe_passes_on_a_console_bound_off_loopback(console: ServerThread) -> None:
    cmd = compose_probe()
    # Off loopback every other route wants the token: the old probe (/api/info) got 401.
    assert httpx.get(console.url + "/api/info", timeout=5).status_code == 401
    old = [c.replace("/healthz", "/api/info") for c in cmd]
    assert run_probe(old, console.port).returncode != 0
    probe = run_probe(cmd, console.port)
    assert probe.returncode == 0, probe.stderr


def test_healthz_reveals_only_ok_or_faulted(console: ServerThread) -> None:
    r = httpx.get(console.url + "/healthz", timeout=5)
    assert (r.status_code, r.text) == (200, "ok")
    assert "set-cookie" not in r.headers
    assert httpx.head(console.url + "/healthz", timeout=5).status_code == 200
    # A wrong token is neither needed nor counted, and a locked-out address still gets it.
    for _ in range(12):
        httpx.get(console.url + "/api/state", headers={"Authorization": "Bearer x"}, timeout=5)
    assert httpx.get(console.url + "/api/state", timeout=5).status_code == 429
    r = httpx.get(console.url + "/healthz", headers={"Authorization": "Bearer x"}, timeout=5)
    assert (r.status_code, r.text) == (200, "ok")
    # Only GET and HEAD are open: anything else on the path is behind the guard.
    assert httpx.post(console.url + "/healthz", timeout=5).status_code == 429
    assert console.server is not None
    console.server.config.app.state.token_failures.clear()
    assert httpx.post(console.url + "/healthz", timeout=5).status_code == 401


def test_the_probe_fails_while_the_loop_is_faulted_and_passes_after_reset(
    console: ServerThread,
) -> None:
    assert console.server is not None
    loop = console.server.config.app.state.loop
    os.kill(loop._proc.pid, signal.SIGKILL)
    assert _wait(lambda: httpx.get(console.url + "/healthz", timeout=5).status_code == 503)
    r = httpx.get(console.url + "/healthz", timeout=5)
    assert r.text == "faulted"  # not the reason: that is behind the token
    assert run_probe(compose_probe(), console.port).returncode != 0
    bearer = {"Authorization": f"Bearer {TOKEN}"}
    reset = httpx.post(console.url + "/api/reset", headers=bearer, timeout=120)
    assert reset.status_code == 200, reset.text
    assert _wait(lambda: httpx.get(console.url + "/healthz", timeout=5).text == "ok", 60)
    assert run_probe(compose_probe(), console.port).returncode == 0

"""A real console server on a free loopback port, for the tests that need HTTP for real.

uvicorn runs in a thread; the app's lifespan starts and stops the loop process
(and viser, when the settings ask for it). It binds the settings' host (loopback
unless a test asks otherwise); :attr:`ServerThread.url` is always the loopback one.
:meth:`ServerThread.start` returns once the loop runs: the server answers before
that, and the loop may compile for minutes on a loaded machine, so it waits for as
long as the loop keeps reporting progress (the loop's own start gives up after a
minute without any), not for a fixed time.
"""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Callable
from typing import Any

import uvicorn

from app.console.server import create_app
from app.console.settings import Settings

#: Ports this test process has handed out: never the same one twice (a test asks for
#: the console's and viser's ports one after the other, and the OS may offer a port
#: again once its socket is closed).
_GIVEN: set[int] = set()


def free_port() -> int:
    """A TCP port that was free on 127.0.0.1 a moment ago, and not handed out before."""
    while True:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port: int = s.getsockname()[1]
        if port not in _GIVEN:
            _GIVEN.add(port)
            return port


class ServerThread:
    """``with ServerThread(settings) as srv: ... srv.url``; or :meth:`start` / :meth:`stop`."""

    def __init__(
        self,
        settings: Settings,
        start_timeout_s: float = 90.0,
        wait_loop: bool = True,
        loop_factory: Any = None,
        chaos: bool = False,
    ) -> None:
        self.settings = settings
        self.wait_loop = wait_loop
        self.loop_factory = loop_factory
        self.chaos = chaos
        self.app: Any = None
        self.port = settings.port
        self.url = f"http://127.0.0.1:{self.port}"
        self.start_timeout_s = start_timeout_s
        self.server: uvicorn.Server | None = None
        self.failure: BaseException | None = None
        self.thread: threading.Thread | None = None

    def start(self) -> ServerThread:
        self.app = create_app(self.settings, loop_factory=self.loop_factory, chaos=self.chaos)
        config = uvicorn.Config(
            self.app,
            host=self.settings.host,
            port=self.port,
            log_level="warning",
        )
        self.server = uvicorn.Server(config)
        self.failure: BaseException | None = None
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()
        deadline = time.monotonic() + self.start_timeout_s
        while not self.server.started:
            if not self.thread.is_alive() or time.monotonic() > deadline:
                # uvicorn exits its thread (SystemExit) when a bind or the lifespan's
                # start-up fails, and logs why: say so here too, so a CI log shows it.
                why = "timed out" if self.thread.is_alive() else f"server exited: {self.failure!r}"
                raise RuntimeError(f"server did not start on port {self.port} ({why})")
            time.sleep(0.05)
        if self.wait_loop:
            self.wait_running()
        return self

    def _serve(self) -> None:
        assert self.server is not None
        try:
            self.server.run()
        except BaseException as exc:  # SystemExit included: uvicorn's way out
            self.failure = exc
            raise

    def wait_running(self) -> None:
        """Wait until the loop runs (as long as it reports progress); raise if it failed."""
        start = self.app.state.loop_start
        while not start.done.wait(0.1):
            if self.thread is None or not self.thread.is_alive():
                raise RuntimeError("server stopped while its loop was starting")
        if start.error:
            raise RuntimeError(f"loop did not start: {start.error}")

    def stop(self) -> None:
        if self.server is not None and self.thread is not None:
            self.server.should_exit = True
            self.thread.join(15.0)
        self.server = self.thread = None

    def __enter__(self) -> ServerThread:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


def poll_until(pred: Callable[[], Any], timeout_s: float) -> Any:
    """Poll ``pred`` every 50 ms until it returns something truthy or ``timeout_s``
    passes; return its last value (falsy when the time ran out)."""
    deadline = time.monotonic() + timeout_s
    value = None
    while time.monotonic() < deadline:
        value = pred()
        if value:
            return value
        time.sleep(0.05)
    return value


def wait_until(pred: Callable[[], Any], timeout_s: float = 900.0) -> Any:
    """:func:`poll_until`, but AssertionError when the time runs out (generous by
    default: on a loaded machine with a stale numba cache a loop process's ordinary
    engine alone compiles for minutes)."""
    value = poll_until(pred, timeout_s)
    if value:
        return value
    raise AssertionError("condition not met in time")

"""Shared by the stop-flag tests: a process killed at the instant it checks a stop request."""

from __future__ import annotations

import os
import signal
import time
import warnings
from typing import Any


def killed_while_checking(stop: Any) -> None:
    """Fork a process that checks ``stop`` without pause, as a child does, and SIGKILL it."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # forking a threaded process
        pid = os.fork()
    if pid == 0:
        try:
            while not stop.is_set():
                pass
        finally:
            os._exit(0)
    time.sleep(0.02)
    os.kill(pid, signal.SIGKILL)
    os.waitpid(pid, 0)

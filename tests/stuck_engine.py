"""A console engine whose assembly gets stuck while the loop process's heartbeat goes on.

The loop process builds :class:`StuckEngine` (``options["engine"]``) when asked: it
builds the ordinary engine, creates the file ``options["stuck"]`` (when given), then
blocks its thread on a lock nobody releases (as a driver waiting for ever on a
device's lock or a pipe would), using no CPU and firing no compile event, for at
most :data:`HOLD_MAX_S` (a start that is not given up still ends). Meanwhile the loop
process's heartbeat thread repeats its last report every second, as it does
whatever the assembling thread does.

:class:`BusyEngine` instead works (uses the CPU, as LLVM compiling a large kernel
does) for ``options["busy_s"]`` CPU seconds, firing no compile event either.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from app.console.loop.engine import Engine

SPEC = "stuck_engine:StuckEngine"
"""What ``options["engine"]`` names to build this engine in the loop process."""

#: The longest the assembly stays stuck, seconds.
HOLD_MAX_S = 90.0


def stuck_in_assembly() -> None:
    """Block the calling thread, idle, for :data:`HOLD_MAX_S` (the frame a stack dump names)."""
    lock = threading.Lock()
    lock.acquire()
    lock.acquire(timeout=HOLD_MAX_S)


class StuckEngine(Engine):
    def __init__(self, options: Mapping[str, Any]) -> None:
        super().__init__(options)
        if options.get("stuck"):
            Path(str(options["stuck"])).touch()
        stuck_in_assembly()


def busy_in_assembly(busy_s: float) -> None:
    """Use the CPU for ``busy_s`` seconds of its own time, firing no compile event."""
    t0 = time.thread_time()
    x = 0
    while time.thread_time() - t0 < busy_s:
        x += 1


class BusyEngine(Engine):
    """Assembles for ``options["busy_s"]`` CPU seconds (as a long compilation would)."""

    def __init__(self, options: Mapping[str, Any]) -> None:
        super().__init__(options)
        busy_in_assembly(float(options["busy_s"]))

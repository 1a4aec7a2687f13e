"""What the loop process is doing before it runs: importing, assembling, compiling kernels.

The first start after an install compiles the project's numba kernels (tens of
seconds on a small machine); later starts load them from numba's disk cache. The
loop process reports its progress to the server as ``("progress", {...})`` events,
so the console can print its URL at once and say, on the command line, in
``GET /api/state`` and on the page, what is still being compiled.

:class:`CompileReporter` listens to numba's own compile events (``numba:compile``,
fired for a real compilation and not for a load from the cache), so what it names
is exactly what is being compiled now. A kernel's family is named after its module
(:data:`FAMILIES`).
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from typing import Any

log = logging.getLogger("fuzzyforce.loop")

#: Kernel families by module-name prefix (first match wins), in words for the operator.
FAMILIES: tuple[tuple[str, str], ...] = (
    ("core.geometry", "collision distances"),
    ("core.step", "control step"),
    ("core.fuzzy", "fuzzy inference"),
    ("core.kinematics", "arm kinematics"),
    ("core.layout", "packed tables"),
    ("drivers.sim.motor", "simulated motors"),
    ("drivers.sim.person", "simulated operator"),
    ("drivers.nxt", "NXT joint servo"),
    ("drivers.falcon", "Falcon kinematics"),
    ("app.headless", "headless tick"),
)

#: Phases before the loop runs, in order.
PHASES = ("importing", "assembling", "compiling")

#: Longest gap between two progress events while the loop process assembles its
#: engine, seconds. A thread repeats the current report (LLVM optimising a large
#: kernel reports no event of its own for tens of seconds on a loaded machine, nor
#: does importing a large library), so a start that is slow is told from one that is
#: frozen, which goes silent and is given up. A device that does not answer is its
#: driver's to time out (it fails the start with the driver's reason). Since that
#: thread beats whatever the assembling thread does, each report also carries the
#: assembling thread's activity (:meth:`CompileReporter.activity`): a start whose
#: assembly is stuck (blocked on a lock, say) while the beats go on is told apart too.
HEARTBEAT_S = 1.0


def _cpu_clock_of_this_thread() -> int | None:
    """The CPU-time clock of the calling thread, for reading from another (None: none)."""
    try:
        return time.pthread_getcpuclockid(threading.get_ident())
    except (AttributeError, OSError):  # not on this platform
        return None


def family_of(module: str) -> str:
    """The family a kernel defined in ``module`` belongs to (the module itself if none)."""
    for prefix, name in FAMILIES:
        if module.startswith(prefix):
            return name
    return module


def progress(phase: str, what: str, kernel: str = "", compiled: int = 0) -> dict[str, Any]:
    """One progress report (picklable, JSON-ready)."""
    return {"phase": phase, "what": what, "kernel": kernel, "compiled": compiled}


def describe(report: Mapping[str, Any]) -> str:
    """A report in words: ``compiling collision distances (capsules_to_rows)``."""
    phase = str(report.get("phase", "starting"))
    what = str(report.get("what", ""))
    kernel = str(report.get("kernel", ""))
    text = f"{phase} {what}".strip()
    return f"{text} ({kernel})" if kernel else text


class CompileReporter:
    """Turns numba's compile events into progress reports for ``send``.

    A top-level compilation (a kernel called from Python) is reported when it
    starts; the current report is refreshed every :data:`HEARTBEAT_S`
    (:meth:`beat`), so a long compilation or import still shows progress. Each
    report goes with the assembling thread's :meth:`activity` (``send(report,
    activity)``). ``send`` errors (the server went away) are ignored here: the loop
    process notices that itself. Thread-safe (the beats come from another thread).

    Built on the thread that assembles the engine: the thread whose CPU time
    :meth:`activity` reads.
    """

    def __init__(
        self,
        send: Callable[[dict[str, Any], dict[str, Any]], None],
        clock: Any = time.monotonic,
    ):
        self._send = send
        self._clock = clock
        self._lock = threading.Lock()
        self._depth = 0
        self._last_s = -float("inf")
        self._worker_clock = _cpu_clock_of_this_thread()
        self.compiled = 0
        #: numba compile events seen, started and ended, nested ones too.
        self.events = 0
        self.current: dict[str, Any] = progress("assembling", "the scene, rules and devices")

    def activity(self) -> dict[str, Any]:
        """What the assembling thread has done so far: ``events`` (numba compile events,
        started or ended, nested ones too) and ``cpu_s`` (its CPU time, seconds; None
        where a thread's CPU time cannot be read). Neither moves while it is blocked."""
        cpu_s = None
        if self._worker_clock is not None:
            with contextlib.suppress(OSError):
                cpu_s = time.clock_gettime(self._worker_clock)
        return {"events": self.events, "cpu_s": cpu_s}

    def report(self, report: dict[str, Any]) -> None:
        with self._lock:
            self.current = report
            self._last_s = self._clock()
            with contextlib.suppress(OSError, ValueError):
                self._send(dict(report), self.activity())

    def beat(self) -> None:
        """Refresh the current report if it is due."""
        if self._clock() - self._last_s >= HEARTBEAT_S:
            self.report(dict(self.current, compiled=self.compiled))

    def on_start(self, event: Any) -> None:
        self._depth += 1
        self.events += 1
        fn = getattr(event.data.get("dispatcher"), "py_func", None)
        name = getattr(fn, "__name__", "?")
        if self._depth == 1:
            module = getattr(fn, "__module__", "") or ""
            self.report(progress("compiling", family_of(module), name, self.compiled))
        else:
            self.beat()

    def on_end(self, event: Any) -> None:
        self._depth = max(0, self._depth - 1)
        self.events += 1
        if self._depth == 0:
            self.compiled += 1
            self.report(progress("assembling", "the scene, rules and devices", "", self.compiled))
        else:
            self.beat()


@contextlib.contextmanager
def compile_progress(
    send: Callable[[dict[str, Any], dict[str, Any]], None],
) -> Iterator[CompileReporter]:
    """Report numba's compilations to ``send`` while the block runs (none without numba).

    Entered on the thread that then assembles the engine (see :class:`CompileReporter`).
    """
    reporter = CompileReporter(send)
    reporter.report(reporter.current)
    try:
        from numba.core import event
    except ImportError:  # pragma: no cover - numba is a dependency
        yield reporter
        return

    class _Listener(event.Listener):  # type: ignore[misc]
        def on_start(self, ev: Any) -> None:
            reporter.on_start(ev)

        def on_end(self, ev: Any) -> None:
            reporter.on_end(ev)

    listener = _Listener()
    done = threading.Event()

    def beats() -> None:
        while not done.wait(HEARTBEAT_S / 4):
            reporter.beat()

    beater = threading.Thread(target=beats, name="compile-progress", daemon=True)
    event.register("numba:compile", listener)
    beater.start()
    try:
        yield reporter
    finally:
        done.set()
        beater.join()
        event.unregister("numba:compile", listener)


class LoopStart:
    """Starts a loop (``loop.start(timeout_s)``) on a thread, so the server answers meanwhile.

    :attr:`done` is set once the loop runs or failed to (:attr:`error` says why);
    until then the loop reports itself as starting.
    """

    def __init__(self, loop: Any, timeout_s: float = 60.0) -> None:
        self.loop = loop
        self.timeout_s = timeout_s
        self.done = threading.Event()
        self.error = ""
        self.cancelled = False
        self.t0_s = time.monotonic()
        self._thread = threading.Thread(target=self._run, name="loop-start", daemon=True)

    def begin(self) -> LoopStart:
        self._thread.start()
        return self

    def _run(self) -> None:
        try:
            self.loop.start(self.timeout_s)
        except Exception as exc:  # shown by the state, the routes and serve
            if not self.cancelled:
                self.error = str(exc) or type(exc).__name__
                log.error("%s", self.error)
        finally:
            self.done.set()

    def cancel(self) -> None:
        """The server is shutting down: a failure from here on is the stop's, not news."""
        self.cancelled = True

    def join(self, timeout_s: float = 5.0) -> None:
        self._thread.join(timeout_s)

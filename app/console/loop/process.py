"""The control loop in its own process, and the handle the server holds on it.

Why a process: the 1 kHz loop must not share a GIL with uvicorn, viser and the
JSON encoding of every browser's stream. :class:`LoopProcess` spawns a child
(multiprocessing ``spawn`` context, so nothing of the server's threads is
inherited) that assembles the devices, controller and spread sources from the
settings and runs a wall-clock, deadline-scheduled loop.

Two pipes connect them:

* commands, parent → child: ``(id, kind, payload)`` with ``kind`` one of
  :data:`COMMANDS`. The child polls this pipe once per tick and applies a command
  between two steps, so a step never sees half an edit. Each command is answered
  with an acknowledgement.
* events, child → parent: ``("progress", report, activity)`` while it starts
  (importing, assembling, compiling which kernel, and whether the assembling thread
  is getting anywhere: :mod:`app.console.loop.startup`),
  ``("ready", snapshot)``, ``("snapshot", snapshot)`` at ``snapshot_hz``,
  ``("ack", id, ok, payload_or_reason, snapshot)``, ``("fatal", reason)``. A reader
  thread in the parent keeps only the latest snapshot. A successful edit's
  acknowledgement carries the new rule base or scene and the snapshot taken right
  after it (None when refused), so the parent takes both in one step: a reader never
  sees the edit's version in a snapshot while the rules or scene are still the old.

While it starts (:attr:`LoopProcess.starting`) nothing reaches the devices (they
are opened once everything is compiled); an emergency stop asked for meanwhile is
latched and applied before the first tick, and every other command is refused
(:class:`LoopUnavailableError`, saying what is still compiling).

Snapshots are JSON-ready dicts (lists and floats, SI units, base frame unless a
key says otherwise); see :func:`_snapshot` for the keys.

Edits are validated twice: in the parent (so the API can answer 422 at once
without touching the loop) and again in the child before anything is swapped, so
a rejected edit changes nothing either way.
"""

from __future__ import annotations

import contextlib
import faulthandler
import gc
import itertools
import multiprocessing
import multiprocessing.connection
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Mapping
from typing import Any

from app.console.loop.cpu_latency import CpuLatencyRequest
from app.console.loop.devices import secure_after_loop_death
from app.console.loop.engine import (
    CHAOS_COMMANDS,
    COMMANDS,
    CommandError,
    Engine,
    validate_method,
    validate_params,
    validate_rules,
    validate_scene,
)
from app.console.loop.startup import compile_progress, describe, progress
from app.console.loop.watchdogs import (
    REALTIME_SLEEP_FLOOR_S,
    TickScheduler,
    WallClock,
    log,
)
from app.stop_flag import StopFlag


class LoopUnavailableError(RuntimeError):
    """The loop process is not running or did not answer in time."""


def _terminated(signum: int, frame: Any) -> None:
    raise SystemExit(128 + signum)  # unwinds through the loop's finally: force zero, brake


#: Seconds a starting loop process may take to import its modules before its first
#: report (a fresh interpreter importing numpy, numba, fastapi's models, python-fcl:
#: seconds on an idle machine, a minute or more on a loaded one).
IMPORT_LIMIT_S = 300.0

#: Seconds a starting loop process may go on reporting while the thread assembling its
#: engine gets nowhere: no numba compile event (started or ended, nested ones too), no
#: change of phase, kernel or count compiled, and less than :data:`STALL_CPU_S` of CPU
#: time (its heartbeat thread repeats the report whatever that thread does, so a
#: thread blocked on a lock or a pipe would otherwise be waited for for ever). A
#: compilation, however long, uses CPU the whole time; a device that does not answer
#: is its driver's to time out well within this.
STALL_LIMIT_S = 120.0

#: CPU seconds of the assembling thread that count as getting somewhere (a blocked
#: thread uses none; one polling a device every few milliseconds gets there within
#: :data:`STALL_LIMIT_S`, and is its driver's to time out).
STALL_CPU_S = 0.1

#: The signal on which a loop process writes every thread's stack to its stderr
#: (:mod:`faulthandler`): sent to a start that is given up, just before it is killed,
#: so that the server's log says where it was stuck.
STACKS_SIGNAL = getattr(signal, "SIGUSR1", None)

#: Seconds a start given up waits after :data:`STACKS_SIGNAL` for the stacks to be written.
STACKS_WAIT_S = 0.5


class LoopStartingError(LoopUnavailableError):
    """The loop process is still starting (compiling its kernels); the message says what."""

    #: Seconds after which asking again makes sense.
    retry_after_s = 2


class _ParentGoneError(Exception):
    """The server that started the loop process is gone (the child was re-parented)."""


def _exit_reason(exitcode: int | None) -> str:
    """How a child process ended, in words (``-9`` is 'killed by SIGKILL')."""
    if exitcode is None:
        return "exit status unknown"
    if exitcode < 0:
        try:
            name = signal.Signals(-exitcode).name
        except ValueError:
            name = f"signal {-exitcode}"
        return f"killed by {name}"
    return f"exited with status {exitcode}"


#: Seconds a death's reason waits for the dead loop process's exit status. Its pipes
#: close a moment before the kernel can say how it ended (~0.2 ms, ~10 ms under load
#: on two cores); until then the reason handed out would lack the signal.
EXIT_STATUS_WAIT_S = 0.5


#: Seconds a restart waits for the reader of the dead loop process to finish (it has
#: made the devices safe by then: braking an NXT takes up to
#: :data:`app.console.loop.devices.BRAKE_GIVE_UP_S` after finding the brick), so
#: that the fresh process does not open them meanwhile.
SECURED_WAIT_S = 10.0


#: Housekeeping (a snapshot, a command) starts only with at least this much time left
#: before the next tick's deadline, seconds: a snapshot costs ~0.1 ms, more under load.
HOUSEKEEPING_S = 4e-4


def _raise_priority(nice: int, realtime: int = 0) -> str:
    """Ask the OS to favour the loop over the server, browsers and viser; '' when done.

    A 1 kHz loop sharing a small machine with a software-rendering browser loses
    ticks to plain CPU contention. Real-time priority (``SCHED_FIFO`` at
    ``realtime``, Linux, needs privileges) lets a waking tick preempt everything
    else; failing that, a lower nice value fixes most of it. Without either
    privilege the loop runs at normal priority, and says so.
    """
    notes = []
    _favour_other_threads(nice)
    if realtime > 0 and hasattr(os, "sched_setscheduler"):
        try:
            # Reset on fork: a child of the loop (none today) must not inherit it.
            policy = os.SCHED_FIFO | getattr(os, "SCHED_RESET_ON_FORK", 0)
            os.sched_setscheduler(0, policy, os.sched_param(realtime))
        except (OSError, ValueError) as exc:
            reason = exc.strerror if isinstance(exc, OSError) else str(exc)
            notes.append(f"loop real-time priority refused ({reason}); using nice")
        else:
            return ""
    if nice < 0 and hasattr(os, "setpriority"):
        try:
            os.setpriority(os.PRIO_PROCESS, 0, nice)
        except OSError as exc:
            notes.append(f"loop priority unchanged (nice {nice} refused: {exc.strerror})")
    return "; ".join(notes)


def _favour_other_threads(nice: int) -> None:
    """Give the process's other threads (an NXT's servo thread, a Zenoh callback's) the
    loop's nice value: they serve the loop, and at normal priority on a loaded machine
    they wait in the run queue long enough to trip the arm's watchdog. Linux only
    (each thread has its own nice value there); best effort, silently."""
    if nice >= 0 or not hasattr(os, "setpriority"):
        return
    me = threading.get_native_id()
    try:
        tids = [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        return
    for tid in tids:
        if tid != me:
            with contextlib.suppress(OSError):
                os.setpriority(os.PRIO_PROCESS, tid, nice)


def is_realtime() -> bool:
    """True when the calling thread runs under a real-time policy (FIFO or round robin)."""
    if not hasattr(os, "sched_getscheduler"):
        return False
    policy = os.sched_getscheduler(0) & ~getattr(os, "SCHED_RESET_ON_FORK", 0)
    return policy in (os.SCHED_FIFO, os.SCHED_RR)


def _child_main(
    options: dict[str, Any],
    commands: multiprocessing.connection.Connection,
    events: multiprocessing.connection.Connection,
    stop: StopFlag,
) -> None:
    """Entry point of the loop process: assemble, announce, run until ``stop`` is set."""
    # Ctrl-C reaches the whole process group; the parent decides when the loop stops
    # (after zeroing the force), so the child ignores it instead of dying mid-tick.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    # A stop while still compiling terminates the process (nothing is open yet); once
    # the devices are open, SIGTERM unwinds through safe_stop like any other way out.
    signal.signal(signal.SIGTERM, _terminated)
    if STACKS_SIGNAL is not None:
        # A diagnosis only (stderr may be closed or not a file): never a reason to fail.
        with contextlib.suppress(Exception):
            faulthandler.register(STACKS_SIGNAL, file=sys.stderr, all_threads=True)
    parent_pid = os.getppid()

    def report(progress: dict[str, Any], activity: dict[str, Any]) -> None:
        events.send(("progress", progress, activity))

    try:
        with compile_progress(report):
            engine = _make_engine(options)
            _resume(engine, options.get("resume"))
        rules = engine.systems.to_dict()
    except Exception as exc:
        events.send(("fatal", f"{type(exc).__name__}: {exc}"))
        return
    try:
        _run(engine, rules, options, commands, events, stop, parent_pid)
    finally:
        engine.safe_stop()
        with contextlib.suppress(Exception):
            events.send(("stopped", {}))


def _apply_command(engine: Engine, events: Any, cid: int, kind: str, payload: Any) -> None:
    """Apply one command between two ticks and acknowledge it (a fresh snapshot first)."""
    try:
        result = engine.apply(kind, payload)
        if kind == "set_rules":
            result["rules"] = engine.systems.to_dict()
        if kind == "set_scene":
            result["scene"] = engine.controller.scene.to_dict()
        # The fresh snapshot travels with the ack, so a read right after it sees the
        # edit, and the edit's version never shows before its rules or scene.
        events.send(("ack", cid, True, result, engine.snapshot()))
    except CommandError as exc:
        events.send(("ack", cid, False, {"field": exc.field, "reason": exc.reason}, None))
    except Exception as exc:
        events.send(("ack", cid, False, {"field": "", "reason": repr(exc)}, None))


def _run(
    engine: Engine,
    rules: dict[str, Any],
    options: dict[str, Any],
    commands: multiprocessing.connection.Connection,
    events: multiprocessing.connection.Connection,
    stop: StopFlag,
    parent_pid: int,
) -> None:
    """Announce the engine, then tick until ``stop`` is set or the parent goes away."""
    # What was asked while compiling (an emergency stop: nothing else is sent then)
    # is applied before the first tick.
    while commands.poll(0):
        _apply_command(engine, events, *commands.recv())
    # Only now: building the engine (loading or compiling kernels) takes seconds, and
    # must not run at real-time priority.
    note = _raise_priority(int(options.get("loop_nice", -10)), int(options.get("loop_realtime", 0)))
    if note:
        engine.notes.append(note)
    latency = CpuLatencyRequest()
    asked = options.get("loop_cpu_latency_us", "off")
    if asked != "off":
        note = latency.hold(int(asked))
        if note:
            engine.notes.append(note)
        engine.cpu_latency_us = latency.latency_us
    engine.loop_wait = wait_mode(options)
    ready = {
        "snapshot": engine.snapshot(),
        "rules": rules,
        "scene": engine.controller.scene.to_dict(),
    }
    events.send(("ready", ready))
    snap_every = max(1, round(engine.hz / float(options.get("snapshot_hz", 60.0))))
    scheduler = TickScheduler(wait_clock(options), 1.0 / engine.hz)
    ticks = itertools.count()
    status = engine.status
    # A recording's tap (one row per tick into a preallocated shared ring), when asked.
    tap = _recording_tap(options.get("record_ring"))
    snapshot_due = False
    command_starved = False
    waited = 0
    collector = _Collector()

    def between(slack_s: float) -> None:
        # Runs after each tick, in the slack before the next deadline (never inside a
        # step): publish the state, or apply one command, or collect garbage
        # (_Collector). Each waits for a tick with room for it (HOUSEKEEPING_S) rather
        # than make the next tick late; a change of status is published at once.
        # (A loop with no such room for a whole snapshot period does it anyway.)
        nonlocal snapshot_due, waited, command_starved
        if os.getppid() != parent_pid:
            raise _ParentGoneError
        if tap is not None:
            tap.put(engine)
        snapshot_due = snapshot_due or next(ticks) % snap_every == 0
        forced = slack_s <= HOUSEKEEPING_S and waited >= snap_every
        room = forced or slack_s > HOUSEKEEPING_S
        waited = 0 if room else waited + 1
        # A loop with no slack at all (every tick overruns) alternates its forced turns
        # between a snapshot and a command, so that commands (a reset, an e-stop) still
        # get through.
        commands_turn = forced and command_starved and commands.poll(0)
        changed = engine.status != status
        if not changed and snapshot_due and room and not forced and engine.explanation_due():
            # The fuzzy explanation (~0.2 ms) gets a slot of its own, the snapshot the
            # next one (a change of status does not wait; a command's acknowledgement,
            # rare, still builds both in its slot).
            engine.explanation()
        elif changed or (snapshot_due and room and not commands_turn):
            events.send(("snapshot", engine.snapshot()))
            snapshot_due = False
            command_starved = forced
        elif room and commands.poll(0):  # one command per tick
            command_starved = False
            _apply_command(engine, events, *commands.recv())
        elif room and collector.due():
            collector.collect()

    try:
        while not stop.is_set():
            status = engine.status
            scheduler.run_tick(engine, between)
    except (_ParentGoneError, BrokenPipeError, EOFError, OSError):
        pass  # the parent went away: the caller zeroes the force and brakes
    finally:
        collector.close()
        latency.release()


def wait_mode(options: Mapping[str, Any]) -> str:
    """The loop's wait between ticks, ``nap`` or ``sleep``, from the ``loop_wait`` option.

    ``auto`` (the default) naps on a machine with two cores or more when the arm is
    simulated: the loop then keeps one core busy (spinning to each deadline), which
    leaves the others to the server. It sleeps instead on a single core (the spin
    would starve the server) and with a real NXT, whose servo thread shares the loop
    process's interpreter lock: a spinning loop hands the lock over only during its
    naps, which slows the servo's telegram exchanges to about one a millisecond.
    """
    mode = str(options.get("loop_wait", "auto"))
    if mode == "auto":
        shares_lock = str(options.get("arm", "sim")) != "sim"
        return "nap" if (os.cpu_count() or 1) >= 2 and not shares_lock else "sleep"
    if mode not in ("nap", "sleep"):
        raise ValueError(f"loop_wait: must be 'auto', 'nap' or 'sleep', got {mode!r}")
    return mode


def wait_clock(options: Mapping[str, Any]) -> WallClock:
    """The loop's clock and wait (:class:`WallClock`) from its options (see :func:`wait_mode`)."""
    spin_s = float(options.get("loop_spin_us", 200.0)) * 1e-6
    nap_s = None
    if wait_mode(options) == "nap":
        nap_s = float(options.get("loop_nap_us", 100.0)) * 1e-6
    realtime = is_realtime()
    floor_s = REALTIME_SLEEP_FLOOR_S if realtime else 0.0
    return WallClock(spin_s, nap_s=nap_s, yield_spin=realtime, floor_s=floor_s)


class _Collector:
    """Python's cyclic garbage collector, run in the housekeeping slot, never inside a tick.

    Left automatic, a collection starts inside whichever allocation crosses its
    threshold, tick or not, and a full one walks every object of the process (numba,
    FCL, numpy: ~0.3 s measured). Here everything built before the loop is frozen (a
    full collection then walks only what the loop made since) and automatic collection
    is off; the slot runs the generations on the same schedule as Python would (the
    youngest once 700 objects accumulate, the next every 10th, the oldest every 100th).
    """

    THRESHOLD = 700

    def __init__(self) -> None:
        gc.freeze()
        gc.disable()
        self.runs = 0

    def due(self) -> bool:
        return gc.get_count()[0] >= self.THRESHOLD

    def collect(self) -> None:
        self.runs += 1
        gc.collect(2 if self.runs % 100 == 0 else 1 if self.runs % 10 == 0 else 0)

    def close(self) -> None:
        gc.enable()


def _make_engine(options: Mapping[str, Any]) -> Engine:
    """The engine the options name (``engine``: ``"module:Class"``, a subclass of
    :class:`Engine`, e.g. the operator's site of a two-site setup), else :class:`Engine`."""
    spec = options.get("engine")
    if not spec:
        return Engine(options)
    import importlib

    module, _, name = str(spec).partition(":")
    cls = getattr(importlib.import_module(module), name)
    if not (isinstance(cls, type) and issubclass(cls, Engine)):
        raise TypeError(f"engine: {spec!r} is not an Engine")
    engine: Engine = cls(options)
    return engine


#: What a fresh loop process takes over from the one that died, in the order applied.
RESUMED = ("set_scene", "set_rules", "set_params", "set_method")


def _resume(engine: Engine, resume: Mapping[str, Any] | None) -> None:
    """Put the edits of the loop that died back: its scene, rules, params and method.

    ``resume`` maps each of :data:`RESUMED` to its command's payload. An engine whose
    scene is not its own (``Engine.scene_is_local`` False: a replica of another
    site's) keeps the scene it was built with. A payload the fresh engine refuses is
    left out and said in the engine's notes; the rest still applies.
    """
    if not resume:
        return
    for kind in RESUMED:
        payload = resume.get(kind)
        if payload is None or (kind == "set_scene" and not engine.scene_is_local):
            continue
        try:
            engine.apply(kind, payload)
        except CommandError as exc:
            engine.notes.append(
                f"after the restart, the edited {kind.removeprefix('set_')} was not kept "
                f"({exc.field}: {exc.reason})"
            )


def _recording_tap(spec: Any) -> Any:
    """The recording's per-tick hook for a ring spec (None: not recording)."""
    if spec is None:
        return None
    from app.recording.ring import EngineTap, SampleRing

    return EngineTap(SampleRing.attach(spec))


class LoopProcess:
    """The server's handle on the control-loop child process.

    Thread-safe: API handlers and the scene updater may call it concurrently.

    Args:
        options: the picklable settings (:meth:`app.console.settings.Settings.loop_options`).
    """

    def __init__(self, options: Mapping[str, Any]) -> None:
        self.options = dict(options)
        self._ctx = multiprocessing.get_context("spawn")
        self._proc: Any = None
        self._cmd_parent: multiprocessing.connection.Connection | None = None
        self._evt_parent: multiprocessing.connection.Connection | None = None
        self._stop: StopFlag | None = None
        self._reader: threading.Thread | None = None
        self._lock = threading.Lock()
        self._send_lock = threading.Lock()
        self._stop_lock = threading.Lock()
        self._cond = threading.Condition(self._lock)
        self._snapshot: dict[str, Any] = {}
        self._rules: dict[str, Any] = {}
        self._scene: dict[str, Any] = {}
        self._acks: dict[int, tuple[bool, Any]] = {}
        self._ids = itertools.count(1)
        self._ready = False
        self._fatal = ""
        self._eof = False
        self._snapshots_seen = 0
        self._stopping = False
        self._death = ""
        self._death_pending = False  # died, its exit status (the reason's end) not yet known
        self._death_notes: list[str] = []
        self._death_t: float | None = None
        self._launched_t: float | None = None
        self._progress: dict[str, Any] = progress("importing", "the loop's modules")
        self._progress_t = 0.0
        self._reported = False
        # The last report that showed the assembling thread getting somewhere (when,
        # what it said, and that thread's activity then); see STALL_LIMIT_S.
        self._advanced_t = 0.0
        self._advanced: tuple[Any, ...] = ()
        self._advanced_cpu_s: float | None = None
        self._estop_latched = False
        self._orphans: set[int] = set()  # commands sent while starting, answered unawaited
        #: Seconds from launch to the loop's first tick (None until it runs).
        self.started_in_s: float | None = None
        #: The stall bound of every start, restarts included (see :data:`STALL_LIMIT_S`).
        self.stall_s = STALL_LIMIT_S
        #: Called with every event message from the child, on the reader thread
        #: (a recording listens here); it must not block.
        self.on_event: Callable[[tuple[Any, ...]], None] | None = None

    # ------------------------------------------------------------ lifecycle

    def start(self, timeout_s: float = 60.0, stall_s: float | None = None) -> None:
        """Spawn the child and wait until it has assembled everything.

        Args:
            timeout_s: the longest the child may go without reporting progress once
                it has reported (it repeats its report every second while it imports
                and compiles): a first start compiling for minutes on a loaded
                machine is waited for, a frozen child is not. Before its first
                report (the interpreter importing the loop's modules) it has
                :data:`IMPORT_LIMIT_S`.
            stall_s: the longest its reports may go on while the thread assembling
                the engine gets nowhere (None: :attr:`stall_s`; see :data:`STALL_LIMIT_S`).

        Raises:
            LoopUnavailableError: the child failed to start (the reason is in the message).
        """
        self.launch()
        self.wait_started(timeout_s, stall_s)

    def launch(self) -> None:
        """Spawn the child and return at once; :attr:`starting` until it runs."""
        self._eof = False
        self._fatal = ""
        self._stopping = False
        self._ready = False
        self._orphans = set()
        self.started_in_s = None
        self._launched_t = self._progress_t = self._advanced_t = time.monotonic()
        self._progress = progress("importing", "the loop's modules")
        self._reported = False
        self._advanced = ()
        self._advanced_cpu_s = None
        cmd_child, self._cmd_parent = self._ctx.Pipe(duplex=False)
        self._evt_parent, evt_child = self._ctx.Pipe(duplex=False)
        self._stop = StopFlag(self._ctx)
        self._proc = self._ctx.Process(
            target=_child_main,
            args=(self.options, cmd_child, evt_child, self._stop),
            name="fuzzyforce-loop",
            daemon=True,
        )
        self._proc.start()
        cmd_child.close()
        evt_child.close()
        if self._estop_latched:  # asked for before the process existed
            self._send_orphan("estop")
        self._reader = threading.Thread(target=self._read_events, name="loop-events", daemon=True)
        self._reader.start()

    def wait_started(self, timeout_s: float = 60.0, stall_s: float | None = None) -> None:
        """Wait until the launched child runs, as long as it keeps reporting progress
        and its reports show it getting somewhere (see :meth:`start` for the bounds).

        A start given up is killed, after its threads' stacks were written to its
        stderr (:data:`STACKS_SIGNAL`).

        Raises:
            LoopUnavailableError: it failed, exited, was silent for too long, or was
                stuck for too long while its heartbeat went on.
        """

        def over() -> bool:
            return self._ready or bool(self._fatal) or self._eof

        if stall_s is None:
            stall_s = self.stall_s
        stuck = ""
        with self._cond:
            while not over():
                now = time.monotonic()
                limit_s = timeout_s if self._reported else max(timeout_s, IMPORT_LIMIT_S)
                silent_s = now - self._progress_t
                if silent_s >= limit_s:
                    stuck = f"no progress for {limit_s:g} s (last: {describe(self._progress)})"
                    break
                left_s = limit_s - silent_s
                if self._reported:
                    stalled_s = now - self._advanced_t
                    if stalled_s >= stall_s:
                        stuck = (
                            f"stuck for {stall_s:g} s while {describe(self._progress)}: "
                            "no kernel compiled, no change of phase, no work done; "
                            "only its heartbeat went on"
                        )
                        break
                    left_s = min(left_s, stall_s - stalled_s)
                self._cond.wait_for(over, min(left_s, 1.0))
            ok = self._ready
        if self._fatal or self._eof or not ok:
            reason = self._fatal or ("the process exited" if self._eof else stuck)
            if stuck and self._dump_stacks():
                reason += "; its threads' stacks were asked for, on its stderr"
            self.stop()
            raise LoopUnavailableError(f"control loop failed to start: {reason}")
        with self._cond:  # a fault for a death before this start ends here
            self._death = ""
            self._death_pending = False
            self._death_notes = []
            self._death_t = None

    def _dump_stacks(self) -> bool:
        """Have the starting child write every thread's stack to its stderr; whether asked.

        The child registers the handler as soon as it runs its own code; one still
        importing its modules is ended by the signal instead (it is killed next anyway).
        """
        proc = self._proc
        if STACKS_SIGNAL is None or proc is None or proc.pid is None or not proc.is_alive():
            return False
        try:
            os.kill(proc.pid, STACKS_SIGNAL)
        except OSError:
            return False
        proc.join(STACKS_WAIT_S)  # written from the signal handler: at once unless frozen
        return True

    def stop(self, timeout_s: float = 5.0) -> None:
        """Ask the child to zero the force, close the devices and exit; kill it if it hangs."""
        with self._stop_lock:  # the server's shutdown and a failed start may both stop it
            self._stop_child(timeout_s)

    def _stop_child(self, timeout_s: float) -> None:
        proc = self._proc
        if proc is None:
            return
        self._stopping = True
        if self._stop is not None:
            self._stop.set()
        # A stopped child (SIGSTOP, a tracer's stop: state T or t in /proc) sees neither
        # the flag nor a SIGTERM until it is continued, so waiting on it only delays the
        # kill that ends it anyway: killed at once. (No /proc: the waits below, then the kill.)
        state = b""
        if proc.pid is not None and proc.is_alive():
            with contextlib.suppress(OSError):
                with open(f"/proc/{proc.pid}/stat", "rb") as fh:
                    stat = fh.read()
                state = stat[stat.rfind(b")") + 1 :].split()[0]  # the name may hold ")"
        if state in (b"T", b"t"):
            proc.kill()
            proc.join(1.0)
        if not self._ready and proc.is_alive():
            # Still compiling: nothing is open to zero or brake, so no need to wait for
            # a first tick (were the devices just opened, SIGTERM unwinds through safe_stop).
            proc.terminate()
        proc.join(timeout_s)
        if proc.is_alive():
            proc.terminate()
            proc.join(1.0)
        if proc.is_alive():  # frozen (stopped, or stuck in C): only a kill ends it
            proc.kill()
            proc.join(1.0)
        # The event reader first: the process is gone, so its pipe ends and the reader
        # leaves. Closing the pipe under a reader still inside recv() breaks the read
        # half-way (seen under load: a TypeError from the closed handle).
        if self._reader is not None:
            self._reader.join(1.0)
        for conn in (self._cmd_parent, self._evt_parent):
            if conn is not None:
                with contextlib.suppress(OSError):
                    conn.close()
        self._proc = None
        with self._cond:
            self._ready = False
            self._cond.notify_all()

    @property
    def alive(self) -> bool:
        return self._proc is not None and self._proc.is_alive() and self._ready

    @property
    def pid(self) -> int | None:
        """The loop process's id while it runs (None otherwise)."""
        proc = self._proc
        return proc.pid if proc is not None and proc.is_alive() else None

    @property
    def starting(self) -> bool:
        """Not yet running, and neither failed nor stopped (also before :meth:`launch`)."""
        return not (self._ready or self._fatal or self._eof or self._stopping or self._death)

    def startup(self) -> dict[str, Any]:
        """What the starting child reports: ``phase``, ``what``, ``kernel``, ``compiled``
        (kernels compiled so far), ``elapsed_s``, ``estop_pending``, and ``starting`` in words."""
        with self._lock:
            report = dict(self._progress)
            t0 = self._launched_t
            latched = self._estop_latched
        report["elapsed_s"] = 0.0 if t0 is None else round(time.monotonic() - t0, 3)
        report["estop_pending"] = latched
        report["starting"] = describe(report)
        return report

    def starting_state(self) -> dict[str, Any]:
        """The state while starting: ``status`` ``"starting"``, what it is doing, no force."""
        report = self.startup()
        return {
            "status": "starting",
            "starting": report.pop("starting"),
            "startup": report,
            "estop_pending": report["estop_pending"],
            "device_force": [0.0, 0.0, 0.0],
        }

    def _unavailable(self) -> LoopUnavailableError:
        """Why a command or a read cannot be answered now."""
        if self.starting:
            report = self.startup()
            return LoopStartingError(
                f"control loop is starting ({report['starting']}, {report['elapsed_s']:.0f} s"
                " so far): only an emergency stop is taken until it runs"
            )
        return LoopUnavailableError(self._fatal or "control loop is not running")

    @property
    def died(self) -> str:
        """Why the loop process died unasked ('' while it runs or after a clean stop)."""
        with self._cond:
            return self._death_reason()

    def _death_reason(self) -> str:
        """:attr:`died`, with the lock held: just after the death is noticed, waits for
        the exit status (at most about :data:`EXIT_STATUS_WAIT_S`), so that every reason
        handed out says how the process ended (``killed by SIGKILL``)."""
        self._cond.wait_for(lambda: not self._death_pending, 2 * EXIT_STATUS_WAIT_S)
        return self._death

    @property
    def died_at_s(self) -> float | None:
        """When the death was noticed, ``time.monotonic()`` seconds (None: no death)."""
        return self._death_t

    @property
    def available(self) -> bool:
        """Running, or died and held as a fault (a reset starts a fresh process)."""
        with self._lock:
            self._notice_exit_locked()
        return self.alive or bool(self._death)

    def _read_events(self) -> None:
        conn = self._evt_parent
        proc = self._proc
        assert conn is not None and proc is not None
        sentinel = proc.sentinel
        while True:
            try:
                # The process's sentinel as well as the pipe: a death is seen at once
                # even if something else still held the pipe's other end.
                ready = multiprocessing.connection.wait([conn, sentinel])
                if conn not in ready:
                    break
                msg = conn.recv()
            except (EOFError, OSError):
                break
            except TypeError:
                # The pipe was closed while recv() read it (a reader that outlived the
                # stop's wait for it): the process is gone, so is the rest of its events.
                if not conn.closed:
                    raise
                break
            kind = msg[0]
            if self.on_event is not None:
                try:
                    self.on_event(msg)
                except Exception as exc:  # a listener's bug must not stop the events
                    log.warning("loop event listener failed: %r", exc)
            with self._cond:
                if self._replaced(proc):
                    break
                if kind == "snapshot":
                    self._snapshot = msg[1]
                    self._snapshots_seen += 1
                elif kind == "progress":
                    self._progress = dict(msg[1])
                    self._progress_t = time.monotonic()
                    self._reported = True
                    self._note_activity(msg[2] if len(msg) > 2 else {})
                elif kind == "ack" and msg[1] in self._orphans:
                    self._orphans.discard(msg[1])
                    if len(msg) > 4 and msg[4] is not None:
                        self._snapshot = msg[4]
                        self._snapshots_seen += 1
                elif kind == "ack":
                    cid, ok, payload = msg[1], msg[2], msg[3]
                    if len(msg) > 4 and msg[4] is not None:
                        self._snapshot = msg[4]
                        self._snapshots_seen += 1
                    if ok and isinstance(payload, dict) and "rules" in payload:
                        self._rules = payload.pop("rules")
                    if ok and isinstance(payload, dict) and "scene" in payload:
                        self._scene = payload.pop("scene")
                    self._acks[cid] = (ok, payload)
                elif kind == "ready":
                    self._snapshot = msg[1]["snapshot"]
                    self._rules = msg[1]["rules"]
                    self._scene = msg[1].get("scene", {})
                    self._ready = True
                    self._estop_latched = False
                    if self._launched_t is not None:
                        self.started_in_s = time.monotonic() - self._launched_t
                elif kind == "fatal":
                    self._fatal = msg[1]
                self._cond.notify_all()
        with self._cond:
            # A reader that lagged behind a restart (its process already replaced by a
            # fresh one) must not mark the fresh one exited or not ready.
            replaced = self._replaced(proc)
            died = not replaced and self._ready and not self._stopping
            if not replaced:
                self._ready = False
                self._eof = True
            if died:  # faulted at once (never 'not running' in between); why follows
                self._mark_dead_locked()
            self._cond.notify_all()
        if died:
            self._on_death(proc)

    def _replaced(self, proc: Any) -> bool:
        """A fresh process was launched since ``proc`` (lock held)."""
        return self._proc is not None and self._proc is not proc

    def _note_activity(self, activity: Mapping[str, Any]) -> None:
        """A progress report arrived (lock held): did the assembling thread get anywhere
        since the last one that did? (A repeated report with nothing new did not.)"""
        report = self._progress
        seen = (
            report.get("phase"),
            report.get("what"),
            report.get("kernel"),
            report.get("compiled"),
            activity.get("events"),
        )
        cpu_s = activity.get("cpu_s")
        worked = (
            isinstance(cpu_s, (int, float))
            and self._advanced_cpu_s is not None
            and cpu_s - self._advanced_cpu_s >= STALL_CPU_S
        )
        if seen != self._advanced or worked:
            self._advanced = seen
            self._advanced_t = self._progress_t
            self._advanced_cpu_s = float(cpu_s) if isinstance(cpu_s, (int, float)) else None

    def _mark_dead_locked(self) -> None:
        """Fault at once on a death (lock held); :meth:`_on_death` then says how it ended."""
        if not self._death:
            self._death = "control loop process died"
            self._death_pending = True
        if self._death_t is None:
            self._death_t = time.monotonic()

    def _notice_exit_locked(self) -> None:
        """A loop process that has exited while its pipes are not yet seen closed (lock
        held): faulted from now on, not 'not running' (the reader thread secures the
        devices and names the signal once it sees the pipes close)."""
        proc = self._proc
        ready = self._ready and not self._stopping and not self._death
        if ready and proc is not None and not proc.is_alive():
            self._mark_dead_locked()

    def _on_death(self, proc: Any) -> None:
        """The loop process died unasked (already faulted): say how, make the devices safe."""
        # The pipes closed a moment before the kernel has the exit status; readers of
        # the reason wait meanwhile (see _death_reason).
        proc.join(EXIT_STATUS_WAIT_S)
        reason = f"control loop process died ({_exit_reason(proc.exitcode)})"
        with self._cond:
            self._death = reason
            self._death_pending = False
            self._cond.notify_all()
        log.error("%s; zeroing the haptic force and braking the arm", reason)
        notes = secure_after_loop_death(self.options)
        for note in notes:
            log.warning("after the loop's death: %s", note)
        with self._cond:
            self._death_notes = notes
            self._cond.notify_all()

    def wait_died(self, timeout_s: float = 2.0) -> float | None:
        """Wait until a death of the loop process was noticed; when (see :attr:`died_at_s`).

        None when no death was noticed within ``timeout_s``.
        """
        with self._cond:
            self._cond.wait_for(lambda: self._death_t is not None, timeout_s)
            return self._death_t

    def wait_secured(self, timeout_s: float = 5.0) -> list[str]:
        """After a death: wait until the devices were made safe; what was done."""
        with self._cond:
            self._cond.wait_for(lambda: bool(self._death_notes), timeout_s)
            return list(self._death_notes)

    def _faulted_snapshot(self) -> dict[str, Any]:
        """The latest state, marked faulted with the death's reason (force zero)."""
        reason = self._death_reason()
        snap = dict(self._snapshot)
        entry = {"t_s": snap.get("t_s", 0.0), "reason": reason}
        snap.update(
            status="faulted",
            fault=reason,
            fault_t_s=snap.get("t_s", 0.0),
            fault_log=[*snap.get("fault_log", []), entry],
            device_force=[0.0, 0.0, 0.0],
            notes=[*snap.get("notes", []), *self._death_notes],
        )
        return snap

    # ------------------------------------------------------------ queries

    def snapshot(self) -> dict[str, Any]:
        """The latest state (JSON-ready; see :func:`_snapshot`). Raises if not running."""
        with self._lock:
            self._notice_exit_locked()
            if self._death:
                return self._faulted_snapshot()
            ready = self._ready
            snap = self._snapshot
        if not ready:
            raise self._unavailable()
        return snap

    def rules(self) -> dict[str, Any]:
        """The rule base the loop is using (JSON form). Raises while it starts."""
        with self._lock:
            known = self._ready or bool(self._death)
            rules = self._rules
        if not known:
            raise self._unavailable()
        return rules

    def scene(self) -> dict[str, Any]:
        """The scene the loop is using (the scene-file form). Raises while it starts."""
        with self._lock:
            known = self._ready or bool(self._death)
            scene = self._scene
        if not known:
            raise self._unavailable()
        return scene

    def set_scene(self, data: Mapping[str, Any]) -> dict[str, Any]:
        """Validate here, then swap the loop's collision world; returns the new scene."""
        validate_scene(data)
        self.command("set_scene", dict(data))
        return self.scene()

    def wait_snapshot(self, after: int, timeout_s: float = 1.0) -> dict[str, Any]:
        """Block until more than ``after`` snapshots have arrived; returns the latest."""
        with self._cond:
            self._cond.wait_for(lambda: self._snapshots_seen > after or not self._ready, timeout_s)
            return self._snapshot

    @property
    def snapshots_seen(self) -> int:
        return self._snapshots_seen

    # ------------------------------------------------------------ commands

    def command(self, kind: str, payload: Any = None, timeout_s: float = 5.0) -> Any:
        """Send a command, wait for the child's acknowledgement, return its result.

        Raises:
            CommandError: the child refused it (nothing changed).
            LoopUnavailableError: the loop is not running or did not answer in time.
        """
        chaos = kind in CHAOS_COMMANDS and bool(self.options.get("chaos"))
        if kind not in COMMANDS and not chaos:
            raise CommandError("kind", f"unknown command {kind!r}")
        cid = next(self._ids)
        with self._send_lock:
            if not self.alive or self._cmd_parent is None:
                raise self._unavailable()
            try:
                self._cmd_parent.send((cid, kind, payload))
            except (OSError, BrokenPipeError) as exc:
                raise LoopUnavailableError(f"control loop is gone: {exc}") from None
        with self._cond:
            got = self._cond.wait_for(lambda: cid in self._acks or not self._ready, timeout_s)
            if cid not in self._acks:
                reason = "loop stopped" if got else f"no acknowledgement within {timeout_s:g} s"
                raise LoopUnavailableError(f"{kind}: {reason}")
            ok, result = self._acks.pop(cid)
        if not ok:
            raise CommandError(str(result.get("field", "")), str(result.get("reason", "")))
        return result

    def set_rules(self, data: Mapping[str, Any]) -> dict[str, Any]:
        """Validate here, then in the child; returns the new rule base (JSON form)."""
        validate_rules(data, backend="numpy")
        self.command("set_rules", dict(data))
        return self.rules()

    def set_method(self, method: str, static_sigma_m: float | None = None) -> Any:
        validate_method(method)
        if static_sigma_m is not None:
            validate_params({"static_sigma_m": static_sigma_m})
        return self.command("set_method", {"method": method, "static_sigma_m": static_sigma_m})

    def set_params(self, params: Mapping[str, Any]) -> Any:
        validate_params(params)
        return self.command("set_params", dict(params))

    def estop(self) -> Any:
        """Stop now; while starting, latched: the loop's first tick is already stopped."""
        if self._death:
            return {"status": "faulted", "fault": self.died}  # nothing left running to stop
        with self._send_lock:
            if self.starting:
                if not self._estop_latched:
                    with self._lock:
                        self._estop_latched = True
                    # The child reads it before its first tick (or, sent just as it
                    # announced itself, between its first two ticks, as a running stop);
                    # before the process exists, launch() sends it.
                    if self._cmd_parent is not None:
                        self._send_orphan("estop")
                return {"status": "starting", "estop_pending": True}
        return self.command("estop")

    def _send_orphan(self, kind: str) -> None:
        """Send a command whose acknowledgement nobody waits for (it is dropped)."""
        assert self._cmd_parent is not None
        cid = next(self._ids)
        with self._lock:
            self._orphans.add(cid)
        try:
            self._cmd_parent.send((cid, kind, None))
        except (OSError, BrokenPipeError) as exc:
            raise LoopUnavailableError(f"control loop is gone: {exc}") from None

    def reset(self) -> Any:
        """Leave a stop or a fault; after the process died, start a fresh one.

        Raises:
            LoopUnavailableError: the fresh process failed to start (the reason says why).
        """
        if self._death:
            self.restart()
            return {"status": "running"}
        return self.command("reset")

    def _edits_in_force(self) -> dict[str, Any]:
        """The scene, rules, params and method the loop last reported (see :func:`_resume`)."""
        with self._cond:
            snap = self._snapshot
            out: dict[str, Any] = {
                "set_scene": dict(self._scene) or None,
                "set_rules": dict(self._rules) or None,
                "set_params": dict(snap.get("params") or {}) or None,
            }
            if snap.get("method"):
                out["set_method"] = {"method": snap["method"]}
        return out

    def restart(self, timeout_s: float = 60.0) -> None:
        """Start a fresh loop process after the last one died, with the same options
        and the edits in force when it died (scene, rules, params, method); the bounds
        on its start are :meth:`start`'s (its stall bound: :attr:`stall_s`).

        Raises:
            LoopUnavailableError: it failed to start; the loop stays faulted, saying why.
        """
        with self._send_lock:
            death = self.died
            if not death:
                return  # another caller restarted it meanwhile
            # The fresh process starts from the edits in force, not the start-up files.
            self.options["resume"] = self._edits_in_force()
            if self._reader is not None:
                self._reader.join(SECURED_WAIT_S)
            self.stop()
            try:
                self.start(timeout_s)  # (a subclass's start may take only that)
            except LoopUnavailableError as exc:
                with self._cond:
                    self._death = f"{death}; a fresh loop process failed to start: {exc}"
                raise
            log.warning("fresh control loop process started after: %s", death)

"""A recording in progress: the ring, the writer (a process or a thread) and its drain loop.

:class:`Recorder` owns a :class:`app.recording.ring.SampleRing` and starts a writer
that drains it into a :class:`app.recording.writer.McapSession`:

* ``process=True`` (the console): the writer is a spawned process and the ring is in
  shared memory, so encoding and compression share neither the loop's GIL nor its
  process; the loop process only copies a row per tick.
* ``process=False`` (headless runs, which may run inside pool workers that cannot
  have children): a daemon thread, with a lossless ring (simulated time can wait).

Events (rule edits, parameter changes, faults, resets, e-stops) and ``/state``
messages go to the writer through a queue; nothing here blocks the caller.
A write failure (disk full, path gone) stops the recording with a message on
stderr and in :attr:`Recorder.error`; the loop goes on.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import queue
import sys
import threading
import time
from pathlib import Path
from typing import Any

from app.recording.ring import (
    WRITER_RUNNING,
    WRITER_STOPPED,
    RingSpec,
    SampleRing,
)
from app.recording.writer import McapSession, RecordingError, SessionConfig
from app.stop_flag import StopFlag

#: Rows taken from the ring at a time: small enough that the flush and the size limit
#: are looked at every half second or so even when the writer is behind.
DRAIN_ROWS = 512

#: How long a writer that stopped by itself has to say why before it is called lost, s.
REPORT_GRACE_S = 10.0


def check_writable(directory: str | Path) -> Path:
    """Create ``directory`` if needed and prove a file can be written there.

    Raises:
        RecordingError: naming the directory and the OS's reason.
    """
    d = Path(directory)
    try:
        d.mkdir(parents=True, exist_ok=True)
        probe = d / f".fuzzyforce-probe-{os.getpid()}"
        with open(probe, "wb") as fh:
            fh.write(b"\0" * 4096)
            fh.flush()
            os.fsync(fh.fileno())
        probe.unlink()
    except OSError as exc:
        raise RecordingError(f"--record {d}: cannot write there ({exc.strerror or exc})") from None
    return d


def record_option_error(directory: str | Path | None) -> str | None:
    """Why ``--record DIR`` cannot be used, or None (also when the option is absent).

    The command-line check shared by the runs that record one file per trial: the
    directory is proved writable (:func:`check_writable`) before any trial runs.
    """
    if directory is None:
        return None
    try:
        check_writable(directory)
    except RecordingError as exc:
        return str(exc)
    return None


def drain_loop(
    cfg: SessionConfig,
    ring: SampleRing,
    events: Any,
    stop: Any,
    report: Any,
    parent_pid: int | None = None,
) -> None:
    """The writer: drain rows and events into the file until ``stop`` is set (then finish).

    The file opens once the producer has set the ring's epoch (its first sample, or
    the headless tap's start). ``report.put`` receives ``("ready",)``, then
    ``("error", message)`` or ``("done", totals)``.
    """
    session: McapSession | None = None
    pending: list[Any] = []
    last_flush = time.monotonic()
    last_t = 0.0
    ring.writer_state = WRITER_RUNNING
    report.put(("ready",))
    try:
        # The slow part (imports, the arm's URDF, the scene's meshes) while the loop
        # starts; the ring holds its first samples meanwhile, and the first file opens
        # with the first of them.
        try:
            prepared = McapSession(cfg)
        except RecordingError:
            raise
        except Exception as exc:
            raise RecordingError(f"{cfg.path}: the recording cannot start ({exc})") from None
        while True:
            rows, dropped = ring.drain(DRAIN_ROWS)
            if session is None and ring.epoch_ns:
                prepared.begin(ring.epoch_ns)
                session = prepared
            got_event = False
            while True:
                try:
                    item = events.get_nowait()
                except queue.Empty:
                    break
                except (EOFError, OSError):
                    break
                got_event = True
                pending.append(item)
            if session is not None:
                if dropped:
                    session.drops(dropped, float(rows[0, 0]) if rows.shape[0] else last_t)
                if rows.shape[0]:
                    session.samples(rows)
                    last_t = float(rows[-1, 0])
                for kind, payload in pending:
                    if kind == "event":
                        session.event(payload)
                    elif kind == "state":
                        session.state(payload)
                    elif kind == "metadata":
                        session.metadata(*payload)
                pending.clear()
                now = time.monotonic()
                if now - last_flush >= cfg.flush_s:
                    session.flush()
                    session.roll_if_needed()
                    last_flush = now
            orphaned = parent_pid is not None and os.getppid() != parent_pid
            if (stop.is_set() or orphaned) and rows.shape[0] == 0 and not got_event:
                break
            if rows.shape[0] == 0:
                time.sleep(0.004)
        totals: dict[str, Any] = {"files": [], "rows": 0, "dropped": 0, "lost": ring.lost}
        if session is not None:
            lost = ring.lost
            session.close({"lost": str(lost)} if lost else None)
            totals = {
                "files": [str(p) for p in session.files],
                "rows": session.rows,
                "dropped": session.dropped_total,
                "lost": lost,
                "counts": dict(session.counts),
            }
        ring.writer_state = WRITER_STOPPED
        report.put(("done", totals))
    except RecordingError as exc:
        ring.writer_state = WRITER_STOPPED
        print(f"fuzzyforce: {exc}; the loop goes on without recording", file=sys.stderr)
        if session is not None:
            with contextlib.suppress(Exception):
                session.close()
        report.put(("error", str(exc)))


def _writer_process(
    cfg: SessionConfig, spec: RingSpec, events: Any, stop: Any, report: Any, parent_pid: int
) -> None:
    """Entry point of the writer process."""
    import signal

    # Ctrl-C reaches the whole process group; the parent stops the writer after the loop.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    ring = SampleRing.attach(spec)
    try:
        drain_loop(cfg, ring, events, stop, report, parent_pid)
    finally:
        ring.close()


class Recorder:
    """A recording: a ring to write samples into, and a writer draining it.

    Args:
        cfg: the writer's settings (the first file's path among them).
        process: the writer in its own process (the console), else a thread.
        lossless: the producer waits for room (simulated time only).
        capacity: ring rows (16384: 16 s of a 1 kHz loop).
    """

    def __init__(
        self,
        cfg: SessionConfig,
        process: bool = True,
        lossless: bool = False,
        capacity: int = 16384,
    ) -> None:
        self.cfg = cfg
        self.process = process
        self.ring = SampleRing.create(capacity, shared=process, lossless=lossless)
        self.error = ""
        self.totals: dict[str, Any] = {}
        self._worker: Any = None
        self._stopped_seen: float | None = None
        if process:
            ctx = multiprocessing.get_context("spawn")
            self._events: Any = ctx.Queue()
            self._report: Any = ctx.Queue()
            # A lock-free flag: a writer killed while reading it leaves nothing held.
            self._stop: Any = StopFlag(ctx)
            self._ctx: Any = ctx
        else:
            self._events = queue.Queue()
            self._report = queue.Queue()
            self._stop = threading.Event()

    @property
    def path(self) -> Path:
        return Path(self.cfg.path)

    def start(self, timeout_s: float = 60.0) -> Recorder:
        """Check the directory, start the writer, wait until it runs.

        Raises:
            RecordingError: the directory cannot be written, or the writer failed to start.
        """
        check_writable(self.path.parent)
        if self.path.exists():
            raise RecordingError(f"{self.path}: exists already; recordings are never overwritten")
        if self.process:
            self._worker = self._ctx.Process(
                target=_writer_process,
                args=(
                    self.cfg,
                    self.ring.spec,
                    self._events,
                    self._stop,
                    self._report,
                    os.getpid(),
                ),
                name="fuzzyforce-recorder",
                daemon=True,
            )
        else:
            self._worker = threading.Thread(
                target=drain_loop,
                args=(self.cfg, self.ring, self._events, self._stop, self._report),
                name="fuzzyforce-recorder",
                daemon=True,
            )
        self._worker.start()
        deadline = time.monotonic() + timeout_s
        msg: Any = None
        while msg is None:
            try:
                msg = self._report.get(timeout=0.1)
            except queue.Empty:
                gone = not self._worker.is_alive()
                if gone or time.monotonic() > deadline:
                    self.stop(timeout_s=1.0)
                    why = "exited" if gone else f"did not start within {timeout_s:g} s"
                    raise RecordingError(f"{self.path}: the writer {why}") from None
        if msg[0] == "error":
            self.error = str(msg[1])
            self.stop()
            raise RecordingError(self.error)
        return self

    @property
    def running(self) -> bool:
        """The writer is draining (False once it stopped, failed or was killed)."""
        if self._worker is None or self.ring.writer_state == WRITER_STOPPED:
            return False
        return bool(self._worker.is_alive())

    def pause(self, paused: bool = True) -> None:
        """Stop (or resume) taking samples from the loop; the file shows a gap.

        For ``fuzzyforce bench``'s recording-off phases: the loop then copies nothing
        and the writer has nothing to write, in the same run.
        """
        self.ring.paused = paused

    def lost_writer(self) -> str:
        """Why the writer is gone although nobody stopped it ('' while it runs or was stopped).

        A write failure reports itself (:attr:`error`); a writer killed from outside
        (a SIGKILL, the OOM killer) is found here by its exit code.
        """
        if self._worker is None or self._stop.is_set() or self.running:
            return ""
        with contextlib.suppress(queue.Empty, EOFError, OSError):
            msg = self._report.get_nowait()
            if msg[0] == "error":
                self.error = str(msg[1])
        if not self.error:
            code = getattr(self._worker, "exitcode", None)
            if code is None:
                # Stopped but still there: a failed writer closes its file, then reports
                # why; wait for that (a few calls later) rather than guess.
                now = time.monotonic()
                if self._stopped_seen is None:
                    self._stopped_seen = now
                if now - self._stopped_seen < REPORT_GRACE_S:
                    return ""
            if code is None:
                why = f"stopped and said nothing of why within {REPORT_GRACE_S:g} s"
            elif code < 0:
                why = f"killed by signal {-code}"
            else:
                why = f"exited (code {code})"
            self.error = (
                f"{self._current_file()}: the recording's writer {why}; the file is readable "
                "up to its last flushed chunk"
            )
        return self.error

    def event(
        self,
        kind: str,
        t_s: float,
        message: str,
        level: str = "info",
        data: dict[str, Any] | None = None,
    ) -> None:
        """Queue an event for the file (never blocks; dropped once the writer has stopped)."""
        if not self.running:
            return
        payload = {"kind": kind, "t_s": float(t_s), "message": message, "level": level}
        if data is not None:
            payload["data"] = data
        with contextlib.suppress(Exception):
            self._events.put_nowait(("event", payload))

    def state(self, state: dict[str, Any]) -> None:
        """Queue a ``/state`` message (``t_s`` inside)."""
        if self.running:
            with contextlib.suppress(Exception):
                self._events.put_nowait(("state", state))

    def metadata(self, name: str, record: dict[str, str]) -> None:
        """Queue an MCAP metadata record (string keys and values)."""
        if self.running:
            with contextlib.suppress(Exception):
                self._events.put_nowait(("metadata", (name, dict(record))))

    def _current_file(self) -> Path:
        """The file being written: the first, or its latest roll-over."""
        stem = self.path.with_suffix("").name
        rolled = sorted(self.path.parent.glob(f"{stem}-[0-9][0-9][0-9].mcap"))
        return rolled[-1] if rolled else self.path

    def stop(self, timeout_s: float = 30.0) -> dict[str, Any]:
        """Let the writer drain what is left and finish the file; returns its totals."""
        if self._worker is None:
            return self.totals
        self._stop.set()
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            alive = self._worker.is_alive()
            try:
                msg = self._report.get(timeout=0.1)
            except queue.Empty:
                if alive:
                    continue
                break  # gone (failed, killed): nothing more will come
            if msg[0] == "done":
                self.totals = dict(msg[1])
                break
            if msg[0] == "error":
                self.error = str(msg[1])
                break
        self._worker.join(max(0.1, deadline - time.monotonic()))
        if self.process and self._worker.is_alive():
            self._worker.terminate()
            self._worker.join(1.0)
        self._worker = None
        if self.process:
            for q in (self._events, self._report):
                with contextlib.suppress(Exception):
                    if not self.totals:  # the writer died: nobody will read what is queued
                        q.cancel_join_thread()
                    q.close()
                    q.join_thread()
        self.ring.close()
        return self.totals

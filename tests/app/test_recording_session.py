"""``serve --record``: a live session recorded, rolled over by size, and its writer killed.

One real loop process with simulated devices is recorded into files of a small size
limit while the rule base, a parameter and the method change and the loop is
e-stopped and reset; then the writer process is SIGKILLed. The files are read with
the ``mcap`` reader: the rolled-over ones complete, the killed one up to its last
flushed chunk, the loop never stopping. A full disk (a real 1.5 MB tmpfs in a mount
namespace, where ``unshare -rm`` may mount one) and a write the kernel refuses (a file
size limit, which needs no privileges, so it always runs) each stop the recording
with a clear message while the loop goes on; a path that cannot be written is
refused before anything starts.
"""

from __future__ import annotations

import copy
import itertools
import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from typing import Any

import pytest
from mcap.reader import NonSeekingReader, make_reader

from app.console.settings import Settings
from app.recording.read import read
from app.recording.session import RecordedLoop, recorded_loop_factory
from app.recording.summary import summarise
from app.recording.writer import RecordingError

ROOT = Path(__file__).resolve().parents[2]
MAX_BYTES = 600_000
EASED = {"overrun_ticks": 1_000_000, "haptic_timeout_s": 30.0, "arm_timeout_periods": 1e4}

pytestmark = pytest.mark.slow


def _options() -> dict[str, Any]:
    """The console's loop options, its timing watchdogs eased for a machine shared by many.

    (They are tested elsewhere; here a late tick must not fault the loop, so that its
    status shows only what the recording did to it.)
    """
    options = Settings(viser=False).loop_options()
    options.update(EASED)
    return options


def _wait(pred: Any, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not pred():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.02)


def _newest(out: Path) -> Path:
    return max(out.glob("*.mcap"), key=lambda p: (p.stem.count("-"), p.name))


def _advance(loop: RecordedLoop, seconds: float) -> float:
    """Wait until the loop's own time moved on by ``seconds``; returns the new time."""
    t0 = float(loop.snapshot()["t_s"])
    _wait(lambda: float(loop.snapshot()["t_s"]) >= t0 + seconds, 60.0, "the loop's time")
    return float(loop.snapshot()["t_s"])


@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    out = tmp_path_factory.mktemp("session")
    loop = RecordedLoop(_options(), out, max_bytes=MAX_BYTES)
    loop.start(timeout_s=240)
    try:
        rec = loop.recorder
        assert rec is not None
        _advance(loop, 0.5)
        rules = copy.deepcopy(loop.rules())
        rules["rules"]["high"]["high"] = "medium_high"
        loop.set_rules(rules)
        loop.set_params({"gain": 1.5})
        loop.set_method("static", 0.02)
        _advance(loop, 0.3)
        loop.estop()
        _advance(loop, 0.3)
        loop.reset()
        # Long enough for a few files of MAX_BYTES each (about 0.5 MB/s).
        _wait(lambda: len(list(out.glob("*.mcap"))) >= 3, 90.0, "two roll-overs")
        # A few flushed chunks into the file being written, then kill its writer.
        _wait(lambda: _newest(out).stat().st_size > 150_000, 60.0, "chunks in the last file")
        pid = rec._worker.pid
        os.kill(pid, signal.SIGKILL)
        listener = loop.listener
        assert listener is not None
        _wait(lambda: bool(listener.lost), 30.0, "the server to notice the writer's death")
        killed_at = float(loop.snapshot()["t_s"])  # a snapshot from after the kill
        after = _advance(loop, 0.5)
        status = loop.snapshot()["status"]
    finally:
        t_stop = time.monotonic()
        loop.stop()
        stop_s = time.monotonic() - t_stop
    return {
        "dir": out,
        # session-<stamp>.mcap, then its roll-overs session-<stamp>-001.mcap, ...
        "files": sorted(out.glob("*.mcap"), key=lambda p: (p.stem.count("-"), p.name)),
        "rules": rules,
        "killed_at": killed_at,
        "after": after,
        "status": status,
        "lost": listener.lost,
        "stop_s": stop_s,
    }


def _messages(path: Path) -> tuple[dict[str, list[tuple[int, Any]]], bool]:
    """topic -> [(log_time, message)] read with the mcap reader; and whether it is complete."""
    out: dict[str, list[tuple[int, Any]]] = {}
    complete = True
    with path.open("rb") as fh:
        try:
            for schema, channel, message in NonSeekingReader(fh).iter_messages(
                log_time_order=False
            ):
                data = json.loads(message.data) if channel.message_encoding == "json" else schema
                out.setdefault(channel.topic, []).append((message.log_time, data))
        except Exception:
            complete = False  # cut short: everything before the last complete chunk was read
    return out, complete


def test_files_roll_over_at_the_size_limit_each_complete(session: dict[str, Any]) -> None:
    files = session["files"]
    assert len(files) >= 3, files
    first = files[0].stem
    assert [f.name for f in files[1:]] == [f"{first}-{i:03d}.mcap" for i in range(1, len(files))]
    for f in files[:-1]:
        # Checked at each flush (every 0.5 s, about 0.25 MB apart at this rate).
        assert MAX_BYTES <= f.stat().st_size < MAX_BYTES + 600_000, f
        with f.open("rb") as fh:
            reader = make_reader(fh)
            summary = reader.get_summary()
            assert summary is not None, f"{f.name} has no summary section"
            meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
            assert meta["run"]["kind"] == "session" and "versions" in meta
            assert {a.name for a in reader.iter_attachments()} >= {"arm.urdf", "scene.json"}
            names = {summary.schemas[c.schema_id].name for c in summary.channels.values()}
            assert {"foxglove.SceneUpdate", "foxglove.JointStates", "foxglove.Log"} <= names


def test_the_killed_writers_file_reads_up_to_its_last_chunk(session: dict[str, Any]) -> None:
    last = session["files"][-1]
    with last.open("rb") as fh:
        try:
            summary = make_reader(fh).get_summary()
        except Exception:
            summary = None
    assert summary is None  # no summary: its writer never finished it
    msgs, complete = _messages(last)
    assert not complete
    haptic = [m["t_s"] for _, m in msgs["/haptic"]]
    assert len(haptic) >= 100  # at least one complete chunk (512 kB of messages)
    assert all(b > a for a, b in itertools.pairwise(haptic))
    assert haptic[-1] <= session["killed_at"]
    f = read(last)
    assert f.truncated and f.counts["/haptic"] == len(haptic)
    assert f.metadata["run"]["kind"] == "session"
    s = summarise(str(last))
    assert not s["complete"] and s["channels"]["/haptic"]["count"] == len(haptic)


def test_the_loop_goes_on_without_its_writer(session: dict[str, Any]) -> None:
    assert session["after"] >= session["killed_at"] + 0.5
    assert session["status"] == "running"
    assert "killed by signal 9" in session["lost"]
    assert session["lost"].startswith(str(session["files"][-1]))
    assert session["stop_s"] < 10.0


def test_samples_run_on_across_files_and_events_are_logged(session: dict[str, Any]) -> None:
    t_all: list[float] = []
    events: list[dict[str, Any]] = []
    logs: list[Any] = []
    rules_msgs: list[dict[str, Any]] = []
    for f in session["files"]:
        msgs, _ = _messages(f)
        t_all += [m["t_s"] for _, m in msgs["/haptic"]]
        events += [m for _, m in msgs.get("/events", [])]
        logs += msgs.get("/log", [])
        rules_msgs += [m for _, m in msgs.get("/rules", [])]
        times = [lt for ms in msgs.values() for lt, _ in ms]
        assert times, f
    assert all(b > a for a, b in itertools.pairwise(t_all))
    kinds = [e["kind"] for e in events]
    for kind in ("rules", "params", "method", "estop", "reset"):
        assert kind in kinds, (kind, kinds)
    assert len(logs) == len(events)
    edited = [e for e in events if e["kind"] == "rules" and e["data"]["version"] > 1]
    assert edited and edited[0]["data"]["rules"] == session["rules"]
    assert any(m["rules"] == session["rules"] for m in rules_msgs)
    params = [e for e in events if e["kind"] == "params"]
    assert params[0]["data"]["params"]["gain"] == 1.5
    # Each file opens with the rule base in force then (the edit came before the roll-over).
    for f in session["files"][1:]:
        msgs, _ = _messages(f)
        assert msgs["/rules"][0][1]["rules"] == session["rules"]
    s = summarise(str(session["files"][0]))
    assert [e["kind"] for e in s["faults_and_stops"]] == ["estop", "reset"]


def test_an_unwritable_path_is_refused_before_anything_starts(tmp_path: Path) -> None:
    from app.cli import main

    blocker = tmp_path / "a-file"
    blocker.write_text("not a directory")
    with pytest.raises(RecordingError, match=r"a-file/rec: cannot write there \(Not a directory"):
        recorded_loop_factory(blocker / "rec")
    assert main(["serve", "--no-viser", "--record", str(blocker / "rec")]) == 1


_FULL_DISK = textwrap.dedent(
    """
    import json, resource, sys, time
    from app.console.settings import Settings
    from app.recording.recorder import Recorder
    from app.recording.session import RecordedLoop

    def limit_the_writers_files(start, limit):
        # The writer process is spawned with the soft limit lowered, so only it has it
        # (the shared ring and the loop process are made before and after).
        def start_limited(self, *args, **kwargs):
            old = resource.getrlimit(resource.RLIMIT_FSIZE)
            resource.setrlimit(resource.RLIMIT_FSIZE, (limit, old[1]))
            try:
                return start(self, *args, **kwargs)
            finally:
                resource.setrlimit(resource.RLIMIT_FSIZE, old)
        return start_limited

    if __name__ == "__main__":  # the loop and the writer are spawned processes
        options = Settings(viser=False).loop_options()
        options.update(json.loads(sys.argv[2]))
        if len(sys.argv) > 3:
            Recorder.start = limit_the_writers_files(Recorder.start, int(sys.argv[3]))
        loop = RecordedLoop(options, sys.argv[1])
        loop.start(timeout_s=240)
        try:
            deadline = time.monotonic() + 240
            while not (loop.listener and loop.listener.lost) and time.monotonic() < deadline:
                time.sleep(0.05)
            t1 = loop.snapshot()["t_s"]
            deadline = time.monotonic() + 30
            while loop.snapshot()["t_s"] < t1 + 0.5 and time.monotonic() < deadline:
                time.sleep(0.05)  # the loop's own time half a second on, or the deadline
            snap = loop.snapshot()
            print(json.dumps({"lost": loop.listener.lost, "t1": t1, "t2": snap["t_s"],
                              "status": snap["status"], "fault": snap.get("fault")}))
        finally:
            loop.stop()
    """
)


def _run_full_disk(tmp_path: Path, rec_dir: Path, cmd: list[str], *extra: str) -> dict[str, Any]:
    """Run :data:`_FULL_DISK` (a recorded loop until its recording stops); what it saw."""
    script = tmp_path / "full_disk.py"
    script.write_text(_FULL_DISK)
    done = subprocess.run(
        [*cmd, sys.executable, str(script), str(rec_dir), json.dumps(EASED), *extra],
        capture_output=True,
        text=True,
        timeout=560,
        cwd=ROOT,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )
    assert done.returncode == 0, done.stderr[-3000:]
    got: dict[str, Any] = json.loads(done.stdout.strip().splitlines()[-1])
    got["stderr"] = done.stderr
    return got


#: No file of the writer's may grow past this, in the test of a write the OS refuses.
FSIZE_LIMIT = 1_500_000


def test_a_write_the_os_refuses_stops_the_recording_not_the_loop(tmp_path: Path) -> None:
    """The writer's process may not grow a file past :data:`FSIZE_LIMIT` (RLIMIT_FSIZE).

    The kernel then refuses the write that would pass it (EFBIG; Python ignores the
    SIGXFSZ that comes with it) as a full disk refuses one (ENOSPC), and the writer's
    path from there is the same; no privileges are needed, so this always runs.
    """
    got = _run_full_disk(tmp_path, tmp_path / "rec", [], str(FSIZE_LIMIT))
    assert "recording stopped: the file reached this process's file size limit" in got["lost"]
    assert f"ulimit -f: {FSIZE_LIMIT} bytes" in got["lost"], got["lost"]
    assert got["t2"] >= got["t1"] + 0.5 and got["status"] == "running", got
    assert "recording: stopped:" in got["stderr"] and "the loop goes on" in got["stderr"]
    (path,) = (tmp_path / "rec").glob("*.mcap")
    assert path.stat().st_size <= FSIZE_LIMIT
    f = read(path)  # readable up to the last chunk that fitted
    assert f.counts["/haptic"] > 100 and f.metadata["run"]["kind"] == "session"


def _can_mount_tmpfs() -> bool:
    if shutil.which("unshare") is None:
        return False
    probe = subprocess.run(
        ["unshare", "-rm", "sh", "-c", "mount -t tmpfs -o size=64k none /tmp"],
        capture_output=True,
        timeout=30,
    )
    return probe.returncode == 0


@pytest.mark.skipif(not _can_mount_tmpfs(), reason="needs unshare -rm to mount a small tmpfs")
def test_a_full_disk_stops_the_recording_not_the_loop(tmp_path: Path) -> None:
    """A real full disk: a 1.5 MB tmpfs, mounted in a mount namespace of its own."""
    mnt = tmp_path / "small-disk"
    mnt.mkdir()
    mount = ["unshare", "-rm", "sh", "-c", f'mount -t tmpfs -o size=1500k none {mnt} && exec "$@"']
    got = _run_full_disk(tmp_path, mnt / "rec", [*mount, "sh"])
    assert "no space left on the disk" in got["lost"], got
    assert got["t2"] >= got["t1"] + 0.5 and got["status"] == "running", got
    assert "recording: stopped:" in got["stderr"] and "the loop goes on" in got["stderr"]

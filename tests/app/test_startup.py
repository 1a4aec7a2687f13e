"""A quick first start: the command line imports only the command it runs, and
``fuzzyforce serve`` answers (and says what is still compiling) before the loop runs."""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import httpx
import pytest
from gated_engine import gated_options
from live import ServerThread, free_port
from live import wait_until as _wait

from app.console.loop import LoopProcess, LoopUnavailableError
from app.console.loop.startup import HEARTBEAT_S
from app.console.settings import Settings

#: Modules that take a second or more to import between them; none is needed to list
#: the commands or to parse a command's arguments.
HEAVY = ("numba", "numpy", "scipy", "trimesh", "fcl", "fastapi", "viser", "uvicorn", "skfuzzy")


def _imported_after(code: str) -> list[str]:
    """The heavy modules a fresh interpreter holds after running ``code``."""
    tail = f"import sys, json\nprint(json.dumps(sorted(m for m in {HEAVY!r} if m in sys.modules)))"
    probe = f"{code}\n{tail}"
    out = subprocess.run(
        [sys.executable, "-c", probe], capture_output=True, text=True, timeout=120, check=True
    )
    heavy: list[str] = json.loads(out.stdout.strip().splitlines()[-1])
    return heavy


def test_the_command_list_imports_no_command_module() -> None:
    code = (
        "import contextlib, io, sys\n"
        "from app.cli import main\n"
        "with contextlib.redirect_stdout(io.StringIO()) as out, contextlib.suppress(SystemExit):\n"
        "    main(['--help'])\n"
        "assert 'serve' in out.getvalue() and 'bench' in out.getvalue(), out.getvalue()\n"
        "mine = [m for m in sys.modules if m.startswith(('app.console', 'app.bench', 'core.'))]\n"
        "assert not mine, mine\n"
    )
    assert _imported_after(code) == []


def test_serves_help_imports_only_the_settings() -> None:
    code = (
        "import contextlib, io, sys\n"
        "from app.cli import main\n"
        "with contextlib.redirect_stdout(io.StringIO()) as out, contextlib.suppress(SystemExit):\n"
        "    main(['serve', '--help'])\n"
        "assert '--viser-port' in out.getvalue(), out.getvalue()\n"
        "assert 'app.bench.cli' not in sys.modules and 'app.console.server' not in sys.modules\n"
    )
    # The settings use numpy; nothing compiles, serves or meshes just to print the flags.
    assert _imported_after(code) == ["numpy"]


def test_every_command_still_parses_its_own_arguments() -> None:
    from app.cli import COMMANDS, build_parser

    for name, _, _ in COMMANDS:
        sub = build_parser(name)._subparsers._group_actions[0].choices[name]  # type: ignore[union-attr]
        assert len(sub._actions) > 1, name  # more than --help: its module configured it


# ------------------------------------------------------------------ the loop while it starts


def _options(**extra: Any) -> dict[str, Any]:
    opts = Settings(viser=False, scene="corridor").loop_options()
    opts.update(extra)
    return opts


def test_the_loop_says_what_it_compiles_and_takes_only_an_estop_meanwhile(
    tmp_path: Path,
) -> None:
    gate = tmp_path / "gate"
    loop = LoopProcess(gated_options(_options(), gate))
    loop.launch()
    try:
        # (The ordinary engine is built first: on an empty cache its own kernels come
        # before the gate's.)
        report = _wait(lambda: (r := loop.startup())["kernel"] == "gate_kernel" and r)
        assert report["phase"] == "compiling" and report["what"] == "gated_engine"
        assert report["starting"] == "compiling gated_engine (gate_kernel)"
        assert loop.starting and not loop.alive
        state = loop.starting_state()
        assert state["status"] == "starting" and state["device_force"] == [0.0, 0.0, 0.0]
        with pytest.raises(LoopUnavailableError, match=r"starting \(compiling gated_engine"):
            loop.set_params({"gain": 1.5})
        with pytest.raises(LoopUnavailableError, match="only an emergency stop"):
            loop.reset()
        with pytest.raises(LoopUnavailableError, match="starting"):
            loop.rules()
        with pytest.raises(LoopUnavailableError, match="starting"):
            loop.snapshot()
        assert loop.estop() == {"status": "starting", "estop_pending": True}
        assert loop.estop() == {"status": "starting", "estop_pending": True}  # once is enough
        assert loop.startup()["estop_pending"]
        gate.touch()
        loop.wait_started(60.0)
        # The stop asked for while compiling holds from the first tick on.
        snap = loop.snapshot()
        assert snap["status"] == "estopped", snap["status"]
        assert snap["device_force"] == [0.0, 0.0, 0.0]
        assert loop.started_in_s is not None and not loop.starting
        assert loop.set_params({"gain": 1.5})["gain"] == 1.5  # edits are taken now
        assert loop.reset()["status"] == "running"
    finally:
        loop.stop()


#: The silence limit the start is held against in the test below: a safe multiple of the
#: loop process's heartbeat on a loaded machine (a beat late by a second or two is still
#: well inside it), and the hold is longer than the limit by more than the limit again.
SILENCE_LIMIT_S = 4.0 * HEARTBEAT_S
HOLD_S = 2.25 * SILENCE_LIMIT_S


@pytest.mark.parametrize("hold", ["compiling", "assembling"])
def test_the_start_waits_as_long_as_the_loop_process_reports(tmp_path: Path, hold: str) -> None:
    # Held for HOLD_S, in one compilation (a large kernel in LLVM on a loaded machine
    # reports no event of its own) or outside any: more than twice the silence limit,
    # and still waited for, since the loop process repeats its report while it works.
    # (The clock starts once the child reports: how long its interpreter takes to
    # import is the machine's load.)
    gate = tmp_path / "gate"
    loop = LoopProcess(gated_options(_options(), gate, hold=hold))
    loop.launch()
    try:
        _wait(lambda: loop._reported)
        if hold == "compiling":
            _wait(lambda: loop.startup()["kernel"] == "gate_kernel")
        threading.Timer(HOLD_S, gate.touch).start()
        t0 = time.monotonic()
        loop.wait_started(timeout_s=SILENCE_LIMIT_S)
        assert time.monotonic() - t0 >= HOLD_S - 0.5
        assert loop.alive
    finally:
        loop.stop()


def _noted(done: list[str], name: str, call: Any) -> Any:
    """``call`` (no arguments), noting ``name`` in ``done`` first."""

    def noted() -> Any:
        done.append(name)
        return call()

    return noted


def test_a_frozen_start_is_given_up_and_killed(tmp_path: Path) -> None:
    # A frozen loop process (stopped here; stuck in C, say) reports nothing: given up
    # after the silence limit, saying where it was, and killed.
    loop = LoopProcess(gated_options(_options(), tmp_path / "never", hold="assembling"))
    loop.launch()
    try:
        _wait(lambda: loop._reported)
        assert loop._proc is not None and loop._proc.pid is not None
        proc = loop._proc
        # What the stop does to the process, in order. (A stopped process takes no
        # SIGTERM and sees no flag until continued: it is killed first, not waited for.)
        done: list[str] = []
        real_stop_child, real_join = loop._stop_child, proc.join

        def stop_child(timeout_s: float) -> None:
            done.append("stop")
            real_stop_child(timeout_s)

        def join(timeout: float | None = None) -> None:
            real_join(timeout)
            done.append("join, " + ("still alive" if proc.is_alive() else "ended"))

        loop._stop_child = stop_child  # type: ignore[method-assign]
        proc.join = join  # type: ignore[method-assign]
        for name in ("terminate", "kill"):
            setattr(proc, name, _noted(done, name, getattr(proc, name)))
        os.kill(proc.pid, signal.SIGSTOP)
        with pytest.raises(LoopUnavailableError, match=r"no progress for 2 s \(last: "):
            loop.wait_started(timeout_s=2.0)
        assert not loop.starting and loop._proc is None  # stopped, not left starting
        assert not proc.is_alive()
        stopping = done[done.index("stop") :]
        assert stopping[:2] == ["stop", "kill"], done
    finally:
        loop.stop()


@pytest.mark.server
def test_the_api_while_the_loop_compiles(tmp_path: Path) -> None:
    gate = tmp_path / "gate"
    settings = Settings(port=free_port(), viser=False, scene="corridor")

    def factory(opts: dict[str, Any]) -> LoopProcess:
        return LoopProcess(gated_options(opts, gate))

    with (
        ServerThread(settings, wait_loop=False, loop_factory=factory) as srv,
        httpx.Client(base_url=srv.url, timeout=10.0) as api,
    ):
        state = _wait(
            lambda: (
                (s := api.get("/api/state").json()).get("startup", {}).get("kernel")
                == "gate_kernel"
                and s
            )
        )
        assert state["status"] == "starting"
        assert state["starting"] == "compiling gated_engine (gate_kernel)"
        assert state["device_force"] == [0.0, 0.0, 0.0] and not state["estop_pending"]
        health = api.get("/healthz")
        assert (health.status_code, health.text) == (503, "starting")
        # Edits and reads of what the loop holds: refused, saying why and when to retry.
        for method, path, body in (
            ("PUT", "/api/params", {"gain": 1.5}),
            ("PUT", "/api/method", {"method": "static"}),
            ("GET", "/api/rules", None),
            ("GET", "/api/scene", None),
            ("POST", "/api/reset", None),
        ):
            r = api.request(method, path, json=body)
            assert r.status_code == 503, (path, r.status_code, r.text)
            assert "starting (compiling gated_engine" in r.json()["detail"], (path, r.text)
            assert r.headers["Retry-After"] == "2"
        # A refused body is still refused as such (422), before the loop's state matters.
        assert api.put("/api/params", json={"gain": "x"}).status_code == 422
        stop = api.post("/api/estop")
        assert stop.status_code == 200
        assert stop.json() == {
            "status": "starting",
            "fault": "",
            "refused": "",
            "estop_pending": True,
        }
        assert api.get("/api/state").json()["estop_pending"]
        gate.touch()
        srv.wait_running()
        state = api.get("/api/state").json()
        assert state["status"] == "estopped", state["status"]
        assert api.get("/healthz").text == "ok"
        assert api.post("/api/reset").json()["status"] == "running"
        assert api.put("/api/params", json={"gain": 1.5}).status_code == 200


# ------------------------------------------------------------------ a real first start


#: The control step kernel's numba cache index: present once a loop's kernels are cached.
STEP_KERNEL_INDEX = "kernel._step_py-*.nbi"


def first_start_cache(tmp_path: Path) -> Path:
    """A numba cache without the loop's kernels, for a first start: the run's own
    (``NUMBA_CACHE_DIR``, tests/conftest.py) while none of them is in it yet, as on a
    fresh clone, where the tests after this one then load what this start compiled;
    else an empty one of its own."""
    shared = os.environ.get("NUMBA_CACHE_DIR", "")
    if shared and not any(Path(shared).rglob(STEP_KERNEL_INDEX)):
        return Path(shared)
    return tmp_path / "numba"


@pytest.mark.server
@pytest.mark.slow
def test_a_first_serve_prints_the_url_says_what_it_compiles_and_runs(tmp_path: Path) -> None:
    """``fuzzyforce serve`` on an empty numba cache (the first start after an install):
    the URL, then a ``starting: compiling ...`` line, and the loop runs; meanwhile
    ``/api/state`` answers, starting or running."""
    port = free_port()
    cache = first_start_cache(tmp_path)
    env = dict(os.environ, NUMBA_CACHE_DIR=str(cache), PYTHONUNBUFFERED="1")
    cmd = [sys.executable, "-m", "app.cli", "serve", "--no-viser", "--port", str(port)]
    proc = subprocess.Popen(  # our own interpreter and module
        cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env
    )
    lines: list[str] = []
    seen = threading.Condition()

    def read() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            with seen:
                lines.append(line.rstrip("\n"))
                seen.notify_all()
        with seen:
            lines.append("<exited>")
            seen.notify_all()

    def wait_line(mark: str, timeout_s: float = 1800.0) -> int:
        with seen:
            ok = seen.wait_for(
                lambda: any(mark in x for x in lines) or "<exited>" in lines, timeout_s
            )
            assert ok and any(mark in x for x in lines), (mark, lines)
            return next(i for i, x in enumerate(lines) if mark in x)

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        url_at = wait_line(f"fuzzyforce console: open http://127.0.0.1:{port}")
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=30.0) as api:
            state = api.get("/api/state").json()
            assert state["status"] in ("starting", "running"), state
            if state["status"] == "starting":
                assert state["starting"].startswith(("importing", "assembling", "compiling"))
            compiling_at = wait_line("starting: compiling ")
            running_at = wait_line("control loop running")
            assert url_at < compiling_at < running_at, lines
            assert "numba compiles each kernel once" in lines[compiling_at]
            assert _wait(lambda: api.get("/api/state").json()["status"] == "running", 60.0)
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            code = proc.wait(30.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            code = proc.wait(5.0)
        reader.join(5.0)
        assert proc.stdout is not None
        proc.stdout.close()
    assert code == 0, lines


@pytest.mark.server
@pytest.mark.slow
def test_the_startup_bench_section_reports_its_starts(tmp_path: Path) -> None:
    """``fuzzyforce bench --quick --section startup``: warm starts timed to the URL and
    to the running loop, each with its pass against the target, in the JSON."""
    from app.bench import cli as bench

    out = tmp_path / "bench.json"
    parser = argparse.ArgumentParser()
    bench.configure(parser)
    args = ["--quick", "--section", "startup", "--json", str(out)]
    assert bench.run(parser.parse_args(args)) == 0
    figures = json.loads(out.read_text())["startup"]
    assert figures["help_s"] > 0
    assert 0 < figures["warm_url_s"] <= figures["warm_running_s"], figures
    assert isinstance(figures["warm_url_pass"], bool)
    assert isinstance(figures["warm_running_pass"], bool)
    assert "warm_output" not in figures  # only there when a start did not finish


class _FakeLoop:
    """A loop that reports the given phases in turn, then runs."""

    def __init__(self, reports: list[dict[str, Any]], done: threading.Event) -> None:
        self.reports = reports
        self.done = done
        self.starting = True
        self.started_in_s = 1.5

    def startup(self) -> dict[str, Any]:
        report = self.reports.pop(0) if len(self.reports) > 1 else self.reports[0]
        if len(self.reports) == 1:
            self.done.set()
        return report


@pytest.mark.parametrize("uncached", [False, True])
def test_serve_names_each_family_once_and_says_whether_later_starts_are_quick(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], uncached: bool
) -> None:
    from types import SimpleNamespace

    from app.console import serve
    from app.console.loop.startup import progress

    monkeypatch.setattr("core.jit.UNCACHED", ["core.x.k"] if uncached else [])
    done = threading.Event()
    reports = [
        progress("assembling", "the scene, rules and devices"),
        progress("compiling", "fuzzy inference", "a"),
        progress("assembling", "the scene, rules and devices", "", 1),
        progress("compiling", "fuzzy inference", "b", 1),
        progress("compiling", "control step", "c", 2),
        progress("assembling", "the scene, rules and devices", "", 3),
    ]
    start = SimpleNamespace(done=done, cancelled=False, error="")
    app = SimpleNamespace(state=SimpleNamespace(loop_start=start, loop=_FakeLoop(reports, done)))
    failed: list[str] = []
    serve.report_start(app, SimpleNamespace(should_exit=False), failed, poll_s=0.001)
    out = capsys.readouterr().out.splitlines()
    assert [line.split(" (")[0] for line in out] == [
        "starting: assembling the scene, rules and devices",
        "starting: compiling fuzzy inference",
        "starting: compiling control step",
        "control loop running",
    ]
    assert failed == []
    if uncached:
        assert "every start compiles: set NUMBA_CACHE_DIR" in out[1]
    else:
        assert "numba compiles each kernel once" in out[1]
    assert "(" not in out[2]  # said once


def test_serve_stops_the_server_when_the_loop_fails_to_start(
    capsys: pytest.CaptureFixture[str],
) -> None:
    from types import SimpleNamespace

    from app.console import serve

    done = threading.Event()
    done.set()
    start = SimpleNamespace(done=done, cancelled=False, error="control loop failed to start: x")
    loop = SimpleNamespace(starting=False)
    app = SimpleNamespace(state=SimpleNamespace(loop_start=start, loop=loop))
    server = SimpleNamespace(should_exit=False)
    failed: list[str] = []
    serve.report_start(app, server, failed)
    assert failed == ["control loop failed to start: x"] and server.should_exit
    assert "serve: control loop failed to start: x" in capsys.readouterr().err

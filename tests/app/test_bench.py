"""``fuzzyforce bench --quick``: the fuzzy section runs and reports sane figures."""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from app.bench import cli as bench


def test_bench_quick_writes_json(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    parser = argparse.ArgumentParser()
    bench.configure(parser)
    out = tmp_path / "bench.json"
    assert bench.run(parser.parse_args(["--quick", "--section", "fuzzy", "--json", str(out)])) == 0
    fig = json.loads(out.read_text())["fuzzy"]
    for key in (
        "batch9_us",
        "skfuzzy_batch9_us",
        "speedup",
        "throughput_10k_per_s",
        "compile_table1_ms",
        "skfuzzy_build_table1_ms",
        "max_abs_diff_vs_skfuzzy",
    ):
        assert fig[key] > 0 or key == "max_abs_diff_vs_skfuzzy"
    assert fig["max_abs_diff_vs_skfuzzy"] <= 1e-9
    assert fig["speedup"] == pytest.approx(fig["skfuzzy_batch9_us"] / fig["batch9_us"])
    assert fig["speedup"] > 1.0  # a benchmark, not a timed test: only the ordering is asserted
    assert "batch9_us" in capsys.readouterr().out
    machine = json.loads(out.read_text())["machine"]
    assert machine["reference_ms"] == pytest.approx(
        machine["reference_python_ms"] + machine["reference_numpy_ms"], abs=0.02
    )
    assert machine["reference_python_ms"] > 0 and machine["reference_numpy_ms"] > 0
    assert set(bench.SECTIONS) >= {"fuzzy", "step", "loop", "console"}


def test_bench_headless_reports_the_real_time_factor(tmp_path: Path) -> None:
    parser = argparse.ArgumentParser()
    bench.configure(parser)
    out = tmp_path / "bench.json"
    args = ["--quick", "--section", "headless", "--json", str(out)]
    assert bench.run(parser.parse_args(args)) == 0
    fig = json.loads(out.read_text())["headless"]
    for method in ("dynamic", "static"):
        row = fig[method]
        assert row["sim_s"] > 5.0  # a whole corridor trial ran (several simulated seconds)
        # One trial in quick mode: its factor is its own sim / wall (figures are rounded).
        assert row["real_time_factor"] == pytest.approx(row["sim_s"] / row["wall_s"], rel=2e-2)
        assert row["tick_us"] == pytest.approx(1000.0 / row["real_time_factor"], rel=1e-2)
        assert row["cpu_s"] > 0 and row["cpu_real_time_factor"] > 0
    assert fig["target_x"] == 40.0
    assert fig["meets_target"] == (fig["real_time_factor"] >= 40.0)


def test_bench_loop_reports_a_steady_state_window_beside_the_whole_run() -> None:
    from app.bench.loop import bench_loop

    fig = bench_loop(duration_s=3.0)
    steady = fig["steady"]
    assert steady["seconds"] == 2  # three one-second samples, the first one warm-up
    assert 0 < steady["tick_work_us_p50"] <= steady["tick_work_us_p99"]
    assert steady["tick_work_us_p99"] <= steady["tick_work_us_max"] <= fig["step_us_max"]
    assert steady["lateness_us_p50"] <= steady["lateness_us_p99"] <= steady["lateness_us_max"]
    assert steady["lateness_us_max"] <= fig["jitter_max_us"]
    assert steady["lateness_us_p99"] >= 0 and steady["rate_hz_min"] > 0
    assert 0 <= steady["late_1ms_ticks"] <= fig["deadline_misses"]
    assert fig["ticks"] > 1000 and "jitter_p99_us" in fig


@pytest.mark.slow
def test_bench_study_reports_trials_per_minute(tmp_path: Path) -> None:
    parser = argparse.ArgumentParser()
    bench.configure(parser)
    out = tmp_path / "bench.json"
    assert bench.run(parser.parse_args(["--quick", "--section", "study", "--json", str(out)])) == 0
    fig = json.loads(out.read_text())["study"]
    assert fig["trials"] == 6 and fig["jobs"] == 2 and fig["pairs"] <= 3
    assert fig["trials_per_minute"] == pytest.approx(6 / fig["wall_s"] * 60.0, rel=2e-2)
    assert fig["target_trials_per_minute"] == 100.0
    assert fig["meets_target"] == (fig["trials_per_minute"] >= 100.0)
    assert fig["short_by_percent"] == pytest.approx(
        max(0.0, 100.0 - fig["trials_per_minute"]), abs=0.2
    )
    # The load-independent figure: CPU seconds per trial and the rate two free cores give.
    assert fig["cpu_s_per_trial"] > 0.0
    assert fig["cpu_trials_per_minute"] == pytest.approx(
        2 * 60.0 / fig["cpu_s_per_trial"], rel=2e-2
    )
    assert len(fig["load_average_before"]) == len(fig["load_average_after"]) == 3


class _StopError(Exception):
    """Ends a bench section once the calls under test were seen."""


def _same(a: Any, b: Any) -> bool:
    """Equal dataclasses, tuples and arrays, field by field (arrays element-wise)."""
    import dataclasses

    import numpy as np

    if dataclasses.is_dataclass(a) and not isinstance(a, type):
        return type(a) is type(b) and all(
            _same(getattr(a, f.name), getattr(b, f.name)) for f in dataclasses.fields(a)
        )
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return bool(np.array_equal(a, b))
    if isinstance(a, tuple | list):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    return bool(a == b)


def test_the_step_section_times_the_consoles_controller(monkeypatch: pytest.MonkeyPatch) -> None:
    """``corridor_cached`` is the console's own step: the loop engine's controller
    configuration, scene, mapping and arm, and its dynamic source (Table I)."""
    from app.bench import step as bench_step
    from app.console.loop.engine import Engine
    from app.console.settings import Settings as ConsoleSettings
    from core.step import FuzzySpread

    calls: list[tuple[Any, Any]] = []

    def latency(ctrl: Any, source: Any, *_a: Any) -> dict[str, float]:
        calls.append((ctrl, source))
        if len(calls) == 2:
            raise _StopError
        return {}

    monkeypatch.setattr(bench_step, "_latency", latency)
    with pytest.raises(_StopError):
        bench_step.bench_step(n_steps=10)
    (exact, _), (cached, source) = calls
    engine = Engine(ConsoleSettings(viser=False).loop_options())
    try:
        console = engine.controller
        assert cached.config == console.config
        for part in ("scene", "mapping", "arm"):
            assert _same(getattr(cached, part), getattr(console, part)), part
        assert isinstance(source, FuzzySpread) and isinstance(engine.dynamic, FuzzySpread)
        mine, theirs = source.systems, engine.dynamic.systems
        assert mine.default.rule_base == theirs.default.rule_base
        assert mine.default.backend == theirs.default.backend
        assert mine.overrides.keys() == theirs.overrides.keys()
        # The worst-case row differs from the product only in re-querying every step.
        assert exact.config == replace(console.config, requery_m=0.0)
    finally:
        engine.close()


@pytest.mark.server
def test_the_loop_section_runs_the_console_loop_process(monkeypatch: pytest.MonkeyPatch) -> None:
    """The loop section measures the console's own loop process and reports its ticks."""
    from app.bench import loop as bench_loop
    from app.console.loop.process import LoopProcess

    started: list[LoopProcess] = []
    real_start = LoopProcess.start

    def start(self: LoopProcess, *a: Any, **k: Any) -> None:
        started.append(self)
        real_start(self, *a, **k)

    monkeypatch.setattr(LoopProcess, "start", start)
    fig = bench_loop.bench_loop(duration_s=0.5)
    assert len(started) == 1
    assert fig["status"] == "running"
    assert fig["ticks"] > 0 and fig["rate_hz"] == pytest.approx(fig["ticks"] / 0.5, rel=0.5)
    assert 0.0 < fig["step_us_p50"] <= fig["step_us_p99"]
    assert 0 <= fig["deadline_misses"] <= fig["ticks"]
    assert json.loads(json.dumps(fig)) == fig


@pytest.mark.server
@pytest.mark.slow
def test_the_console_section_hammers_a_real_console(tmp_path: Path) -> None:
    """``--section console --quick``: a real ``fuzzyforce serve`` with a browser-like
    client and an API hammer; no 5xx, the loop ran in every phase, the figures are JSON."""
    parser = argparse.ArgumentParser()
    bench.configure(parser)
    out = tmp_path / "bench.json"
    args = ["--quick", "--section", "console", "--json", str(out)]
    assert bench.run(parser.parse_args(args)) == 0
    fig = json.loads(out.read_text())["console"]
    assert fig["http_5xx"] == 0 and fig["ws_errors"] == 0
    assert fig["http_requests"] > 0 and fig["ws_state_msgs_per_s"] > 0
    for phase in ("before", "while", "after"):
        assert fig[f"{phase}_rate_hz"] > 0
    # The 3D view's frame, A/B: the console's delta frame sends less than the full one.
    assert fig["view_frames"] > 0 and fig["viser_target_hz"] == 30.0
    assert 0 < fig["view_delta_bytes_per_frame"] < fig["view_full_bytes_per_frame"]


def _scripted_recording_loop(block: Any) -> Any:
    """A stand-in for RecordedLoop whose lateness histogram grows by ``block(paused, n)``
    for the block just run (``paused``: the recording's state since the last read; ``n``:
    the block's number)."""

    class Rec:
        def __init__(self) -> None:
            self.paused, self.error = False, ""
            self.totals = {"rows": 7, "dropped": 0}

        def pause(self, paused: bool) -> None:
            self.paused = paused

    class Loop:
        def __init__(self, options: Any, directory: str) -> None:
            self.recorder = Rec()
            self.cum = np.zeros(2001, np.int64)
            self.mode: bool | None = None
            self.blocks = 0
            self.kinds: list[str] = []

        def start(self, timeout_s: float) -> None:
            pass

        def stop(self) -> None:
            pass

        def command(self, kind: str) -> dict[str, Any]:
            self.kinds.append(kind)
            if self.mode is not None:
                for k, n in block(self.mode, self.blocks).items():
                    self.cum[k] += n
                self.blocks += 1
            self.mode = self.recorder.paused
            nz = np.flatnonzero(self.cum)
            return {
                "ticks": int(self.cum.sum()),
                "bin_us": 10.0,
                "size": 2001,
                "bins": [[int(k), int(self.cum[k])] for k in nz],
            }

        def snapshot(self) -> dict[str, Any]:
            return {"status": "running", "loop": {}}

    return Loop


def test_the_recording_section_pools_each_conditions_blocks_from_the_loops_histogram(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The arithmetic of ``--section recording`` on a scripted loop: blocks alternate
    off/on, each block's ticks go to its own condition, p99 is pooled per condition, and
    the target asks the bootstrap interval's upper end to stay within 20 us."""
    import app.bench.recording as rb
    import app.recording.session as session

    monkeypatch.setattr(rb.time, "sleep", lambda s: None)

    # Off blocks: 98 ticks 20-30 us late, 2 ticks 400-410 us; on blocks 2 ticks at 430-440.
    def plus30(paused: bool, n: int) -> dict[int, int]:
        return {2: 98, 40: 2} if paused else {2: 98, 43: 2}

    monkeypatch.setattr(session, "RecordedLoop", _scripted_recording_loop(plus30))
    fig = rb.bench_recording(duration_s=2.0, block_s=0.2)  # 5 pairs
    assert fig["pairs"] == 5 and fig["ticks_off"] == fig["ticks_on"] == 500
    assert fig["lateness_us_p99_off"] == 410.0 and fig["lateness_us_p99_on"] == 440.0
    assert fig["lateness_us_p99_diff"] == 30.0
    assert fig["diff_ci95_us"] == [30.0, 30.0]  # every pair alike: no spread
    assert not fig["within_target"]

    # Recording adds 10 us in three pairs of five, nothing in two: within 20 us.
    def mixed(paused: bool, n: int) -> dict[int, int]:
        if paused:
            return {2: 98, 40: 2}
        return {2: 98, 41: 2} if (n // 2) % 5 < 3 else {2: 98, 40: 2}

    monkeypatch.setattr(session, "RecordedLoop", _scripted_recording_loop(mixed))
    fig = rb.bench_recording(duration_s=2.0, block_s=0.2)
    low, high = fig["diff_ci95_us"]
    assert 0.0 <= low <= fig["lateness_us_p99_diff"] <= high <= 10.0
    assert fig["within_target"]


def test_the_recording_sections_p99_is_the_loops_own() -> None:
    from app.bench.recording import pooled_p99_us
    from app.console.loop.engine import _LoopStats

    stats = _LoopStats.create(1000)
    rng = np.random.default_rng(3)
    for late in rng.exponential(60e-6, size=5000):
        stats.add(0.0, 1e-5, float(late))
    assert pooled_p99_us(stats.late_hist, stats.LATE_BIN_US) == stats.lateness_us(0.99)
    reply = stats.lateness_histogram()
    assert reply["ticks"] == 5000 and sum(n for _, n in reply["bins"]) == 5000


def test_the_floor_engine_ticks_its_fixed_work_and_leaves_the_devices_alone() -> None:
    from app.bench.floor import FixedWorkEngine, fixed_tick_work
    from app.console.settings import Settings

    engine = FixedWorkEngine(Settings(viser=False).loop_options())
    try:

        def no_exchange(*a: Any, **k: Any) -> Any:
            raise AssertionError("the floor's tick must not exchange with a device")

        engine.haptic.exchange = no_exchange  # type: ignore[method-assign]
        engine.arm.read = no_exchange  # type: ignore[method-assign]
        for i in range(5):
            engine.tick(1e-3 * (i + 1), 1e-3)
        assert engine.t_s == pytest.approx(5e-3)
        assert engine.force_n.tolist() == [0.0, 0.0, 0.0]
        rng = np.random.default_rng(1)
        a, v = rng.normal(size=(3, 3)), rng.normal(size=3)
        assert engine.floor_acc == fixed_tick_work(a, v, {})  # the fixed workload, not a step
        assert engine.last is None
        json.dumps(engine.snapshot())  # housekeeping works as in the real loop
    finally:
        engine.safe_stop()


def test_the_loop_section_runs_the_floor_in_the_same_loop_process() -> None:
    from app.bench import loop as bench_loop

    fig = bench_loop.bench_loop(duration_s=0.5, engine=bench_loop.FLOOR_ENGINE)
    assert fig["status"] == "running" and fig["ticks"] > 0
    assert bench_loop.FLOOR_ENGINE in fig["process"]


def test_the_floor_engine_repeats_its_workload_when_asked_and_refuses_bad_counts() -> None:
    from app.bench import floor as floor_mod
    from app.bench.floor import FixedWorkEngine
    from app.console.settings import Settings

    calls: list[int] = []
    real = floor_mod.fixed_tick_work

    def counted(*a: Any) -> float:
        calls.append(1)
        return real(*a)

    options = Settings(viser=False).loop_options()
    engine = FixedWorkEngine({**options, "floor_repeats": 3})
    try:
        floor_mod.fixed_tick_work = counted  # type: ignore[assignment]
        engine.tick(1e-3, 1e-3)
        engine.tick(2e-3, 1e-3)
    finally:
        floor_mod.fixed_tick_work = real  # type: ignore[assignment]
        engine.safe_stop()
    assert len(calls) == 6
    for bad in (0, 101, 1.5, True, "2"):
        with pytest.raises(ValueError, match="floor_repeats"):
            FixedWorkEngine({**options, "floor_repeats": bad})


def test_the_remote_sections_floor_runs_the_loop_process_once_per_window() -> None:
    from app.bench.remote import floor_lateness

    rows = floor_lateness(2, 0.4, repeats=2)
    assert len(rows) == 2
    for row in rows:
        assert row["repeats"] == 2 and row["floor_version"] >= 1
        assert 0.0 < row["rate_hz"] < 2000.0 and 0.0 <= row["late_1ms_pct"] <= 100.0
        assert row["tick_us_p99"] >= row["tick_us_p50"] > 0.0

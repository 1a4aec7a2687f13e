"""The ``loop`` section of ``fuzzyforce bench``.

:func:`bench_loop`: the 1 kHz deadline-scheduled loop on the wall clock, with the
console's own loop in its own process (:class:`app.console.loop.process.LoopProcess`).
It returns a JSON-ready dict.
"""

from __future__ import annotations

import time
from typing import Any

from app.bench.step import bench_step
from app.console.loop.process import LoopProcess as ConsoleLoop
from app.console.loop.process import wait_mode
from app.console.settings import Settings as ConsoleSettings


def bench_loop(
    duration_s: float = 10.0,
    spin_us: float | None = None,
    wait: str | None = None,
    engine: str | None = None,
    cpu_latency_us: int | str | None = None,
) -> dict[str, Any]:
    """The ``loop`` section: the console's own 1 kHz loop, in its own process, for ``duration_s``.

    This is the product loop (:class:`app.console.loop.process.LoopProcess`: the embedded
    default scene, simulated devices, the demo hand, every safety layer), with no
    web server attached; ``fuzzyforce bench --section console`` measures it while a
    browser-like client and an API hammer run. ``spin_us`` and ``wait``: the loop's
    ``loop_spin_us`` and ``loop_wait`` instead of the defaults. ``engine``: another
    engine class for the loop process (``"module:Class"``; :data:`FLOOR_ENGINE` ticks a
    fixed workload instead of the control tick). ``cpu_latency_us``: the loop's
    ``loop_cpu_latency_us`` instead of the default (``"off"``: no request).
    """
    overrides: dict[str, Any] = {}
    if spin_us is not None:
        overrides["loop_spin_us"] = spin_us
    if wait is not None:
        overrides["loop_wait"] = wait
    if cpu_latency_us is not None:
        overrides["loop_cpu_latency_us"] = cpu_latency_us
    settings = ConsoleSettings(viser=False, **overrides)
    options = settings.loop_options()
    if engine is not None:
        options["engine"] = engine
    proc = ConsoleLoop(options)
    proc.start()
    windows: list[dict[str, Any]] = []
    try:
        first = proc.snapshot()["loop"]
        t0 = time.monotonic()
        # One snapshot a second: each carries the tick work and lateness over the
        # last ~second of ticks (the loop's ring buffers), so the seconds after the
        # first (warm-up: first allocations, compiled code's first calls) make the
        # steady-state window.
        while (remaining := duration_s - (time.monotonic() - t0)) > 0:
            time.sleep(min(1.0, remaining))
            windows.append(proc.snapshot()["loop"])
        snap = proc.snapshot()
        elapsed = time.monotonic() - t0
    finally:
        proc.stop()
    last = snap["loop"]
    ticks = int(last["ticks"]) - int(first["ticks"])
    # The steady window starts where the first (warm-up) sample ends.
    steady, start = (windows[1:], windows[0]) if len(windows) > 1 else (windows, first)
    return {
        "target_hz": float(settings.loop_hz),
        "rate_hz": round(ticks / elapsed, 1),
        "jitter_p99_us": last["lateness_us_p99"],
        "jitter_p50_us": last["lateness_us_p50"],
        "deadline_misses": int(last["late_1ms_ticks"]) - int(first["late_1ms_ticks"]),
        "late_1ms_pct": round(
            100.0 * (int(last["late_1ms_ticks"]) - int(first["late_1ms_ticks"])) / max(ticks, 1), 3
        ),
        "ticks": ticks,
        "step_us_p50": round(float(last["step_us_p50"]), 1),
        "step_us_p99": round(float(last["step_us_p99"]), 1),
        "step_us_max": round(float(last.get("step_us_max_run", 0.0)), 1),
        "jitter_max_us": round(float(last.get("lateness_us_max", 0.0)), 1),
        "steady": _steady(steady, start),
        "status": snap["status"],
        "spin_us": settings.loop_spin_us,
        "wait": wait_mode(options),
        "cpu_latency_us": last.get("cpu_latency_us"),
        "nap_us": settings.loop_nap_us,
        "process": "the console's loop process (spawn), simulated devices, demo hand, no server"
        if engine is None
        else f"the console's loop process (spawn) ticking {engine}, no server",
        "whole_run": "jitter_*, late_1ms_pct and step_us_max: every tick of the run (warm-up "
        "included); step_us_p50/p99: the last ~second",
    }


def _steady(windows: list[dict[str, Any]], start: dict[str, Any]) -> dict[str, Any]:
    """Tick work and lateness over the steady-state window: one-second samples after warm-up.

    ``tick_work_us_p50`` and ``lateness_us_p50``: the median of the samples' medians;
    ``tick_work_us_p99`` and ``lateness_us_p99``: the worst sample's p99 (so a bound over
    every second of the window); ``tick_work_us_max`` and ``lateness_us_max``: the
    largest single tick of the window; ``late_1ms_ticks`` / ``late_1ms_pct``: ticks of
    the window started > 1 ms late (counted from ``start``, the sample the window
    begins after); ``rate_hz_min``: the slowest second.
    """
    if not windows:
        return {"seconds": 0}

    def median(key: str) -> float:
        values = sorted(float(w.get(key, 0.0)) for w in windows)
        return round(values[len(values) // 2], 1)

    def worst(key: str) -> float:
        return round(max(float(w.get(key, 0.0)) for w in windows), 1)

    late = int(windows[-1]["late_1ms_ticks"]) - int(start["late_1ms_ticks"])
    ticks = int(windows[-1]["ticks"]) - int(start["ticks"])

    return {
        "seconds": len(windows),
        "tick_work_us_p50": median("step_us_p50"),
        "tick_work_us_p99": worst("step_us_p99"),
        "tick_work_us_max": worst("step_us_max"),
        "lateness_us_p50": median("lateness_us_p50_window"),
        "lateness_us_p99": worst("lateness_us_p99_window"),
        "lateness_us_max": worst("lateness_us_max_window"),
        "late_1ms_ticks": late,
        "late_1ms_pct": round(100.0 * late / max(ticks, 1), 3),
        "rate_hz_min": round(min(float(w["rate_hz"]) for w in windows), 1),
    }


def bench_sections(loop_s: float = 10.0) -> dict[str, Any]:
    """Both sections, ``{"step": ..., "loop": ...}``."""
    return {"step": bench_step(), "loop": bench_loop(loop_s)}


#: The engine of the machine's floor (:mod:`app.bench.floor`): the loop process
#: ticking a fixed workload the size of a control tick.
FLOOR_ENGINE = "app.bench.floor:FixedWorkEngine"


def section_loop(opts: Any) -> dict[str, Any]:
    """``SECTIONS["loop"]`` for app/bench/cli.py: 10 s (1 s quick) with the default wait,
    then, in the same run for comparison, the sleeping wait with its 200 us spun tail
    (``sleep_spin``: the default before the nap), plain sleep (``sleep_only``) and the
    machine's floor (``floor``: the same loop process, default wait, ticking a fixed
    workload instead of the control tick; see :mod:`app.bench.floor`), and the default
    loop without its CPU latency request (``no_cpu_latency``: idle CPUs may halt or
    sleep deeply between ticks; see :mod:`app.console.loop.cpu_latency`)."""
    from app.bench.floor import FLOOR_VERSION

    duration = 1.0 if bool(getattr(opts, "quick", False)) else 10.0
    out = bench_loop(duration_s=duration)
    out["sleep_spin"] = bench_loop(duration_s=duration, spin_us=200.0, wait="sleep")
    out["sleep_only"] = bench_loop(duration_s=duration, spin_us=0.0, wait="sleep")
    out["floor"] = bench_loop(duration_s=duration, engine=FLOOR_ENGINE)
    out["floor"]["floor_version"] = FLOOR_VERSION
    out["no_cpu_latency"] = bench_loop(duration_s=duration, cpu_latency_us="off")
    return out


if __name__ == "__main__":  # pragma: no cover - manual run
    import json

    print(json.dumps(bench_sections(), indent=2))

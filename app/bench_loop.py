"""The ``step`` and ``loop`` sections of ``fuzzyforce bench``.

* :func:`bench_step`: latency of the whole control step (median, p99) on the corridor
  scene and on random scenes of 1, 10, 100 and 1,000 obstacles around the arm, every
  step a full collision query (``requery_m = 0``, the worst case) and, for the
  corridor, also with the default proximity cache.
* :func:`bench_loop`: the 1 kHz deadline-scheduled loop on the wall clock, with the
  controller and simulated devices in its own process (:class:`app.runner.LoopProcess`).

Both return JSON-ready dicts (the shapes in the issue).
"""

from __future__ import annotations

import time
from dataclasses import replace
from typing import Any

import numpy as np

from app.assemble import Settings, assemble
from app.runner import LoopProcess
from core.geometry import random_scene
from core.step import Controller


def _latency(
    ctrl: Controller, source: Any, n: int, radius_m: float, centre: np.ndarray
) -> dict[str, float]:
    """Median and p99 of ``n`` steps along a slow circle in device space, µs."""
    state = ctrl.initial_state()
    times = np.empty(n)
    clock = time.perf_counter
    for k in range(n + 200):
        a = 2.0 * np.pi * k / 2000.0
        p = centre + radius_m * np.array([np.sin(a), 0.3 * np.sin(2 * a), np.cos(a)])
        t0 = clock()
        _, state = ctrl.step(state, p, 1e-3, source)
        if k >= 200:  # warm-up: caches, first allocations
            times[k - 200] = clock() - t0
    us = times * 1e6
    return {
        "p50_us": round(float(np.median(us)), 1),
        "p99_us": round(float(np.percentile(us, 99)), 1),
    }


def bench_step(n_steps: int = 3000, seed: int = 0) -> dict[str, Any]:
    """The ``step`` section: corridor and 1/10/100/1000-obstacle scenes."""
    asm = assemble(Settings())
    source = asm.source("dynamic")
    centre = np.array([0.0, 0.0, 0.125])
    exact = asm.controller.with_config(replace(asm.settings.step, requery_m=0.0))
    out: dict[str, Any] = {
        "corridor": _latency(exact, source, n_steps, 0.01, centre),
        "corridor_cached": _latency(asm.controller, source, n_steps, 0.01, centre),
        "obstacles": {},
    }
    for n in (1, 10, 100, 1000):
        # Obstacles scattered in a 1 m cube around the work area: the broad phase must
        # keep the far ones cheap.
        scene = random_scene(n, seed, extent_m=1.0, centre_m=(0.2, 0.0, 0.1))
        ctrl = Controller(asm.arm, scene, asm.mapping, replace(asm.settings.step, requery_m=0.0))
        out["obstacles"][str(n)] = _latency(ctrl, source, max(n_steps // 3, 500), 0.01, centre)
    t10 = out["obstacles"]["10"]["p50_us"]
    out["ratio_1000_to_10"] = round(out["obstacles"]["1000"]["p50_us"] / t10, 2) if t10 else None
    return out


def bench_loop(duration_s: float = 10.0, rate_hz: float = 1000.0) -> dict[str, Any]:
    """The ``loop`` section: a wall-clock 1 kHz loop in its own process for ``duration_s``."""
    proc = LoopProcess({}, duration_s=duration_s, rate_hz=rate_hz)
    try:
        msg = proc.wait_stats(timeout_s=duration_s + 60.0)
    finally:
        proc.close()
    loop: dict[str, Any] = dict(msg["loop"])
    loop["process"] = "own (spawn), controller + simulated devices, lissajous hand"
    return loop


def bench_sections(loop_s: float = 10.0) -> dict[str, Any]:
    """Both sections, ``{"step": ..., "loop": ...}``."""
    return {"step": bench_step(), "loop": bench_loop(loop_s)}


def section_step(opts: Any) -> dict[str, Any]:
    """``SECTIONS["step"]`` for app/bench.py: ``opts`` is its ``BenchOptions``."""
    quick = bool(getattr(opts, "quick", False))
    return bench_step(n_steps=600 if quick else 3000, seed=int(getattr(opts, "seed", 0)))


def section_loop(opts: Any) -> dict[str, Any]:
    """``SECTIONS["loop"]`` for app/bench.py (10 s, or 1 s in quick mode)."""
    return bench_loop(duration_s=1.0 if bool(getattr(opts, "quick", False)) else 10.0)


if __name__ == "__main__":  # pragma: no cover - manual run
    import json

    print(json.dumps(bench_sections(), indent=2))

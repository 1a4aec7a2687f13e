"""The loop engine's tick path: one component's query at most, nothing held, no logging.

Through the loop's own :class:`app.console.loop.engine.Engine` on simulated devices,
ticked on simulated time (no scheduler, no clock): what one tick may do.
"""

from __future__ import annotations

import json
import logging
import subprocess
import sys
import textwrap
from collections.abc import Iterator
from pathlib import Path

import pytest

from app.console.loop.engine import Engine
from app.console.settings import Settings
from core.geometry import Scene
from core.step import Controller

PERIOD_S = 1e-3
ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def engine() -> Iterator[Engine]:
    e = Engine(Settings(viser=False).loop_options())
    # The loop's first tick: it has no proximity cache yet and queries every component
    # (warm-up, like its first allocations); every tick after it is the steady state.
    e.tick(PERIOD_S, PERIOD_S)
    try:
        yield e
    finally:
        e.safe_stop()


class Ticks:
    """Ticks the engine as the scheduler does: the tick, then its after_tick."""

    def __init__(self, engine: Engine) -> None:
        self.engine = engine
        self.t_s = engine.t_s

    def run(self, n: int) -> None:
        e = self.engine
        for _ in range(n):
            self.t_s += PERIOD_S
            e.tick(self.t_s, PERIOD_S)
            e.after_tick(self.t_s, 1e-5, 0.0)


def test_a_tick_queries_at_most_one_component(
    engine: Engine, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Also right after a scene swap and a reset: those fill the cache between ticks."""
    per_tick: list[int] = []
    between: list[int] = [0]  # queries made by the commands, between two ticks
    requery = Controller.requery

    def spy(self: Controller, cache: object, seg: object, mask: int, reach: float) -> object:
        (per_tick if in_tick[0] else between)[-1] += bin(mask).count("1")
        return requery(self, cache, seg, mask, reach)  # type: ignore[arg-type]

    monkeypatch.setattr(Controller, "requery", spy)
    # On a compiled world the query, merge and phase 1 are one kernel call instead.
    from core.step import controller as step_controller

    requery_step = step_controller._requery_step

    def spy_kernel(*args: object) -> object:
        (per_tick if in_tick[0] else between)[-1] += bin(int(args[13])).count("1")  # type: ignore[call-overload]
        return requery_step(*args)

    monkeypatch.setattr(step_controller, "_requery_step", spy_kernel)
    ticks = Ticks(engine)
    in_tick = [False]

    def run(n: int) -> None:
        for _ in range(n):
            per_tick.append(0)
            in_tick[0] = True
            ticks.run(1)
            in_tick[0] = False

    run(1500)
    engine.apply("set_scene", Scene.builtin("corridor").to_dict())
    run(500)
    engine.apply("estop", None)
    run(10)
    assert engine.apply("reset", None)["status"] == "running"
    run(500)
    assert engine.status == "running"
    assert [i for i, n in enumerate(per_tick) if n > 1] == []
    assert between == [6]  # the scene swap and the reset each queried all three
    assert sum(per_tick) > 20  # the hand moves the arm: components were queried


#: The measurement, in a fresh interpreter of its own: the collector's count and
#: tracemalloc are process-wide, and the compiled kernels release the GIL, so in the
#: test process any thread an earlier test left behind (a Dask client's IO loop, a
#: server's) runs during the ticks and its objects would be counted as theirs. The
#: loop's engine runs in a process of its own in the console too.
MEASURE = textwrap.dedent(
    """
    import gc, json, sys, threading, tracemalloc
    from app.console.loop.engine import Engine
    from app.console.settings import Settings
    from core.geometry import Scene

    PERIOD_S = 1e-3
    e = Engine(Settings(viser=False).loop_options())
    t_s = PERIOD_S
    e.tick(t_s, PERIOD_S)  # the first tick queries every component (warm-up)

    def run(n):
        global t_s
        for _ in range(n):
            t_s += PERIOD_S
            e.tick(t_s, PERIOD_S)
            e.after_tick(t_s, 1e-5, 0.0)

    run(1500)
    # A scene swap and a reset, as the test before this one does to the shared engine.
    e.apply("set_scene", Scene.builtin("corridor").to_dict())
    run(500)
    e.apply("estop", None)
    run(10)
    e.apply("reset", None)
    run(500)
    gc.collect()
    gc.disable()
    tracemalloc.start()
    run(500)
    held_0 = tracemalloc.get_traced_memory()[0]
    objects_0 = gc.get_count()[0]
    run(2000)
    held_1 = tracemalloc.get_traced_memory()[0]
    objects_1 = gc.get_count()[0]
    tracemalloc.stop()
    out = {
        "held": held_1 - held_0,
        "objects": objects_1 - objects_0,
        "threads": [t.name for t in threading.enumerate()],
        "status": e.status,
    }
    e.safe_stop()
    print(json.dumps(out))
    """
)


def test_warmed_ticks_hold_no_memory_and_make_no_garbage() -> None:
    """Nothing accumulates tick after tick: no memory held, no objects for the collector.

    (Each tick still makes short-lived objects, freed by reference counting within the
    tick; the loop process runs the cyclic collector only between ticks.)
    """
    done = subprocess.run(
        [sys.executable, "-c", MEASURE], cwd=ROOT, capture_output=True, text=True, check=False
    )
    assert done.returncode == 0, done.stderr[-4000:]
    got = json.loads(done.stdout.strip().splitlines()[-1])
    assert got["threads"] == ["MainThread"]  # only the ticks ran while measured
    assert got["status"] == "running"
    # The latest step's record, pairs and cache replace the previous ones: their sizes
    # vary with the number of pairs near the arm (a few hundred bytes), nothing more.
    assert got["held"] < 2048, got
    assert got["objects"] <= 2, got


def test_the_tick_path_logs_only_after_the_ticks_work(
    engine: Engine, caplog: pytest.LogCaptureFixture
) -> None:
    with caplog.at_level(logging.WARNING, "fuzzyforce.safety"):
        engine.estop("a test's stop")
        assert "a test's stop" not in caplog.text  # held back
        engine.after_tick(engine.t_s, 1e-5, 0.0)
        assert "emergency stop" in caplog.text and "a test's stop" in caplog.text
    engine.apply("reset", None)

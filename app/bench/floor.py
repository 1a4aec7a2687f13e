"""The machine's floor for a 1 kHz loop: the console's loop process ticking a fixed workload.

A loop's tail (tick work p99, lateness) is the sum of what its code costs and what
the machine does to any code run once a millisecond: interrupts, the hypervisor's
other guests, caches that went cold during the wait. The second part is the
machine's, and no change to the control tick removes it. :class:`FixedWorkEngine`
measures it: the same process, priority, wait, housekeeping and snapshots as the
console's loop (it is an :class:`~app.console.loop.engine.Engine`), but each tick
runs :func:`fixed_tick_work`, a fixed pure-Python and numpy workload that does not
depend on the project's code, instead of the devices and the control step. Its
figures beside the real loop's say how much of the real loop's tail the machine
alone accounts for.

The workload never changes between versions (:data:`FLOOR_VERSION`); it is sized
like one control tick's Python side (a few hundred bytecodes, a dozen small numpy
calls): about 30-40 us when run back to back on the machine it was sized on.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from app.console.loop.engine import Engine

#: Version of :func:`fixed_tick_work`; bump it (and say so) if the workload changes.
FLOOR_VERSION = 1


def fixed_tick_work(a: np.ndarray, v: np.ndarray, table: dict[int, float]) -> float:
    """One tick's fixed workload: float arithmetic, dict and tuple work, tiny numpy calls."""
    acc = 0.0
    for i in range(80):
        x = (i % 13) * 0.01
        acc += math.sqrt(x * x + 1.0) - x
        table[i & 31] = acc
    for _ in range(4):
        w = a @ v
        n = float(np.linalg.norm(w))
        v = w / n if n > 0.0 else v
        acc += float(np.clip(v, -0.5, 0.5).sum())
    return acc + table[7]


class FixedWorkEngine(Engine):
    """The console's engine with its tick replaced by :func:`fixed_tick_work` (see the module).

    The devices are built and opened as usual (so housekeeping and snapshots cost
    what they cost in the real loop) but never exchanged with; the force stays zero.
    Option ``floor_repeats`` (default 1): the workload runs this many times a tick, for
    the floor of a bigger tick (the operator's site's, in the remote bench).
    """

    def __init__(self, options: Any) -> None:
        repeats = options.get("floor_repeats", 1)
        if isinstance(repeats, bool) or not isinstance(repeats, int) or not 1 <= repeats <= 100:
            raise ValueError(
                f"floor_repeats: must be a whole number from 1 to 100, got {repeats!r}"
            )
        super().__init__(options)
        rng = np.random.default_rng(1)
        self._a = rng.normal(size=(3, 3))
        self._v = rng.normal(size=3)
        self._table: dict[int, float] = {}
        self.floor_acc = 0.0
        self.repeats = repeats

    def tick(self, now_s: float, dt_s: float) -> None:
        self.t_s = now_s
        for _ in range(self.repeats):
            self.floor_acc = fixed_tick_work(self._a, self._v, self._table)

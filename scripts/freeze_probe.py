"""How often does this machine stop a real-time process that does nothing?

``python scripts/freeze_probe.py [SECONDS]`` (Linux; real-time priority needs root or
CAP_SYS_NICE, else it runs at normal priority and says so). For SECONDS (default 10)
it reads the clock in a tight loop and sleeps 0.1 ms once a millisecond, like the
console's loop between its ticks, and counts the times it did not run for longer than
2 ms. No tick can be on time across such a freeze: on a machine with a few a second,
``fuzzyforce bench``'s "ticks > 1 ms late" and rate rows cannot hold whatever the
loop does (docs/LOOP.md). Bare metal or a VM with dedicated CPUs shows none or
almost none.
"""

from __future__ import annotations

import os
import sys
import time

FREEZE_S = 2e-3
NAP_S = 1e-4
PERIOD_S = 1e-3


def probe(seconds: float) -> list[tuple[float, float]]:
    """(when, how long) of each freeze > :data:`FREEZE_S`, seconds from the start."""
    clock = time.perf_counter
    freezes: list[tuple[float, float]] = []
    start = prev = clock()
    nap_at = start + PERIOD_S
    while prev - start < seconds:
        now = clock()
        if now >= nap_at:
            time.sleep(NAP_S)
            nap_at += PERIOD_S
            now = clock()
            allowed = FREEZE_S + NAP_S  # the nap itself is not a freeze
        else:
            allowed = FREEZE_S
        if now - prev > allowed:
            freezes.append((prev - start, now - prev))
        prev = now
    return freezes


def main(argv: list[str]) -> int:
    try:
        seconds = float(argv[1]) if len(argv) > 1 else 10.0
    except ValueError:
        seconds = float("nan")
    if not 0 < seconds < float("inf"):
        print(f"SECONDS: must be > 0, got {argv[1]!r}", file=sys.stderr)
        return 2
    priority = "normal priority"
    if hasattr(os, "sched_setscheduler"):
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
            priority = "SCHED_FIFO 10"
        except OSError as exc:
            priority = f"normal priority (real-time refused: {exc.strerror})"
    freezes = probe(seconds)
    lengths_ms = sorted(f[1] * 1e3 for f in freezes)
    print(f"{len(freezes)} freezes > {FREEZE_S * 1e3:.0f} ms in {seconds:g} s at {priority}")
    if lengths_ms:
        print(
            f"  {len(freezes) / seconds:.1f} a second; shortest {lengths_ms[0]:.1f} ms, "
            f"median {lengths_ms[len(lengths_ms) // 2]:.1f} ms, longest {lengths_ms[-1]:.1f} ms"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv))

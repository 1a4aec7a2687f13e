"""The ``recording`` section of ``fuzzyforce bench``: loop lateness with recording on and off.

One console loop process records a session (:class:`app.recording.session.RecordedLoop`,
the writer in its own process). The recording is paused and resumed in short
alternating blocks of the same run (:data:`BLOCK_S`), so that both conditions share the
process, its caches and every swing of the machine's load. Each block's ticks are
counted exactly: the loop's own whole-run lateness histogram (10 µs bins) is read by
a command the loop answers between two ticks, at each block's edges, and the block's
histogram is the difference of the two reads. The blocks of each condition are pooled,
and the section reports the pooled lateness p99 of each, their difference (on - off),
and a 95 % bootstrap interval of that difference over the pairs of blocks
(``scipy.stats.bootstrap``, paired). The target holds when the interval's upper end is
at most :data:`TARGET_DIFF_US`: the run then shows that recording adds no more than
that to the loop's lateness p99.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from app.console.loop.engine import histogram_quantile_us
from app.console.settings import Settings as ConsoleSettings

#: The difference of lateness p99 (on - off) that counts as noise, µs.
TARGET_DIFF_US = 20.0

#: Length of each block of one condition, seconds.
BLOCK_S = 0.2

#: Length of the whole comparison, seconds: 300 pairs of blocks. (30 s, 75 pairs, left
#: an interval about 50 us wide on a 2-core VM: too wide to show a 20-us bound.)
DURATION_S = 120.0

#: Bootstrap resamples of the pairs of blocks, and the generator's seed.
RESAMPLES = 2000
SEED = 0

IntArray = NDArray[np.int64]


def _histogram(reply: dict[str, Any]) -> IntArray:
    """The dense histogram of a ``lateness_histogram`` reply."""
    hist = np.zeros(int(reply["size"]), np.int64)
    for k, n in reply["bins"]:
        hist[int(k)] = int(n)
    return hist


def pooled_p99_us(hist: IntArray, bin_us: float) -> float:
    """The 0.99-quantile of a lateness histogram, µs, as the loop reports it (upper bin edge)."""
    return histogram_quantile_us(hist, 0.99, bin_us)


def compare(off: IntArray, on: IntArray, bin_us: float) -> dict[str, Any]:
    """Pooled p99 of each condition and the bootstrap interval of their difference.

    Args:
        off, on: (pairs, bins) each block's lateness histogram; row i of both is pair i.
        bin_us: the histogram's bin width, µs.
    """
    from scipy import stats

    p99_off = pooled_p99_us(off.sum(axis=0), bin_us)
    p99_on = pooled_p99_us(on.sum(axis=0), bin_us)
    pairs = off.shape[0]

    def diff(idx: NDArray[np.int64]) -> float:
        rows = np.asarray(idx, dtype=np.int64)
        return pooled_p99_us(on[rows].sum(axis=0), bin_us) - pooled_p99_us(
            off[rows].sum(axis=0), bin_us
        )

    if pairs >= 2:
        res = stats.bootstrap(
            (np.arange(pairs),),
            diff,
            vectorized=False,
            paired=True,
            n_resamples=RESAMPLES,
            confidence_level=0.95,
            method="percentile",
            random_state=np.random.default_rng(SEED),
        )
        low, high = float(res.confidence_interval.low), float(res.confidence_interval.high)
    else:
        low = high = float("nan")
    return {
        "lateness_us_p99_off": round(p99_off, 1),
        "lateness_us_p99_on": round(p99_on, 1),
        "lateness_us_p99_diff": round(p99_on - p99_off, 1),
        "diff_ci95_us": [round(low, 1), round(high, 1)],
        "target_diff_us": TARGET_DIFF_US,
        "within_target": bool(np.isfinite(high) and high <= TARGET_DIFF_US),
        "pairs": pairs,
        "ticks_off": int(off.sum()),
        "ticks_on": int(on.sum()),
    }


def bench_recording(duration_s: float = DURATION_S, block_s: float = BLOCK_S) -> dict[str, Any]:
    """Alternate blocks (off, on) of ``block_s`` seconds for about ``duration_s`` seconds."""
    from app.recording.session import RecordedLoop

    settings = ConsoleSettings(viser=False)
    pairs = max(1, round(duration_s / (2.0 * block_s)))
    blocks: dict[bool, list[IntArray]] = {True: [], False: []}
    bin_us = 10.0
    with tempfile.TemporaryDirectory(prefix="fuzzyforce-bench-rec-") as tmp:
        loop = RecordedLoop(settings.loop_options(), tmp)
        loop.start(timeout_s=240.0)
        rec = loop.recorder
        assert rec is not None
        try:
            time.sleep(1.0)  # past the start: the writer has opened its file
            prev: IntArray | None = None
            paused_prev = True
            for i in range(2 * pairs + 1):
                paused = i % 2 == 0
                # The flag first, then the read: the ticks after the read see the new flag
                # (at most the tick in flight was sampled under the old one).
                rec.pause(paused)
                reply = loop.command("lateness_histogram")
                bin_us = float(reply["bin_us"])
                hist = _histogram(reply)
                if prev is not None:
                    blocks[paused_prev].append(hist - prev)
                prev, paused_prev = hist, paused
                if i < 2 * pairs:
                    time.sleep(block_s)
            rec.pause(False)
            snap = loop.snapshot()
        finally:
            loop.stop()
        totals = rec.totals
        size = sum(p.stat().st_size for p in Path(tmp).glob("*.mcap"))
    off = np.array(blocks[True], dtype=np.int64)
    on = np.array(blocks[False], dtype=np.int64)
    out = compare(off, on, bin_us)
    out.update(
        block_s=block_s,
        rows_written=int(totals.get("rows", 0)),
        rows_dropped=int(totals.get("dropped", 0)),
        bytes_written=int(size),
        status=snap["status"],
        writer_error=rec.error,
        process="the console's loop process and the recording's writer process, "
        "simulated devices, demo hand; recording paused and resumed in alternating "
        "blocks of one run, lateness pooled per condition from the loop's histogram",
    )
    return out


def section_recording(opts: Any) -> dict[str, Any]:
    """The section for ``fuzzyforce bench`` (``--quick``: 3 s)."""
    if opts.quick:
        return bench_recording(duration_s=3.0)
    return bench_recording()

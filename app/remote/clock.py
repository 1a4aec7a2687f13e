"""Round trip and clock offset between the two sites, from the echoes messages carry.

Each site stamps what it sends with its own monotonic clock (``t_s``) and echoes the
other side's latest stamp with how long it held it (``echo_t_s``, ``echo_held_s``).
When an echo comes back at local time ``t4`` for a message this side sent at ``t1``,
which the other side received at its ``t2`` and answered at ``t3 = t2 + held``:

* round trip ``rtt = (t4 - t1) - held``;
* offset of the other clock (other minus local), as NTP estimates it,
  ``theta = ((t2 - t1) + (t3 - t4)) / 2``; here ``t3`` is the reply's ``t_s`` and
  ``t2 = t3 - held``.

The offset is taken from the sample with the smallest round trip among the recent
ones (the least queued, so the most symmetric), which makes a delay spike show up as
age instead of being absorbed into the offset. Then the age of a message stamped
``t_remote`` and read at local ``t_local`` is ``t_local - (t_remote - theta)``.

Pure bookkeeping: time comes in as arguments.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass


@dataclass(frozen=True)
class SyncSample:
    """One echo: round trip and offset (other minus local), seconds."""

    rtt_s: float
    offset_s: float


class ClockSync:
    """Round trip, its jitter, and the other site's clock offset.

    Args:
        window: how many recent samples to keep (the best of them sets the offset).
    """

    def __init__(self, window: int = 200) -> None:
        if window < 1:
            raise ValueError(f"window: must be >= 1, got {window!r}")
        self._window = window
        self._samples: deque[SyncSample] = deque(maxlen=window)
        # The window's least and greatest round trips, kept as the samples come (each
        # read is then O(1) where a scan of the window was O(window): the operator reads
        # them for every snapshot, the robot's gate for every target and servo tick).
        # Each holds (index, sample) with the round trips monotonic; among equal round
        # trips the oldest is kept in front, as ``min`` over the window would pick.
        self._count = 0
        self._lows: deque[tuple[int, SyncSample]] = deque()
        self._highs: deque[tuple[int, SyncSample]] = deque()
        self._jitter: tuple[int, float] = (-1, 0.0)

    @property
    def synced(self) -> bool:
        """True once one echo has come back."""
        return bool(self._samples)

    def observe(
        self, sent_local_s: float, reply_remote_s: float, held_remote_s: float, now_local_s: float
    ) -> SyncSample | None:
        """Book one echo; returns it, or None when its numbers cannot be right.

        Args:
            sent_local_s: this side's ``t_s`` of the echoed message (``echo_t_s``).
            reply_remote_s: the reply's ``t_s`` on the other side's clock.
            held_remote_s: how long the other side held the echoed message (``echo_held_s``).
            now_local_s: when the reply arrived, this side's clock.
        """
        values = (sent_local_s, reply_remote_s, held_remote_s, now_local_s)
        if not all(math.isfinite(x) for x in values) or held_remote_s < 0.0:
            return None
        rtt = (now_local_s - sent_local_s) - held_remote_s
        if rtt < 0.0:
            return None
        received_remote = reply_remote_s - held_remote_s
        offset = ((received_remote - sent_local_s) + (reply_remote_s - now_local_s)) / 2.0
        sample = SyncSample(rtt, offset)
        self._samples.append(sample)
        index = self._count
        self._count += 1
        lows, highs = self._lows, self._highs
        while lows and lows[-1][1].rtt_s > rtt:
            lows.pop()
        lows.append((index, sample))
        while highs and highs[-1][1].rtt_s < rtt:
            highs.pop()
        highs.append((index, sample))
        oldest = self._count - self._window  # indices below this have left the window
        while lows[0][0] < oldest:
            lows.popleft()
        while highs[0][0] < oldest:
            highs.popleft()
        return sample

    def _best(self) -> SyncSample:
        return self._lows[0][1]

    @property
    def offset_s(self) -> float:
        """The other clock minus this one, seconds (0 before the first echo)."""
        return self._best().offset_s if self._samples else 0.0

    @property
    def rtt_s(self) -> float:
        """The latest round trip, seconds (``nan`` before the first echo)."""
        return self._samples[-1].rtt_s if self._samples else math.nan

    @property
    def rtt_max_s(self) -> float:
        """The largest of the recent round trips, seconds (``nan`` before the first echo)."""
        return self._highs[0][1].rtt_s if self._samples else math.nan

    @property
    def rtt_jitter_s(self) -> float:
        """Standard deviation of the recent round trips, seconds (0 with one sample)."""
        n = len(self._samples)
        if n < 2:
            return 0.0
        at, value = self._jitter
        if at == self._count:  # no sample since it was computed
            return value
        mean = sum(s.rtt_s for s in self._samples) / n
        value = math.sqrt(sum((s.rtt_s - mean) ** 2 for s in self._samples) / (n - 1))
        self._jitter = (self._count, value)
        return value

    def age_s(self, remote_t_s: float, now_local_s: float) -> float:
        """How old a message stamped ``remote_t_s`` (other clock) is at ``now_local_s``.

        ``inf`` before the first echo: nothing can be shown to be fresh yet.
        """
        if not self._samples:
            return math.inf
        return now_local_s - (remote_t_s - self.offset_s)

"""Watchdogs of the control loop, and the tick scheduler on a clock that can be simulated.

The loop process (:mod:`app.console.loop.engine`) runs its engine through a
:class:`TickScheduler` on a :class:`WallClock`; tests run the very same engine and
scheduler on a :class:`SimClock`, whose time only moves when the scheduler sleeps or a
(fault-injected) device "takes time", so every watchdog can be measured exactly.

What trips (:class:`Watchdogs`, every time on the loop's clock):

* a tick whose own work (device exchanges + step) takes longer than the period,
  ``overrun_ticks`` times in a row;
* the haptic device: an exception from ``exchange``; a reading that is not three
  finite coordinates within ``max_device_position_m`` of the origin or whose button
  mask has undefined bits; no fresh reading (its ``t_s`` does not advance) for
  ``haptic_timeout_s`` while the loop keeps asking;
* the arm: an exception from ``read`` or ``set_target``; a measurement that is not three
  finite angles within ``arm_q_margin_rad`` of the joint limits; no fresh measurement
  for ``arm_timeout_periods`` of its servo periods while the loop keeps asking.

Staleness counts only ticks at which the loop asked and got nothing new: a loop that
was itself descheduled for a while is not taken for a silent device.
"""

from __future__ import annotations

import logging
import math
import os
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from drivers.base import ArmReading, FloatArray, HapticReading

log = logging.getLogger("fuzzyforce.safety")

_F64 = np.dtype(np.float64)

#: Falcon button bit of the centre button (the emergency stop on the grip).
CENTRE_BUTTON = 0x4


class Clock(Protocol):
    """The loop's time source."""

    def now(self) -> float:
        """Seconds since the loop's start."""
        ...

    def sleep(self, dt_s: float) -> None:
        """Wait ``dt_s`` seconds."""


class WallClock:
    """``time.perf_counter`` from construction, and a wait that ends on time.

    Two ways to wait (:func:`sleep_part` decides how much of a wait is slept):

    * ``nap_s`` None ("sleep"): sleep all but the last ``spin_s`` seconds of the wait and
      spin through those: the OS wakes a sleeper ~0.1 ms late, and later under load, so
      spinning the tail trades a little CPU for punctual ticks. ``spin_s`` 0: plain sleep.
    * ``nap_s`` given ("nap"): sleep only ``nap_s`` at the start of the wait (never
      closer than ``spin_s`` to its end), then spin to the end. On a virtual machine a
      core that idles for most of each millisecond comes back with cold caches (the
      same tick's work measured ~1.5-2x slower after a 0.8 ms sleep than after a spin);
      the short nap still gives the core to other tasks once a tick.

    ``floor_s``: the least part of every wait that is slept, whatever the two rules say
    (cutting into the spun tail if it must). A real-time loop needs it: Linux stops a
    real-time task that has run for 95 % of a second for the rest of that second
    (``sched_rt_runtime_us``), ~50 ms in which no tick runs; a loop that never sleeps
    (slack always under ``spin_s``, or a nap of 0) would get there. The loop process
    passes :data:`REALTIME_SLEEP_FLOOR_S` at real-time priority.

    While it spins, a loop at real-time priority calls ``sched_yield`` each turn
    (``yield_spin``): that releases Python's lock for the process's other threads (an
    NXT's servo thread, a Zenoh callback) without idling the core, as Linux hands a
    real-time task's core only to real-time tasks of its own priority. (At normal
    priority it would give the core to any task for up to a scheduler slice, so there
    the spin does not yield.)

    Args:
        spin_s: the part of each wait always spun, seconds, >= 0.
        nap_s: None, or the nap at the start of each wait, seconds, >= 0.
        yield_spin: call ``os.sched_yield`` on each turn of the spin.
        floor_s: the least part of each wait slept, seconds, >= 0.
    """

    def __init__(
        self,
        spin_s: float = 0.0,
        nap_s: float | None = None,
        yield_spin: bool = False,
        floor_s: float = 0.0,
    ) -> None:
        if not (math.isfinite(spin_s) and spin_s >= 0.0):
            raise ValueError(f"spin_s: must be finite and >= 0, got {spin_s!r}")
        if nap_s is not None and not (math.isfinite(nap_s) and nap_s >= 0.0):
            raise ValueError(f"nap_s: must be None or finite and >= 0, got {nap_s!r}")
        if not (math.isfinite(floor_s) and floor_s >= 0.0):
            raise ValueError(f"floor_s: must be finite and >= 0, got {floor_s!r}")
        self._t0 = time.perf_counter()
        self.floor_s = float(floor_s)
        self.spin_s = float(spin_s)
        self.nap_s = None if nap_s is None else float(nap_s)
        self.yield_spin = bool(yield_spin) and hasattr(os, "sched_yield")

    def now(self) -> float:
        return time.perf_counter() - self._t0

    def sleep(self, dt_s: float) -> None:
        part = sleep_part(dt_s, self.spin_s, self.nap_s, self.floor_s)
        if part >= dt_s:
            time.sleep(dt_s)
            return
        until = time.perf_counter() + dt_s
        if part > 0.0:
            time.sleep(part)
        if self.yield_spin:
            while time.perf_counter() < until:
                os.sched_yield()
        else:
            while time.perf_counter() < until:
                pass


#: The least part of each wait a loop at real-time priority sleeps, seconds: 8 % of a
#: 1 kHz period, so that it stays clear of Linux's real-time limit (95 % of a second).
REALTIME_SLEEP_FLOOR_S = 8e-5


def sleep_part(dt_s: float, spin_s: float, nap_s: float | None, floor_s: float = 0.0) -> float:
    """How much of a wait of ``dt_s`` seconds :class:`WallClock` sleeps (it spins the rest).

    ``nap_s`` None: all but the last ``spin_s`` (the whole wait when ``spin_s`` is 0);
    else ``nap_s``, cut short so that at least ``spin_s`` is left to spin. Either way at
    least ``floor_s`` (never more than the wait). Never negative.
    """
    if dt_s <= 0.0:
        return 0.0
    if nap_s is None:
        part = dt_s if spin_s <= 0.0 else max(0.0, dt_s - spin_s)
    else:
        part = max(0.0, min(nap_s, dt_s - spin_s))
    return min(dt_s, max(part, floor_s))


class SimClock:
    """Simulated time: moves only by :meth:`sleep` (a device's delay, the scheduler's wait).

    Attributes:
        t_s: the time now, seconds.
    """

    def __init__(self, t_s: float = 0.0) -> None:
        self.t_s = float(t_s)

    def now(self) -> float:
        return self.t_s

    def sleep(self, dt_s: float) -> None:
        if dt_s > 0.0:
            self.t_s += dt_s


class TickTarget(Protocol):
    """What the scheduler drives (the loop's engine)."""

    def tick(self, now_s: float, dt_s: float) -> None: ...

    def after_tick(self, start_s: float, work_s: float, late_s: float) -> None: ...

    def missed_deadline(self) -> None: ...


class TickScheduler:
    """Deadline scheduling: one :meth:`run_tick` per period on ``clock``.

    A tick more than a whole period late re-anchors the schedule instead of bursting
    catch-up ticks (the devices take the real time as input).

    Args:
        clock: where time comes from.
        period_s: the tick period, seconds, > 0.
    """

    def __init__(self, clock: Clock, period_s: float) -> None:
        if not (math.isfinite(period_s) and period_s > 0.0):
            raise ValueError(f"period_s: must be finite and > 0, got {period_s!r}")
        self.clock = clock
        self.period_s = float(period_s)
        self.deadline_s = clock.now()
        self._prev_s: float | None = None

    def run_tick(self, target: TickTarget, between: Callable[[float], None] | None = None) -> None:
        """Run one tick, then ``between`` (housekeeping), then wait for the next deadline.

        The target learns each tick's work time and how late it started after its
        deadline (its lateness: the loop's jitter). Housekeeping runs in the slack
        before the next deadline, so that its cost delays no tick (done after the
        wait, it would make the next tick late by as much); it is given that slack,
        in seconds, to decide what fits.
        """
        start = self.clock.now()
        late = max(0.0, start - self.deadline_s)
        dt = self.period_s if self._prev_s is None else start - self._prev_s
        target.tick(start, dt)
        end = self.clock.now()
        target.after_tick(start, end - start, late)
        if between is not None:
            between(self.deadline_s + self.period_s - self.clock.now())
        self._prev_s = start
        self.deadline_s += self.period_s
        slack = self.deadline_s - self.clock.now()
        if slack > 0.0:
            self.clock.sleep(slack)
        elif slack < -self.period_s:
            target.missed_deadline()
            self.deadline_s = self.clock.now()


@dataclass(frozen=True)
class WatchdogConfig:
    """When the watchdogs trip.

    Attributes:
        period_s: the haptic tick's deadline, seconds.
        overrun_ticks: consecutive overrunning ticks that fault, >= 1 (10: the loop has
            then failed to serve the Falcon on time for 10 ms, its answer timeout; fewer
            trips on plain CPU contention on a shared machine).
        haptic_timeout_s: longest time without a fresh haptic reading, seconds (10 ms).
        arm_period_s: the arm's servo period, seconds.
        arm_timeout_periods: servo periods without a fresh arm measurement that fault (3).
        max_device_position_m: a haptic position farther than this from the device
            origin in any axis is garbage, metres.
        arm_q_margin_rad: a measured joint farther than this outside its limits is
            garbage, radians.
    """

    period_s: float = 1e-3
    overrun_ticks: int = 10
    haptic_timeout_s: float = 0.010
    arm_period_s: float = 0.020
    arm_timeout_periods: float = 3.0
    max_device_position_m: float = 1.0
    arm_q_margin_rad: float = 1.0

    def __post_init__(self) -> None:
        for name in ("period_s", "haptic_timeout_s", "arm_period_s", "arm_timeout_periods"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"{name}: must be finite and > 0, got {v!r}")
        if self.overrun_ticks < 1:
            raise ValueError(f"overrun_ticks: must be >= 1, got {self.overrun_ticks!r}")

    @property
    def arm_timeout_s(self) -> float:
        return self.arm_timeout_periods * self.arm_period_s

    @staticmethod
    def from_options(
        options: Mapping[str, Any], period_s: float, arm_period_s: float
    ) -> WatchdogConfig:
        """From the loop's options (``overrun_ticks``, ``haptic_timeout_s``, ...), else defaults."""
        d = WatchdogConfig()
        return WatchdogConfig(
            period_s=period_s,
            overrun_ticks=int(options.get("overrun_ticks", d.overrun_ticks)),
            haptic_timeout_s=float(options.get("haptic_timeout_s", d.haptic_timeout_s)),
            arm_period_s=float(options.get("arm_period_s", arm_period_s)),
            arm_timeout_periods=float(options.get("arm_timeout_periods", d.arm_timeout_periods)),
            max_device_position_m=float(
                options.get("max_device_position_m", d.max_device_position_m)
            ),
            arm_q_margin_rad=float(options.get("arm_q_margin_rad", d.arm_q_margin_rad)),
        )


def _describe(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}"


class Watchdogs:
    """Tracks the devices' health and the tick timing; each check returns '' or a reason.

    Args:
        config: thresholds.
        q_min_rad, q_max_rad: (3,) the arm's joint limits, radians.
    """

    def __init__(self, config: WatchdogConfig, q_min_rad: FloatArray, q_max_rad: FloatArray):
        self.config = config
        self._q_lo = np.asarray(q_min_rad, dtype=np.float64) - config.arm_q_margin_rad
        self._q_hi = np.asarray(q_max_rad, dtype=np.float64) + config.arm_q_margin_rad
        # Float copies for the per-tick checks: numpy's overhead dominates on 3 values.
        self._q_lo_t = tuple(float(x) for x in self._q_lo.reshape(-1))
        self._q_hi_t = tuple(float(x) for x in self._q_hi.reshape(-1))
        self._pos_lim_m = float(config.max_device_position_m)
        self.overruns = 0
        self.last_work_s = 0.0
        self.haptic_fresh_s: float | None = None
        self.arm_fresh_s: float | None = None
        self._haptic_t: float | None = None
        self._haptic_problem = ""
        self._arm_problem = ""
        self._now_s = 0.0

    # ------------------------------------------------------------ haptic

    def haptic_failed(self, exc: BaseException) -> str:
        self._haptic_problem = f"haptic device: {_describe(exc)}"
        return self._haptic_problem

    def check_haptic(self, reading: HapticReading, now_s: float) -> str:
        """'' for a good reading; else why it is bad or the device is silent."""
        self._now_s = now_s
        self._haptic_problem = self._haptic_reason(reading, now_s)
        return self._haptic_problem

    def _haptic_reason(self, reading: HapticReading, now_s: float) -> str:
        p = reading.position_m
        if type(p) is np.ndarray and p.dtype is _F64 and p.shape == (3,):
            # The hot path: a good float64 (3,) reading is accepted with float checks;
            # anything doubtful goes through the full checks below for the reason.
            x, y, z = p.tolist()
            lim = self._pos_lim_m
            if (
                math.isfinite(x + y + z)
                and -lim <= x <= lim
                and -lim <= y <= lim
                and -lim <= z <= lim
            ):
                return self._haptic_time(reading, now_s)
        return self._haptic_checked(reading, now_s)

    def _haptic_checked(self, reading: HapticReading, now_s: float) -> str:
        try:
            p = np.asarray(reading.position_m, dtype=np.float64)
        except (TypeError, ValueError):
            return f"haptic device: garbage reading (position {reading.position_m!r})"
        if p.shape != (3,):
            return f"haptic device: garbage reading (position of shape {p.shape}, expected (3,))"
        if not np.isfinite(p).all():
            return f"haptic device: non-finite position {p.tolist()}"
        lim = self.config.max_device_position_m
        if float(np.abs(p).max()) > lim:
            return f"haptic device: garbage reading (position {p.tolist()} m beyond {lim:g} m)"
        return self._haptic_time(reading, now_s)

    def _haptic_time(self, reading: HapticReading, now_s: float) -> str:
        """The checks after the position's: buttons, sample time, freshness."""
        b = reading.buttons
        if isinstance(b, bool) or not isinstance(b, int) or b & ~0xF:
            return f"haptic device: garbage reading (button mask {b!r})"
        t = float(reading.t_s)
        if not math.isfinite(t):
            return f"haptic device: non-finite sample time {t!r}"
        if self.haptic_fresh_s is None or t != self._haptic_t:
            self.haptic_fresh_s = now_s
        self._haptic_t = t
        return self._haptic_stale(now_s)

    def _haptic_stale(self, now_s: float) -> str:
        age = now_s - (self.haptic_fresh_s if self.haptic_fresh_s is not None else now_s)
        limit = self.config.haptic_timeout_s
        if age >= limit - 1e-9:
            return (
                f"haptic device stopped answering: no fresh reading for {age * 1e3:.1f} ms "
                f"(limit {limit * 1e3:g} ms)"
            )
        return ""

    # ------------------------------------------------------------ arm

    def arm_failed(self, exc: BaseException) -> str:
        self._arm_problem = f"arm: {_describe(exc)}"
        return self._arm_problem

    def check_arm(self, reading: ArmReading, now_s: float) -> str:
        """'' for a good (or not yet due) measurement; else why it is bad or missing."""
        self._now_s = now_s
        self._arm_problem = self._arm_reason(reading, now_s)
        return self._arm_problem

    def _arm_reason(self, reading: ArmReading, now_s: float) -> str:
        q = reading.q_rad
        lo, hi = self._q_lo_t, self._q_hi_t
        if (
            type(q) is np.ndarray
            and q.dtype is _F64
            and q.shape == (3,)
            and len(lo) == 3
            and len(hi) == 3
        ):
            # The hot path, as for the haptic reading: accept with float checks, else
            # the full checks below say what is wrong.
            a, b, c = q.tolist()
            if (
                math.isfinite(a + b + c)
                and lo[0] <= a <= hi[0]
                and lo[1] <= b <= hi[1]
                and lo[2] <= c <= hi[2]
            ):
                return self._arm_time(reading, now_s)
        return self._arm_checked(reading, now_s)

    def _arm_checked(self, reading: ArmReading, now_s: float) -> str:
        try:
            q = np.asarray(reading.q_rad, dtype=np.float64)
        except (TypeError, ValueError):
            return f"arm: garbage measurement ({reading.q_rad!r})"
        if q.shape != (3,):
            return f"arm: garbage measurement (shape {q.shape}, expected (3,))"
        if not np.isfinite(q).all():
            return f"arm: non-finite joint angles {q.tolist()}"
        if bool(np.any(q < self._q_lo) or np.any(q > self._q_hi)):
            return f"arm: garbage measurement (joint angles {np.round(q, 3).tolist()} rad)"
        return self._arm_time(reading, now_s)

    def _arm_time(self, reading: ArmReading, now_s: float) -> str:
        """The freshness check after the angles'."""
        if self.arm_fresh_s is None or reading.fresh:
            self.arm_fresh_s = now_s
        age = now_s - self.arm_fresh_s
        limit = self.config.arm_timeout_s
        if age >= limit - 1e-9:
            return (
                f"arm stopped answering: no fresh measurement for {age * 1e3:.0f} ms "
                f"(limit {self.config.arm_timeout_periods:g} periods = {limit * 1e3:.0f} ms)"
            )
        return ""

    # ------------------------------------------------------------ timing

    def end_tick(self, work_s: float) -> str:
        """Count a tick's own duration against the period; a reason once too many overran."""
        self.last_work_s = work_s
        period = self.config.period_s
        if work_s > period:
            self.overruns += 1
        else:
            self.overruns = 0
        if self.overruns >= self.config.overrun_ticks:
            return (
                f"loop overran its {period * 1e3:g} ms deadline {self.overruns} ticks in a row "
                f"(last tick {work_s * 1e3:.1f} ms)"
            )
        return ""

    # ------------------------------------------------------------ reset

    def cause(self) -> str:
        """What is still wrong as of the latest tick ('' when a reset may proceed)."""
        parts = [p for p in (self._haptic_problem, self._arm_problem) if p]
        if self.overruns >= self.config.overrun_ticks:
            parts.append(f"ticks still overrun ({self.last_work_s * 1e3:.1f} ms)")
        return "; ".join(parts)

    def restart(self) -> None:
        """After a reset: timing counts afresh (device freshness carries on)."""
        self.overruns = 0

    def summary(self) -> dict[str, float | int]:
        """JSON-ready figures for the snapshot (ages in ms on the loop clock)."""
        now = self._now_s
        h = 0.0 if self.haptic_fresh_s is None else (now - self.haptic_fresh_s) * 1e3
        a = 0.0 if self.arm_fresh_s is None else (now - self.arm_fresh_s) * 1e3
        return {
            "overruns_in_row": self.overruns,
            "haptic_age_ms": h,
            "arm_age_ms": a,
            "haptic_timeout_ms": self.config.haptic_timeout_s * 1e3,
            "arm_timeout_ms": self.config.arm_timeout_s * 1e3,
        }


__all__ = [
    "CENTRE_BUTTON",
    "REALTIME_SLEEP_FLOOR_S",
    "Clock",
    "SimClock",
    "TickScheduler",
    "WallClock",
    "WatchdogConfig",
    "Watchdogs",
    "log",
]

"""The multi-rate loop: the haptic step at 1 kHz, the arm at its own rate.

Two clocks, one tick body:

* :class:`HeadlessRunner` runs on simulated time, as fast as the machine allows
  (the experiment and the tests). Each haptic tick: exchange the last force for
  the device position, run one :meth:`core.step.Controller.step`, keep its force
  for the next exchange; every arm period: read the arm (its measurement re-seeds
  the next inverse kinematics), command the latest prediction, and show the
  measured tip to a simulated operator.
* :func:`deadline_loop` runs a tick function on the wall clock at a fixed rate,
  deadline-scheduled (sleep until ``spin_s`` before the deadline, then spin), and
  measures how late each tick started. :class:`LoopProcess` runs the controller
  with simulated devices in such a loop in its own process (``spawn``), taking
  commands and publishing state through a pipe: a loop sharing its process with
  a web/3-D server misses deadlines (see the bench).
"""

from __future__ import annotations

import contextlib
import math
import multiprocessing as mp
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from multiprocessing.connection import Connection
from typing import Any

import numpy as np

from core.kinematics import forward
from core.step import Controller, ControlState, SpreadSource, StepResult
from drivers.base import ArmDevice, ArmReading, HapticDevice, HapticReading

FloatArray = np.ndarray

TickHook = Callable[[float, HapticReading, StepResult], None]
ArmHook = Callable[[float, ArmReading], None]
StopTest = Callable[[float], bool]


@dataclass
class RunSummary:
    """What a headless run did.

    Attributes:
        ticks: haptic ticks run.
        arm_ticks: arm reads/commands.
        sim_time_s: simulated time at the end, seconds.
        wall_time_s: wall-clock time the run took, seconds.
        stopped_early: True when the stop test ended the run before ``duration_s``.
    """

    ticks: int
    arm_ticks: int
    sim_time_s: float
    wall_time_s: float
    stopped_early: bool

    @property
    def real_time_factor(self) -> float:
        """Simulated seconds per wall-clock second."""
        return self.sim_time_s / self.wall_time_s if self.wall_time_s > 0 else math.inf


class HeadlessRunner:
    """Drive a controller and two devices on simulated time.

    Args:
        controller: the step.
        source: the spread source (dynamic or static); :attr:`source` may be swapped.
        haptic: the haptic device (e.g. :class:`drivers.sim_falcon.SimFalcon`).
        arm: the arm device (e.g. :class:`drivers.sim_arm.SimArm`).
        haptic_rate_hz: haptic tick rate, Hz (1000: the Falcon's servo rate).
        arm_rate_hz: arm read/command rate, Hz; None: the arm's ``rates_hz["servo"]``.
        show_tip: called with the measured tip mapped into the device frame at every
            fresh arm measurement (a simulated operator's eyes), or None.
    """

    def __init__(
        self,
        controller: Controller,
        source: SpreadSource,
        haptic: HapticDevice,
        arm: ArmDevice,
        haptic_rate_hz: float = 1000.0,
        arm_rate_hz: float | None = None,
        show_tip: Callable[[FloatArray, float], None] | None = None,
    ) -> None:
        if not (math.isfinite(haptic_rate_hz) and haptic_rate_hz > 0):
            raise ValueError(f"haptic_rate_hz: must be > 0, got {haptic_rate_hz!r}")
        rate = arm.info.rates_hz.get("servo", 50.0) if arm_rate_hz is None else arm_rate_hz
        if not (math.isfinite(rate) and 0 < rate <= haptic_rate_hz):
            raise ValueError(f"arm_rate_hz: must be in (0, haptic_rate_hz], got {rate!r}")
        self.controller = controller
        self.source = source
        self.haptic = haptic
        self.arm = arm
        self.dt_s = 1.0 / haptic_rate_hz
        # The arm is serviced every `arm_every` haptic ticks (an integer grid: no drift).
        self.arm_every = max(1, round(haptic_rate_hz / rate))
        self.show_tip = show_tip
        self.state: ControlState = controller.initial_state()
        self.tick = 0
        self.force_n: FloatArray = np.zeros(3)
        self.last_result: StepResult | None = None
        self.q_target_rad: FloatArray | None = None

    @property
    def now_s(self) -> float:
        """Simulated time of the next tick, seconds."""
        return self.tick * self.dt_s

    def run(
        self,
        duration_s: float,
        on_tick: TickHook | None = None,
        on_arm: ArmHook | None = None,
        stop: StopTest | None = None,
    ) -> RunSummary:
        """Run ``duration_s`` of simulated time (continuing from where the last run ended).

        Args:
            duration_s: simulated seconds to run.
            on_tick: called after each haptic step with (t, reading, result).
            on_arm: called at each arm service with (t, reading).
            stop: tested at each arm service with t; True ends the run.

        Returns:
            The run's summary.
        """
        wall0 = time.perf_counter()
        end_tick = self.tick + round(duration_s / self.dt_s)
        ctrl, haptic, arm = self.controller, self.haptic, self.arm
        dt, every = self.dt_s, self.arm_every
        mapping = ctrl.mapping
        arm_ticks = 0
        stopped = False
        q_meas: FloatArray | None = None
        state = self.state
        force = self.force_n
        while self.tick < end_tick:
            t = self.tick * dt
            reading = haptic.exchange(force, t)
            if self.tick % every == 0:
                arm_reading = arm.read(t)
                arm_ticks += 1
                if arm_reading.fresh:
                    q_meas = np.asarray(arm_reading.q_rad, dtype=np.float64)
                    if self.show_tip is not None:
                        tip = forward(ctrl.arm, q_meas).tip_in_base
                        self.show_tip(mapping.to_device(tip), t)
                if on_arm is not None:
                    on_arm(t, arm_reading)
            result, state = ctrl.step(state, reading.position_m, dt, self.source, q_meas)
            q_meas = None
            force = result.device_force_n
            if self.tick % every == 0:
                arm.set_target(result.ik.q_rad, t)
            if on_tick is not None:
                on_tick(t, reading, result)
            self.last_result = result
            self.tick += 1
            if stop is not None and self.tick % every == 0 and stop(t):
                stopped = True
                break
        self.state = state
        self.force_n = force
        return RunSummary(
            ticks=self.tick,
            arm_ticks=arm_ticks,
            sim_time_s=self.tick * dt,
            wall_time_s=time.perf_counter() - wall0,
            stopped_early=stopped,
        )


# ------------------------------------------------------------------ wall clock


@dataclass
class LoopStats:
    """Timing of a wall-clock loop.

    Attributes:
        target_hz: the asked rate, Hz.
        ticks: ticks run.
        duration_s: wall time from the first deadline to the last tick, seconds.
        lateness_us: (ticks,) how late each tick started after its deadline, µs.
        work_us: (ticks,) time spent in the tick function, µs.
    """

    target_hz: float
    ticks: int
    duration_s: float
    lateness_us: np.ndarray = field(repr=False)
    work_us: np.ndarray = field(repr=False)

    @property
    def rate_hz(self) -> float:
        return self.ticks / self.duration_s if self.duration_s > 0 else 0.0

    def summary(self, miss_us: float = 1000.0) -> dict[str, Any]:
        """The bench's ``loop`` dict: rate, jitter (lateness) p99, misses (> ``miss_us`` late)."""
        late = self.lateness_us
        period_us = 1e6 / self.target_hz
        misses = int(np.count_nonzero(late > miss_us))
        return {
            "target_hz": self.target_hz,
            "rate_hz": round(self.rate_hz, 2),
            "rate_error_pct": round(100.0 * (self.rate_hz - self.target_hz) / self.target_hz, 3),
            "jitter_p50_us": round(float(np.percentile(late, 50)), 1) if late.size else 0.0,
            "jitter_p99_us": round(float(np.percentile(late, 99)), 1) if late.size else 0.0,
            "jitter_max_us": round(float(late.max()), 1) if late.size else 0.0,
            "deadline_misses": misses,
            "deadline_miss_pct": round(100.0 * misses / max(late.size, 1), 3),
            "miss_threshold_us": miss_us,
            "overruns": int(np.count_nonzero(self.work_us > period_us)),
            "work_p50_us": round(float(np.percentile(self.work_us, 50)), 1) if late.size else 0.0,
            "work_p99_us": round(float(np.percentile(self.work_us, 99)), 1) if late.size else 0.0,
            "ticks": self.ticks,
        }


def deadline_loop(
    tick: Callable[[float], bool | None],
    rate_hz: float,
    duration_s: float,
    spin_s: float = 2e-4,
    clock: Callable[[], float] = time.perf_counter,
) -> LoopStats:
    """Run ``tick(t)`` at ``rate_hz`` on the wall clock for ``duration_s``.

    Deadline scheduling: tick ``k`` is due at ``t0 + k / rate_hz``; the loop sleeps
    until ``spin_s`` before it (the OS sleep overshoots by ~50-100 µs) and spins the
    rest. A tick that ends after the next deadline makes the next one start late;
    the schedule is not shifted, so the mean rate holds. ``tick`` returning True
    ends the loop.

    Args:
        tick: the work; given the loop time since the start, seconds.
        rate_hz: ticks per second, > 0.
        duration_s: how long to run, seconds.
        spin_s: spin this long before each deadline, seconds.
        clock: the clock (monotonic seconds).

    Returns:
        The loop's timing.
    """
    period = 1.0 / rate_hz
    n = max(1, round(duration_s * rate_hz))
    late = np.zeros(n)
    work = np.zeros(n)
    t0 = clock() + period
    k = 0
    sleep = time.sleep
    while k < n:
        due = t0 + k * period
        now = clock()
        if due - now > spin_s:
            sleep(due - now - spin_s)
        now = clock()
        while now < due:
            now = clock()
        late[k] = (now - due) * 1e6
        done = tick(now - t0)
        work[k] = (clock() - now) * 1e6
        k += 1
        if done:
            break
    end = clock()
    # From the first deadline to the end of the last period (or later, if it overran).
    duration = k * period + max(0.0, end - (t0 + k * period))
    return LoopStats(rate_hz, k, duration, late[:k], work[:k])


# ------------------------------------------------------------------ own process


def _loop_main(conn: Connection, settings_dict: dict[str, Any], options: dict[str, Any]) -> None:
    """Child process: the controller and simulated devices on a deadline-scheduled loop.

    Commands (dicts on the pipe): ``{"cmd": "method", "value": "dynamic"|"static"}``,
    ``{"cmd": "rules", "value": <spread-systems dict>}``, ``{"cmd": "estop"}``,
    ``{"cmd": "reset"}``, ``{"cmd": "stop"}``. State is published as dicts
    ``{"kind": "state", ...}`` at ``publish_hz``; at the end ``{"kind": "stats", ...}``.
    """
    from app.assemble import Settings, assemble, sim_devices
    from core.fuzzy import SpreadSystems
    from core.step import FuzzySpread
    from drivers.sim_falcon import ScriptedHand, lissajous

    asm = assemble(Settings.from_dict(settings_dict))
    falcon, arm_dev = sim_devices(asm)
    falcon.attach_operator(ScriptedHand(lissajous()))
    runner = HeadlessRunner(
        asm.controller, asm.source(options.get("method", "dynamic")), falcon, arm_dev
    )
    rate = float(options.get("rate_hz", 1000.0))
    publish_every = max(1, round(rate / float(options.get("publish_hz", 30.0))))
    estop = False
    errors: list[str] = []
    counter = {"k": 0}

    def handle(msg: Any) -> bool:
        nonlocal estop
        if not isinstance(msg, dict) or "cmd" not in msg:
            errors.append(f"command: expected a dict with 'cmd', got {msg!r}")
            return False
        cmd = msg["cmd"]
        if cmd == "stop":
            return True
        if cmd == "method":
            runner.source = asm.source(str(msg.get("value")))
        elif cmd == "rules":
            try:
                systems = SpreadSystems.from_dict(msg.get("value", {}))
            except ValueError as exc:
                errors.append(str(exc))
                conn.send({"kind": "error", "message": str(exc)})
                return False
            dyn = FuzzySpread(systems, asm.arm.components)
            asm.sources["dynamic"] = dyn
            if runner.source is not asm.sources["static"]:
                runner.source = dyn
        elif cmd == "estop":
            estop = True
            arm_dev.brake()
        elif cmd == "reset":
            estop = False
            runner.state = asm.controller.initial_state()
        else:
            errors.append(f"command: unknown cmd {cmd!r}")
        return False

    def tick(t: float) -> bool:
        # Commands first: a switch takes effect on this very tick.
        while conn.poll():
            if handle(conn.recv()):
                return True
        if estop:
            falcon.exchange(np.zeros(3), t)
        else:
            runner.tick = round(t / runner.dt_s)
            runner.run(runner.dt_s)
        counter["k"] += 1
        if counter["k"] % publish_every == 0 and runner.last_result is not None:
            r = runner.last_result
            conn.send(
                {
                    "kind": "state",
                    "t_s": t,
                    "q_rad": r.ik.q_rad.tolist(),
                    "device_force_n": r.device_force_n.tolist(),
                    "spread_m": r.spread_m.tolist(),
                    "estop": estop,
                }
            )
        return False

    stats = deadline_loop(tick, rate, float(options.get("duration_s", 10.0)))
    conn.send({"kind": "stats", "loop": stats.summary(), "errors": errors})
    conn.close()


class LoopProcess:
    """The wall-clock control loop in its own process (multiprocessing, spawn).

    Args:
        settings: :class:`app.assemble.Settings` as a dict (it crosses the process boundary).
        duration_s: how long the loop runs, seconds.
        rate_hz: haptic rate, Hz.
        method: initial method, "dynamic" or "static".
        publish_hz: how often state is sent to the parent, Hz.
    """

    def __init__(
        self,
        settings: dict[str, Any] | None = None,
        duration_s: float = 10.0,
        rate_hz: float = 1000.0,
        method: str = "dynamic",
        publish_hz: float = 30.0,
    ) -> None:
        ctx = mp.get_context("spawn")
        self.conn, child = ctx.Pipe()
        options = {
            "duration_s": duration_s,
            "rate_hz": rate_hz,
            "method": method,
            "publish_hz": publish_hz,
        }
        self.process = ctx.Process(
            target=_loop_main, args=(child, settings or {}, options), daemon=True
        )
        self.process.start()
        child.close()

    def send(self, command: dict[str, Any]) -> None:
        """Send a command dict (see :func:`_loop_main`)."""
        self.conn.send(command)

    def wait_stats(self, timeout_s: float = 60.0) -> dict[str, Any]:
        """Drain published states until the final stats arrive; return them."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.conn.poll(0.1):
                try:
                    msg = self.conn.recv()
                except EOFError:
                    break
                if isinstance(msg, dict) and msg.get("kind") == "stats":
                    self.process.join(5.0)
                    return msg
        raise TimeoutError("control loop process did not report its stats in time")

    def close(self) -> None:
        """Stop the loop (if still running) and join the process."""
        if self.process.is_alive():
            with contextlib.suppress(BrokenPipeError, OSError):
                self.conn.send({"cmd": "stop"})
            self.process.join(2.0)
        if self.process.is_alive():
            self.process.terminate()
            self.process.join(2.0)
        self.conn.close()

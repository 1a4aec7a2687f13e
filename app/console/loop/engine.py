"""The loop's engine: the devices, the controller and the safety layers, tick by tick.

:class:`Engine` is what the loop process (:mod:`app.console.loop.process`) runs:
each tick exchanges with the haptic device, runs the control step, shapes the
force, guards the arm command and applies the commands that arrived between two
ticks (:data:`COMMANDS`), so a step never sees half an edit. Edits are validated
here (:func:`validate_rules`, :func:`validate_params`, :func:`validate_method`),
in the server before they are sent and again in the loop before anything is
swapped, so a rejected edit changes nothing either way.

Snapshots (:func:`_snapshot`) are JSON-ready dicts (lists and floats, SI units,
base frame unless a key says otherwise).
"""

from __future__ import annotations

import contextlib
import logging
import math
from collections.abc import Mapping
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
from numpy.typing import NDArray

from app.console.loop.watchdogs import (
    CENTRE_BUTTON,
    WatchdogConfig,
    Watchdogs,
    log,
)
from core.fuzzy import Backend, RuleBaseError, SpreadSystems
from core.safety import ArmGuard, ArmGuardConfig, ForceShaper, ShaperConfig, stiffness_for_rate
from drivers.base import ArmDevice, HapticDevice, HapticReading, LinkState

FloatArray = NDArray[np.float64]


#: How often the snapshot's fuzzy inference (``explain``) is recomputed, loop seconds.
#: It costs ~0.2-0.8 ms (numpy on 9 inputs), so it is done at display rate and only
#: while building a snapshot, never inside a tick.
EXPLAIN_PERIOD_S = 0.1

#: Most output-universe samples the explanation carries per system (a universe with
#: more points is shown at this many evenly spaced samples of its own; the spread
#: itself is always the model's).
EXPLAIN_MAX_SAMPLES = 101

#: Commands the child understands.
COMMANDS = (
    "set_rules",
    "set_method",
    "set_params",
    "set_scene",
    "estop",
    "reset",
    "ping",
    "lateness_histogram",
)

#: Commands only a loop started with the ``chaos`` option understands (fault
#: injection for soak tests, ``fuzzyforce serve --chaos``); any other loop refuses them
#: as unknown.
CHAOS_COMMANDS = ("inject_fault",)

#: Devices a chaos loop can make misbehave (each wrapped in :mod:`drivers.faults`).
CHAOS_DEVICES = ("haptic", "arm")

#: How many of the latest forces / joint targets a chaos loop's fault wrappers keep.
CHAOS_KEEP = 1000

#: Most obstacles a scene sent to a running loop may have (each costs broad-phase time).
MAX_SCENE_OBSTACLES = 64


METHODS = ("dynamic", "static")


# Tunables a client may change with set_params, and their valid ranges (inclusive
# bounds unless marked open). The step config's own fields keep their names.
PARAM_RANGES: dict[str, tuple[float, float, bool, bool]] = {
    # name: (lo, hi, lo_open, hi_open)
    # delta_f and force_floor enter ln(1/x) (eq. 2's threshold, the force range): a
    # floor of 1e-6 keeps both finite and the proximity query's reach bounded.
    "delta_f": (1e-6, 1.0, False, True),
    "gain": (0.0, 100.0, False, False),
    "weight_floor_mps": (0.0, 10.0, True, False),
    "force_floor": (1e-6, 1.0, False, True),
    "newtons_per_unit": (0.0, 50.0, False, False),
    "force_limit_n": (0.0, 8.9, False, False),
    "static_sigma_m": (0.0, 1.0, True, False),
}


class CommandError(ValueError):
    """A command was refused; ``field`` names what was wrong, the message says why."""

    def __init__(self, field: str, reason: str) -> None:
        self.field = field
        self.reason = reason
        super().__init__(f"{field}: {reason}" if field else reason)


def validate_rules(data: Any, backend: Backend = "auto") -> SpreadSystems:
    """Validate a rule base JSON form (optionally with ``overrides``) and compile it.

    The parent process validates with ``backend="numpy"``: it only needs the checks,
    and compiling the numba kernel there would cost seconds on the first edit.

    Raises:
        CommandError: with the JSON path of the first problem.
    """
    if not isinstance(data, Mapping):
        raise CommandError("rules", f"must be a JSON object, got {type(data).__name__}")
    try:
        return SpreadSystems.from_dict(data, backend=backend)
    except RuleBaseError as exc:
        raise CommandError("rules", str(exc)) from None


def validate_params(data: Any) -> dict[str, float]:
    """Check a ``set_params`` payload: known names, finite numbers inside their ranges.

    Returns:
        The payload as floats.

    Raises:
        CommandError: naming the first bad field.
    """
    if not isinstance(data, Mapping) or not data:
        raise CommandError("params", "must be a non-empty object of name: number")
    out: dict[str, float] = {}
    for name, value in data.items():
        if name not in PARAM_RANGES:
            raise CommandError(str(name), f"unknown parameter (known: {', '.join(PARAM_RANGES)})")
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise CommandError(name, f"must be a number, got {value!r}")
        x = float(value)
        lo, hi, lo_open, hi_open = PARAM_RANGES[name]
        above = x > lo if lo_open else x >= lo
        below = x < hi if hi_open else x <= hi
        if not (math.isfinite(x) and above and below):
            left, right = "(" if lo_open else "[", ")" if hi_open else "]"
            raise CommandError(name, f"must be in {left}{lo:g}, {hi:g}{right}, got {value!r}")
        out[name] = x
    return out


def validate_method(method: Any) -> str:
    """Check a method name.

    Raises:
        CommandError: not one of :data:`METHODS`.
    """
    if method not in METHODS:
        raise CommandError("method", f"must be one of {', '.join(METHODS)}, got {method!r}")
    return str(method)


def validate_scene(data: Any) -> Any:
    """Validate a scene (the scene-file form, :mod:`core.geometry.scene`) for the loop.

    Raises:
        CommandError: field ``scene.<path>`` (e.g. ``scene.obstacles[2].shape.size``).
    """
    from core.geometry import Scene
    from core.geometry.shapes import SceneError

    if not isinstance(data, Mapping):
        raise CommandError("scene", "must be an object (a scene file's content)")
    obstacles = data.get("obstacles")
    if isinstance(obstacles, list) and len(obstacles) > MAX_SCENE_OBSTACLES:
        raise CommandError(
            "scene.obstacles", f"at most {MAX_SCENE_OBSTACLES} obstacles (got {len(obstacles)})"
        )
    try:
        return Scene.from_dict(data)
    except SceneError as exc:
        raise CommandError(f"scene.{exc.path}" if exc.path else "scene", exc.reason) from None
    except (ValueError, TypeError, OSError) as exc:
        raise CommandError("scene", str(exc)) from None


def scene_workspace(scene: Any) -> tuple[Any, Any]:
    """The arm guard's workspace box the scene gives (``task.workspace.lo_m`` / ``hi_m``,
    3 numbers each, base frame, metres), or (None, None)."""
    box = ((getattr(scene, "task", None) or {}).get("workspace")) or {}
    lo, hi = _triple(box.get("lo_m")), _triple(box.get("hi_m"))
    if lo is None or hi is None or not all(a < b for a, b in zip(lo, hi, strict=True)):
        return None, None
    return lo, hi


def load_rules_file(path: str | Path) -> SpreadSystems:
    """Read a rule base from a ``.json`` or ``.fis`` file.

    Raises:
        CommandError: unreadable file or invalid content (the message names the file).
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise CommandError("rules", f"{p}: cannot read ({exc.strerror})") from None
    try:
        if p.suffix.lower() == ".fis":
            from core.fuzzy.fis import from_fis

            return SpreadSystems.shared(from_fis(text))
        from core.fuzzy import parse_json

        return SpreadSystems.from_dict(parse_json(text))
    except RuleBaseError as exc:
        raise CommandError("rules", f"{p}: {exc}") from None


def _triple(value: Any) -> tuple[float, float, float] | None:
    """Three floats from an option, or None when absent."""
    if value is None:
        return None
    x, y, z = (float(v) for v in value)
    return (x, y, z)


def _arm_period_s(arm: Any) -> float:
    """The arm's nominal servo period, seconds: its link profile, else its measured rate."""
    link = getattr(arm, "link", None)
    hz = getattr(link, "cycle_hz", None)
    if not isinstance(hz, int | float) or not hz > 0:
        hz = getattr(getattr(arm, "info", None), "rates_hz", {}).get("servo")
    if not isinstance(hz, int | float) or not hz > 0:
        hz = 50.0  # the USB link's rate: the shortest, so the strictest timeout
    return 1.0 / float(hz)


def _quantile(ascending: FloatArray, q: float) -> float:
    """The q-quantile (0..1) of a sorted, non-empty array: numpy's default (linear) rule."""
    pos = q * (ascending.shape[0] - 1)
    lo = math.floor(pos)
    hi = min(lo + 1, ascending.shape[0] - 1)
    a, b = float(ascending[lo]), float(ascending[hi])
    t = pos - lo
    # numpy's two-sided form: from the nearer end, so the same float as np.percentile.
    return b - (b - a) * (1.0 - t) if t >= 0.5 else a + (b - a) * t


def histogram_quantile_us(
    hist: NDArray[np.int64],
    q: float,
    bin_us: float,
    cumulative: NDArray[np.int64] | None = None,
) -> float:
    """The q-quantile (0..1) of a lateness histogram of ``bin_us`` bins, µs (upper bin
    edge; 0 for an empty one). ``cumulative``: its running sum, when the caller has it."""
    cum = np.cumsum(hist) if cumulative is None else cumulative
    total = int(cum[-1]) if cum.size else 0
    if total == 0:
        return 0.0
    k = int(np.searchsorted(cum, q * total))
    return float((k + 1) * bin_us)


@dataclass
class _LoopStats:
    """Timing of the loop, wall clock.

    Rate and step time come from ring buffers over the last ~second of ticks; the
    lateness (how late each tick started after its deadline) is kept for the whole
    run in a histogram of 10 µs bins, so that its percentiles cover a long bench; the
    largest step time and lateness of the whole run are kept as well.
    """

    window: int
    step_s: FloatArray
    tick_t_s: FloatArray
    late_hist: NDArray[np.int64]
    late_s: FloatArray | None = None
    count: int = 0
    deadline_misses: int = 0
    late_1ms: int = 0
    step_max_s: float = 0.0
    late_max_s: float = 0.0

    LATE_BIN_US: ClassVar[float] = 10.0

    @staticmethod
    def create(window: int) -> _LoopStats:
        # Bins of 10 µs up to 20 ms; the last bin holds everything later.
        return _LoopStats(
            window, np.zeros(window), np.zeros(window), np.zeros(2001, np.int64), np.zeros(window)
        )

    def add(self, t_s: float, step_s: float, late_s: float = 0.0) -> None:
        count = self.count
        i = count % self.window
        self.step_s[i] = step_s
        self.tick_t_s[i] = t_s
        if self.late_s is not None:
            self.late_s[i] = late_s
        self.count = count + 1
        if step_s > self.step_max_s:
            self.step_max_s = step_s
        if late_s > self.late_max_s:
            self.late_max_s = late_s
        late_us = late_s * 1e6
        hist = self.late_hist
        k = int(late_us / self.LATE_BIN_US)
        last = hist.size - 1
        hist[k if k < last else last] += 1
        if late_us > 1000.0:
            self.late_1ms += 1

    def lateness_histogram(self) -> dict[str, Any]:
        """The whole run's lateness histogram so far: ``ticks``, ``bin_us`` and ``bins``, the
        non-empty bins as ``[index, count]`` (bin k holds lateness in [k, k+1) bins, the
        last bin everything later). Read between two ticks, so two reads bracket whole ticks."""
        hist = self.late_hist
        nz = np.flatnonzero(hist)
        return {
            "ticks": self.count,
            "bin_us": self.LATE_BIN_US,
            "size": int(hist.size),
            "bins": [[int(k), int(hist[k])] for k in nz],
        }

    def lateness_us(self, q: float, cumulative: NDArray[np.int64] | None = None) -> float:
        """The q-quantile (0..1) of tick lateness over the run, µs (upper bin edge).

        ``cumulative``: the histogram's running sum, when the caller has it already.
        """
        return histogram_quantile_us(self.late_hist, q, self.LATE_BIN_US, cumulative)

    def summary(self) -> dict[str, float | int]:
        # This runs in the loop's housekeeping slot (one snapshot per ~17 ticks): one
        # running sum and one sort per buffer rather than np.percentile's general path.
        n = min(self.count, self.window)
        cum = np.cumsum(self.late_hist)
        late = {
            "lateness_us_p50": self.lateness_us(0.50, cum),
            "lateness_us_p99": self.lateness_us(0.99, cum),
            "lateness_us_max": self.late_max_s * 1e6,
            "step_us_max_run": self.step_max_s * 1e6,
            "late_1ms_ticks": self.late_1ms,
            "late_1ms_pct": 100.0 * self.late_1ms / self.count if self.count else 0.0,
        }
        if n < 2:
            return {
                "rate_hz": 0.0,
                "step_us_p50": 0.0,
                "step_us_p99": 0.0,
                "step_us_max": 0.0,
                "deadline_misses": self.deadline_misses,
                "ticks": self.count,
                **late,
            }
        steps = self.step_s[:n] if self.count < self.window else self.step_s
        ts = self.tick_t_s[:n] if self.count < self.window else self.tick_t_s
        span = float(ts.max() - ts.min())
        steps_sorted = np.sort(steps)
        p50, p99 = _quantile(steps_sorted, 0.50) * 1e6, _quantile(steps_sorted, 0.99) * 1e6
        if self.late_s is not None:
            late_window = self.late_s[:n] if self.count < self.window else self.late_s
            # Over the last window of ticks (~1 s): what a bench phase samples.
            late_sorted = np.sort(late_window)
            late["lateness_us_p50_window"] = _quantile(late_sorted, 0.50) * 1e6
            late["lateness_us_p99_window"] = _quantile(late_sorted, 0.99) * 1e6
            late["lateness_us_max_window"] = float(late_sorted[-1] * 1e6)
        return {
            "rate_hz": (n - 1) / span if span > 0 else 0.0,
            "step_us_p50": float(p50),
            "step_us_p99": float(p99),
            "step_us_max": float(steps_sorted[-1] * 1e6),
            "deadline_misses": self.deadline_misses,
            "ticks": self.count,
            **late,
        }


class Engine:
    """Everything the child owns: devices, controller, spread sources, state, statistics.

    Built with :func:`app.assemble.assemble`; the devices are chosen here from the
    ``falcon`` / ``arm`` options. The simulated Falcon is held by a scripted hand
    tracing a slow Lissajous figure, so the arm moves near the obstacles with nobody
    at the controls.

    Safety: every force passes a :class:`core.safety.ForceShaper` and every
    joint target an :class:`core.safety.ArmGuard`; :class:`app.console.loop.watchdogs.Watchdogs`
    put the engine into ``faulted`` (force zero at once, arm braked, reason recorded
    and logged) and :meth:`apply` ``reset`` leaves it only once the cause is gone.
    The Falcon's centre button is an emergency stop.

    Args:
        options: the loop's settings (see :meth:`app.console.settings.Settings.loop_options`);
            safety tunables, all optional: ``overrun_ticks``, ``haptic_timeout_s``,
            ``arm_period_s``, ``arm_timeout_periods``, ``k_max_n_per_m`` (default:
            3,000 N/m scaled to the loop rate), ``drift_n_per_s``, ``slew_n_per_s``,
            ``fade_in_s``, ``max_step_rad``, ``workspace_lo_in_base`` /
            ``workspace_hi_in_base`` (3 floats each, metres).
        haptic, arm: devices to use instead of those named in ``options`` (tests wrap
            simulated devices in :mod:`drivers.faults`); they are opened here.
    """

    scene_is_local: ClassVar[bool] = True
    """The engine's scene is its own to edit (False: a replica of another site's)."""

    def __init__(
        self,
        options: Mapping[str, Any],
        haptic: HapticDevice | None = None,
        arm: ArmDevice | None = None,
    ) -> None:
        from app.assemble import Settings as AssemblySettings
        from app.assemble import assemble, motor_map_for
        from core.step import FuzzySpread, StaticSpread
        from drivers.sim.arm import SimArm
        from drivers.sim.falcon import ScriptedHand, SimFalcon, lissajous

        self.options = dict(options)
        sigma = options.get("static_sigma_m")
        self.asm = assemble(
            AssemblySettings(
                scene=str(options["scene"]),
                static_sigma_m=None if sigma is None else float(sigma),
            )
        )
        rules = options.get("rules")
        systems = load_rules_file(rules) if rules else self.asm.systems
        self._FuzzySpread = FuzzySpread
        self._StaticSpread = StaticSpread
        self.controller = self.asm.controller
        self.names = tuple(self.asm.arm.components)
        self.systems = systems
        self.dynamic = FuzzySpread(systems, self.names)
        static = self.asm.sources["static"]
        assert isinstance(static, StaticSpread)
        self.static = static
        self.method = validate_method(options.get("method", "dynamic"))
        self.rules_version = 1
        self.scene_version = 1
        falcon_spec = str(options.get("falcon", "sim"))
        if haptic is not None:
            self.haptic: Any = haptic
        elif falcon_spec == "sim":
            self.haptic = SimFalcon(
                ScriptedHand(lissajous()),
                max_force_n=min(self.controller.config.force_limit_n, 8.9),
            )
        else:
            from app.console.loop.devices import falcon_device

            self.haptic = falcon_device(options)
        arm_spec = str(options.get("arm", "sim"))
        if arm is not None:
            self.arm: Any = arm
        elif arm_spec == "sim":
            self.arm = SimArm(motor_map_for(self.asm.arm))
        else:
            from drivers.nxt.arm import NxtArm

            self.arm = NxtArm(motor_map_for(self.asm.arm), arm_spec)
        self.haptic.open()
        try:
            self.arm.open()
        except Exception:
            self.haptic.close()
            raise
        self.notes: list[str] = []
        self.status = "running"
        self.fault = ""
        self.force_n = np.zeros(3)
        self.state = self.controller.initial_state()
        self.last: Any = None
        self.q_measured = np.asarray(self.asm.arm.q_home, dtype=np.float64)
        self.device_position = np.zeros(3)
        self.t_s = 0.0
        self.hz = float(options.get("loop_hz", 1000.0))
        #: How the loop process waits between ticks (``nap`` or ``sleep``; '' when the
        #: engine runs outside one).
        self.loop_wait = ""
        #: The CPU wake-up latency the loop process holds (microseconds; None: no
        #: request held, see :mod:`app.console.loop.cpu_latency`).
        self.cpu_latency_us: int | None = None
        self.stats = _LoopStats.create(max(2, int(self.hz)))
        self._explained: tuple[float, int, dict[str, Any] | None] = (-math.inf, 0, None)
        self._init_safety(options)
        self.chaos = bool(options.get("chaos", False))
        if self.chaos:
            self._wrap_for_chaos()

    def _wrap_for_chaos(self) -> None:
        """Put both devices behind :mod:`drivers.faults` wrappers (a chaos loop only).

        Done after the watchdogs are configured, which read the arm's link profile.
        """
        from drivers.faults import FaultyArm, FaultyHaptic

        self.haptic = FaultyHaptic(self.haptic, keep=CHAOS_KEEP)
        self.arm = FaultyArm(self.arm, keep=CHAOS_KEEP)

    def inject_fault(self, payload: Any) -> dict[str, Any]:
        """Make a device misbehave (``{"device", "fault", "delay_s"}``; ``"none"`` heals).

        Raises:
            CommandError: not a chaos loop, or a bad device, fault or delay.
        """
        from drivers.faults import FaultSpecError

        if not self.chaos:
            raise CommandError("kind", "unknown command 'inject_fault'")
        if not isinstance(payload, Mapping):
            raise CommandError("fault", "payload must be an object")
        device = payload.get("device")
        if device not in CHAOS_DEVICES:
            raise CommandError(
                "device", f"must be one of {', '.join(CHAOS_DEVICES)}, got {device!r}"
            )
        target = self.haptic if device == "haptic" else self.arm
        try:
            target.inject(str(payload.get("fault")), float(payload.get("delay_s", 0.0)))
        except FaultSpecError as exc:
            field, _, reason = str(exc).partition(": ")
            raise CommandError(field, reason) from None
        except (TypeError, ValueError) as exc:
            raise CommandError("delay_s", str(exc)) from None
        return {"device": device, "fault": target.fault, "delay_s": target.delay_s}

    def _init_safety(self, options: Mapping[str, Any]) -> None:
        geom = self.asm.arm
        d = ShaperConfig()
        self.shaper = ForceShaper(
            ShaperConfig(
                limit_n=float(self.controller.config.force_limit_n),
                k_max_n_per_m=float(options.get("k_max_n_per_m", stiffness_for_rate(self.hz))),
                drift_n_per_s=float(options.get("drift_n_per_s", d.drift_n_per_s)),
                slew_n_per_s=float(options.get("slew_n_per_s", d.slew_n_per_s)),
                fade_in_s=float(options.get("fade_in_s", d.fade_in_s)),
            )
        )
        self._build_guard()
        self.watch = Watchdogs(
            WatchdogConfig.from_options(options, 1.0 / self.hz, _arm_period_s(self.arm)),
            np.asarray(geom.q_min_rad, dtype=np.float64),
            np.asarray(geom.q_max_rad, dtype=np.float64),
        )
        self.fault_t_s: float | None = None
        self.fault_log: list[dict[str, Any]] = []
        self._pending_log: list[tuple[int, str, tuple[Any, ...]]] = []
        self.arm_refused = 0
        self.arm_last_issue = ""
        self.force_limited = 0
        self._buttons = 0
        self._haptic_failed = False

    def _build_guard(self) -> None:
        """The arm guard; its workspace box: the options', else the scene's, else the arm's."""
        geom, options = self.asm.arm, self.options
        lo = _triple(options.get("workspace_lo_in_base"))
        hi = _triple(options.get("workspace_hi_in_base"))
        if lo is None and hi is None:
            lo, hi = scene_workspace(self.controller.scene)
        self.guard = ArmGuard(
            geom,
            ArmGuardConfig.for_arm(
                geom, lo, hi, max_step_rad=float(options.get("max_step_rad", 0.2))
            ),
            self.q_measured,
        )

    def use_scene(self, scene: Any) -> None:
        """Swap the collision world for ``scene``'s between two ticks (the loop goes on).

        The controller keeps its arm, mapping and tunables; the proximity cache is queried
        afresh here, at the last device position (its obstacle indices were the old
        scene's); the arm guard takes the new scene's workspace box when it gives one.
        """
        from core.step import Controller, ControlState

        c = self.controller
        self.controller = Controller(c.arm, scene, c.mapping, c.config)
        s = self.state
        # The new scene's cache filled here, between two ticks (the old one's obstacle
        # indices are the old scene's): the next tick queries at most one component.
        self.state = self.controller.primed(
            ControlState(s.q_base_rad, s.centres_in_base, s.velocity_mps),
            self.device_position,
            self.source,
        )
        self._build_guard()
        self.scene_version += 1

    @property
    def source(self) -> Any:
        return self.dynamic if self.method == "dynamic" else self.static

    def close(self) -> None:
        for dev in (self.haptic, self.arm):
            with contextlib.suppress(Exception):
                dev.close()

    # --------------------------------------------------------------- commands

    def apply(self, kind: str, payload: Any) -> Any:
        """Apply one command between two ticks; raises CommandError and changes nothing."""
        if kind == "ping":
            return {"status": self.status}
        if kind == "lateness_histogram":
            return self.stats.lateness_histogram()
        if kind == "inject_fault":
            return self.inject_fault(payload)
        if kind == "set_rules":
            systems = validate_rules(payload)
            self.dynamic = self._FuzzySpread(systems, self.names)
            self.systems = systems
            self.rules_version += 1
            return {"rules_version": self.rules_version}
        if kind == "set_scene":
            self.use_scene(validate_scene(payload))
            return {"scene_version": self.scene_version}
        if kind == "set_method":
            if not isinstance(payload, Mapping):
                raise CommandError("method", "payload must be an object")
            method = validate_method(payload.get("method"))
            sigma = payload.get("static_sigma_m")
            new_static = self.static
            if sigma is not None:
                checked = validate_params({"static_sigma_m": sigma})
                new_static = self._StaticSpread(checked["static_sigma_m"])
            self.method, self.static = method, new_static
            return {"method": self.method, "static_sigma_m": self.static.sigma_m}
        if kind == "set_params":
            params = validate_params(payload)
            sigma = params.pop("static_sigma_m", None)
            cfg = replace(self.controller.config, **params) if params else self.controller.config
            new_controller = self.controller.with_config(cfg) if params else self.controller
            if sigma is not None:
                self.static = self._StaticSpread(sigma)
            self.controller = new_controller
            self.shaper.configure(
                replace(self.shaper.config, limit_n=float(new_controller.config.force_limit_n))
            )
            return self.params()
        if kind == "estop":
            self.estop("emergency stop from the console")
            return {"status": self.status}
        if kind == "reset":
            return self.reset()
        raise CommandError("kind", f"unknown command {kind!r} (known: {', '.join(COMMANDS)})")

    def params(self) -> dict[str, float]:
        cfg = self.controller.config
        names = {f.name for f in fields(cfg)}
        out = {k: float(getattr(cfg, k)) for k in PARAM_RANGES if k in names}
        out["static_sigma_m"] = float(self.static.sigma_m)
        return out

    # --------------------------------------------------------------- one tick

    def estop(self, why: str) -> None:
        """Zero the force at once and brake the arm until a reset (a fault stays a fault)."""
        if self.status == "running":
            self.status = "estopped"
            self._log_later(logging.WARNING, "emergency stop at t=%.3f s: %s", self.t_s, why)
            self._record(why)
        self._stop_outputs(send_zero=True)

    def reset(self) -> dict[str, Any]:
        """Leave ``estopped`` or ``faulted`` and resume, fading the force in.

        A fault is left only once its cause is gone (as of the latest tick); otherwise the
        engine stays faulted and the answer says what is still wrong.
        """
        if self.status == "faulted":
            self._reopen_haptic()
            cause = self.watch.cause()
            if cause:
                log.warning("reset refused at t=%.3f s: %s", self.t_s, cause)
                return {"status": self.status, "fault": self.fault, "refused": cause}
        log.info(
            "reset at t=%.3f s (was %s%s)",
            self.t_s,
            self.status,
            f": {self.fault}" * bool(self.fault),
        )
        self.status = "running"
        self.fault = ""
        self.fault_t_s = None
        self.force_n = np.zeros(3)
        self.shaper.reset()
        self.guard.reset(self.q_measured)
        self.watch.restart()
        # The cache filled here, between two ticks: the next tick queries one component.
        self.state = self.controller.primed(
            self.controller.initial_state(self.q_measured), self.device_position, self.source
        )
        return {"status": self.status}

    def _reopen_haptic(self) -> None:
        """A haptic driver that gave up (the Falcon after its missed replies) is opened again.

        Only the haptic device: re-opening the arm would reset its joint references at the
        home pose, wherever the arm is.
        """
        if not self._haptic_failed or self.haptic.info.state is LinkState.CONNECTED:
            return
        try:
            self.haptic.open()
            reading = self.haptic.exchange(np.zeros(3), self.t_s)
        except Exception as exc:
            self.watch.haptic_failed(exc)
            return
        self._haptic_failed = False
        self.watch.check_haptic(reading, self.t_s)

    def _record(self, reason: str) -> None:
        self.fault_log.append({"t_s": self.t_s, "reason": reason})
        del self.fault_log[:-20]

    def _stop_outputs(self, send_zero: bool) -> None:
        """Force zero now (one extra zero-force exchange when the device still answers), brake."""
        self.force_n = np.zeros(3)
        self.shaper.zero()
        if send_zero and not self._haptic_failed:
            with contextlib.suppress(Exception):
                self.haptic.exchange(self.force_n, self.t_s)
        try:
            self.arm.brake()
        except Exception as exc:  # an unplugged arm cannot brake; it is already stopped
            log.debug("brake failed: %r", exc)

    def safe_stop(self) -> None:
        """Zero the force and brake the arm (the loop is about to end), then close the devices."""
        self._stop_outputs(send_zero=True)
        self.close()
        self.flush_log()

    def trip(self, reason: str) -> None:
        """Enter ``faulted`` with ``reason`` (the first reason is kept until a reset)."""
        if self.status != "faulted":
            self.status = "faulted"
            self.fault = reason
            self.fault_t_s = self.t_s
            self._log_later(logging.ERROR, "fault at t=%.3f s: %s", self.t_s, reason)
            self._record(reason)
        self._stop_outputs(send_zero=True)

    def tick(self, now_s: float, dt_s: float) -> None:
        """Exchange with the devices, check them, run one control step (force zero unless running).

        Nothing raises out of here: a device or step failure trips a fault instead.
        """
        # This runs every millisecond: locals instead of repeated attribute look-ups,
        # and no list of reasons unless something is wrong.
        self.t_s = now_s
        watch = self.watch
        haptic_bad = ""
        reading: HapticReading | None = None
        try:
            reading = self.haptic.exchange(self.force_n, now_s)
        except Exception as exc:
            self._haptic_failed = True
            haptic_bad = watch.haptic_failed(exc)
        else:
            self._haptic_failed = False
            haptic_bad = watch.check_haptic(reading, now_s)
            if not haptic_bad:
                self.device_position = np.asarray(reading.position_m, dtype=np.float64)
        q_meas = None
        try:
            arm_reading = self.arm.read(now_s)
        except Exception as exc:
            arm_bad = watch.arm_failed(exc)
        else:
            arm_bad = watch.check_arm(arm_reading, now_s)
            if not arm_bad and arm_reading.fresh:
                q_meas = np.asarray(arm_reading.q_rad, dtype=np.float64)
                self.q_measured = q_meas
        if haptic_bad or arm_bad:
            self.trip("; ".join(r for r in (haptic_bad, arm_bad) if r))
            return
        assert reading is not None
        buttons = reading.buttons
        pressed = buttons & ~self._buttons
        self._buttons = buttons
        if pressed & CENTRE_BUTTON:
            self.estop("emergency stop from the Falcon's centre button")
        if self.status != "running":
            self.force_n = np.zeros(3)
            self.shaper.zero()
            return
        source = self.dynamic if self.method == "dynamic" else self.static
        try:
            result, self.state = self.controller.step(
                self.state, self.device_position, dt_s, source, q_meas
            )
        except Exception as exc:  # a fault must zero the force, not kill the loop
            self.trip(f"step: {type(exc).__name__}: {exc}")
            return
        self.last = result
        shaped = self.shaper.shape(result.device_force_n, self.device_position, dt_s)
        if shaped.nonfinite:
            self.trip(f"step: non-finite device force {np.asarray(result.device_force_n).tolist()}")
            return
        if shaped.limited:
            self.force_limited += 1
        self.force_n = shaped.force_n
        cmd = self.guard.check(result.q_rad, dt_s)
        outcome = cmd.outcome
        if outcome != "ok" and outcome != "capturing":
            self.arm_last_issue = f"{outcome}: {cmd.reason}"
        if not cmd.send:
            self.arm_refused += 1
            return
        try:
            self.arm.set_target(cmd.q_rad, now_s)
        except Exception as exc:
            self.trip(watch.arm_failed(exc))

    def after_tick(self, start_s: float, work_s: float, late_s: float = 0.0) -> None:
        """Timing of a tick just run (the scheduler calls this, after the tick's timed
        work): statistics and overruns, and the log lines the tick left."""
        self.stats.add(start_s, work_s, late_s)
        reason = self.watch.end_tick(work_s)
        if reason:
            self.trip(reason)
        if self._pending_log:
            self.flush_log()

    def _log_later(self, level: int, msg: str, *args: Any) -> None:
        """A log line from the tick path, written by :meth:`flush_log` after the tick's work
        (a handler's I/O has no bound, so none runs inside a tick)."""
        self._pending_log.append((level, msg, args))

    def flush_log(self) -> None:
        """Write the log lines held back by the tick path."""
        pending, self._pending_log = self._pending_log, []
        for level, msg, args in pending:
            log.log(level, msg, *args)

    def missed_deadline(self) -> None:
        self.stats.deadline_misses += 1

    def snapshot(self) -> dict[str, Any]:
        return _snapshot(self)

    def explanation(self) -> dict[str, Any] | None:
        """The fuzzy inference behind the latest step's spreads (see :func:`_explain`).

        Recomputed at most every :data:`EXPLAIN_PERIOD_S` of loop time (and at once after
        a rule edit); None before the first step.
        """
        if self.last is None:
            return None
        if self.explanation_due():
            explained = _explain(self.systems, self.names, self.last)
            self._explained = (self.t_s, self.rules_version, explained)
        return self._explained[2]

    def explanation_due(self) -> bool:
        """True when :meth:`explanation` would recompute (a step exists and the cached one
        is older than :data:`EXPLAIN_PERIOD_S` or predates the rule base): the loop
        process then gives the recomputation a housekeeping slot of its own."""
        t_s, version, cached = self._explained
        return self.last is not None and (
            cached is None or version != self.rules_version or self.t_s - t_s >= EXPLAIN_PERIOD_S
        )


def _explain(systems: SpreadSystems, names: tuple[str, ...], result: Any) -> dict[str, Any]:
    """Per component and axis: the inputs, term memberships, rule strengths, output set.

    JSON-ready: ``{"systems": {key: {"universe_m": [..]}}, "components": [{"name",
    "axes": [{"axis", "system", "distance_m", "speed_mps", "distance_mu" (Td,),
    "velocity_mu" (Tv,), "firing" (Td, Tv), "cuts" (To,), "aggregated" (No,),
    "spread_m"}]}]}``; the
    system key is ``shared`` or ``<component>.<axis>`` (an override). Term order is the
    rule base's; the spread is the model's own output at these inputs (the dynamic
    method's, whichever method is in force).
    """
    from core.fuzzy import AXES
    from core.fuzzy.explain import explain

    d = np.asarray(result.distance_m, dtype=np.float64)
    v = np.abs(np.asarray(result.velocity_mps, dtype=np.float64))
    groups: dict[str, list[tuple[int, int]]] = {}
    for i, name in enumerate(names):
        for k, axis in enumerate(AXES):
            key = f"{name}.{axis}" if (name, axis) in systems.overrides else "shared"
            groups.setdefault(key, []).append((i, k))
    axes: dict[tuple[int, int], dict[str, Any]] = {}
    universes: dict[str, Any] = {}
    for key, cells in groups.items():
        model = systems.default if key == "shared" else systems.model_for(*key.split("."))
        ii = [i for i, _ in cells]
        kk = [k for _, k in cells]
        ex = explain(model, d[ii, kk], v[ii, kk])
        shown = _display_samples(ex.universe_m.shape[0])
        universes[key] = {"universe_m": np.round(ex.universe_m[shown], 6).tolist()}
        for n, (i, k) in enumerate(cells):
            axes[(i, k)] = {
                "axis": AXES[k],
                "system": key,
                "distance_m": float(d[i, k]),
                "speed_mps": float(v[i, k]),
                "distance_mu": np.round(ex.distance_mu[n], 4).tolist(),
                "velocity_mu": np.round(ex.velocity_mu[n], 4).tolist(),
                "firing": np.round(ex.firing[n], 4).tolist(),
                "cuts": np.round(ex.cuts[n], 4).tolist(),
                "aggregated": np.round(ex.aggregated[n, shown], 4).tolist(),
                "spread_m": float(ex.spread_m[n]),
            }
    comps = [
        {"name": name, "axes": [axes[(i, k)] for k in range(len(AXES))]}
        for i, name in enumerate(names)
    ]
    return {"systems": universes, "components": comps}


def _display_samples(n: int) -> Any:
    """Indices of at most :data:`EXPLAIN_MAX_SAMPLES` evenly spaced samples of ``n``."""
    if n <= EXPLAIN_MAX_SAMPLES:
        return slice(None)
    return np.unique(np.linspace(0, n - 1, EXPLAIN_MAX_SAMPLES).round().astype(np.intp))


def _snapshot(e: Engine) -> dict[str, Any]:
    """The JSON-ready state (SI units; base frame unless the key says device).

    Keys: ``t_s``, ``status``, ``fault``, ``method``, ``rules_version``, ``params``,
    ``loop`` (rate_hz, step_us_p50, step_us_p99, deadline_misses, ticks), ``components``
    (name, position, velocity, distance, spread, force, segment (2x3), radius),
    ``device_force`` (N, device frame), ``device_position`` (m, device frame),
    ``force_in_base``, ``target``, ``q_measured``, ``q_predicted`` (rad), ``in_contact``,
    ``out_of_reach``, ``devices``, ``scene``, ``notes``, ``explain`` (the fuzzy inference
    behind the spreads, refreshed at display rate: :meth:`Engine.explanation`); safety:
    ``fault_t_s`` (loop time of the fault, or None), ``fault_log`` (the latest faults and
    stops: t_s, reason), ``safety`` (overruns_in_row, haptic_age_ms, arm_age_ms, haptic_timeout_ms,
    arm_timeout_ms, fade, force_limited_ticks, k_max_n_per_m, arm_refused, arm_last_issue).
    """
    r = e.last
    comps: list[dict[str, Any]] = []
    if r is not None:
        seg = r.pose.segments_in_base
        centres = 0.5 * (seg[:, 0, :] + seg[:, 1, :])
        for i, name in enumerate(e.names):
            comps.append(
                {
                    "name": name,
                    "position": centres[i].tolist(),
                    "velocity": r.velocity_mps[i].tolist(),
                    "distance": r.distance_m[i].tolist(),
                    "spread": r.spread_m[i].tolist(),
                    "force": r.component_force[i].tolist(),
                    "segment": seg[i].tolist(),
                    "radius": float(r.pose.radii_m[i]),
                }
            )
    devices = []
    for dev in (e.haptic, e.arm):
        info = dev.info
        devices.append(
            {
                "name": info.name,
                "kind": info.kind,
                "state": str(info.state),
                "detail": info.detail,
                "rates_hz": {k: float(v) for k, v in info.rates_hz.items()},
            }
        )
    return {
        "t_s": e.t_s,
        "status": e.status,
        "fault": e.fault,
        "fault_t_s": e.fault_t_s,
        "fault_log": list(e.fault_log),
        "safety": {
            **e.watch.summary(),
            "fade": e.shaper.fade,
            "force_limited_ticks": e.force_limited,
            "k_max_n_per_m": e.shaper.config.k_max_n_per_m,
            "arm_refused": e.arm_refused,
            "arm_last_issue": e.arm_last_issue,
        },
        "method": e.method,
        "rules_version": e.rules_version,
        "params": e.params(),
        "loop": {**e.stats.summary(), "wait": e.loop_wait, "cpu_latency_us": e.cpu_latency_us},
        "components": comps,
        "device_force": e.force_n.tolist(),
        "device_position": e.device_position.tolist(),
        "force_in_base": [] if r is None else r.force_in_base.tolist(),
        "target": [] if r is None else r.target_in_base.tolist(),
        "q_measured": e.q_measured.tolist(),
        "q_predicted": [] if r is None else r.ik.q_rad.tolist(),
        "in_contact": False if r is None else bool(r.in_contact),
        "out_of_reach": False if r is None else bool(r.out_of_reach),
        "devices": devices,
        "scene": e.controller.scene.name,
        "scene_version": e.scene_version,
        "d_max_m": float(e.controller.config.d_max_m),
        "notes": list(e.notes),
        "explain": e.explanation(),
    }

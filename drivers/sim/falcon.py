"""A simulated Novint Falcon: the device's workspace and force limit, and a hand holding it.

:class:`SimFalcon` implements :class:`drivers.base.HapticDevice`. What moves the grip is
a *hand*: an :class:`~drivers.sim.person.OperatorModel` (a model of a person, for
headless experiments), a :class:`ScriptedHand` (a trajectory ``f(t)``, for the console's
demo mode), or nothing (the grip rests where it is).

Time: :meth:`SimFalcon.exchange` advances the hand on a fixed grid of internal steps
(1 ms by default) from the previous call's time up to ``now_s``, so a run is the same
however the caller spaces its calls, and works on simulated or wall-clock time alike.

Frame: the device frame of libnifalcon (x right, y up, z towards the user), metres.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from drivers.base import DeviceError, DeviceInfo, HapticReading, LinkState
from drivers.sim.person import OperatorModel

FloatArray = NDArray[np.float64]

_empty = np.empty  # (float64 by default) one global look-up on the exchange's path
# The native float64 dtype: arrays of it give Python floats from tolist().
_FLOAT64 = np.dtype(np.float64)
_CONNECTED = LinkState.CONNECTED  # (an enum member's look-up costs more than the test)

# Centre of the Falcon's usable workspace in its own frame (libnifalcon's z is the
# distance out from the body; 0.125 m is the middle of the grip's travel).
FALCON_CENTRE_IN_DEVICE = (0.0, 0.0, 0.125)
# About 10 cm a side (the "4 inch cube" of the specification).
FALCON_HALF_EXTENT_M = 0.05
# The device's peak force is a little over 8.9 N; CHAI3D's profile uses 8 N.
FALCON_PEAK_FORCE_N = 8.9
FALCON_DEFAULT_MAX_FORCE_N = 8.0


class SimFalconError(ValueError):
    """A bad argument to the simulated Falcon; the message names the field and the reason."""


class Hand(Protocol):
    """Whatever holds (or drives) the simulated grip."""

    @property
    def position_in_device(self) -> FloatArray:
        """(3,) grip position, device frame, metres."""
        ...

    def step(
        self, dt_s: float, force_n: ArrayLike, seen_tip_in_device: ArrayLike | None = None
    ) -> FloatArray:
        """Advance by ``dt_s`` under the device force ``force_n`` (3,), newtons."""
        ...

    def constrain(self, lo_in_device: Sequence[float], hi_in_device: Sequence[float]) -> bool:
        """Clip to the mechanical limits (box corners, metres); True if it was outside."""
        ...


Trajectory = Callable[[float], ArrayLike]


def lissajous(
    centre_in_device: ArrayLike = FALCON_CENTRE_IN_DEVICE,
    amplitude_m: ArrayLike = (0.03, 0.02, 0.015),
    freq_hz: ArrayLike = (0.10, 0.13, 0.07),
    phase_rad: ArrayLike = (0.0, math.pi / 2.0, 0.0),
) -> Trajectory:
    """A slow Lissajous figure, ``centre + amplitude * sin(2 pi f t + phase)`` per axis.

    Args:
        centre_in_device: (3,) centre, device frame, metres.
        amplitude_m: (3,) amplitude per axis, metres.
        freq_hz: (3,) frequency per axis, Hz.
        phase_rad: (3,) phase per axis, radians.

    Returns:
        ``f(t_s) -> (3,)`` position in the device frame, metres (a :class:`Lissajous`,
        whose :meth:`Lissajous.floats` gives the same numbers as a float triple).
    """
    arrays = {}
    for name, value in (
        ("centre_in_device", centre_in_device),
        ("amplitude_m", amplitude_m),
        ("freq_hz", freq_hz),
        ("phase_rad", phase_rad),
    ):
        a = np.array(value, dtype=np.float64)
        if a.shape != (3,) or not np.all(np.isfinite(a)):
            raise SimFalconError(f"{name}: expected 3 finite numbers, got {value!r}")
        arrays[name] = a
    return Lissajous(
        _floats3(arrays["centre_in_device"], "centre_in_device"),
        _floats3(arrays["amplitude_m"], "amplitude_m"),
        _floats3(2.0 * np.pi * arrays["freq_hz"], "freq_hz"),
        _floats3(arrays["phase_rad"], "phase_rad"),
    )


class Lissajous:
    """The trajectory :func:`lissajous` returns: ``c + a sin(w t + phase)`` per axis.

    Plain float arithmetic per axis (``math.sin``): the demo hand evaluates it every
    millisecond, and three-element numpy arithmetic cost more than the rest of the
    exchange. Each axis is computed in the same order of operations as the former
    numpy expression ``c + amp * np.sin(w * t + ph)``.

    Args:
        centre_in_device: centre per axis, device frame, metres.
        amplitude_m: amplitude per axis, metres.
        omega_rad_per_s: angular frequency per axis, ``2 pi f``, radians/second.
        phase_rad: phase per axis, radians.
    """

    __slots__ = ("_a", "_c", "_ph", "_w")

    def __init__(
        self,
        centre_in_device: tuple[float, float, float],
        amplitude_m: tuple[float, float, float],
        omega_rad_per_s: tuple[float, float, float],
        phase_rad: tuple[float, float, float],
    ) -> None:
        self._c = centre_in_device
        self._a = amplitude_m
        self._w = omega_rad_per_s
        self._ph = phase_rad

    def floats(self, t_s: float) -> tuple[float, float, float]:
        """The position at ``t_s`` seconds as three floats, device frame, metres."""
        c, a, w, ph, sin = self._c, self._a, self._w, self._ph, math.sin
        return (
            c[0] + a[0] * sin(w[0] * t_s + ph[0]),
            c[1] + a[1] * sin(w[1] * t_s + ph[1]),
            c[2] + a[2] * sin(w[2] * t_s + ph[2]),
        )

    def __call__(self, t_s: float) -> FloatArray:
        """(3,) the position at ``t_s`` seconds, device frame, metres."""
        return np.array(self.floats(float(t_s)), dtype=np.float64)


class ScriptedHand:
    """A hand that moves the grip along ``trajectory(t)``, ignoring force (demo mode).

    Args:
        trajectory: ``f(t_s) -> (3,)`` grip position, device frame, metres; ``t_s``
            counts from 0 at the first exchange.
    """

    def __init__(self, trajectory: Trajectory) -> None:
        self._f = trajectory
        # A Lissajous gives float triples directly (no array to build and unpack).
        self._floats = trajectory.floats if isinstance(trajectory, Lissajous) else None
        self.t_s = 0.0
        self._x = self._evaluate(0.0)

    def _evaluate(self, t_s: float) -> tuple[float, float, float]:
        fl = self._floats
        x = fl(t_s) if fl is not None else _floats3(self._f(t_s), "trajectory")
        if not (math.isfinite(x[0]) and math.isfinite(x[1]) and math.isfinite(x[2])):
            raise SimFalconError(f"trajectory: f({t_s}) must give 3 finite metres, got {x!r}")
        return x

    @property
    def position_in_device(self) -> FloatArray:
        """(3,) grip position, device frame, metres."""
        return np.array(self._x, dtype=np.float64)

    def step(
        self, dt_s: float, force_n: ArrayLike, seen_tip_in_device: ArrayLike | None = None
    ) -> FloatArray:
        """Advance the script by ``dt_s``; force and tip are ignored."""
        x = self._evaluate(self.t_s + dt_s)
        self.t_s += dt_s
        self._x = x
        return np.array(x, dtype=np.float64)

    def position_floats(self) -> tuple[float, float, float]:
        """:attr:`position_in_device` as three floats (no array)."""
        return self._x

    def step_constrained(
        self,
        steps: int,
        dt_s: float,
        lo_in_device: tuple[float, float, float],
        hi_in_device: tuple[float, float, float],
    ) -> int:
        """``steps`` times :meth:`step` by ``dt_s`` then :meth:`constrain` to the box, in
        floats (the simulated Falcon's per-exchange path: no array per step).

        Returns:
            How many of the steps ended outside the box (and were clipped).
        """
        clips = 0
        lo0, lo1, lo2 = lo_in_device
        hi0, hi1, hi2 = hi_in_device
        for _ in range(steps):
            x = self._evaluate(self.t_s + dt_s)
            self.t_s += dt_s
            a, b, c = x
            # constrain()'s min(max(v, lo), hi), spelled as the comparisons the builtins
            # make (max keeps v unless lo > v; min keeps it unless hi < it): same floats.
            a = lo0 if lo0 > a else a
            a = hi0 if hi0 < a else a
            b = lo1 if lo1 > b else b
            b = hi1 if hi1 < b else b
            c = lo2 if lo2 > c else c
            c = hi2 if hi2 < c else c
            if a == x[0] and b == x[1] and c == x[2]:
                self._x = x
            else:
                self._x = (a, b, c)
                clips += 1
        return clips

    def constrain(self, lo_in_device: Sequence[float], hi_in_device: Sequence[float]) -> bool:
        """Clip the scripted position to the box; True if it was outside."""
        x = self._x
        x0 = min(max(x[0], float(lo_in_device[0])), float(hi_in_device[0]))
        x1 = min(max(x[1], float(lo_in_device[1])), float(hi_in_device[1]))
        x2 = min(max(x[2], float(lo_in_device[2])), float(hi_in_device[2]))
        if x0 == x[0] and x1 == x[1] and x2 == x[2]:
            return False
        self._x = (x0, x1, x2)
        return True


def _vec3(value: ArrayLike, name: str) -> FloatArray:
    try:
        a = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise SimFalconError(f"{name}: expected 3 numbers, got {value!r}") from None
    if a.shape != (3,):
        raise SimFalconError(f"{name}: expected shape (3,), got {a.shape}")
    return a


def _floats3(value: ArrayLike, name: str) -> tuple[float, float, float]:
    """Three floats (possibly non-finite) from a (3,) array-like; the exchange's hot path."""
    comps = value.tolist() if isinstance(value, np.ndarray) and value.shape == (3,) else None
    if comps is None:
        comps = _vec3(value, name).tolist()
    return (float(comps[0]), float(comps[1]), float(comps[2]))


class SimFalcon:
    """A simulated Falcon (implements :class:`drivers.base.HapticDevice`).

    Args:
        hand: what holds the grip (an operator model, a scripted hand) or None.
        max_force_n: force limit, newtons, in (0, 8.9]; the magnitude of every
            commanded force is clamped to it, direction kept.
        centre_in_device: (3,) workspace centre, device frame, metres.
        half_extent_m: half the side of the (box) workspace, metres.
        substep_s: internal integration step, seconds, in (0, 1e-3].
        max_gap_s: a longer pause between exchanges is not simulated (only this much
            is; the time base then skips), so a stalled wall-clock loop cannot stall
            the simulation catching up.
        name: shown in the console.

    Attributes:
        nan_force_count: exchanges whose force had a non-finite entry (applied as zero).
        clamped_force_count: exchanges whose force exceeded ``max_force_n``.
        clip_count: internal steps in which the grip hit the workspace limits.
        skipped_s: simulated time skipped over because of gaps > ``max_gap_s``.
        buttons: button mask reported in readings (settable, for tests and demos).
    """

    def __init__(
        self,
        hand: Hand | None = None,
        *,
        max_force_n: float = FALCON_DEFAULT_MAX_FORCE_N,
        centre_in_device: ArrayLike = FALCON_CENTRE_IN_DEVICE,
        half_extent_m: float = FALCON_HALF_EXTENT_M,
        substep_s: float = 1e-3,
        max_gap_s: float = 0.5,
        name: str = "Simulated Falcon",
    ) -> None:
        if not (math.isfinite(max_force_n) and 0.0 < max_force_n <= FALCON_PEAK_FORCE_N):
            raise SimFalconError(
                f"max_force_n: must be in (0, {FALCON_PEAK_FORCE_N}] N, got {max_force_n!r}"
            )
        if not (math.isfinite(half_extent_m) and half_extent_m > 0.0):
            raise SimFalconError(f"half_extent_m: must be > 0, got {half_extent_m!r}")
        if not (math.isfinite(substep_s) and 0.0 < substep_s <= 1e-3):
            raise SimFalconError(f"substep_s: must be in (0, 1e-3] s, got {substep_s!r}")
        if not (math.isfinite(max_gap_s) and max_gap_s >= substep_s):
            raise SimFalconError(f"max_gap_s: must be >= substep_s, got {max_gap_s!r}")
        centre = _vec3(centre_in_device, "centre_in_device")
        if not np.all(np.isfinite(centre)):
            raise SimFalconError(f"centre_in_device: must be finite, got {centre_in_device!r}")

        self.info = DeviceInfo(name=name, kind="sim_falcon", detail="simulated")
        self.max_force_n = float(max_force_n)
        self.centre_in_device: FloatArray = centre
        self.lo_in_device: FloatArray = centre - half_extent_m
        self.hi_in_device: FloatArray = centre + half_extent_m
        self.substep_s = float(substep_s)
        self.max_gap_s = float(max_gap_s)

        self.leds = 0
        self.buttons = 0
        self.nan_force_count = 0
        self.clamped_force_count = 0
        self.clip_count = 0
        self.skipped_s = 0.0

        self._hand: Hand | None = None
        self._rest_m: FloatArray = centre.copy()
        self._force_n: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self._tip_in_device: tuple[float, float, float] | None = None
        # The box corners as float tuples, for the per-step mechanical stop.
        self._lo_t = (
            float(self.lo_in_device[0]),
            float(self.lo_in_device[1]),
            float(self.lo_in_device[2]),
        )
        self._hi_t = (
            float(self.hi_in_device[0]),
            float(self.hi_in_device[1]),
            float(self.hi_in_device[2]),
        )
        self._t0_s: float | None = None  # time base of the step grid
        self._steps_done = 0
        # The longest gap simulated, in internal steps.
        self._max_steps = math.floor(self.max_gap_s / self.substep_s + 1e-9)
        # The hand when it is an operator model (its compiled fast path), else None.
        self._operator: OperatorModel | None = None
        # The hand when it is exactly a ScriptedHand (its float path), else None.
        self._scripted: ScriptedHand | None = None
        # The scripted hand's position as its last clipped step (here) left it, or None.
        self._inside_x: tuple[float, float, float] | None = None
        self._last_now_s: float | None = None
        if hand is not None:
            self.attach_operator(hand)

    # --- HapticDevice ---------------------------------------------------------

    def open(self) -> None:
        """Mark the device connected; there is nothing to load."""
        self.info.state = LinkState.CONNECTED
        self.info.detail = "simulated"

    def close(self) -> None:
        """Zero the force and disconnect. Safe to call twice."""
        self._force_n = (0.0, 0.0, 0.0)
        self.info.state = LinkState.DISCONNECTED

    def set_leds(self, mask: int) -> None:
        """Remember the LED mask (0x02 green, 0x04 blue, 0x08 red)."""
        if isinstance(mask, bool) or not isinstance(mask, int) or mask & ~0x0E:
            raise SimFalconError(f"mask: expected an int using bits 0x02|0x04|0x08, got {mask!r}")
        self.leds = mask

    def exchange(self, force_n: FloatArray, now_s: float) -> HapticReading:
        """Apply the previous force up to ``now_s``, latch the new force, read the grip.

        As on the real device, the force sent in one exchange acts until the next: the
        hand is advanced from the previous call's time to ``now_s`` under the force
        latched last time, then ``force_n`` (clamped) is latched. The first call only
        starts the time base.

        Args:
            force_n: (3,) force, device frame, newtons. A non-finite entry makes the
                whole force zero (and is counted); the magnitude is clamped to
                ``max_force_n``.
            now_s: loop time, seconds; must not go backwards.

        Returns:
            The grip position at the last internal step at or before ``now_s``.

        Raises:
            DeviceError: the device is not open.
            SimFalconError: ``force_n`` is not (3,), or ``now_s`` is not finite or goes
                backwards; nothing is changed.
        """
        if self.info.state is not _CONNECTED:
            raise DeviceError("simulated Falcon is not open: call open() first")
        if type(force_n) is np.ndarray and force_n.dtype is _FLOAT64 and force_n.shape == (3,):
            a, b, c = force_n.tolist()  # the hot path: Python floats in one call
            f = (a, b, c)
        elif type(force_n) is np.ndarray and force_n.shape == (3,):
            c3 = force_n.tolist()
            f = (float(c3[0]), float(c3[1]), float(c3[2]))
        else:
            f = _floats3(force_n, "force_n")
        if not math.isfinite(now_s):
            raise SimFalconError(f"now_s: must be finite, got {now_s!r}")
        now = float(now_s)
        last = self._last_now_s
        if last is not None and now < last:
            raise SimFalconError(f"now_s: went backwards ({now_s!r} < previous {last!r})")
        return HapticReading(self.exchange_floats(f, now), self.buttons, True, now_s)

    def exchange_floats(self, f: tuple[float, float, float], now: float) -> FloatArray:
        """:meth:`exchange` on validated input, returning only the grip position.

        For loops that check their own inputs (the headless runner): ``f`` is three
        floats, ``now`` finite and not before the previous exchange, the device open.

        Returns:
            (3,) grip position, device frame, metres (a new array).
        """
        last = self._last_now_s
        position: FloatArray | None = None
        t0 = self._t0_s
        if t0 is None:
            self._t0_s = now
            self._steps_done = 0
        else:
            # Integer step counts on a fixed grid: no drift from summing floats, and the
            # same trajectory whatever the spacing of the calls.
            target = math.floor((now - t0) / self.substep_s + 1e-9)
            n = target - self._steps_done
            op = self._operator
            if op is not None and n <= self._max_steps:
                # The hot path (no pause to skip): force and tip are validated float
                # tuples; the operator's kernel writes the clipped grip position.
                position = np.empty(3)
                self.clip_count += op.step_validated(
                    n, self.substep_s, self._force_n,
                    self._tip_in_device, self._lo_t, self._hi_t, position,
                )  # fmt: skip
                if target > self._steps_done:
                    self._steps_done = target
            elif n <= self._max_steps and (scripted := self._scripted) is not None:
                # The demo's hot path: the scripted hand steps in floats.
                if n > 0:
                    self.clip_count += scripted.step_constrained(
                        n, self.substep_s, self._lo_t, self._hi_t
                    )
                    self._steps_done = target
                    self._inside_x = scripted.position_floats()
                x = scripted.position_floats()
                if x is self._inside_x:
                    # What the clipped step left (nothing moved the hand since): inside
                    # the box already, and clipping it again would give the same floats.
                    position = _empty(3)
                    position[0], position[1], position[2] = x
                else:
                    position = self._clipped(x)
            else:
                position = self._advance_to(now)
            if last is not None and now > last:
                self._note_rate(1.0 / (now - last))
        self._last_now_s = now
        # The force acts from now until the next exchange: clamp it to the device limit.
        # (A non-finite entry makes the norm non-finite too, so one test covers both.)
        norm = math.sqrt(f[0] * f[0] + f[1] * f[1] + f[2] * f[2])
        self._force_n = f if norm <= self.max_force_n else self._condition_force(f)
        if position is None:
            position = self.position_in_device
        return position

    def loop_state(
        self,
    ) -> tuple[OperatorModel, float, float, int, int, tuple[float, float, float]]:
        """What a compiled loop needs to run this Falcon's exchanges itself.

        Valid after one :meth:`exchange` with the operator model attached: (the
        operator, the time base t0 s, the internal step s, steps done, the longest gap
        in steps, the latched force N). The loop advances the operator on the same
        grid, latches forces as :meth:`exchange_floats` does, and hands the result
        back with :meth:`commit_loop`.

        Raises:
            SimFalconError: no operator model holds the grip, or no exchange yet.
        """
        op, t0 = self._operator, self._t0_s
        if op is None or t0 is None:
            raise SimFalconError("loop_state: needs an operator model and one exchange first")
        # No steps: loads the stop's box and the step length into the model (what its
        # first stepping exchange would do first) and changes nothing else.
        op.step_validated(0, self.substep_s, self._force_n, None, self._lo_t, self._hi_t)
        if self._tip_in_device is not None:
            op.show_tip(self._tip_in_device)
        return op, t0, self.substep_s, self._steps_done, self._max_steps, self._force_n

    def commit_loop(
        self,
        steps_done: int,
        force_n: tuple[float, float, float],
        now_s: float,
        clips: int,
        nan_forces: int,
        clamped_forces: int,
        exchanges: int,
    ) -> None:
        """Take back the state after ``exchanges`` exchanges run by a compiled loop."""
        last = self._last_now_s
        if exchanges > 0 and last is not None and now_s > last:
            self._note_rate(exchanges / (now_s - last))
        self._steps_done = steps_done
        self._force_n = force_n
        self._last_now_s = now_s
        self.clip_count += clips
        self.nan_force_count += nan_forces
        self.clamped_force_count += clamped_forces

    def _note_rate(self, rate_hz: float) -> None:
        """Fold an exchange rate into the device info's (a short moving average, so the
        console shows a steady number)."""
        rates = self.info.rates_hz
        old = rates.get("exchange")
        rates["exchange"] = rate_hz if old is None else old + 0.05 * (rate_hz - old)

    # --- simulation -----------------------------------------------------------

    def attach_operator(self, hand: Hand | None) -> None:
        """Give the grip to ``hand`` (an operator model or a scripted hand), or release it.

        A released grip rests where the hand left it.

        Raises:
            SimFalconError: an operator model whose path leaves the workspace.
        """
        if isinstance(hand, OperatorModel):
            path = hand.path_in_device
            outside = np.any((path < self.lo_in_device) | (path > self.hi_in_device), axis=1)
            if np.any(outside):
                i = int(np.argmax(outside))
                raise SimFalconError(
                    f"path_in_device: waypoint {i} {path[i].tolist()} is outside the workspace "
                    f"[{self.lo_in_device.tolist()}, {self.hi_in_device.tolist()}] m"
                )
        if self._hand is not None:
            self._rest_m = self._hand.position_in_device
        self._hand = hand
        self._operator = hand if isinstance(hand, OperatorModel) else None
        # Not a subclass: one that overrides step or constrain takes the generic path.
        self._scripted = hand if type(hand) is ScriptedHand else None
        self._inside_x = None

    @property
    def hand(self) -> Hand | None:
        """What holds the grip now, or None."""
        return self._hand

    def observe_tip(self, tip_in_device: ArrayLike, now_s: float) -> None:
        """Show the operator the arm's tip, mapped into the device frame, metres.

        The runner calls this whenever it has a new tip; the hand receives the latest
        one at every internal step until the next (what the person's eyes get; the
        reaction delay is the operator model's business).

        Raises:
            SimFalconError: ``tip_in_device`` is not 3 finite numbers.
        """
        tip = _floats3(tip_in_device, "tip_in_device")
        if not all(math.isfinite(c) for c in tip):
            raise SimFalconError(f"tip_in_device: must be finite, got {tip_in_device!r}")
        self._tip_in_device = tip

    @property
    def position_in_device(self) -> FloatArray:
        """(3,) grip position now, clipped to the workspace, device frame, metres."""
        hand = self._hand
        scripted = self._scripted
        if scripted is not None:
            x: Sequence[float] = scripted.position_floats()
        elif isinstance(hand, OperatorModel):
            x = hand.position_vec3
        else:
            x = np.asarray(
                hand.position_in_device if hand is not None else self._rest_m, dtype=np.float64
            ).tolist()
        return self._clipped(x)

    def _clipped(self, x: Sequence[float]) -> FloatArray:
        """(3,) ``x`` clipped to the workspace, as a new array."""
        # Plain floats: np.clip costs more than the rest of an exchange. Each axis is
        # min(max(v, lo), hi) spelled as the comparisons the builtins make (max keeps v
        # unless lo > v, min keeps it unless hi < it): the same floats, fewer calls.
        lo0, lo1, lo2 = self._lo_t
        hi0, hi1, hi2 = self._hi_t
        a, b, c = float(x[0]), float(x[1]), float(x[2])
        a = lo0 if lo0 > a else a
        b = lo1 if lo1 > b else b
        c = lo2 if lo2 > c else c
        out = _empty(3)  # filled element by element: cheaper than np.array of a list
        out[0] = hi0 if hi0 < a else a
        out[1] = hi1 if hi1 < b else b
        out[2] = hi2 if hi2 < c else c
        return out

    @property
    def force_n(self) -> FloatArray:
        """(3,) force being rendered now (after clamping), device frame, newtons."""
        return np.array(self._force_n, dtype=np.float64)

    @property
    def sim_time_s(self) -> float | None:
        """Loop time of the last internal step, seconds (None before the first exchange)."""
        if self._t0_s is None:
            return None
        return self._t0_s + self._steps_done * self.substep_s

    def _condition_force(self, f: tuple[float, float, float]) -> tuple[float, float, float]:
        """``f`` (N) made safe to render: zero if not finite, clamped to ``max_force_n``."""
        if not (math.isfinite(f[0]) and math.isfinite(f[1]) and math.isfinite(f[2])):
            self.nan_force_count += 1
            return (0.0, 0.0, 0.0)
        norm = math.sqrt(f[0] * f[0] + f[1] * f[1] + f[2] * f[2])
        if norm > self.max_force_n:
            self.clamped_force_count += 1
            s = self.max_force_n / norm
            return (f[0] * s, f[1] * s, f[2] * s)
        return f

    def _advance_to(self, now_s: float) -> FloatArray | None:
        """Advance the hand over the internal steps up to ``now_s`` (on the step grid).

        Returns:
            (3,) the grip position after the steps, in the workspace, device frame,
            metres, when the hand is an operator model (its kernel writes it); else None.
        """
        assert self._t0_s is not None
        # Integer step counts on a fixed grid: no drift from summing floats, and the
        # same trajectory whatever the spacing of the calls.
        target = math.floor((now_s - self._t0_s) / self.substep_s + 1e-9)
        n = target - self._steps_done
        if n > self._max_steps:
            skipped = n - self._max_steps
            self._t0_s += skipped * self.substep_s
            self.skipped_s += skipped * self.substep_s
            n = self._max_steps
            target = self._steps_done + n
        op = self._operator
        if op is not None:
            # Force and tip are already validated float tuples; the operator's kernel
            # writes the clipped grip position into a fresh array.
            position = np.empty(3, dtype=np.float64)
            self.clip_count += op.step_validated(
                n, self.substep_s, self._force_n, self._tip_in_device, self._lo_t, self._hi_t,
                position,
            )  # fmt: skip
            self._steps_done = max(target, self._steps_done)
            return position
        scripted = self._scripted
        if scripted is not None:
            if n > 0:
                self.clip_count += scripted.step_constrained(
                    n, self.substep_s, self._lo_t, self._hi_t
                )
            self._steps_done = max(target, self._steps_done)
            return None
        hand = self._hand
        for _ in range(max(n, 0)):
            if hand is not None:
                hand.step(self.substep_s, self._force_n, self._tip_in_device)
                if hand.constrain(self._lo_t, self._hi_t):
                    self.clip_count += 1
        self._steps_done = max(target, self._steps_done)
        return None

"""Force and arm safety: what may leave the controller for the devices (issue 7).

Two small stateful filters, pure numerics (time comes in as ``dt_s``):

* :class:`ForceShaper` turns the step's device force into the force actually sent:
  non-finite guard, clamp to the device limit, fade-in after a reset, and a per-tick
  bound on the change that caps the rendered field's effective stiffness.
* :class:`ArmGuard` turns the step's joint target into the command actually sent:
  joint limits, a workspace box for the tip, and a refused jump larger than a set step.

Frames: forces and positions of the haptic device are in the device frame (newtons,
metres); arm targets are joint angles (radians) and the workspace box is in the arm's
base frame (metres).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from core.kinematics import ArmGeometry, forward, inverse

FloatArray = NDArray[np.float64]

#: CHAI3D's stable stiffness for the Falcon at a 1 kHz servo rate, N/m (HARDWARE.md).
FALCON_K_MAX_1KHZ_N_PER_M = 3000.0


class SafetyConfigError(ValueError):
    """A safety setting is out of range; the message names the field and the reason."""


def _check(name: str, value: float, ok: bool, what: str) -> None:
    if not (math.isfinite(value) and ok):
        raise SafetyConfigError(f"{name}: must be finite and {what}, got {value!r}")


def stiffness_for_rate(
    rate_hz: float, k_at_1khz_n_per_m: float = FALCON_K_MAX_1KHZ_N_PER_M
) -> float:
    """The stiffness cap for a servo rate, N/m: proportional to the rate, never above 1 kHz's.

    A sampled spring is passive while ``K T / 2 < b`` (Colgate and Schenkel; ``b`` the
    device's physical damping, ``T`` the period), so the stable stiffness scales with the
    rate; CHAI3D's 3,000 N/m at 1 kHz is the anchor.

    Args:
        rate_hz: haptic loop rate, hertz, > 0.
        k_at_1khz_n_per_m: the cap at 1 kHz, N/m.

    Raises:
        SafetyConfigError: ``rate_hz`` not finite and > 0.
    """
    _check("rate_hz", rate_hz, rate_hz > 0.0, "> 0")
    return k_at_1khz_n_per_m * min(1.0, rate_hz / 1000.0)


@dataclass(frozen=True)
class ShaperConfig:
    """Limits of the force sent to the haptic device.

    Attributes:
        limit_n: largest force magnitude, newtons, in [0, 8.9] (the Falcon's peak).
        k_max_n_per_m: stiffness cap, N/m, > 0 (see :class:`ForceShaper`).
        drift_n_per_s: how fast the force may change with the grip still, N/s, >= 0.
        slew_n_per_s: how fast the force may change at all, N/s, > 0.
        fade_in_s: after :meth:`ForceShaper.reset` the target force is scaled by a ramp
            from 0 to 1 over this long, seconds, >= 0 (0: no ramp).
    """

    limit_n: float = 8.0
    k_max_n_per_m: float = FALCON_K_MAX_1KHZ_N_PER_M
    drift_n_per_s: float = 20.0
    slew_n_per_s: float = 2000.0
    fade_in_s: float = 0.5

    def __post_init__(self) -> None:
        _check("limit_n", self.limit_n, 0.0 <= self.limit_n <= 8.9, "in [0, 8.9] N")
        _check("k_max_n_per_m", self.k_max_n_per_m, self.k_max_n_per_m > 0.0, "> 0 N/m")
        _check("drift_n_per_s", self.drift_n_per_s, self.drift_n_per_s >= 0.0, ">= 0 N/s")
        _check("slew_n_per_s", self.slew_n_per_s, self.slew_n_per_s > 0.0, "> 0 N/s")
        _check("fade_in_s", self.fade_in_s, self.fade_in_s >= 0.0, ">= 0 s")


@dataclass(frozen=True)
class ShapedForce:
    """One tick of :meth:`ForceShaper.shape`.

    Attributes:
        force_n: (3,) force to send, device frame, newtons; always finite.
        nonfinite: the input force or position had a non-finite entry (target set to zero).
        clamped: the target was longer than ``limit_n`` and was scaled down.
        limited: the change was cut by the stiffness or slew bound.
        fade: the fade-in factor applied to the target, in [0, 1].
    """

    force_n: FloatArray
    nonfinite: bool
    clamped: bool
    limited: bool
    fade: float


class ForceShaper:
    """The last filter before the haptic device.

    Each tick, with the previous output ``F_prev``, the grip's displacement since the
    previous tick ``dp`` and the tick's duration ``dt``:

    1. a non-finite force (or position) makes the target zero;
    2. the target's magnitude is clamped to ``limit_n``;
    3. the target is scaled by the fade-in factor ``min(1, t_since_reset / fade_in_s)``;
    4. the change ``target - F_prev`` is scaled down to at most
       ``min(slew * dt, k_max * |dp| + drift * dt)``;
    5. the result is clamped to ``limit_n`` again (only bites when the limit was lowered)
       and replaced by zero if it were not finite.

    Guarantee (the stiffness bound): for every two consecutive outputs under one
    configuration, ``|F_k - F_{k-1}| <= k_max * |p_k - p_{k-1}| + drift * dt_k``
    and ``|F_k - F_{k-1}| <= slew * dt_k``. So the rendered force, seen as a function of
    the grip position tick by tick, is no steeper than a spring of ``k_max`` N/m, apart
    from a time-driven change of at most ``drift`` N/s (changes of the field that do not
    come from the grip's motion: the arm's speed, edited parameters, the fade-in). With
    the grip still the force can only creep at ``drift`` N/s, far below the hand's
    dynamics, so a stiff field (a wall the step renders with a steep gradient) cannot
    make the device chatter; it is felt as a ``k_max`` spring until the force catches up.
    It also holds across :meth:`reset` (the output restarts from zero) but not across
    :meth:`zero`, which drops the force at once on purpose, nor when ``limit_n`` is lowered
    below the previous output (the limit wins).

    Args:
        config: the limits.
    """

    def __init__(self, config: ShaperConfig | None = None) -> None:
        self.config = config if config is not None else ShaperConfig()
        self._prev_force_n: FloatArray = np.zeros(3)
        self._prev_p_m: FloatArray | None = None
        self._since_reset_s = math.inf  # the first start is not a reset: no fade

    @property
    def force_n(self) -> FloatArray:
        """(3,) the latest output, device frame, newtons."""
        return self._prev_force_n.copy()

    @property
    def fade(self) -> float:
        """The fade-in factor the next tick starts from, in [0, 1]."""
        if self.config.fade_in_s <= 0.0:
            return 1.0
        return min(1.0, self._since_reset_s / self.config.fade_in_s)

    def configure(self, config: ShaperConfig) -> None:
        """Use new limits from the next tick on (the output is kept)."""
        self.config = config

    def zero(self) -> None:
        """Make the output zero at once (a fault or an emergency stop)."""
        self._prev_force_n = np.zeros(3)
        self._prev_p_m = None

    def reset(self) -> None:
        """Restart from zero force with the fade-in ramp (after a fault or stop is cleared)."""
        self.zero()
        self._since_reset_s = 0.0

    def shape(self, force_n: FloatArray, p_in_device: FloatArray, dt_s: float) -> ShapedForce:
        """One tick: the force to send.

        Args:
            force_n: (3,) the step's force, device frame, newtons (may be anything).
            p_in_device: (3,) grip position this tick, device frame, metres.
            dt_s: time since the previous tick, seconds; a non-finite or negative value
                counts as 0 (no time-driven change allowed this tick).

        Returns:
            The :class:`ShapedForce`; its ``force_n`` is also kept as the previous output.
        """
        # Plain float arithmetic on the three components: this runs every haptic tick,
        # and numpy's per-call overhead on 3-vectors was most of its cost.
        cfg = self.config
        dt = dt_s if math.isfinite(dt_s) and dt_s > 0.0 else 0.0
        target = np.asarray(force_n, dtype=np.float64).reshape(-1)
        p = np.asarray(p_in_device, dtype=np.float64).reshape(-1)
        tx = ty = tz = 0.0
        nonfinite = True
        if target.shape == (3,) and p.shape == (3,):
            tx, ty, tz = float(target[0]), float(target[1]), float(target[2])
            px, py, pz = float(p[0]), float(p[1]), float(p[2])
            nonfinite = not all(map(math.isfinite, (tx, ty, tz, px, py, pz)))
        if nonfinite:
            tx = ty = tz = 0.0
        norm = math.hypot(tx, ty, tz)
        clamped = norm > cfg.limit_n
        if clamped:
            k = cfg.limit_n / norm if norm > 0.0 else 0.0
            tx, ty, tz = tx * k, ty * k, tz * k

        self._since_reset_s += dt
        fade = self.fade
        tx, ty, tz = tx * fade, ty * fade, tz * fade

        prev = self._prev_force_n
        fx, fy, fz = float(prev[0]), float(prev[1]), float(prev[2])
        if nonfinite or self._prev_p_m is None:
            moved_m = 0.0
        else:
            q = self._prev_p_m
            moved_m = math.hypot(px - float(q[0]), py - float(q[1]), pz - float(q[2]))
        allowed_n = min(cfg.slew_n_per_s * dt, cfg.k_max_n_per_m * moved_m + cfg.drift_n_per_s * dt)
        cx, cy, cz = tx - fx, ty - fy, tz - fz
        size = math.hypot(cx, cy, cz)
        limited = size > allowed_n
        if limited:
            k = allowed_n / size
            cx, cy, cz = cx * k, cy * k, cz * k
        ox, oy, oz = fx + cx, fy + cy, fz + cz
        out_norm = math.hypot(ox, oy, oz)
        if out_norm > cfg.limit_n:
            k = cfg.limit_n / out_norm
            ox, oy, oz = ox * k, oy * k, oz * k
        if not (math.isfinite(ox) and math.isfinite(oy) and math.isfinite(oz)):
            ox = oy = oz = 0.0
        self._prev_force_n = np.array((ox, oy, oz), dtype=np.float64)
        if not nonfinite:
            self._prev_p_m = np.array((px, py, pz), dtype=np.float64)
        return ShapedForce(self._prev_force_n.copy(), nonfinite, clamped, limited, fade)


# ------------------------------------------------------------------ the arm


@dataclass(frozen=True)
class ArmGuardConfig:
    """Limits of the joint targets sent to the arm.

    Attributes:
        q_min_rad: (3,) lower joint limits, radians.
        q_max_rad: (3,) upper joint limits, radians, each > the lower one.
        box_lo_in_base: (3,) lower corner of the tip's workspace box, base frame, metres.
        box_hi_in_base: (3,) upper corner, base frame, metres, each > the lower one.
        max_step_rad: largest change of any joint from the previous command, radians, > 0.
        capture_rad_per_s: after a start or reset, how fast the command may travel from
            the measured pose to the requested one, radians/second, > 0.
    """

    q_min_rad: tuple[float, float, float]
    q_max_rad: tuple[float, float, float]
    box_lo_in_base: tuple[float, float, float]
    box_hi_in_base: tuple[float, float, float]
    max_step_rad: float = 0.2
    capture_rad_per_s: float = 1.0

    def __post_init__(self) -> None:
        for lo_name, hi_name in (("q_min_rad", "q_max_rad"), ("box_lo_in_base", "box_hi_in_base")):
            lo, hi = getattr(self, lo_name), getattr(self, hi_name)
            if len(lo) != 3 or len(hi) != 3:
                raise SafetyConfigError(f"{lo_name}/{hi_name}: need 3 values each")
            for i in range(3):
                _check(f"{lo_name}[{i}]", float(lo[i]), True, "a number")
                _check(f"{hi_name}[{i}]", float(hi[i]), hi[i] > lo[i], f"> {lo_name}[{i}]")
        _check("max_step_rad", self.max_step_rad, self.max_step_rad > 0.0, "> 0 rad")
        rate = self.capture_rad_per_s
        _check("capture_rad_per_s", rate, rate > 0.0, "> 0 rad/s")

    @staticmethod
    def for_arm(
        geom: ArmGeometry,
        box_lo_in_base: tuple[float, float, float] | None = None,
        box_hi_in_base: tuple[float, float, float] | None = None,
        max_step_rad: float = 0.2,
    ) -> ArmGuardConfig:
        """The arm's own joint limits; the box defaults to a cube of the arm's reach.

        The default box is the cube of the arm's maximum reach around the base (a scene
        with a table or walls should pass a tighter one).
        """
        reach = float(geom.reach_m()[1])
        lo = box_lo_in_base if box_lo_in_base is not None else (-reach, -reach, -reach)
        hi = box_hi_in_base if box_hi_in_base is not None else (reach, reach, reach)
        return ArmGuardConfig(
            q_min_rad=tuple(float(x) for x in geom.q_min_rad),  # type: ignore[arg-type]
            q_max_rad=tuple(float(x) for x in geom.q_max_rad),  # type: ignore[arg-type]
            box_lo_in_base=lo,
            box_hi_in_base=hi,
            max_step_rad=max_step_rad,
        )


@dataclass(frozen=True)
class ArmCommand:
    """What :meth:`ArmGuard.check` decided.

    Attributes:
        q_rad: (3,) the joint target to send, radians (the previous command when refused).
        send: False when the command was refused (send nothing: the arm keeps its target).
        outcome: ``"ok"``, ``"clipped"`` (joint limits), ``"held"`` (outside the box: the
            nearest pose inside it), ``"capturing"`` (travelling at ``capture_rad_per_s``
            towards the request after a start or reset), or ``"refused"`` (jump larger than
            the step).
        reason: '' for ``"ok"``; else what was wrong, with numbers.
    """

    q_rad: FloatArray
    send: bool
    outcome: str
    reason: str = ""


class ArmGuard:
    """Checks every joint target before it leaves for the arm.

    In order: a non-finite target is refused; joint angles are clipped to the limits;
    if the tip of the (clipped) pose lies outside the workspace box, the target becomes
    the nearest pose whose tip is on the box (inverse kinematics of the tip clipped to the
    box, from the last command), or, if that is still outside, the last command (held);
    finally a target more than ``max_step_rad`` from the last command in any joint is
    refused and the last command stays. Refusals do not move the reference, so the arm
    resumes once targets come back within a step of where it was sent.

    After a start or :meth:`reset` the guard is *capturing*: the grip may be anywhere, so
    the command travels from the measured pose towards the request at
    ``capture_rad_per_s`` (per joint) instead of being refused, and tracking (with jump
    refusal) begins once the request is within a step of the command.

    Args:
        geom: the arm (for forward and inverse kinematics).
        config: the limits.
        q_start_rad: (3,) the reference the first step is measured from (the measured pose).
    """

    def __init__(self, geom: ArmGeometry, config: ArmGuardConfig, q_start_rad: FloatArray) -> None:
        self.geom = geom
        self.config = config
        self._q_min = np.asarray(config.q_min_rad, dtype=np.float64)
        self._q_max = np.asarray(config.q_max_rad, dtype=np.float64)
        self._lo = np.asarray(config.box_lo_in_base, dtype=np.float64)
        self._hi = np.asarray(config.box_hi_in_base, dtype=np.float64)
        # Float tuples for the per-tick checks (numpy's overhead dominates on 3 values).
        self._lo_t = tuple(float(x) for x in self._lo)
        self._hi_t = tuple(float(x) for x in self._hi)
        self._q_min_t = tuple(float(x) for x in self._q_min)
        self._q_max_t = tuple(float(x) for x in self._q_max)
        self._last: FloatArray = np.clip(
            np.asarray(q_start_rad, dtype=np.float64), self._q_min, self._q_max
        )
        self.capturing = True

    @property
    def last_q_rad(self) -> FloatArray:
        """(3,) the last command sent (or the start reference), radians."""
        return self._last.copy()

    def reset(self, q_rad: FloatArray) -> None:
        """Measure the next step from ``q_rad`` (3,), radians (the arm's measured pose)."""
        q = np.asarray(q_rad, dtype=np.float64)
        if q.shape == (3,) and np.isfinite(q).all():
            self._last = np.clip(q, self._q_min, self._q_max)
        self.capturing = True

    def _inside(self, q_rad: FloatArray, tol_m: float = 1e-9) -> bool:
        tip = forward(self.geom, q_rad).tip_in_base
        lo, hi = self._lo_t, self._hi_t
        return all(lo[i] - tol_m <= float(tip[i]) <= hi[i] + tol_m for i in range(3))

    def check(self, q_rad: FloatArray, dt_s: float) -> ArmCommand:
        """Decide what to send for the target ``q_rad`` (3,), radians.

        Args:
            q_rad: (3,) the requested joint target, radians.
            dt_s: time since the previous check, seconds (paces the capture; a
                non-finite or negative value counts as 0).

        Returns:
            The :class:`ArmCommand`; when ``send`` is True its ``q_rad`` becomes the reference.
        """
        q = np.asarray(q_rad, dtype=np.float64).reshape(-1)
        if q.shape != (3,) or not all(math.isfinite(float(x)) for x in q):
            return ArmCommand(self.last_q_rad, False, "refused", f"q_rad: not 3 finite angles: {q}")
        outcome, reason = "ok", ""
        qs = [float(x) for x in q]
        cl = [
            min(max(x, lo), hi) for x, lo, hi in zip(qs, self._q_min_t, self._q_max_t, strict=True)
        ]
        if cl != qs:
            j = max(range(3), key=lambda i: abs(cl[i] - qs[i]))
            outcome = "clipped"
            lo, hi = self._q_min_t[j], self._q_max_t[j]
            reason = f"joint {j} target {qs[j]:.3f} rad outside [{lo:.3f}, {hi:.3f}]"
            q = np.array(cl, dtype=np.float64)
        if not self._inside(q):
            tip = forward(self.geom, q).tip_in_base
            ik = inverse(self.geom, np.clip(tip, self._lo, self._hi), q_hint_rad=self._last)
            q = ik.q_rad if self._inside(ik.q_rad, 1e-6) else self._last.copy()
            outcome = "held"
            reason = f"tip {np.round(tip, 4).tolist()} m outside the workspace box"
        last = self._last
        jump = max(abs(float(q[i]) - float(last[i])) for i in range(3))
        if self.capturing:
            if jump <= self.config.max_step_rad:
                self.capturing = False
            else:
                dt = dt_s if math.isfinite(dt_s) and dt_s > 0.0 else 0.0
                move = min(self.config.capture_rad_per_s * dt, self.config.max_step_rad)
                q = self._last + np.clip(q - self._last, -move, move)
                self._last = np.asarray(q, dtype=np.float64)
                why = f"travelling to the requested pose, {jump:.3f} rad to go"
                return ArmCommand(self.last_q_rad, True, "capturing", why)
        if jump > self.config.max_step_rad:
            return ArmCommand(
                self.last_q_rad,
                False,
                "refused",
                f"jump of {jump:.3f} rad exceeds the {self.config.max_step_rad:.3f} rad step",
            )
        self._last = np.asarray(q, dtype=np.float64).copy()
        return ArmCommand(self.last_q_rad, True, outcome, reason)

"""Force and arm safety: the last filters between the controller and the devices.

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
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from core.kinematics import ArmGeometry, inverse
from core.kinematics.kernel import POSE_OUT, _pose_k

FloatArray = NDArray[np.float64]
Vec3 = tuple[float, float, float]

_F64 = np.dtype(np.float64)

#: CHAI3D's stable stiffness for the Falcon at a 1 kHz servo rate, N/m (HARDWARE.md).
FALCON_K_MAX_1KHZ_N_PER_M = 3000.0


class SafetyConfigError(ValueError):
    """A safety setting is out of range; the message names the field and the reason."""


def _check(name: str, value: float, ok: bool, what: str) -> None:
    if not (math.isfinite(value) and ok):
        raise SafetyConfigError(f"{name}: must be finite and {what}, got {value!r}")


def _floats3(x: object) -> Vec3 | None:
    """``x`` as three floats when it flattens to 3 values, else None (the hot path first).

    The same values as ``np.asarray(x, dtype=np.float64).reshape(-1)``'s entries, which
    is what the slow path computes; conversion errors propagate as they did.
    """
    if type(x) is np.ndarray and x.dtype is _F64 and x.shape == (3,):
        a, b, c = x.tolist()
        return (a, b, c)
    arr = np.asarray(x, dtype=np.float64).reshape(-1)
    if arr.shape != (3,):
        return None
    a, b, c = arr.tolist()
    return (float(a), float(b), float(c))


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


class ShapedForce(NamedTuple):
    """One tick of :meth:`ForceShaper.shape` (a named tuple: built every tick, and a
    frozen dataclass costs ~2.5x as much to build).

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
        # The previous output and grip position as float triples: the filter runs every
        # haptic tick, and numpy's per-call overhead on 3-vectors was most of its cost.
        self._prev_f: Vec3 = (0.0, 0.0, 0.0)
        self._prev_p: Vec3 | None = None
        self._since_reset_s = math.inf  # the first start is not a reset: no fade

    @property
    def force_n(self) -> FloatArray:
        """(3,) the latest output, device frame, newtons."""
        return np.array(self._prev_f, dtype=np.float64)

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
        self._prev_f = (0.0, 0.0, 0.0)
        self._prev_p = None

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
        # Plain float arithmetic on the three components (see __init__).
        cfg = self.config
        dt = dt_s if math.isfinite(dt_s) and dt_s > 0.0 else 0.0
        target = _floats3(force_n)
        p = _floats3(p_in_device)
        tx = ty = tz = px = py = pz = 0.0
        nonfinite = True
        if target is not None and p is not None:
            tx, ty, tz = target
            px, py, pz = p
            # A finite sum proves all six finite; only a non-finite one needs the look.
            nonfinite = not math.isfinite(tx + ty + tz + px + py + pz) and not all(
                map(math.isfinite, (tx, ty, tz, px, py, pz))
            )
        if nonfinite:
            tx = ty = tz = 0.0
        norm = math.hypot(tx, ty, tz)
        limit_n = cfg.limit_n
        clamped = norm > limit_n
        if clamped:
            k = limit_n / norm if norm > 0.0 else 0.0
            tx, ty, tz = tx * k, ty * k, tz * k

        since = self._since_reset_s + dt
        self._since_reset_s = since
        fade_in_s = cfg.fade_in_s
        fade = 1.0 if fade_in_s <= 0.0 else min(1.0, since / fade_in_s)
        tx, ty, tz = tx * fade, ty * fade, tz * fade

        fx, fy, fz = self._prev_f
        q = None if nonfinite else self._prev_p
        moved_m = 0.0 if q is None else math.hypot(px - q[0], py - q[1], pz - q[2])
        allowed_n = min(cfg.slew_n_per_s * dt, cfg.k_max_n_per_m * moved_m + cfg.drift_n_per_s * dt)
        cx, cy, cz = tx - fx, ty - fy, tz - fz
        size = math.hypot(cx, cy, cz)
        limited = size > allowed_n
        if limited:
            k = allowed_n / size
            cx, cy, cz = cx * k, cy * k, cz * k
        ox, oy, oz = fx + cx, fy + cy, fz + cz
        out_norm = math.hypot(ox, oy, oz)
        if out_norm > limit_n:
            k = limit_n / out_norm
            ox, oy, oz = ox * k, oy * k, oz * k
        if not (math.isfinite(ox) and math.isfinite(oy) and math.isfinite(oz)):
            ox = oy = oz = 0.0
        self._prev_f = (ox, oy, oz)
        if not nonfinite:
            self._prev_p = (px, py, pz)
        return ShapedForce(
            np.array(self._prev_f, dtype=np.float64), nonfinite, clamped, limited, fade
        )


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


class ArmCommand(NamedTuple):
    """What :meth:`ArmGuard.check` decided (a named tuple, as :class:`ShapedForce`).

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
        self._lo_t = _as_vec3(self._lo)
        self._hi_t = _as_vec3(self._hi)
        self._q_min_t = _as_vec3(self._q_min)
        self._q_max_t = _as_vec3(self._q_max)
        # The box widened by the default tolerance of the inside test, precomputed.
        self._lo_tol_t = _as_vec3(self._lo - 1e-9)
        self._hi_tol_t = _as_vec3(self._hi + 1e-9)
        # Forward kinematics of a checked command: the kernel :func:`core.kinematics.forward`
        # runs (the same numbers), into a reused buffer, without building an ArmPose.
        self._packed = geom.packed
        self._pose_buf: FloatArray = np.empty(POSE_OUT.size)
        tip_at = POSE_OUT.joints + 9  # the tip: the last joint point
        self._tip_view = self._pose_buf[tip_at : tip_at + 3]
        last = np.clip(np.asarray(q_start_rad, dtype=np.float64), self._q_min, self._q_max)
        self._last_t: Vec3 = _as_vec3(last)
        self.capturing = True

    @property
    def last_q_rad(self) -> FloatArray:
        """(3,) the last command sent (or the start reference), radians."""
        return np.array(self._last_t, dtype=np.float64)

    def reset(self, q_rad: FloatArray) -> None:
        """Measure the next step from ``q_rad`` (3,), radians (the arm's measured pose)."""
        q = np.asarray(q_rad, dtype=np.float64)
        if q.shape == (3,) and np.isfinite(q).all():
            self._last_t = _as_vec3(np.clip(q, self._q_min, self._q_max))
        self.capturing = True

    def _tip(self, q0: float, q1: float, q2: float) -> list[float]:
        """The tip of the joint angles (rad), base frame, metres: ``forward(...).tip_in_base``."""
        _pose_k(self._packed, q0, q1, q2, self._pose_buf, 0)
        tip: list[float] = self._tip_view.tolist()
        return tip

    def _inside(self, q: Vec3 | list[float], tol_m: float = 1e-9) -> bool:
        x, y, z = self._tip(q[0], q[1], q[2])
        if tol_m == 1e-9:
            lo, hi = self._lo_tol_t, self._hi_tol_t
            return lo[0] <= x <= hi[0] and lo[1] <= y <= hi[1] and lo[2] <= z <= hi[2]
        lo, hi = self._lo_t, self._hi_t
        return all(lo[i] - tol_m <= (x, y, z)[i] <= hi[i] + tol_m for i in range(3))

    def check(self, q_rad: FloatArray, dt_s: float) -> ArmCommand:
        """Decide what to send for the target ``q_rad`` (3,), radians.

        Args:
            q_rad: (3,) the requested joint target, radians.
            dt_s: time since the previous check, seconds (paces the capture; a
                non-finite or negative value counts as 0).

        Returns:
            The :class:`ArmCommand`; when ``send`` is True its ``q_rad`` becomes the reference.
        """
        qs = _floats3(q_rad)
        if qs is None or not (
            math.isfinite(qs[0] + qs[1] + qs[2])
            or all(math.isfinite(x) for x in qs)  # a sum can overflow: look closer
        ):
            q_bad = np.asarray(q_rad, dtype=np.float64).reshape(-1)
            why = f"q_rad: not 3 finite angles: {q_bad}"
            return ArmCommand(self.last_q_rad, False, "refused", why)
        outcome, reason = "ok", ""
        q0, q1, q2 = qs
        lo0, lo1, lo2 = self._q_min_t
        hi0, hi1, hi2 = self._q_max_t
        # min(max(x, lo), hi) unrolled (hi > lo is validated).
        c0 = lo0 if q0 < lo0 else (hi0 if q0 > hi0 else q0)
        c1 = lo1 if q1 < lo1 else (hi1 if q1 > hi1 else q1)
        c2 = lo2 if q2 < lo2 else (hi2 if q2 > hi2 else q2)
        q: Vec3 | list[float] = qs
        if c0 != q0 or c1 != q1 or c2 != q2:
            cl = (c0, c1, c2)
            j = max(range(3), key=lambda i: abs(cl[i] - qs[i]))
            outcome = "clipped"
            lo, hi = self._q_min_t[j], self._q_max_t[j]
            reason = f"joint {j} target {qs[j]:.3f} rad outside [{lo:.3f}, {hi:.3f}]"
            q = cl
        if not self._inside(q):
            # Rare: the nearest pose on the box, by inverse kinematics from the last command.
            tip = np.array(self._tip(q[0], q[1], q[2]), dtype=np.float64)
            last_arr = self.last_q_rad
            ik = inverse(self.geom, np.clip(tip, self._lo, self._hi), q_hint_rad=last_arr)
            q_ik: list[float] = ik.q_rad.tolist()
            q = q_ik if self._inside(q_ik, 1e-6) else self._last_t
            outcome = "held"
            reason = f"tip {np.round(tip, 4).tolist()} m outside the workspace box"
        l0, l1, l2 = self._last_t
        jump = max(abs(q[0] - l0), abs(q[1] - l1), abs(q[2] - l2))
        max_step = self.config.max_step_rad
        if self.capturing:
            if jump <= max_step:
                self.capturing = False
            else:
                dt = dt_s if math.isfinite(dt_s) and dt_s > 0.0 else 0.0
                move = min(self.config.capture_rad_per_s * dt, max_step)
                # numpy as ever here (a few hundred ticks after a start or reset).
                last = self.last_q_rad
                q_arr = np.array(q, dtype=np.float64)
                self._last_t = _as_vec3(last + np.clip(q_arr - last, -move, move))
                why = f"travelling to the requested pose, {jump:.3f} rad to go"
                return ArmCommand(self.last_q_rad, True, "capturing", why)
        if jump > max_step:
            return ArmCommand(
                self.last_q_rad,
                False,
                "refused",
                f"jump of {jump:.3f} rad exceeds the {max_step:.3f} rad step",
            )
        last_t = self._last_t = (q[0], q[1], q[2])
        return ArmCommand(np.array(last_t, dtype=np.float64), True, outcome, reason)


def _as_vec3(a: FloatArray) -> Vec3:
    """A (3,) float array as a float triple."""
    x, y, z = a.tolist()
    return (float(x), float(y), float(z))

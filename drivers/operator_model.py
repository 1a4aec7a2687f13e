"""A model of the person holding the haptic grip, for headless runs and the simulated Falcon.

The model knows the task's path, what it sees (the arm's tip mapped back into the
device frame) and what it feels (the force the device renders). It never knows
which force-feedback method produced that force: the same law answers any force.

Four parts, each one a small piece of human motor behaviour:

1. **Intent** (the equilibrium point the person aims the hand at, after Feldman's
   lambda model): a target that travels along the waypoint polyline with a smooth
   human speed profile (minimum-jerk-like ramps from rest and back to rest, a
   preferred cruise speed between them), plus a visual correction that, after a
   reaction delay, pulls the target to cancel the lateral error the person sees
   between the tip and the path, and slow drift of the aim.
2. **The hand**: a mass-spring-damper pulled towards the intent and displaced by
   the rendered force (the grip is held, so grip and hand move together).
3. **Slowing against resistance**: the person's own progress clock runs slower
   when the felt force opposes the motion or pushes sideways
   (``rate = 1 / (1 + k * f_resist)``, see :class:`OperatorParams`).
4. **Tremor**: physiological tremor, an 8–12 Hz muscle force whose displacement at
   the hand has a configured sub-millimetre RMS, seeded.

Frames and units: everything is in the device frame (libnifalcon's: x right, y up,
z towards the user), metres, seconds, newtons. The model reads no clock: it is
advanced with :meth:`OperatorModel.step` and a ``dt_s``. Given the same seed and
the same calls it produces the same trajectory bit for bit.
"""

from __future__ import annotations

import bisect
import math
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

# The hand is integrated in steps no longer than this, whatever dt_s the caller uses:
# semi-implicit Euler on the default hand (omega_n ~ 32 rad/s) is accurate at 1 ms.
MAX_INTERNAL_STEP_S = 1e-3

# Consecutive waypoints closer than this are merged: a zero-length segment has no tangent.
_MIN_SEGMENT_M = 1e-9


class OperatorModelError(ValueError):
    """A parameter or a path given to the operator model is invalid; the message names it."""


def _smoothstep5(x: float) -> float:
    """The quintic ``10x^3 - 15x^4 + 6x^5`` on [0, 1]: zero slope and curvature at both ends.

    Used as the *speed* shape of a ramp, so acceleration and jerk start and end at zero,
    the property of a minimum-jerk movement (Flash & Hogan 1985).
    """
    x = min(max(x, 0.0), 1.0)
    return x * x * x * (10.0 + x * (-15.0 + 6.0 * x))


def _smoothstep5_integral(x: float) -> float:
    """Integral of :func:`_smoothstep5` from 0 to ``x`` (x in [0, 1]); equals 0.5 at x = 1."""
    x = min(max(x, 0.0), 1.0)
    return x**4 * (2.5 + x * (-3.0 + x))


@dataclass(frozen=True)
class OperatorParams:
    """Tunables of the operator model. Defaults describe a calm adult at a desk.

    Attributes:
        cruise_speed_mps: preferred speed of the intent along the path once under way,
            device frame, m/s. A few cm/s: the Falcon's workspace is ~10 cm and the
            paper's task takes ~17–20 s.
        ramp_time_s: duration of the speed-up from rest and of the slow-down to rest, s.
        hand_mass_kg: effective moving mass of hand, wrist and grip, kg.
        hand_stiffness_n_per_m: stiffness pulling the hand to the intent, N/m.
        hand_damping_ns_per_m: damping of the hand, N·s/m.
        resist_gain_per_n: ``k`` in the slowing law ``rate = 1 / (1 + k * f_resist)``, 1/N.
        lateral_weight: weight of the sideways force magnitude in ``f_resist`` (the
            force component against the motion counts 1, a force along the motion 0).
        feel_time_constant_s: low-pass time constant on the force the person reacts to
            voluntarily, s (the hand's mechanics respond to the raw force instantly).
        visual_gain_per_s: rate at which the aim is shifted to cancel the seen lateral
            error, 1/s (an integral correction: a steady push is eventually resisted).
        reaction_delay_s: visual reaction delay, s; humans take ~150–250 ms to correct a
            seen error.
        max_correction_m: bound on the visual correction of the aim, m.
        projection_window_m: the seen tip is projected onto the part of the path within
            this arc length of the intent (either side), m, so that a path passing near
            itself is not confused.
        tremor_rms_m: RMS of the tremor displacement at the hand, per axis, m.
        tremor_band_hz: (low, high) band of physiological tremor, Hz.
        tremor_components: number of sinusoids per axis that make up the tremor.
        drift_rms_m: stationary RMS of the slow drift of the aim, per axis, m.
        drift_time_constant_s: correlation time of the drift, s.
        done_tolerance_m: the task is done when the intent reached the end and the tip is
            this close to the final waypoint, m.
        steering_time_s: ``tau`` of the steering law (Accot & Zhai 1997): where the
            path is given a free width ``W`` (see :class:`OperatorModel`), the preferred
            speed is ``min(cruise, W / tau)``; seconds. Unused without widths.
        tolerance_fraction: minimum intervention (Todorov & Jordan 2002): a seen lateral
            error smaller than this fraction of the local free half-width is not
            corrected (a dead band); only the excess is. Unused without widths.
    """

    cruise_speed_mps: float = 0.02
    ramp_time_s: float = 1.0
    hand_mass_kg: float = 0.2
    hand_stiffness_n_per_m: float = 200.0
    hand_damping_ns_per_m: float = 10.0
    resist_gain_per_n: float = 0.5
    lateral_weight: float = 0.5
    feel_time_constant_s: float = 0.1
    visual_gain_per_s: float = 2.0
    reaction_delay_s: float = 0.2
    max_correction_m: float = 0.02
    projection_window_m: float = 0.02
    tremor_rms_m: float = 1.5e-4
    tremor_band_hz: tuple[float, float] = (8.0, 12.0)
    tremor_components: int = 8
    drift_rms_m: float = 2.0e-3
    drift_time_constant_s: float = 3.0
    done_tolerance_m: float = 3.0e-3
    steering_time_s: float = 1.0
    tolerance_fraction: float = 0.5

    def __post_init__(self) -> None:
        positive = (
            "cruise_speed_mps",
            "ramp_time_s",
            "hand_mass_kg",
            "hand_stiffness_n_per_m",
            "drift_time_constant_s",
            "done_tolerance_m",
            "steering_time_s",
        )
        non_negative = (
            "hand_damping_ns_per_m",
            "resist_gain_per_n",
            "lateral_weight",
            "feel_time_constant_s",
            "visual_gain_per_s",
            "reaction_delay_s",
            "max_correction_m",
            "projection_window_m",
            "tremor_rms_m",
            "drift_rms_m",
            "tolerance_fraction",
        )
        for name in positive + non_negative:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise OperatorModelError(f"{name}: expected a number, got {value!r}")
            if not math.isfinite(value):
                raise OperatorModelError(f"{name}: must be finite, got {value!r}")
            if name in positive and value <= 0.0:
                raise OperatorModelError(f"{name}: must be > 0, got {value!r}")
            if value < 0.0:
                raise OperatorModelError(f"{name}: must be >= 0, got {value!r}")
        if self.tolerance_fraction >= 1.0:
            raise OperatorModelError(
                f"tolerance_fraction: must be < 1 (a fraction of the free half-width), "
                f"got {self.tolerance_fraction!r}"
            )
        band = self.tremor_band_hz
        if (
            not isinstance(band, tuple)
            or len(band) != 2
            or not all(isinstance(b, int | float) and math.isfinite(b) for b in band)
            or not 0.0 < band[0] <= band[1]
        ):
            raise OperatorModelError(
                f"tremor_band_hz: expected (low, high) with 0 < low <= high, got {band!r}"
            )
        n = self.tremor_components
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise OperatorModelError(f"tremor_components: expected an int >= 1, got {n!r}")
        # The hand is integrated explicitly at 1 ms: keep it well inside the stable region
        # (omega_n * h < 0.5 and c * h / m < 1), or the "hand" would ring or blow up.
        omega_n = math.sqrt(self.hand_stiffness_n_per_m / self.hand_mass_kg)
        if omega_n * MAX_INTERNAL_STEP_S >= 0.5:
            raise OperatorModelError(
                f"hand_mass_kg: {self.hand_mass_kg!r} kg is too light for a stiffness of "
                f"{self.hand_stiffness_n_per_m!r} N/m (natural frequency {omega_n:.0f} rad/s "
                f"must stay below {0.5 / MAX_INTERNAL_STEP_S:.0f} rad/s)"
            )
        if self.hand_damping_ns_per_m * MAX_INTERNAL_STEP_S / self.hand_mass_kg >= 1.0:
            raise OperatorModelError(
                f"hand_damping_ns_per_m: {self.hand_damping_ns_per_m!r} N·s/m is too much for "
                f"a mass of {self.hand_mass_kg!r} kg at a 1 ms step"
            )

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> OperatorParams:
        """Build from a mapping (e.g. a parsed JSON/TOML table); unknown keys are an error.

        Missing keys take their defaults. ``tremor_band_hz`` may be any 2-sequence.
        """
        if not isinstance(data, Mapping):
            raise OperatorModelError(f"operator params: expected a mapping, got {type(data)}")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise OperatorModelError(
                f"{unknown[0]}: unknown operator parameter (known: {', '.join(sorted(known))})"
            )
        values = dict(data)
        if "tremor_band_hz" in values:
            band = values["tremor_band_hz"]
            if isinstance(band, str | bytes) or not hasattr(band, "__len__"):
                raise OperatorModelError(f"tremor_band_hz: expected (low, high), got {band!r}")
            values["tremor_band_hz"] = tuple(band)
        return cls(**values)

    def to_dict(self) -> dict[str, Any]:
        """The parameters as a plain dict (``tremor_band_hz`` as a list), for JSON/TOML."""
        out = asdict(self)
        out["tremor_band_hz"] = list(self.tremor_band_hz)
        return out


def _validate_path(path_in_device: ArrayLike) -> FloatArray:
    """Return the path as (N, 3) float64 with repeated consecutive waypoints merged."""
    return _validate_path_keep(path_in_device)[0]


def _validate_path_keep(path_in_device: ArrayLike) -> tuple[FloatArray, list[int]]:
    """The path as (N, 3) float64, repeats merged, and the indices of the kept waypoints."""
    try:
        path = np.array(path_in_device, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise OperatorModelError(f"path_in_device: not a numeric array ({exc})") from None
    if path.ndim != 2 or path.shape[1] != 3 or path.shape[0] < 1:
        raise OperatorModelError(
            f"path_in_device: expected shape (N, 3) with N >= 1, got {path.shape}"
        )
    if not np.all(np.isfinite(path)):
        bad = int(np.argwhere(~np.isfinite(path))[0, 0])
        raise OperatorModelError(f"path_in_device: waypoint {bad} is not finite")
    keep = [0]
    for i in range(1, path.shape[0]):
        if float(np.linalg.norm(path[i] - path[keep[-1]])) > _MIN_SEGMENT_M:
            keep.append(i)
    return path[keep], keep


def _validate_widths(width_m: ArrayLike, n_in: int, keep: list[int]) -> list[float]:
    """Free widths per (kept) waypoint, metres, each finite and > 0."""
    try:
        w = np.array(width_m, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise OperatorModelError(f"width_m: not a numeric array ({exc})") from None
    if w.shape != (n_in,):
        raise OperatorModelError(
            f"width_m: expected shape ({n_in},), one per waypoint, got {w.shape}"
        )
    if not np.all(np.isfinite(w) & (w > 0.0)):
        bad = int(np.argmax(~(np.isfinite(w) & (w > 0.0))))
        raise OperatorModelError(f"width_m: waypoint {bad} has {w[bad]!r}; must be finite and > 0")
    return [float(w[i]) for i in keep]


# Arc-length step of the table that maps path length to steering effort, metres.
_EFFORT_STEP_M = 5e-4
# Tremor is precomputed for this many internal steps at a time (one numpy call).
_TREMOR_BLOCK = 1024


Vec3 = tuple[float, float, float]


def _dot(a: Vec3, b: Vec3) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _as_vec3(value: ArrayLike, name: str) -> Vec3:
    """Validate a 3-vector of finite floats at the model's edge."""
    if isinstance(value, np.ndarray) and value.shape == (3,):
        comps = value.tolist()  # the hot path: one call, no intermediate array
    else:
        try:
            a = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError):
            raise OperatorModelError(f"{name}: expected 3 finite numbers, got {value!r}") from None
        if a.shape != (3,):
            raise OperatorModelError(f"{name}: expected shape (3,), got {a.shape}")
        comps = a.tolist()
    try:
        x, y, z = float(comps[0]), float(comps[1]), float(comps[2])
    except (TypeError, ValueError):
        raise OperatorModelError(f"{name}: expected 3 finite numbers, got {value!r}") from None
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
        raise OperatorModelError(f"{name}: expected 3 finite numbers, got {value!r}")
    return (x, y, z)


class OperatorModel:
    """A simulated person holding the grip and steering it along a path.

    Args:
        path_in_device: (N, 3) waypoints in the device frame, metres (N >= 1; a single
            waypoint means "hold here"). Repeated consecutive waypoints are merged.
        params: the model's tunables.
        seed: seed of the ``numpy.random.Generator`` that draws tremor and drift.
        width_m: (N,) the free width the person sees at each waypoint, device frame,
            metres (how far the tip may move across the path before it touches; linear
            in arc length between waypoints), or None. With widths, the preferred speed
            follows the steering law and small lateral errors inside the dead band of
            ``tolerance_fraction`` are left alone (see :class:`OperatorParams`).
        up_in_device: (3,) the vertical, device frame, or None. With widths, the dead
            band applies to the horizontal part of the lateral error only: a person
            holds the gripper's height above the table (the vertical error is always
            corrected).

    The hand starts at rest on the first waypoint. Each :meth:`step` advances the
    model by ``dt_s`` given the force the device renders and the tip the person sees.

    The inner loop runs at 1 kHz for tens of simulated seconds per trial, so the
    per-step arithmetic is on Python floats (3-tuples): for 3-vectors that is several
    times faster than numpy's per-call overhead. Arrays are used at the edges.
    """

    def __init__(
        self,
        path_in_device: ArrayLike,
        params: OperatorParams | None = None,
        seed: int | None = 0,
        width_m: ArrayLike | None = None,
        up_in_device: ArrayLike | None = None,
    ) -> None:
        self.params = params if params is not None else OperatorParams()
        if not isinstance(self.params, OperatorParams):
            raise OperatorModelError(f"params: expected OperatorParams, got {type(params)}")
        n_in = int(np.shape(path_in_device)[0]) if np.ndim(path_in_device) >= 1 else 0
        self._path, keep = _validate_path_keep(path_in_device)
        widths = None if width_m is None else _validate_widths(width_m, n_in, keep)
        self._up: Vec3 | None = None
        if up_in_device is not None:
            u = _as_vec3(up_in_device, "up_in_device")
            n_u = math.sqrt(_dot(u, u))
            if n_u == 0.0:
                raise OperatorModelError("up_in_device: must not be the zero vector")
            self._up = (u[0] / n_u, u[1] / n_u, u[2] / n_u)
        seg = np.diff(self._path, axis=0)
        seg_len = np.linalg.norm(seg, axis=1)
        s_vertex = np.concatenate(([0.0], np.cumsum(seg_len)))
        self._pts: list[Vec3] = [(float(p[0]), float(p[1]), float(p[2])) for p in self._path]
        self._dirs: list[Vec3] = [
            (float(d[0] / n), float(d[1] / n), float(d[2] / n))
            for d, n in zip(seg, seg_len, strict=True)
        ]
        self._seg_len: list[float] = [float(n) for n in seg_len]
        self._s_vertex: list[float] = [float(s) for s in s_vertex]
        self.length_m = self._s_vertex[-1]

        p = self.params
        self._widths = widths
        self._init_effort()
        # Nominal timing of the intent: a smooth trapezoid in speed over the *effort*
        # length (the arc length, stretched where the steering law asks for less than
        # cruise speed). If the path is too short to reach cruise speed, the peak speed
        # drops so the two ramps just fit.
        self._peak_speed_mps = min(p.cruise_speed_mps, self.effort_length_m / p.ramp_time_s)
        self.nominal_duration_s = (
            self.effort_length_m / self._peak_speed_mps + p.ramp_time_s
            if self.length_m > 0
            else 0.0
        )

        self._rng = np.random.default_rng(seed)
        self._init_tremor()
        self._normal_block: list[float] = []
        self._normal_i = 0

        self.t_s = 0.0
        self._theta_s = 0.0  # the person's own progress clock, nominal seconds
        self._s_m = 0.0
        # The path segment holding _s_m (kept in step with it: one bisection per step).
        self._seg_j = self._segment_at(0.0)
        self._x: Vec3 = self._pts[0]
        self._v: Vec3 = (0.0, 0.0, 0.0)
        self._corr: Vec3 = (0.0, 0.0, 0.0)
        self._drift: Vec3 = (0.0, 0.0, 0.0)
        self._felt: Vec3 = (0.0, 0.0, 0.0)
        self._seen: deque[tuple[float, Vec3]] = deque()
        self._latest_tip: Vec3 | None = None
        self._tremor_block: list[list[float]] = []
        self._tremor_i = 0
        self._tremor_h = -1.0
        self._decay_h = -1.0
        self._feel_a = 0.0
        self._drift_decay = 1.0
        self._drift_kick = 0.0

    # --- construction helpers -------------------------------------------------

    def _init_effort(self) -> None:
        """Tabulate the effort length sigma(s) = integral of max(1, v_cruise tau / W(s)) ds.

        The steering law (Accot & Zhai 1997) says the speed a person can keep in a
        tunnel of width W is W / tau; the intent runs at ``min(cruise, W / tau)``, i.e.
        at cruise speed in "effort" length. Without widths sigma = s.
        """
        self._eff_s: list[float] = [0.0, self.length_m]
        self._eff_sigma: list[float] = [0.0, self.length_m]
        self.effort_length_m = self.length_m
        widths = self._widths
        if widths is None or not self._seg_len:
            return
        vt = self.params.cruise_speed_mps * self.params.steering_time_s
        s_grid: list[float] = [0.0]
        for i, n_len in enumerate(self._seg_len):
            k = max(2, math.ceil(n_len / _EFFORT_STEP_M))
            s_grid.extend((self._s_vertex[i] + n_len * np.arange(1, k + 1) / k).tolist())
        s_arr = np.array(s_grid)
        w_arr = np.interp(s_arr, np.array(self._s_vertex), np.array(widths))
        rate = np.maximum(1.0, vt / w_arr)
        sigma = np.concatenate(([0.0], np.cumsum(0.5 * (rate[1:] + rate[:-1]) * np.diff(s_arr))))
        self._eff_s = s_arr.tolist()
        self._eff_sigma = sigma.tolist()
        self.effort_length_m = float(sigma[-1])

    def _s_of_sigma(self, sigma_m: float) -> float:
        """Arc length (m) at effort length ``sigma_m``, linear in the table."""
        sig = self._eff_sigma
        i = bisect.bisect_right(sig, sigma_m) - 1
        # min(max(i, 0), len(sig) - 2), without the builtin calls (a hot spot).
        if i < 0:
            i = 0
        if len(sig) - 2 < i:
            i = len(sig) - 2
        s0, s1, g0, g1 = self._eff_s[i], self._eff_s[i + 1], sig[i], sig[i + 1]
        return s0 + (s1 - s0) * (sigma_m - g0) / (g1 - g0) if g1 > g0 else s0

    def width_at(self, s_m: float) -> float:
        """Free width at arc length ``s_m``, device frame, metres (inf without widths)."""
        w = self._widths
        if w is None:
            return math.inf
        if len(w) == 1:
            return w[0]
        i = self._segment_at(s_m)
        u = min(max((s_m - self._s_vertex[i]) / self._seg_len[i], 0.0), 1.0)
        return w[i] + (w[i + 1] - w[i]) * u

    def _width_here(self) -> float:
        """:meth:`width_at` the intent's arc length, on the cached segment index."""
        w = self._widths
        if w is None:
            return math.inf
        if len(w) == 1:
            return w[0]
        i = self._seg_j
        u = min(max((self._s_m - self._s_vertex[i]) / self._seg_len[i], 0.0), 1.0)
        return w[i] + (w[i + 1] - w[i]) * u

    def _init_tremor(self) -> None:
        """Draw the tremor's sinusoids and the muscle-force amplitude of each.

        Tremor is a muscle force, so the device's force and the hand's mechanics shape
        it like any other force; each sinusoid's force amplitude is the hand's dynamic
        stiffness at its frequency times the displacement amplitude it should produce,
        so the displacement at the hand has the configured RMS.
        """
        p = self.params
        n = p.tremor_components
        lo, hi = p.tremor_band_hz
        freq_hz = self._rng.uniform(lo, hi, size=(3, n))
        self._tremor_phase_rad: FloatArray = self._rng.uniform(0.0, 2.0 * np.pi, size=(3, n))
        self._tremor_omega: FloatArray = 2.0 * np.pi * freq_hz
        # n sinusoids of amplitude b have an RMS of b * sqrt(n / 2).
        disp_amp_m = p.tremor_rms_m * math.sqrt(2.0 / n)
        w = self._tremor_omega
        dyn_stiffness = np.hypot(
            p.hand_stiffness_n_per_m - p.hand_mass_kg * w**2, p.hand_damping_ns_per_m * w
        )
        self._tremor_force_amp_n: FloatArray = disp_amp_m * dyn_stiffness
        # The same numbers as Python floats for the per-step sum: (amp, omega, phase).
        self._tremor_terms: list[list[tuple[float, float, float]]] = [
            list(
                zip(
                    self._tremor_force_amp_n[i].tolist(),
                    self._tremor_omega[i].tolist(),
                    self._tremor_phase_rad[i].tolist(),
                    strict=True,
                )
            )
            for i in range(3)
        ]

    # --- read-only state ------------------------------------------------------

    @property
    def tremor_freq_hz(self) -> FloatArray:
        """(3, n) frequencies of the tremor's sinusoids per axis, Hz."""
        return np.asarray(self._tremor_omega / (2.0 * np.pi), dtype=np.float64)

    @property
    def path_in_device(self) -> FloatArray:
        """(N, 3) waypoints actually used (repeats merged), device frame, metres."""
        return self._path.copy()

    @property
    def position_in_device(self) -> FloatArray:
        """(3,) hand (= grip) position, device frame, metres."""
        return np.array(self._x, dtype=np.float64)

    @property
    def velocity_in_device(self) -> FloatArray:
        """(3,) hand velocity, device frame, m/s."""
        return np.array(self._v, dtype=np.float64)

    @property
    def intent_in_device(self) -> FloatArray:
        """(3,) the point the hand is pulled to, device frame, metres."""
        return np.array(self._intent(), dtype=np.float64)

    @property
    def progress(self) -> float:
        """Fraction of the path the intent has covered, in [0, 1]."""
        if self.length_m <= 0.0:
            return 1.0
        return min(self._s_m / self.length_m, 1.0)

    @property
    def intent_finished(self) -> bool:
        """True once the intent reached the final waypoint."""
        return self._theta_s >= self.nominal_duration_s

    @property
    def done(self) -> bool:
        """True when the intent reached the end and the tip is within tolerance of it.

        The tip is the latest one passed to :meth:`step`; without any, the hand itself.
        """
        if not self.intent_finished:
            return False
        tip = self._latest_tip if self._latest_tip is not None else self._x
        end = self._pts[-1]
        dist = math.dist(tip, end)
        return dist <= self.params.done_tolerance_m

    # --- geometry of the path -------------------------------------------------

    def _segment_at(self, s_m: float) -> int:
        i = bisect.bisect_right(self._s_vertex, s_m) - 1
        last = len(self._seg_len) - 1
        # min(max(i, 0), last), without the builtin calls (a hot spot).
        if i < 0:
            i = 0
        return last if last < i else i

    def _point_at(self, s_m: float) -> Vec3:
        if not self._seg_len:
            return self._pts[0]
        i = self._segment_at(s_m)
        a, d, u = self._pts[i], self._dirs[i], s_m - self._s_vertex[i]
        return (a[0] + d[0] * u, a[1] + d[1] * u, a[2] + d[2] * u)

    def _tangent_at(self, s_m: float) -> Vec3:
        if not self._seg_len:
            return (0.0, 0.0, 0.0)
        return self._dirs[self._segment_at(s_m)]

    def _lateral_error(self, tip: Vec3) -> Vec3:
        """The tip's offset from the path, perpendicular to the local path direction.

        The nearest point is searched on the part of the path within the projection
        window of the intent's arc length, so a path passing near itself is not confused.
        """
        if not self._seg_len:
            a = self._pts[0]
            return (tip[0] - a[0], tip[1] - a[1], tip[2] - a[2])
        w = self.params.projection_window_m
        s_lo, s_hi = self._s_m - w, self._s_m + w
        t0, t1, t2 = tip
        pts, dirs, s_vertex, seg_len = self._pts, self._dirs, self._s_vertex, self._seg_len
        best_d2 = math.inf
        e0 = e1 = e2 = d0 = d1 = d2 = 0.0
        # Scalar arithmetic (a hot spot); the same operations in the same order as
        # the vector form r = tip - a, u = clamp(r·d), e = r - d u.
        for i in range(self._segment_at(s_lo), self._segment_at(s_hi) + 1):
            a, d, s0 = pts[i], dirs[i], s_vertex[i]
            r0, r1, r2 = t0 - a[0], t1 - a[1], t2 - a[2]
            di0, di1, di2 = d
            # Conditionals instead of min/max calls: the same values (builtins keep
            # the first argument on ties), at a fraction of the cost.
            x_lo = s_lo - s0
            u_lo = x_lo if x_lo > 0.0 else 0.0
            x_hi, len_i = s_hi - s0, seg_len[i]
            u_hi = x_hi if x_hi < len_i else len_i
            u = r0 * di0 + r1 * di1 + r2 * di2
            if u_lo > u:
                u = u_lo
            if u_hi < u:
                u = u_hi
            f0, f1, f2 = r0 - di0 * u, r1 - di1 * u, r2 - di2 * u
            dist2 = f0 * f0 + f1 * f1 + f2 * f2
            if dist2 < best_d2:
                best_d2 = dist2
                e0, e1, e2, d0, d1, d2 = f0, f1, f2, di0, di1, di2
        along = e0 * d0 + e1 * d1 + e2 * d2
        return (e0 - d0 * along, e1 - d1 * along, e2 - d2 * along)

    # --- dynamics -------------------------------------------------------------

    def _nominal_s(self, theta_s: float) -> float:
        """Arc length reached at nominal time ``theta_s`` on the smooth trapezoid, metres."""
        if self._widths is None:
            return self._nominal_sigma(theta_s)
        return self._s_of_sigma(self._nominal_sigma(theta_s))

    def _nominal_sigma(self, theta_s: float) -> float:
        """Effort length reached at nominal time ``theta_s`` on the smooth trapezoid, m."""
        v = self._peak_speed_mps
        T = self.nominal_duration_s
        ta = self.params.ramp_time_s
        if theta_s <= 0.0:
            return 0.0
        if theta_s >= T:
            return self.effort_length_m
        if theta_s < ta:
            return v * ta * _smoothstep5_integral(theta_s / ta)
        if theta_s <= T - ta:
            return 0.5 * v * ta + v * (theta_s - ta)
        return self.effort_length_m - v * ta * _smoothstep5_integral((T - theta_s) / ta)

    def nominal_speed_mps(self, theta_s: float) -> float:
        """Speed of the intent at nominal time ``theta_s`` with no resistance, m/s."""
        v = self._peak_speed_mps
        T = self.nominal_duration_s
        ta = self.params.ramp_time_s
        if theta_s <= 0.0 or theta_s >= T:
            return 0.0
        v_sigma = v * min(_smoothstep5(theta_s / ta), _smoothstep5((T - theta_s) / ta))
        if self._widths is None:
            return v_sigma
        # d s / d sigma = 1 / max(1, v_cruise tau / W(s)): the steering law's slow-down.
        w = self.width_at(self._nominal_s(theta_s))
        return v_sigma / max(1.0, self.params.cruise_speed_mps * self.params.steering_time_s / w)

    def _intent(self) -> Vec3:
        p, c, d = self._point_at(self._s_m), self._corr, self._drift
        return (p[0] + c[0] + d[0], p[1] + c[1] + d[1], p[2] + c[2] + d[2])

    def resist_rate(self, felt_force_n: ArrayLike) -> float:
        """The slowing law: rate of the person's progress clock for a felt force, in (0, 1].

        ``rate = 1 / (1 + k * f_resist)`` with
        ``f_resist = max(0, -F·t) + lateral_weight * |F - (F·t) t|``, where ``t`` is the
        unit direction of travel at the intent. A force along the motion does not make
        the person hurry beyond their preferred pace. The intent's speed is the nominal
        profile's speed times this rate.

        Args:
            felt_force_n: (3,) force on the hand, device frame, newtons.
        """
        return self._resist_rate(_as_vec3(felt_force_n, "felt_force_n"))

    def _resist_rate(self, f: Vec3) -> float:
        p = self.params
        t = self._tangent_at(self._s_m)
        along = _dot(f, t)
        lat = (f[0] - t[0] * along, f[1] - t[1] * along, f[2] - t[2] * along)
        f_resist = max(0.0, -along) + p.lateral_weight * math.sqrt(_dot(lat, lat))
        return 1.0 / (1.0 + p.resist_gain_per_n * f_resist)

    def tremor_force_n(self, t_s: float) -> FloatArray:
        """(3,) the tremor's muscle force at model time ``t_s``, newtons."""
        return np.array(self._tremor_at(t_s), dtype=np.float64)

    def _tremor_at(self, t_s: float) -> Vec3:
        sin = math.sin
        out = [sum(a * sin(w * t_s + ph) for a, w, ph in axis) for axis in self._tremor_terms]
        return (out[0], out[1], out[2])

    def _normals3(self) -> list[float]:
        """Three standard normal draws, taken from a block (one generator call per block)."""
        if self._normal_i + 3 > len(self._normal_block):
            self._normal_block = self._rng.standard_normal(3 * 1024).tolist()
            self._normal_i = 0
        i = self._normal_i
        self._normal_i = i + 3
        return self._normal_block[i : i + 3]

    def step(
        self,
        dt_s: float,
        force_n: ArrayLike,
        seen_tip_in_device: ArrayLike | None = None,
    ) -> FloatArray:
        """Advance the person by ``dt_s``.

        Args:
            dt_s: time step, seconds, > 0 (split internally into steps <= 1 ms).
            force_n: (3,) force the device applies to the hand during the step, device
                frame, newtons. Non-finite values are the caller's bug: rejected.
            seen_tip_in_device: (3,) the arm's end effector mapped back into the device
                frame, metres, as displayed now; ``None`` when nothing new is shown
                (the person keeps acting on what they saw before).

        Returns:
            (3,) hand position after the step, device frame, metres.

        Raises:
            OperatorModelError: bad ``dt_s``, ``force_n`` or ``seen_tip_in_device``; the
                model's state is unchanged.
        """
        if (
            isinstance(dt_s, bool)
            or not isinstance(dt_s, int | float)
            or not (math.isfinite(dt_s) and dt_s > 0.0)
        ):
            raise OperatorModelError(f"dt_s: must be a finite number > 0, got {dt_s!r}")
        f = _as_vec3(force_n, "force_n")
        if seen_tip_in_device is not None:
            tip = _as_vec3(seen_tip_in_device, "seen_tip_in_device")
            self._latest_tip = tip
            self._seen.append((self.t_s, tip))
        n = max(1, math.ceil(dt_s / MAX_INTERNAL_STEP_S - 1e-9))
        h = dt_s / n
        for _ in range(n):
            self._substep(h, f)
        return np.array(self._x, dtype=np.float64)

    def _delayed_tip(self) -> Vec3 | None:
        """The newest seen tip that is at least the reaction delay old, or None."""
        horizon = self.t_s - self.params.reaction_delay_s
        seen = self._seen
        # Keep exactly one sample at or before the horizon: it is what the person acts on.
        while len(seen) >= 2 and seen[1][0] <= horizon:
            seen.popleft()
        if seen and seen[0][0] <= horizon:
            return seen[0][1]
        return None

    def _set_step(self, h: float) -> None:
        """Cache the per-step constants of a step length ``h`` (it rarely changes)."""
        p = self.params
        self._decay_h = h
        if p.feel_time_constant_s > 0.0:
            self._feel_a = 1.0 - math.exp(-h / p.feel_time_constant_s)
        decay = math.exp(-h / p.drift_time_constant_s)
        self._drift_decay = decay
        self._drift_kick = p.drift_rms_m * math.sqrt(1.0 - decay * decay)

    def _tremor_next(self, h: float) -> Vec3:
        """The tremor force at ``t_s`` (already advanced by ``h``), from a precomputed block.

        One numpy evaluation covers ``_TREMOR_BLOCK`` steps of length ``h``: the sum of
        sinusoids is the hot spot of a pure-Python step. A change of ``h`` restarts it.
        """
        if h != self._tremor_h or self._tremor_i >= len(self._tremor_block):
            t = self.t_s + h * np.arange(_TREMOR_BLOCK)
            ph = self._tremor_omega[None] * t[:, None, None] + self._tremor_phase_rad[None]
            self._tremor_block = (np.sin(ph) * self._tremor_force_amp_n[None]).sum(axis=2).tolist()
            self._tremor_i = 0
            self._tremor_h = h
        v = self._tremor_block[self._tremor_i]
        self._tremor_i += 1
        return (v[0], v[1], v[2])

    def _dead_band(self, err: Vec3) -> Vec3:
        """Minimum intervention: shrink the horizontal lateral error by the dead band."""
        band = self.params.tolerance_fraction * 0.5 * self._width_here()
        up = self._up
        if up is not None:
            e_up = _dot(err, up)
            vert: Vec3 = (up[0] * e_up, up[1] * e_up, up[2] * e_up)
            horiz: Vec3 = (err[0] - vert[0], err[1] - vert[1], err[2] - vert[2])
        else:
            vert, horiz = (0.0, 0.0, 0.0), err
        n_h = math.sqrt(_dot(horiz, horiz))
        keep = max(0.0, 1.0 - band / n_h) if n_h > 0.0 else 0.0
        return (
            vert[0] + keep * horiz[0],
            vert[1] + keep * horiz[1],
            vert[2] + keep * horiz[2],
        )

    def step_validated(
        self,
        n_steps: int,
        dt_s: float,
        force_n: Vec3,
        seen_tip_in_device: Vec3 | None,
        lo_in_device: Sequence[float],
        hi_in_device: Sequence[float],
    ) -> int:
        """``n_steps`` of :meth:`step` then :meth:`constrain`, on already-validated input.

        The simulated Falcon's hot path: the same arithmetic as calling ``step(dt_s,
        force_n, seen_tip_in_device)`` and ``constrain(lo, hi)`` ``n_steps`` times, without
        re-validating the inputs at every step (the caller has: ``force_n`` and the tip are
        tuples of finite floats, ``dt_s`` is finite and > 0).

        Args:
            n_steps: steps to take (none if <= 0).
            dt_s: length of each step, seconds.
            force_n: (3,) device force on the hand, device frame, newtons.
            seen_tip_in_device: (3,) the tip shown now, device frame, metres, or None.
            lo_in_device: (3,) lower corner of the mechanical box, metres.
            hi_in_device: (3,) upper corner, metres.

        Returns:
            How many of the steps ended outside the box (and were clipped).
        """
        n_int = max(1, math.ceil(dt_s / MAX_INTERNAL_STEP_S - 1e-9))
        h = dt_s / n_int
        seen = self._seen
        substep = self._substep
        lo0, lo1, lo2 = lo_in_device[0], lo_in_device[1], lo_in_device[2]
        hi0, hi1, hi2 = hi_in_device[0], hi_in_device[1], hi_in_device[2]
        clips = 0
        for _ in range(n_steps):
            if seen_tip_in_device is not None:
                self._latest_tip = seen_tip_in_device
                # Re-showing the same tip adds nothing: the newest sample at or before
                # the reaction horizon has the same value with or without the repeat.
                if not seen or seen[-1][1] is not seen_tip_in_device:
                    seen.append((self.t_s, seen_tip_in_device))
            for _ in range(n_int):
                substep(h, force_n)
            x = self._x
            if lo0 <= x[0] <= hi0 and lo1 <= x[1] <= hi1 and lo2 <= x[2] <= hi2:
                continue
            self.constrain(lo_in_device, hi_in_device)
            clips += 1
        return clips

    @property
    def position_vec3(self) -> Vec3:
        """(3,) hand position as a tuple of floats, device frame, metres (no array)."""
        return self._x

    def _substep(self, h: float, f: Vec3) -> None:
        # The hot spot of a headless run: the helpers (_resist_rate, _point_at,
        # _tremor_next, _normals3) are inlined here with their exact arithmetic.
        p = self.params
        if h != self._decay_h:
            self._set_step(h)
        has_path = bool(self._seg_len)

        # Voluntary reaction to force: what the person "feels" is a low-passed force.
        if p.feel_time_constant_s > 0.0:
            a = self._feel_a
            g = self._felt
            felt: Vec3 = (
                g[0] + a * (f[0] - g[0]),
                g[1] + a * (f[1] - g[1]),
                g[2] + a * (f[2] - g[2]),
            )
        else:
            felt = f
        self._felt = felt

        # Intent progress: the nominal profile, on a clock slowed by resistance.
        duration = self.nominal_duration_s
        if self._theta_s < duration:
            # The slowing law of _resist_rate.
            t = self._dirs[self._seg_j] if has_path else (0.0, 0.0, 0.0)
            along = felt[0] * t[0] + felt[1] * t[1] + felt[2] * t[2]
            l0, l1, l2 = felt[0] - t[0] * along, felt[1] - t[1] * along, felt[2] - t[2] * along
            push = -along if -along > 0.0 else 0.0  # max(0.0, -along)
            f_resist = push + p.lateral_weight * math.sqrt(l0 * l0 + l1 * l1 + l2 * l2)
            rate = 1.0 / (1.0 + p.resist_gain_per_n * f_resist)
            theta = self._theta_s + h * rate
            self._theta_s = duration if duration < theta else theta
            self._s_m = self._nominal_s(self._theta_s)
            self._seg_j = self._segment_at(self._s_m)

        # Visual correction on the delayed view; at the end the whole error counts
        # (goal-seeking homing on the final waypoint), before it only the lateral part.
        seen = self._delayed_tip()
        if seen is not None and p.visual_gain_per_s > 0.0:
            if self._theta_s >= duration:
                end = self._pts[-1]
                err: Vec3 = (seen[0] - end[0], seen[1] - end[1], seen[2] - end[2])
            else:
                err = self._lateral_error(seen)
                if self._widths is not None:
                    err = self._dead_band(err)
            k = h * p.visual_gain_per_s
            c = self._corr
            corr = (c[0] - k * err[0], c[1] - k * err[1], c[2] - k * err[2])
            norm = math.sqrt(_dot(corr, corr))
            if norm > p.max_correction_m:
                s = p.max_correction_m / norm
                corr = (corr[0] * s, corr[1] * s, corr[2] * s)
            self._corr = corr

        # Slow drift of the aim: an Ornstein-Uhlenbeck process, exact for any step.
        if p.drift_rms_m > 0.0:
            decay, kick = self._drift_decay, self._drift_kick
            # Three standard normal draws from a block (one generator call per block).
            if self._normal_i + 3 > len(self._normal_block):
                self._normal_block = self._rng.standard_normal(3 * 1024).tolist()
                self._normal_i = 0
            i = self._normal_i
            self._normal_i = i + 3
            z = self._normal_block
            d = self._drift
            self._drift = (
                d[0] * decay + kick * z[i],
                d[1] * decay + kick * z[i + 1],
                d[2] * decay + kick * z[i + 2],
            )

        # The hand: m x'' = k (intent - x) - c x' + F_device + F_tremor (semi-implicit Euler).
        # Defaults (0.2 kg, 200 N/m, 10 N·s/m, damping ratio ~0.8) sit in the range
        # identified for hands holding haptic grips: e.g. van Beek et al. 2015 (Sci. Rep.
        # 5:18004) fit ~0.55 kg, ~6.5 N·s/m, ~135 N/m for the whole arm at a handle;
        # a relaxed pen-hold grip (Israr, Choi & Tan 2006) is lighter, so less mass here.
        self.t_s += h
        # The intent (_intent / _point_at): path point + correction + drift.
        if has_path:
            j = self._seg_j
            pa, pd, u = self._pts[j], self._dirs[j], self._s_m - self._s_vertex[j]
            pt: Vec3 = (pa[0] + pd[0] * u, pa[1] + pd[1] * u, pa[2] + pd[2] * u)
        else:
            pt = self._pts[0]
        c, d = self._corr, self._drift
        target0 = pt[0] + c[0] + d[0]
        target1 = pt[1] + c[1] + d[1]
        target2 = pt[2] + c[2] + d[2]
        if p.tremor_rms_m > 0.0:
            if h == self._tremor_h and self._tremor_i < len(self._tremor_block):
                tr = self._tremor_block[self._tremor_i]
                self._tremor_i += 1
                tr0, tr1, tr2 = tr[0], tr[1], tr[2]
            else:
                tr0, tr1, tr2 = self._tremor_next(h)
        else:
            tr0 = tr1 = tr2 = 0.0
        k_h, c_h, m_h = p.hand_stiffness_n_per_m, p.hand_damping_ns_per_m, p.hand_mass_kg
        x, v = self._x, self._v
        v0 = v[0] + h * (k_h * (target0 - x[0]) - c_h * v[0] + f[0] + tr0) / m_h
        v1 = v[1] + h * (k_h * (target1 - x[1]) - c_h * v[1] + f[1] + tr1) / m_h
        v2 = v[2] + h * (k_h * (target2 - x[2]) - c_h * v[2] + f[2] + tr2) / m_h
        self._v = (v0, v1, v2)
        self._x = (x[0] + h * v0, x[1] + h * v1, x[2] + h * v2)

    def constrain(self, lo_in_device: Sequence[float], hi_in_device: Sequence[float]) -> bool:
        """Apply a mechanical stop: clip the hand to the box, stop motion into the walls.

        Args:
            lo_in_device: (3,) lower corner of the box, device frame, metres.
            hi_in_device: (3,) upper corner, metres.

        Returns:
            True when the hand was outside the box and has been clipped.
        """
        x = self._x
        lo, hi = lo_in_device, hi_in_device
        if lo[0] <= x[0] <= hi[0] and lo[1] <= x[1] <= hi[1] and lo[2] <= x[2] <= hi[2]:
            return False
        xs, vs = list(x), list(self._v)
        for i in range(3):
            if xs[i] < lo[i]:
                xs[i] = float(lo[i])
                # Inelastic stop: velocity into the wall is absorbed by the mechanism.
                vs[i] = max(vs[i], 0.0)
            elif xs[i] > hi[i]:
                xs[i] = float(hi[i])
                vs[i] = min(vs[i], 0.0)
        self._x = (xs[0], xs[1], xs[2])
        self._v = (vs[0], vs[1], vs[2])
        return True


#: The person of the headless corridor experiment (docs/EXPERIMENT.md): the defaults,
#: except for the slow drift of the aim. Between visual corrections (and inside the
#: dead band of minimum intervention) the hand is effectively unattended, and an
#: unattended hand drifts by several millimetres to centimetres over seconds (Wann &
#: Ibrahim 1992, Exp. Brain Res. 91:162; Brown, Rosenbaum & Sainburg 2003, J.
#: Neurophysiol. 90:3105): 3 mm RMS per axis with a 3 s correlation time.
TELEOPERATOR = OperatorParams(drift_rms_m=3.0e-3)

"""Kinematics of the 3-DOF LEGO NXT arm: its geometry as data, forward and inverse kinematics.

Frames and conventions (see ``docs/CONTRACTS.md``):

* Base frame ``base``: right-handed, z up, x forward, origin on the table at the yaw axis.
  Metres and radians throughout; arrays are float64.
* Joints ``q = (yaw, shoulder, elbow)``, radians.

  - ``yaw`` rotates the turret about base z (positive turns x towards y).
  - ``shoulder`` is the elevation of the upper arm above the horizontal plane
    (positive raises the arm; 90 deg points it straight up).
  - ``elbow`` is the angle of the forearm relative to the upper arm's direction,
    0 = straight, positive turns the forearm upwards (same sense as ``shoulder``).
    With the default limits the elbow only bends downwards (``elbow <= 0``), which for a
    forward reach puts the elbow above the shoulder-tip line ("elbow up").

* The shoulder joint sits on the yaw axis at ``shoulder_height_m``. The gripper is rigid
  and continues along the forearm (a 3-DOF arm cannot orient it); the end-effector point
  ("tip") is the gripper's far end.
* Components, in order, :data:`COMPONENTS` = upper arm (shoulder to elbow), forearm
  (elbow to wrist), gripper (wrist to tip); each is a capsule: a segment and a radius.

The geometry lives in ``core/data/arm.json`` (lengths in metres, angles in degrees, speeds
in degrees per second); :class:`ArmGeometry` holds it in SI units (radians). The URDF
``core/data/arm.urdf`` for the 3D view is generated from it by :func:`to_urdf`
(``scripts/make_urdf.py``), with the same joint zeros, axes and limits as :func:`forward`.

:func:`forward` and :func:`inverse` run on every 1 kHz haptic tick, so they use plain
``math`` on floats and build a few tiny arrays at the end.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import cache
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from core.jit import compile_kernel

FloatArray = NDArray[np.float64]

COMPONENTS: tuple[str, str, str] = ("upper_arm", "forearm", "gripper")
"""Capsule components of the arm, in the order used by every per-component array."""

JOINTS: tuple[str, str, str] = ("yaw", "shoulder", "elbow")
"""Joint names, in the order of ``q_rad``."""

JOINT_POINTS: tuple[str, str, str, str] = ("shoulder", "elbow", "wrist", "tip")
"""Points of :attr:`ArmPose.joints_in_base`, in order."""

NXT_PORTS: tuple[str, str, str] = ("A", "B", "C")
"""Motor output ports of the NXT brick."""

_TWO_PI = 2.0 * math.pi
# Joint-limit tolerance, radians: an angle this far outside a limit (rounding in acos/atan2)
# still counts as inside and is clamped, so exact-limit poses round-trip.
_LIMIT_TOL_RAD = 1e-12
# Horizontal distance below which a target is on the yaw axis and its yaw is undefined.
_AXIS_EPS_M = 1e-12
# Digits kept for degrees in to_dict: far below any physical meaning (1e-10 deg), and enough
# that decimal degrees from a file survive the radians round trip exactly.
_DEG_DIGITS = 10
# Stall torque of the NXT motor, N·m, only used for the URDF's effort limit.
_NXT_STALL_TORQUE_NM = 0.5

_TOP_KEYS = (
    "name",
    "description",
    "shoulder_height_m",
    "link_lengths_m",
    "capsule_radii_m",
    "joint_limits_deg",
    "home_deg",
    "gear_ratios",
    "motor_directions",
    "motor_ports",
    "max_speed_deg_s",
)
_OPTIONAL_KEYS = frozenset({"name", "description"})

Vec3 = tuple[float, float, float]


class ArmGeometryError(ValueError):
    """An arm description is invalid; ``field`` names the offending entry (JSON path)."""

    def __init__(self, field_name: str, reason: str) -> None:
        super().__init__(f"{field_name}: {reason}")
        self.field = field_name
        self.reason = reason


def _fail(field_name: str, reason: str) -> ArmGeometryError:
    return ArmGeometryError(field_name, reason)


def _num(value: object, path: str) -> float:
    """A finite real number from JSON (``bool`` is not a number here)."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise _fail(path, f"must be a number, got {type(value).__name__} {value!r}")
    out = float(value)
    if not math.isfinite(out):
        raise _fail(path, f"must be finite, got {value!r}")
    return out


def _table(d: Mapping[str, Any], key: str, names: tuple[str, ...]) -> Mapping[str, Any]:
    """The sub-table ``d[key]`` keyed exactly by ``names``."""
    sub = d[key]
    if not isinstance(sub, Mapping):
        raise _fail(key, f"must be an object keyed by {list(names)}, got {type(sub).__name__}")
    for n in names:
        if n not in sub:
            raise _fail(f"{key}.{n}", "missing")
    for k in sub:
        if k not in names:
            raise _fail(f"{key}.{k}", f"unknown key (expected one of {list(names)})")
    return sub


def _nums3(d: Mapping[str, Any], key: str, names: tuple[str, str, str]) -> Vec3:
    sub = _table(d, key, names)
    a, b, c = (_num(sub[n], f"{key}.{n}") for n in names)
    return (a, b, c)


def _round_deg(rad: float) -> float:
    return round(math.degrees(rad), _DEG_DIGITS)


@dataclass(frozen=True)
class ArmGeometry:
    """Geometry, limits and drive train of the arm, SI units (metres, radians, seconds).

    Per-joint tuples are in :data:`JOINTS` order, per-component tuples in
    :data:`COMPONENTS` order. Construction validates every field and raises
    :class:`ArmGeometryError` naming the entry by its JSON path (values shown in the
    file's units).

    Attributes:
        shoulder_height_m: height of the shoulder axis above the table (base z), on the
            yaw axis, metres, > 0.
        link_lengths_m: (upper_arm, forearm, gripper) lengths, metres, > 0.
        capsule_radii_m: capsule radius of each component, metres, > 0.
        q_min_rad: lower joint limits, radians; yaw within [-2π, 2π], shoulder and elbow
            within [-π, π].
        q_max_rad: upper joint limits, radians, each > the lower one; the yaw range spans
            at most 2π.
        q_home_rad: the home pose, radians, within the limits (the NXT driver resets its
            tacho references there).
        gear_ratios: motor degrees per joint degree, > 0.
        motor_directions: +1 or -1: the sign of motor rotation for positive joint motion.
        motor_ports: NXT output port ("A", "B" or "C") driving each joint, all different.
        max_speed_rad_s: the fastest each joint may be driven, radians per second, > 0.
        name: a short label.
        description: free text.
    """

    shoulder_height_m: float
    link_lengths_m: Vec3
    capsule_radii_m: Vec3
    q_min_rad: Vec3
    q_max_rad: Vec3
    q_home_rad: Vec3
    gear_ratios: Vec3
    motor_directions: tuple[int, int, int]
    motor_ports: tuple[str, str, str]
    max_speed_rad_s: Vec3
    name: str = "arm"
    description: str = ""
    _radii: FloatArray = field(init=False, repr=False, compare=False)
    _packed: FloatArray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        self._validate()
        radii = np.array(self.capsule_radii_m, dtype=np.float64)
        radii.flags.writeable = False
        # Shared read-only array: ArmPose hands it out on every tick without a copy.
        object.__setattr__(self, "_radii", radii)
        packed = np.array(
            [*self.link_lengths_m, self.shoulder_height_m, *self.q_min_rad, *self.q_max_rad],
            dtype=np.float64,
        )
        packed.flags.writeable = False
        object.__setattr__(self, "_packed", packed)

    @property
    def packed(self) -> FloatArray:
        """(10,) read-only: link lengths (3), shoulder height, q_min (3), q_max (3); SI units.

        The form the kinematics kernels take the geometry in.
        """
        return self._packed

    def _validate(self) -> None:
        def finite(path: str, x: float) -> None:
            if not (isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)):
                raise _fail(path, f"must be a finite number, got {x!r}")

        def triple(path: str, t: tuple[Any, ...]) -> None:
            if not isinstance(t, tuple) or len(t) != 3:
                raise _fail(path, f"must be a tuple of 3, got {t!r}")

        finite("shoulder_height_m", self.shoulder_height_m)
        if self.shoulder_height_m <= 0.0:
            raise _fail("shoulder_height_m", f"must be > 0, got {self.shoulder_height_m!r}")
        for attr, key, names in (
            ("link_lengths_m", "link_lengths_m", COMPONENTS),
            ("capsule_radii_m", "capsule_radii_m", COMPONENTS),
            ("gear_ratios", "gear_ratios", JOINTS),
            ("max_speed_rad_s", "max_speed_deg_s", JOINTS),
        ):
            values = getattr(self, attr)
            triple(key, values)
            for n, v in zip(names, values, strict=True):
                finite(f"{key}.{n}", v)
                if v <= 0.0:
                    raise _fail(f"{key}.{n}", f"must be > 0, got {v!r}")
        for attr in ("q_min_rad", "q_max_rad", "q_home_rad"):
            values = getattr(self, attr)
            triple(attr, values)
            for n, v in zip(JOINTS, values, strict=True):
                finite(f"{'home_deg' if attr == 'q_home_rad' else 'joint_limits_deg'}.{n}", v)
        bounds = (2.0 * math.pi, math.pi, math.pi)
        for i, n in enumerate(JOINTS):
            lo, hi = self.q_min_rad[i], self.q_max_rad[i]
            path = f"joint_limits_deg.{n}"
            shown = f"[{math.degrees(lo):g}, {math.degrees(hi):g}] deg"
            if not lo < hi:
                raise _fail(path, f"min must be < max, got {shown}")
            if lo < -bounds[i] - 1e-12 or hi > bounds[i] + 1e-12:
                limit = math.degrees(bounds[i])
                raise _fail(path, f"must lie within [-{limit:g}, {limit:g}] deg, got {shown}")
            home = self.q_home_rad[i]
            if not lo <= home <= hi:
                raise _fail(
                    f"home_deg.{n}",
                    f"{math.degrees(home):g} deg is outside the joint limits {shown}",
                )
        if self.q_max_rad[0] - self.q_min_rad[0] > _TWO_PI + 1e-12:
            raise _fail("joint_limits_deg.yaw", "the range must span at most 360 deg")
        triple("motor_directions", self.motor_directions)
        for n, s in zip(JOINTS, self.motor_directions, strict=True):
            if isinstance(s, bool) or s not in (-1, 1):
                raise _fail(f"motor_directions.{n}", f"must be +1 or -1, got {s!r}")
        triple("motor_ports", self.motor_ports)
        for n, port in zip(JOINTS, self.motor_ports, strict=True):
            if port not in NXT_PORTS:
                raise _fail(f"motor_ports.{n}", f"must be one of {list(NXT_PORTS)}, got {port!r}")
        if len(set(self.motor_ports)) != 3:
            raise _fail("motor_ports", f"each joint needs its own port, got {self.motor_ports!r}")
        if not isinstance(self.name, str):
            raise _fail("name", f"must be a string, got {self.name!r}")
        if not isinstance(self.description, str):
            raise _fail("description", f"must be a string, got {self.description!r}")

    # ------------------------------------------------------------------ construction

    @staticmethod
    def default() -> ArmGeometry:
        """The packaged LEGO NXT arm (``core/data/arm.json``), loaded once."""
        return _default_geometry()

    @staticmethod
    def from_dict(d: Mapping[str, Any]) -> ArmGeometry:
        """Build from the JSON form (metres, degrees, degrees per second).

        Args:
            d: a mapping with the keys of ``core/data/arm.json``; ``name`` and
                ``description`` are optional, every other key is required, and unknown
                keys are rejected. Per-joint tables are keyed by :data:`JOINTS`,
                per-component tables by :data:`COMPONENTS`; ``joint_limits_deg`` maps each
                joint to ``[min, max]``.

        Raises:
            ArmGeometryError: naming the entry (e.g. ``joint_limits_deg.elbow``) and why.
        """
        if not isinstance(d, Mapping):
            raise _fail("<root>", f"must be an object, got {type(d).__name__}")
        for key in _TOP_KEYS:
            if key not in d and key not in _OPTIONAL_KEYS:
                raise _fail(key, "missing")
        for key in d:
            if key not in _TOP_KEYS:
                raise _fail(str(key), f"unknown key (expected one of {list(_TOP_KEYS)})")
        limits = _table(d, "joint_limits_deg", JOINTS)
        lo_deg: list[float] = []
        hi_deg: list[float] = []
        for n in JOINTS:
            pair = limits[n]
            path = f"joint_limits_deg.{n}"
            if isinstance(pair, str | bytes) or not isinstance(pair, list | tuple):
                raise _fail(path, f"must be [min, max], got {pair!r}")
            if len(pair) != 2:
                raise _fail(path, f"must be [min, max] (2 numbers), got {len(pair)} values")
            lo_deg.append(_num(pair[0], f"{path}[0]"))
            hi_deg.append(_num(pair[1], f"{path}[1]"))
        home = _nums3(d, "home_deg", JOINTS)
        dirs_table = _table(d, "motor_directions", JOINTS)
        dirs: list[int] = []
        for n in JOINTS:
            s = dirs_table[n]
            if isinstance(s, bool) or s not in (-1, 1) or not isinstance(s, int | float):
                raise _fail(f"motor_directions.{n}", f"must be +1 or -1, got {s!r}")
            dirs.append(int(s))
        ports_table = _table(d, "motor_ports", JOINTS)
        ports: list[str] = []
        for n in JOINTS:
            port = ports_table[n]
            if not isinstance(port, str):
                raise _fail(f"motor_ports.{n}", f"must be a string, got {port!r}")
            ports.append(port)
        speeds = _nums3(d, "max_speed_deg_s", JOINTS)
        name = d.get("name", "arm")
        description = d.get("description", "")
        if not isinstance(name, str):
            raise _fail("name", f"must be a string, got {name!r}")
        if not isinstance(description, str):
            raise _fail("description", f"must be a string, got {description!r}")
        r = math.radians
        return ArmGeometry(
            shoulder_height_m=_num(d["shoulder_height_m"], "shoulder_height_m"),
            link_lengths_m=_nums3(d, "link_lengths_m", COMPONENTS),
            capsule_radii_m=_nums3(d, "capsule_radii_m", COMPONENTS),
            q_min_rad=(r(lo_deg[0]), r(lo_deg[1]), r(lo_deg[2])),
            q_max_rad=(r(hi_deg[0]), r(hi_deg[1]), r(hi_deg[2])),
            q_home_rad=(r(home[0]), r(home[1]), r(home[2])),
            gear_ratios=_nums3(d, "gear_ratios", JOINTS),
            motor_directions=(dirs[0], dirs[1], dirs[2]),
            motor_ports=(ports[0], ports[1], ports[2]),
            max_speed_rad_s=(r(speeds[0]), r(speeds[1]), r(speeds[2])),
            name=name,
            description=description,
        )

    @staticmethod
    def load(path: str | Path) -> ArmGeometry:
        """Load a JSON arm description from ``path`` (see :meth:`from_dict`).

        Raises:
            OSError: the file cannot be read.
            ArmGeometryError: the file is not JSON or not a valid description; the message
                starts with the path.
        """
        p = Path(path)
        return _from_json_text(p.read_text(encoding="utf-8"), str(p))

    def to_dict(self) -> dict[str, Any]:
        """The JSON form (metres, degrees), inverse of :meth:`from_dict`.

        Degrees are rounded to 10 decimals so that a file's decimal degrees round-trip
        exactly (``from_dict(g.to_dict()) == g`` for any geometry loaded from a file).
        """
        deg = _round_deg
        return {
            "name": self.name,
            "description": self.description,
            "shoulder_height_m": self.shoulder_height_m,
            "link_lengths_m": dict(zip(COMPONENTS, self.link_lengths_m, strict=True)),
            "capsule_radii_m": dict(zip(COMPONENTS, self.capsule_radii_m, strict=True)),
            "joint_limits_deg": {
                n: [deg(lo), deg(hi)]
                for n, lo, hi in zip(JOINTS, self.q_min_rad, self.q_max_rad, strict=True)
            },
            "home_deg": {n: deg(v) for n, v in zip(JOINTS, self.q_home_rad, strict=True)},
            "gear_ratios": dict(zip(JOINTS, self.gear_ratios, strict=True)),
            "motor_directions": dict(zip(JOINTS, self.motor_directions, strict=True)),
            "motor_ports": dict(zip(JOINTS, self.motor_ports, strict=True)),
            "max_speed_deg_s": {
                n: deg(v) for n, v in zip(JOINTS, self.max_speed_rad_s, strict=True)
            },
        }

    # ------------------------------------------------------------------ derived values

    @property
    def components(self) -> tuple[str, str, str]:
        """Component names, :data:`COMPONENTS` (the order of per-component arrays)."""
        return COMPONENTS

    @property
    def q_home(self) -> FloatArray:
        """(3,) home pose, radians (a fresh array)."""
        return np.array(self.q_home_rad, dtype=np.float64)

    @property
    def q_limits_rad(self) -> FloatArray:
        """(2, 3) joint limits, radians: row 0 the minima, row 1 the maxima (a fresh array)."""
        return np.array((self.q_min_rad, self.q_max_rad), dtype=np.float64)

    def reach_m(self) -> tuple[float, float]:
        """(min, max) distance from the shoulder to the tip allowed by the elbow limits, m."""
        return _reach(self)


def _from_json_text(text: str, source: str) -> ArmGeometry:
    try:
        d = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ArmGeometryError(source, f"not valid JSON: {exc}") from None
    try:
        return ArmGeometry.from_dict(d)
    except ArmGeometryError as exc:
        raise ArmGeometryError(f"{source}: {exc.field}", exc.reason) from None


@cache
def _default_geometry() -> ArmGeometry:
    text = resources.files("core.data").joinpath("arm.json").read_text(encoding="utf-8")
    return _from_json_text(text, "core/data/arm.json")


# ---------------------------------------------------------------------- kernels
#
# Forward and inverse kinematics run on every haptic tick, inside the control step's
# compiled kernel (core.step) as well as from Python. They are written once, as plain
# functions of floats and of the packed geometry vector ``g`` (ArmGeometry.packed),
# which numba compiles unchanged (core.jit); run uncompiled they give the same floats.

# Layout of the packed geometry vector.
_G_L1, _G_L2, _G_L3, _G_H = 0, 1, 2, 3
_G_QMIN, _G_QMAX = 4, 7
_G_SIZE = 10

# Why a target was not reachable (bit flags of the inverse kernel's code).
_WHY_BEYOND, _WHY_INSIDE, _WHY_SHOULDER, _WHY_YAW = 1, 2, 4, 8
_WHY_TEXT = (
    (_WHY_BEYOND, "beyond reach"),
    (_WHY_INSIDE, "inside minimum reach"),
    (_WHY_SHOULDER, "joint limit: shoulder"),
    (_WHY_YAW, "joint limit: yaw"),
)


def reason_text(code: int) -> str:
    """The :attr:`IKResult.reason` text for an inverse-kinematics reason code (0: '')."""
    return "; ".join(text for bit, text in _WHY_TEXT if code & bit)


def _tip_dist_py(l1: float, l2: float, elbow: float) -> float:
    """Shoulder-to-tip distance for an elbow angle (l2 includes the gripper)."""
    return math.sqrt(max(l1 * l1 + l2 * l2 + 2.0 * l1 * l2 * math.cos(elbow), 0.0))


def _reach_k_py(g: FloatArray) -> tuple[float, float]:
    """(nearest, farthest) shoulder-to-tip distance allowed by the elbow limits, metres."""
    l1 = g[_G_L1]
    l2 = g[_G_L2] + g[_G_L3]
    lo, hi = g[_G_QMIN + 2], g[_G_QMAX + 2]
    # The distance falls monotonically with |elbow| on [0, π]: extremes at the ends, or 0.
    d_far = l1 + l2 if lo <= 0.0 <= hi else max(_tip_dist(l1, l2, lo), _tip_dist(l1, l2, hi))
    d_near = min(_tip_dist(l1, l2, lo), _tip_dist(l1, l2, hi))
    return d_near, d_far


def _reach(geom: ArmGeometry) -> tuple[float, float]:
    return _reach_k(geom.packed)


def _chain_k_py(g: FloatArray, yaw: float, sh: float, el: float, out: FloatArray, at: int) -> None:
    """Shoulder, elbow, wrist and tip in base, written to ``out[at:at + 12]``, metres.

    The one place forward kinematics is computed, so that :func:`forward`,
    :func:`inverse` and the control step agree to the last bit.
    """
    l1, l2, l3, h = g[_G_L1], g[_G_L2], g[_G_L3], g[_G_H]
    cy, sy = math.cos(yaw), math.sin(yaw)
    c1, s1 = math.cos(sh), math.sin(sh)
    c12, s12 = math.cos(sh + el), math.sin(sh + el)
    # Work in the arm's vertical plane (rho = horizontal distance along the yaw heading).
    r_elbow, z_elbow = l1 * c1, h + l1 * s1
    r_wrist, z_wrist = r_elbow + l2 * c12, z_elbow + l2 * s12
    r_tip, z_tip = r_wrist + l3 * c12, z_wrist + l3 * s12
    out[at + 0] = 0.0
    out[at + 1] = 0.0
    out[at + 2] = h
    out[at + 3] = r_elbow * cy
    out[at + 4] = r_elbow * sy
    out[at + 5] = z_elbow
    out[at + 6] = r_wrist * cy
    out[at + 7] = r_wrist * sy
    out[at + 8] = z_wrist
    out[at + 9] = r_tip * cy
    out[at + 10] = r_tip * sy
    out[at + 11] = z_tip


def _pose_k_py(g: FloatArray, yaw: float, sh: float, el: float, out: FloatArray, at: int) -> None:
    """A whole pose into ``out[at:at + 33]``: joints (12), segment end points (18), q (3).

    Segment ``c`` runs from joint point ``c`` to joint point ``c + 1``.
    """
    _chain_k(g, yaw, sh, el, out, at)
    for c in range(3):
        for j in range(6):
            out[at + 12 + 6 * c + j] = out[at + 3 * c + j]
    out[at + 30] = yaw
    out[at + 31] = sh
    out[at + 32] = el


def _wrap_pi_py(a: float) -> float:
    """Angle wrapped into [-π, π)."""
    return (a + math.pi) % _TWO_PI - math.pi


def _in_range_py(a: float, lo: float, hi: float) -> tuple[bool, float]:
    """``a`` shifted by a multiple of 2π into [lo, hi] (tolerance included, then clamped).

    Returns:
        (found, the representative nearest the middle of the range).
    """
    mid = 0.5 * (lo + hi)
    a = mid + _wrap_pi(a - mid)
    for i in range(3):
        cand = a if i == 0 else (a - _TWO_PI if i == 1 else a + _TWO_PI)
        if lo - _LIMIT_TOL_RAD <= cand <= hi + _LIMIT_TOL_RAD:
            return True, min(max(cand, lo), hi)
    return False, 0.0


def _yaw_toward_py(
    g: FloatArray, heading: float, has_hint: bool, hint: float
) -> tuple[float, bool]:
    """The allowed yaw pointing the arm's plane at ``heading``, or the nearest limit.

    Returns:
        (yaw, clamped): clamped is True when no allowed yaw points at ``heading``.
    """
    lo, hi = g[_G_QMIN], g[_G_QMAX]
    first = lo + (heading - lo) % _TWO_PI
    if first <= hi + _LIMIT_TOL_RAD:
        # Several representatives exist only when the range spans 2π: follow the hint.
        best = min(first, hi)
        if has_hint and first + _TWO_PI <= hi and abs(first + _TWO_PI - hint) < abs(best - hint):
            best = first + _TWO_PI
        return best, False
    # Outside the range: the nearest limit in circular distance.
    to_hi = first - hi
    to_lo = lo + _TWO_PI - first
    return (hi if to_hi <= to_lo else lo), True


def _nearest_on_arc_py(
    cx: float,
    cz: float,
    radius: float,
    base: float,
    lo: float,
    hi: float,
    tr: float,
    tz: float,
) -> tuple[float, float]:
    """Nearest point to (tr, tz) on the arc ``c + radius·(cos, sin)(base + t)``, t in [lo, hi].

    Returns:
        (t, squared distance).
    """
    alpha = math.atan2(tz - cz, tr - cx)
    t = lo + (alpha - base - lo) % _TWO_PI
    best_t, best_d2 = lo, math.inf
    # Candidates in order: the unconstrained nearest angle (when on the arc), then the ends.
    for i in range(3):
        if i == 0 and t > hi:
            continue
        c = t if i == 0 else (lo if i == 1 else hi)
        dr = cx + radius * math.cos(base + c) - tr
        dz = cz + radius * math.sin(base + c) - tz
        d2 = dr * dr + dz * dz
        if d2 < best_d2:
            best_t, best_d2 = c, d2
    return best_t, best_d2


def _planar_solve_py(
    g: FloatArray, rho: float, zs: float, elbow_up: bool
) -> tuple[bool, float, float]:
    """Exact (shoulder, elbow) reaching (rho, zs) in the arm plane within limits.

    ``rho`` is the signed horizontal coordinate along the yaw heading, ``zs`` the height
    above the shoulder, metres.

    Returns:
        (found, shoulder, elbow).
    """
    l1 = g[_G_L1]
    l2 = g[_G_L2] + g[_G_L3]
    c3 = (rho * rho + zs * zs - l1 * l1 - l2 * l2) / (2.0 * l1 * l2)
    if not -1.0 - 1e-12 <= c3 <= 1.0 + 1e-12:
        return False, 0.0, 0.0
    bend = math.acos(min(max(c3, -1.0), 1.0))
    s_lo, s_hi = g[_G_QMIN + 1], g[_G_QMAX + 1]
    e_lo, e_hi = g[_G_QMIN + 2], g[_G_QMAX + 2]
    aim = math.atan2(zs, rho)
    first = -1.0 if elbow_up else 1.0
    for i in range(2):
        el = (first if i == 0 else -first) * bend
        if not e_lo - _LIMIT_TOL_RAD <= el <= e_hi + _LIMIT_TOL_RAD:
            continue
        el = min(max(el, e_lo), e_hi)
        ok, sh = _in_range(aim - math.atan2(l2 * math.sin(el), l1 + l2 * math.cos(el)), s_lo, s_hi)
        if ok:
            return True, sh, el
    return False, 0.0, 0.0


def _planar_project_py(g: FloatArray, rho: float, zs: float) -> tuple[float, float, float]:
    """Nearest point of the planar reachable set to (rho, zs): (shoulder, elbow, dist²).

    The set is the image of the joint-limit rectangle; its boundary lies on the images of
    the rectangle's edges (circular arcs) and of the straight-elbow singularity, so the
    nearest of those arcs' nearest points is the exact projection.
    """
    l1 = g[_G_L1]
    l2 = g[_G_L2] + g[_G_L3]
    s_lo, s_hi = g[_G_QMIN + 1], g[_G_QMAX + 1]
    e_lo, e_hi = g[_G_QMIN + 2], g[_G_QMAX + 2]
    b_sh, b_el, b_d2 = s_lo, e_lo, math.inf
    straight = e_lo < 0.0 < e_hi
    for i in range(3):
        if i == 2 and not straight:
            continue
        el = e_lo if i == 0 else (e_hi if i == 1 else 0.0)
        # Fixed elbow: the tip circles the shoulder at radius |l1 + l2·e^{i·el}|.
        radius = _tip_dist(l1, l2, el)
        offset = math.atan2(l2 * math.sin(el), l1 + l2 * math.cos(el))
        sh, d2 = _nearest_on_arc(0.0, 0.0, radius, offset, s_lo, s_hi, rho, zs)
        if d2 < b_d2:
            b_sh, b_el, b_d2 = sh, el, d2
    for i in range(2):
        sh = s_lo if i == 0 else s_hi
        # Fixed shoulder: the tip circles the elbow at radius l2.
        el, d2 = _nearest_on_arc(l1 * math.cos(sh), l1 * math.sin(sh), l2, sh, e_lo, e_hi, rho, zs)
        if d2 < b_d2:
            b_sh, b_el, b_d2 = sh, el, d2
    return b_sh, b_el, b_d2


def _inverse_k_py(
    g: FloatArray,
    x: float,
    y: float,
    z: float,
    has_hint: bool,
    hint: float,
    elbow_up: bool,
    out: FloatArray,
    at: int,
) -> int:
    """:func:`inverse`'s solution into ``out[at:at + 7]``: q (3), reached tip (3), error (m).

    Returns:
        0 when reachable, else the reason code (bit flags ``_WHY_*``).
    """
    horiz = np.hypot(x, y)
    zs = z - g[_G_H]
    if horiz <= _AXIS_EPS_M:
        # On the yaw axis every yaw reaches the target: keep the hint's (or 0), within limits.
        heading = min(max(hint if has_hint else 0.0, g[_G_QMIN]), g[_G_QMAX])
    else:
        heading = math.atan2(y, x)

    # Two planes can hold the target: facing it (rho > 0) or facing away (rho < 0, reached
    # with the shoulder past vertical). Solve each at its nearest allowed yaw.
    found = False
    best_key = math.inf
    q0 = q1 = q2 = 0.0
    have_fallback = False
    f_yaw = f_sh = f_el = f_err2 = 0.0
    f_clamped = False
    for i in range(2):
        flip = 0.0 if i == 0 else math.pi
        yaw, clamped = _yaw_toward(g, heading + flip, has_hint, hint)
        delta = heading - yaw
        rho = horiz * math.cos(delta)
        off_plane = horiz * math.sin(delta)
        ok, sh, el = _planar_solve(g, rho, zs, elbow_up)
        if ok and not clamped:
            key = abs(_wrap_pi(yaw - hint)) if has_hint else 0.0
            if not found or key < best_key - 1e-12:
                found, best_key = True, key
                q0, q1, q2 = yaw, sh, el
            if best_key < 0.5 * math.pi:
                # The other plane's yaw is about π away: it cannot be nearer the hint.
                break
            continue
        if not found:
            # The in-plane target may lie inside the plane's reachable set (only the yaw
            # was clamped); otherwise its nearest point is on the set's boundary.
            d2 = 0.0
            if not ok:
                sh, el, d2 = _planar_project(g, rho, zs)
            err2 = d2 + off_plane * off_plane
            if not have_fallback or err2 < f_err2:
                have_fallback = True
                f_yaw, f_sh, f_el, f_err2, f_clamped = yaw, sh, el, err2, clamped

    code = 0
    if not found:
        # Every candidate plane either solved or was projected: the fallback exists.
        q0, q1, q2 = f_yaw, f_sh, f_el
        d_near, d_far = _reach_k(g)
        dist = np.hypot(horiz, zs)
        if dist > d_far:
            code |= _WHY_BEYOND
        elif dist < d_near:
            code |= _WHY_INSIDE
        elif not f_clamped:
            code |= _WHY_SHOULDER
        if f_clamped:
            code |= _WHY_YAW
        if code == 0:
            code = _WHY_SHOULDER
    out[at + 0] = q0
    out[at + 1] = q1
    out[at + 2] = q2
    # The reached tip by forward kinematics, through the same chain.
    chain = np.empty(12)
    _chain_k(g, q0, q1, q2, chain, 0)
    out[at + 3] = chain[9]
    out[at + 4] = chain[10]
    out[at + 5] = chain[11]
    dx, dy, dz = chain[9] - x, chain[10] - y, chain[11] - z
    out[at + 6] = math.sqrt(dx * dx + dy * dy + dz * dz)
    return code


# The compiled kernels (numba compiles each on its first call; core.jit caches them on
# disk). Kernels call one another through these names.
_tip_dist = compile_kernel(_tip_dist_py)
_reach_k = compile_kernel(_reach_k_py)
_chain_k = compile_kernel(_chain_k_py)
_pose_k = compile_kernel(_pose_k_py)
_wrap_pi = compile_kernel(_wrap_pi_py)
_in_range = compile_kernel(_in_range_py)
_yaw_toward = compile_kernel(_yaw_toward_py)
_nearest_on_arc = compile_kernel(_nearest_on_arc_py)
_planar_solve = compile_kernel(_planar_solve_py)
_planar_project = compile_kernel(_planar_project_py)
_inverse_k = compile_kernel(_inverse_k_py)


# ---------------------------------------------------------------------- records


@dataclass(frozen=True)
class ArmPose:
    """The arm's pose for one joint vector, base frame, metres. Arrays are read-only.

    Attributes:
        q_rad: (3,) joint angles (yaw, shoulder, elbow), radians.
        joints_in_base: (4, 3) shoulder, elbow, wrist and tip positions.
        segments_in_base: (3, 2, 3) capsule end points per component, in
            :data:`COMPONENTS` order: shoulder→elbow, elbow→wrist, wrist→tip.
        radii_m: (3,) capsule radius per component, metres.
        tip_in_base: (3,) end-effector point (the gripper's far end).
    """

    q_rad: FloatArray
    joints_in_base: FloatArray
    segments_in_base: FloatArray
    radii_m: FloatArray
    tip_in_base: FloatArray


@dataclass(frozen=True)
class IKResult:
    """Outcome of :func:`inverse`. Arrays are read-only.

    Attributes:
        q_rad: (3,) joint angles, radians, always within the joint limits.
        reachable: True when the target is reached (within rounding) inside the limits.
        p_reached_in_base: (3,) the tip position of ``q_rad`` by :func:`forward`, metres:
            the target when reachable, else the nearest reachable point.
        error_m: distance from the target to ``p_reached_in_base``, metres.
        reason: '' when reachable, else why not, e.g. ``"beyond reach"``,
            ``"inside minimum reach"``, ``"joint limit: shoulder"``, ``"joint limit: yaw"``
            (several joined by ``"; "``).
    """

    q_rad: FloatArray
    reachable: bool
    p_reached_in_base: FloatArray
    error_m: float
    reason: str


def _as3(x: ArrayLike, name: str) -> tuple[float, float, float]:
    a = np.asarray(x, dtype=np.float64)
    if a.shape != (3,):
        raise ValueError(f"{name}: expected shape (3,), got {a.shape}")
    u, v, w = a.tolist()
    return (u, v, w)


# ---------------------------------------------------------------------- forward


def forward(geom: ArmGeometry, q_rad: ArrayLike) -> ArmPose:
    """Forward kinematics: joint angles to the pose of every component.

    Joint limits are not checked here (a measured pose may sit slightly outside them);
    use :func:`joint_limits_ok`.

    Args:
        geom: the arm.
        q_rad: (3,) joint angles (yaw, shoulder, elbow), radians.

    Returns:
        The :class:`ArmPose`, base frame, metres.

    Raises:
        ValueError: ``q_rad`` is not of shape (3,).
    """
    yaw, sh, el = _as3(q_rad, "q_rad")
    # One allocation for everything (this runs every tick): joints (12), segment end
    # points (18), q (3); the record's arrays are views of it.
    buf = np.empty(33)
    _pose_k(geom.packed, yaw, sh, el, buf, 0)
    return pose_from_buffer(geom, buf)


def pose_from_buffer(geom: ArmGeometry, buf: FloatArray) -> ArmPose:
    """The :class:`ArmPose` viewing a (33,) buffer laid out by the pose kernel (made read-only)."""
    buf.flags.writeable = False
    return ArmPose(
        q_rad=buf[30:],
        joints_in_base=buf[:12].reshape(4, 3),
        segments_in_base=buf[12:30].reshape(3, 2, 3),
        radii_m=geom._radii,
        tip_in_base=buf[9:12],
    )


# ---------------------------------------------------------------------- limits


def joint_limits_ok(geom: ArmGeometry, q_rad: ArrayLike, tol_rad: float = 0.0) -> bool:
    """True when every joint angle lies within its limits (widened by ``tol_rad``).

    Args:
        geom: the arm.
        q_rad: (3,) joint angles, radians.
        tol_rad: allowed excess beyond each limit, radians, >= 0.
    """
    q = _as3(q_rad, "q_rad")
    return all(
        lo - tol_rad <= v <= hi + tol_rad
        for v, lo, hi in zip(q, geom.q_min_rad, geom.q_max_rad, strict=True)
    )


def clamp_to_limits(geom: ArmGeometry, q_rad: ArrayLike) -> FloatArray:
    """(3,) joint angles clamped into the joint limits, radians (a new array)."""
    q = _as3(q_rad, "q_rad")
    return np.array(
        [min(max(v, lo), hi) for v, lo, hi in zip(q, geom.q_min_rad, geom.q_max_rad, strict=True)],
        dtype=np.float64,
    )


# ---------------------------------------------------------------------- inverse


def inverse(
    geom: ArmGeometry,
    p_in_base: ArrayLike,
    elbow_up: bool = True,
    q_hint_rad: ArrayLike | None = None,
) -> IKResult:
    """Inverse kinematics in closed form, projecting unreachable targets onto the workspace.

    Yaw points the arm's vertical plane at the target; the shoulder and elbow then solve
    a two-link planar problem (upper arm, forearm + gripper) by the law of cosines. The
    arm may also reach "over the top" (yaw turned by π, shoulder above 90 deg) when the
    shoulder limits allow; without a hint the forward plane is preferred, with a hint the
    solution whose yaw is nearest the hint's.

    When the target cannot be reached within the joint limits, the result is the exact
    nearest reachable point (Euclidean, base frame): the nearest point over the two
    candidate yaw planes (at the nearest allowed yaws) of each plane's reachable set, whose
    boundary arcs are searched in closed form.

    Args:
        geom: the arm.
        p_in_base: (3,) target tip position, base frame, metres, finite.
        elbow_up: prefer the branch with ``elbow <= 0`` (forearm bent down from the upper
            arm: the elbow above the shoulder-tip line for a forward reach). The other
            branch is used when only it is within the limits.
        q_hint_rad: (3,) current joint angles, radians, or None. Its yaw is kept for a
            target on the yaw axis (else yaw 0 within limits) and picks between
            equivalent yaws.

    Returns:
        The :class:`IKResult`; ``q_rad`` is always within the limits and
        ``p_reached_in_base`` is its tip by forward kinematics.

    Raises:
        ValueError: a shape is not (3,) or the target is not finite.
    """
    x, y, z = _as3(p_in_base, "p_in_base")
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
        raise ValueError(f"p_in_base: must be finite, got {(x, y, z)}")
    hint = 0.0
    if q_hint_rad is not None:
        hint = _as3(q_hint_rad, "q_hint_rad")[0]
        if not math.isfinite(hint):
            raise ValueError(f"q_hint_rad: yaw must be finite, got {hint}")
    buf = np.empty(7)
    code = int(_inverse_k(geom.packed, x, y, z, q_hint_rad is not None, hint, elbow_up, buf, 0))
    return ik_from_buffer(buf, code)


def ik_from_buffer(buf: FloatArray, code: int) -> IKResult:
    """The :class:`IKResult` viewing a (7,) buffer laid out by the inverse kernel.

    ``buf`` holds q (3), the reached tip (3) and the error (m); it is made read-only.
    ``code`` is the kernel's reason code (0: reachable).
    """
    buf.flags.writeable = False
    return IKResult(
        q_rad=buf[:3],
        reachable=code == 0,
        p_reached_in_base=buf[3:6],
        error_m=float(buf[6]),
        reason=reason_text(code),
    )


# ---------------------------------------------------------------------- drive train


def motor_deg_from_q(geom: ArmGeometry, q_rad: ArrayLike) -> FloatArray:
    """(3,) NXT motor angles (tacho degrees) for joint angles, zero at the home pose.

    ``motor = direction · gear_ratio · degrees(q - q_home)``.
    """
    q = _as3(q_rad, "q_rad")
    return np.array(
        [
            s * g * math.degrees(v - h)
            for v, h, g, s in zip(
                q, geom.q_home_rad, geom.gear_ratios, geom.motor_directions, strict=True
            )
        ],
        dtype=np.float64,
    )


def q_from_motor_deg(geom: ArmGeometry, motor_deg: ArrayLike) -> FloatArray:
    """(3,) joint angles, radians, from NXT motor angles (tacho degrees, zero at home)."""
    m = _as3(motor_deg, "motor_deg")
    return np.array(
        [
            h + math.radians(v / (s * g))
            for v, h, g, s in zip(
                m, geom.q_home_rad, geom.gear_ratios, geom.motor_directions, strict=True
            )
        ],
        dtype=np.float64,
    )


# ---------------------------------------------------------------------- URDF


def _f(x: float) -> str:
    # repr is the shortest text that parses back to the same float.
    return repr(float(x))


def to_urdf(geom: ArmGeometry) -> str:
    """A URDF of the arm for the 3D view, consistent with :func:`forward`.

    Links ``base``, ``turret``, ``upper_arm``, ``forearm``, ``gripper`` and a visual-less
    ``tip`` frame at the end-effector point. Revolute joints ``yaw`` (about z),
    ``shoulder`` and ``elbow`` (about -y, so a positive angle raises the arm, as in
    :func:`forward`) carry the same zeros and limits; ``wrist`` and ``tip_joint`` are
    fixed. Each link frame has x along the link, so link ``k``'s frame origin is the
    joint point ``k`` of :attr:`ArmPose.joints_in_base`. Visuals are cylinders with the
    capsule radii plus spheres at the joints.

    Returns:
        The URDF document as text (UTF-8, ends with a newline).
    """
    l1, l2, l3 = geom.link_lengths_m
    r1, r2, r3 = geom.capsule_radii_m
    h = geom.shoulder_height_m
    half_pi = _f(math.pi / 2.0)

    def link_along_x(name: str, length: float, radius: float, rgba: str) -> str:
        return f"""  <link name="{name}">
    <visual>
      <origin xyz="{_f(length / 2.0)} 0 0" rpy="0 {half_pi} 0"/>
      <geometry><cylinder radius="{_f(radius)}" length="{_f(length)}"/></geometry>
      <material name="{name}_material"><color rgba="{rgba}"/></material>
    </visual>
    <visual>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><sphere radius="{_f(radius)}"/></geometry>
      <material name="{name}_material"><color rgba="{rgba}"/></material>
    </visual>
  </link>
"""

    def revolute(i: int, parent: str, child: str, xyz: str, axis: str) -> str:
        effort = _NXT_STALL_TORQUE_NM * geom.gear_ratios[i]
        return f"""  <joint name="{JOINTS[i]}" type="revolute">
    <parent link="{parent}"/>
    <child link="{child}"/>
    <origin xyz="{xyz}" rpy="0 0 0"/>
    <axis xyz="{axis}"/>
    <limit lower="{_f(geom.q_min_rad[i])}" upper="{_f(geom.q_max_rad[i])}" \
effort="{_f(effort)}" velocity="{_f(geom.max_speed_rad_s[i])}"/>
  </joint>
"""

    def fixed(name: str, parent: str, child: str, xyz: str) -> str:
        return f"""  <joint name="{name}" type="fixed">
    <parent link="{parent}"/>
    <child link="{child}"/>
    <origin xyz="{xyz}" rpy="0 0 0"/>
  </joint>
"""

    turret_radius = max(r1, 0.03)
    return (
        '<?xml version="1.0" encoding="utf-8"?>\n'
        "<!-- Generated by scripts/make_urdf.py from core/data/arm.json: edit that file and\n"
        "     regenerate. Joint zeros, axes and limits match core.kinematics.forward. -->\n"
        f'<robot name="{geom.name}">\n'
        f"""  <link name="base">
    <visual>
      <origin xyz="0 0 0.004" rpy="0 0 0"/>
      <geometry><box size="0.16 0.16 0.008"/></geometry>
      <material name="base_material"><color rgba="0.35 0.35 0.38 1"/></material>
    </visual>
  </link>
  <link name="turret">
    <visual>
      <origin xyz="0 0 {_f(h / 2.0)}" rpy="0 0 0"/>
      <geometry><cylinder radius="{_f(turret_radius)}" length="{_f(h)}"/></geometry>
      <material name="turret_material"><color rgba="0.85 0.85 0.85 1"/></material>
    </visual>
  </link>
"""
        + link_along_x("upper_arm", l1, r1, "0.95 0.75 0.1 1")
        + link_along_x("forearm", l2, r2, "0.9 0.2 0.15 1")
        + link_along_x("gripper", l3, r3, "0.2 0.2 0.2 1")
        + '  <link name="tip"/>\n'
        + revolute(0, "base", "turret", "0 0 0", "0 0 1")
        + revolute(1, "turret", "upper_arm", f"0 0 {_f(h)}", "0 -1 0")
        + revolute(2, "upper_arm", "forearm", f"{_f(l1)} 0 0", "0 -1 0")
        + fixed("wrist", "forearm", "gripper", f"{_f(l2)} 0 0")
        + fixed("tip_joint", "gripper", "tip", f"{_f(l3)} 0 0")
        + "</robot>\n"
    )

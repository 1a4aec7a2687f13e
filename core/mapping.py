"""The map between the haptic device's workspace and the arm's base frame.

``p_in_base = base_centre_m + scale * device2base @ (p_in_device - device_centre_m)``.

The default device frame is libnifalcon's (x right, y up, z towards the
operator); the default base frame has z up and x pointing away from the
operator, who stands behind the arm. So device x (right) is base -y, device y
(up) is base z, and device z (towards the operator) is base -x.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

FALCON_TO_BASE = np.array([[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


class MappingError(ValueError):
    """A device mapping description is invalid; the message names the field."""


def _vec3(d: Mapping[str, Any], key: str) -> FloatArray:
    try:
        v = np.asarray(d[key], dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise MappingError(f"{key}: must be 3 numbers ({exc})") from None
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise MappingError(f"{key}: must be 3 finite numbers (got {d[key]!r})")
    return v


@dataclass(frozen=True)
class DeviceMapping:
    """Position and force map between device and base frames.

    Attributes:
        device_centre_m: (3,) the device-frame point that maps to ``base_centre_m``.
        base_centre_m: (3,) base-frame point at the centre of the mapped workspace.
        scale: base metres per device metre (> 0).
        device2base: (3, 3) rotation to the base frame from the device frame.
    """

    device_centre_m: FloatArray = field(default_factory=lambda: np.array([0.0, 0.0, 0.125]))
    base_centre_m: FloatArray = field(default_factory=lambda: np.array([0.20, 0.0, 0.10]))
    scale: float = 3.0
    device2base: FloatArray = field(default_factory=lambda: FALCON_TO_BASE.copy())

    def to_base(self, p_in_device: FloatArray) -> FloatArray:
        """Device position(s) (..., 3) to base-frame position(s), metres."""
        d = np.asarray(p_in_device, dtype=np.float64) - self.device_centre_m
        return np.asarray(self.base_centre_m + self.scale * (d @ self.device2base.T))

    def to_device(self, p_in_base: FloatArray) -> FloatArray:
        """Base-frame position(s) (..., 3) to device position(s), metres."""
        d = (np.asarray(p_in_base, dtype=np.float64) - self.base_centre_m) / self.scale
        return np.asarray(self.device_centre_m + d @ self.device2base)

    def vector_to_device(self, v_in_base: FloatArray) -> FloatArray:
        """Rotate a free vector (a force) from the base frame to the device frame."""
        return np.asarray(np.asarray(v_in_base, dtype=np.float64) @ self.device2base)

    @staticmethod
    def from_dict(d: Mapping[str, Any]) -> DeviceMapping:
        """Build from ``{"device_centre_m", "base_centre_m", "scale", "device2base"}``."""
        known = {"device_centre_m", "base_centre_m", "scale", "device2base"}
        unknown = set(d) - known
        if unknown:
            raise MappingError(f"{sorted(unknown)[0]}: unknown key (expected {sorted(known)})")
        m = DeviceMapping()
        dev = _vec3(d, "device_centre_m") if "device_centre_m" in d else m.device_centre_m
        base = _vec3(d, "base_centre_m") if "base_centre_m" in d else m.base_centre_m
        scale = d.get("scale", m.scale)
        if isinstance(scale, bool) or not isinstance(scale, int | float):
            raise MappingError(f"scale: must be a number (got {scale!r})")
        if not np.isfinite(scale) or scale <= 0:
            raise MappingError(f"scale: must be finite and > 0 (got {scale!r})")
        rot = m.device2base
        if "device2base" in d:
            try:
                rot = np.asarray(d["device2base"], dtype=np.float64)
            except (TypeError, ValueError):
                raise MappingError("device2base: must be a 3x3 matrix of numbers") from None
            if rot.shape != (3, 3) or not np.all(np.isfinite(rot)):
                raise MappingError("device2base: must be a 3x3 matrix of finite numbers")
            if not np.allclose(rot @ rot.T, np.eye(3), atol=1e-6) or np.linalg.det(rot) < 0:
                raise MappingError("device2base: must be a proper rotation (orthonormal, det +1)")
        return DeviceMapping(dev, base, float(scale), rot)

    def to_dict(self) -> dict[str, Any]:
        return {
            "device_centre_m": self.device_centre_m.tolist(),
            "base_centre_m": self.base_centre_m.tolist(),
            "scale": self.scale,
            "device2base": self.device2base.tolist(),
        }

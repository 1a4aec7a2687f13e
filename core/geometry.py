"""Scene geometry on python-fcl: obstacles, component capsules, nearest points.

(Being written; the ``Proximity`` record below is the contract with ``core.forces``.)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


@dataclass(frozen=True)
class Proximity:
    """Nearby (component, obstacle) pairs from one query; P pairs, base frame, metres.

    Attributes:
        component: (P,) index of the component in the arm's component order.
        obstacle: (P,) index of the obstacle in the scene's obstacle order.
        p_component: (P, 3) nearest point on the component.
        p_obstacle: (P, 3) nearest point on the obstacle.
        signed_distance_m: (P,) distance between the shapes, negative when they penetrate.
        separation: (P, 3) ``p_component - p_obstacle``.
        normal: (P, 3) unit vector from the obstacle towards the component, also on
            contact or penetration (then the contact normal, into the component's side).
    """

    component: IntArray
    obstacle: IntArray
    p_component: FloatArray
    p_obstacle: FloatArray
    signed_distance_m: FloatArray
    separation: FloatArray
    normal: FloatArray

    @staticmethod
    def empty() -> Proximity:
        z3 = np.zeros((0, 3), dtype=np.float64)
        zi = np.zeros(0, dtype=np.int64)
        return Proximity(zi, zi.copy(), z3, z3.copy(), np.zeros(0), z3.copy(), z3.copy())

    def __len__(self) -> int:
        return int(self.component.shape[0])

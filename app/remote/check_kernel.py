"""The robot site's target check (:meth:`PoseCheck.limit`) as one compiled call.

The operator's model of the arm runs the check on every target it sends, inside the
1 kHz tick, and near an obstacle each check is up to eight clearances (the new pose,
the old one, six halvings of the step between them). In Python each clearance is a
trip through the pose kernel and the world's compiled pass with their wrappers around
it; here the whole check is one call into the same two kernels
(:func:`core.kinematics.kernel._pose_k`, :func:`core.geometry.compound.near_objects`),
with the bisection between them. It performs the same float operations in the same
order as the Python path (numba with fastmath off), so it returns the same pose to
the bit; tests/app/test_remote_fast_paths.py checks that on random steps.

Only for worlds whose obstacles are all primitives (``CollisionWorld.compiled``) and
finite joint angles; :class:`~app.remote.robot_site.PoseCheck` takes the Python path
otherwise (which validates and raises on NaN, as before).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from core.geometry.compound import near_objects
from core.geometry.distance import HIT
from core.jit import compile_kernel
from core.kinematics.kernel import POSE_OUT, _pose_k

_SEG = POSE_OUT.segments
_DIST = HIT.distance


def _clearance_py(
    g: Any, q0: float, q1: float, q2: float, pose: Any, radii: Any, reach_m: float,
    reach: Any, table: Any, row_object: Any, blend_m: float, cover_m: float, hits: Any,
    rows_scratch: Any, group_scratch: Any, float_scratch: Any, counts: Any,
) -> float:  # fmt: skip
    """The arm's smallest signed distance to an obstacle at (q0, q1, q2) (inf: none near)."""
    _pose_k(g, q0, q1, q2, pose, 0)
    segs = pose[_SEG : _SEG + 18].reshape((3, 2, 3))
    reach.fill(reach_m)
    counts[1] = 0
    n = near_objects(
        segs, radii, reach, 7, table, row_object, blend_m, cover_m, hits, rows_scratch,
        group_scratch, float_scratch, counts,
    )  # fmt: skip
    best = math.inf
    for i in range(n):
        d = hits[i, _DIST]
        if d < best:
            best = d
    return best


def _limit_py(
    g: Any, q_from: Any, q_to: Any, margin_m: float, halvings: int, out: Any, pose: Any,
    radii: Any, reach_m: float, reach: Any, table: Any, row_object: Any, blend_m: float,
    cover_m: float, hits: Any, rows_scratch: Any, group_scratch: Any, float_scratch: Any,
    counts: Any,
) -> int:  # fmt: skip
    """:meth:`PoseCheck.limit` into ``out`` (3,): 0 the whole step (``out`` = ``q_to``),
    1 cut short (``out`` the part kept), 2 refused at the start (``out`` = ``q_from``)."""
    c_to = _clearance(
        g, q_to[0], q_to[1], q_to[2], pose, radii, reach_m, reach, table, row_object,
        blend_m, cover_m, hits, rows_scratch, group_scratch, float_scratch, counts,
    )  # fmt: skip
    if c_to >= margin_m:
        out[:] = q_to
        return 0
    c_from = _clearance(
        g, q_from[0], q_from[1], q_from[2], pose, radii, reach_m, reach, table, row_object,
        blend_m, cover_m, hits, rows_scratch, group_scratch, float_scratch, counts,
    )  # fmt: skip
    if c_from < margin_m:  # already inside: only away from the obstacle
        if c_to >= c_from:
            out[:] = q_to
            return 0
        out[:] = q_from
        return 2
    d0, d1, d2 = q_to[0] - q_from[0], q_to[1] - q_from[1], q_to[2] - q_from[2]
    lo, hi = 0.0, 1.0
    for _ in range(halvings):
        mid = 0.5 * (lo + hi)
        c = _clearance(
            g, q_from[0] + mid * d0, q_from[1] + mid * d1, q_from[2] + mid * d2, pose,
            radii, reach_m, reach, table, row_object, blend_m, cover_m, hits, rows_scratch,
            group_scratch, float_scratch, counts,
        )  # fmt: skip
        if c >= margin_m:
            lo = mid
        else:
            hi = mid
    out[0] = q_from[0] + lo * d0
    out[1] = q_from[1] + lo * d1
    out[2] = q_from[2] + lo * d2
    return 1


_clearance = compile_kernel(_clearance_py)
limit_kernel = compile_kernel(_limit_py)


class CompiledCheck:
    """The buffers one :class:`PoseCheck` hands the kernels (its world's, and a pose buffer).

    The world's buffers are taken again whenever the world has replaced them (a query
    for more components than it had room for grows them).
    """

    def __init__(self, geom: Any, world: Any, reach_m: float) -> None:
        self.world = world
        world._room_for(3)
        self._take_buffers()
        self.g = geom.packed
        self.radii = np.ascontiguousarray(geom._radii, dtype=np.float64)
        self.reach_m = float(reach_m)
        self.pose = np.empty(POSE_OUT.size)
        self.out = np.empty(3)

    def _take_buffers(self) -> None:
        (
            self.reach, self.table, self.row_object, self.blend_m, self.cover_m, self.hits,
            self.rows_scratch, self.group_scratch, self.float_scratch, self.counts,
        ) = self.world.kernel_buffers()  # fmt: skip

    def clearance(self, q: Any) -> float:
        """The clearance at (3,) finite float64 joint angles ``q`` (inf: no obstacle near)."""
        if self.hits is not self.world.hits:
            self._take_buffers()
        return float(
            _clearance(
                self.g, q[0], q[1], q[2], self.pose, self.radii, self.reach_m, self.reach,
                self.table, self.row_object, self.blend_m, self.cover_m, self.hits,
                self.rows_scratch, self.group_scratch, self.float_scratch, self.counts,
            )
        )  # fmt: skip

    def limit(self, q_from: Any, q_to: Any, margin_m: float, halvings: int) -> int:
        """Run the kernel on (3,) finite float64 arrays; the result lands in :attr:`out`."""
        if self.hits is not self.world.hits:
            self._take_buffers()
        return int(
            limit_kernel(
                self.g, q_from, q_to, margin_m, halvings, self.out, self.pose, self.radii,
                self.reach_m, self.reach, self.table, self.row_object, self.blend_m,
                self.cover_m, self.hits, self.rows_scratch, self.group_scratch,
                self.float_scratch, self.counts,
            )
        )  # fmt: skip

"""The compiled capsule-to-primitive distances against python-fcl and exact oracles.

Seeded random poses, 25,000 per primitive kind (100,000 in all), about a fifth
of them penetrating, plus touching poses built from separated ones. Every check
is vectorised; python-fcl runs once per pose.

Where python-fcl is exact (its closed-form sphere and capsule routines, used
without signed distance) the kernel must match it to 1e-9 m in distance and
witness points. Where it is not, it is not the oracle, and each test says why:

* penetration of any pair: python-fcl answers with libccd's EPA, off by up to
  ~1e-6 m (measured here on spheres and capsules, whose true depth is closed
  form), so penetration is checked against closed forms (sphere, capsule), the
  facets of an exact convex hull (box: Qhull on the 16 vertices of box minus
  segment) and a dense direction search refined to convergence (cylinder);
* separated boxes and cylinders: python-fcl runs GJK, whose distances and
  witnesses are off by up to ~1e-3 m, so the kernel is checked by a duality
  certificate instead: its witness points lie on the two shapes (an upper bound
  on the distance) and its normal is a separating direction whose support gap
  equals the distance (a lower bound). Both bounds meeting within 1e-12 m
  proves the distance and that the witnesses are a nearest pair. python-fcl is
  then only asked to be never nearer than the kernel (GJK approaches from above).
"""

from __future__ import annotations

import fcl
import numpy as np
import pytest
from numpy.typing import NDArray
from scipy.spatial import ConvexHull
from scipy.spatial.transform import Rotation

from core.geometry import Box, Capsule, Cylinder, Sphere
from core.geometry import distance as D  # noqa: N812 (the module, as a short prefix)
from core.geometry.rotations import segment_quat_wxyz

F = NDArray[np.float64]

N_PER_KIND = 25_000
EXACT_M = 1e-9
ROUND_M = 1e-12
KINDS = (D.KIND_SPHERE, D.KIND_CAPSULE, D.KIND_BOX, D.KIND_CYLINDER)


class Case:
    """N random poses of one primitive kind, the kernel's answers and python-fcl's."""

    def __init__(self, kind: float, seed: int, n: int = N_PER_KIND) -> None:
        rng = np.random.default_rng(seed)
        self.kind = kind
        dims = rng.uniform(0.02, 0.2, (n, 3))
        if kind == D.KIND_SPHERE:
            dims[:, 1:] = 0.0
        elif kind in (D.KIND_CAPSULE, D.KIND_CYLINDER):
            dims[:, 2] = 0.0
        rot = Rotation.random(n, random_state=rng).as_matrix()
        centre = rng.uniform(-0.1, 0.1, (n, 3))
        a = rng.uniform(-0.3, 0.3, (n, 3))
        b = a + rng.normal(size=(n, 3)) * 0.15
        # A few degenerate axes (zero length: the component is a ball) and axes
        # parallel to the primitive's local z (the cylinder's and capsule's axis).
        b[: n // 100] = a[: n // 100]
        par = slice(n // 100, n // 50)
        b[par] = a[par] + rot[par, :, 2] * rng.uniform(-0.3, 0.3, (n // 50 - n // 100, 1))
        self.seg = np.stack([a, b], axis=1)
        self.radius = rng.uniform(0.005, 0.05, n)
        self.table = np.zeros((n, D.PRIM.size))
        self.table[:, D.PRIM.kind] = kind
        self.table[:, D.PRIM.obstacle] = np.arange(n)
        self.table[:, D.PRIM.centre : D.PRIM.centre + 3] = centre
        self.table[:, D.PRIM.rotation : D.PRIM.rotation + 9] = rot.reshape(n, 9)
        self.table[:, D.PRIM.dims : D.PRIM.dims + 3] = dims
        self.rot, self.centre, self.dims = rot, centre, dims
        self.run()

    def run(self) -> None:
        n = self.seg.shape[0]
        self.out = np.empty((n, D.RESULT.size))
        self.d = np.empty(n)
        D.capsules_to_rows(self.seg, self.radius, self.table, np.arange(n), self.out, self.d)
        self.pc, self.po, self.n = self.out[:, :3], self.out[:, 3:6], self.out[:, 6:9]

    def local(self, p: F) -> F:
        """Points (N, 3) in each primitive's local frame."""
        return np.einsum("nji,nj->ni", self.rot, p - self.centre)

    def support_obstacle(self, n: F) -> F:
        """Support function of each obstacle in base-frame unit directions (N, 3)."""
        m = np.einsum("nji,nj->ni", self.rot, n)
        d0, d1, _ = self.dims.T
        if self.kind == D.KIND_SPHERE:
            loc = d0
        elif self.kind == D.KIND_CAPSULE:
            loc = d1 * np.abs(m[:, 2]) + d0
        elif self.kind == D.KIND_BOX:
            loc = np.abs(m) @ np.zeros(3) + (np.abs(m) * self.dims).sum(axis=1)
        else:
            loc = d0 * np.hypot(m[:, 0], m[:, 1]) + d1 * np.abs(m[:, 2])
        return np.einsum("ni,ni->n", self.centre, n) + loc

    def support_component(self, n: F) -> F:
        """Support function of each component capsule in unit directions (N, 3)."""
        sa = np.einsum("ni,ni->n", self.seg[:, 0], n)
        sb = np.einsum("ni,ni->n", self.seg[:, 1], n)
        return np.maximum(sa, sb) + self.radius

    def outside_obstacle(self, p: F) -> F:
        """How far (m) each point lies outside its obstacle (<= 0 inside)."""
        q = self.local(p)
        d0, d1, _ = self.dims.T
        if self.kind == D.KIND_SPHERE:
            return np.linalg.norm(q, axis=1) - d0
        if self.kind == D.KIND_CAPSULE:
            z = np.clip(q[:, 2], -d1, d1)
            return np.hypot(np.hypot(q[:, 0], q[:, 1]), q[:, 2] - z) - d0
        if self.kind == D.KIND_BOX:
            return (np.abs(q) - self.dims).max(axis=1)
        return np.maximum(np.hypot(q[:, 0], q[:, 1]) - d0, np.abs(q[:, 2]) - d1)

    def outside_component(self, p: F) -> F:
        a, b = self.seg[:, 0], self.seg[:, 1]
        u = b - a
        uu = np.einsum("ni,ni->n", u, u)
        t = np.where(uu > 0, np.einsum("ni,ni->n", p - a, u) / np.where(uu > 0, uu, 1.0), 0.0)
        s = a + np.clip(t, 0.0, 1.0)[:, None] * u
        return np.linalg.norm(p - s, axis=1) - self.radius

    def fcl_distance(self, signed: bool) -> tuple[F, F, F]:
        """python-fcl's distance and nearest points for every pose."""
        n = self.seg.shape[0]
        req = fcl.DistanceRequest(enable_nearest_points=True, enable_signed_distance=signed)
        dist = np.empty(n)
        p1, p2 = np.empty((n, 3)), np.empty((n, 3))
        for i in range(n):
            d0, d1, d2 = self.dims[i]
            if self.kind == D.KIND_BOX:
                g = fcl.Box(2 * d0, 2 * d1, 2 * d2)
            elif self.kind == D.KIND_SPHERE:
                g = fcl.Sphere(d0)
            elif self.kind == D.KIND_CYLINDER:
                g = fcl.Cylinder(d0, 2 * d1)
            else:
                g = fcl.Capsule(d0, 2 * d1)
            obstacle = fcl.CollisionObject(g, fcl.Transform(self.rot[i], self.centre[i]))
            a, b = self.seg[i]
            u = b - a
            q = np.array(segment_quat_wxyz(*u.tolist()))
            comp = fcl.CollisionObject(
                fcl.Capsule(self.radius[i], float(np.linalg.norm(u))),
                fcl.Transform(q, 0.5 * (a + b)),
            )
            res = fcl.DistanceResult()
            dist[i] = fcl.distance(comp, obstacle, req, res)
            p1[i], p2[i] = res.nearest_points
        return dist, p1, p2


@pytest.fixture(scope="module", params=KINDS, ids=["sphere", "capsule", "box", "cylinder"])
def case(request: pytest.FixtureRequest) -> Case:
    return Case(request.param, seed=int(request.param) + 7)


def _segment_segment_distance(a: F, b: F, c: F, e: F) -> F:
    """Distance between segments a-b and c-e (N, 3 each), by exhaustion of candidates.

    Independent of the kernel's clamping cascade: the minimum of the squared
    distance is at an interior stationary point of both parameters or on the
    boundary of the parameter square, where it is a point-to-segment distance.
    """

    def point_seg(p: F, s0: F, s1: F) -> F:
        u = s1 - s0
        uu = np.einsum("ni,ni->n", u, u)
        t = np.where(uu > 0, np.einsum("ni,ni->n", p - s0, u) / np.where(uu > 0, uu, 1.0), 0.0)
        return np.linalg.norm(p - (s0 + np.clip(t, 0, 1)[:, None] * u), axis=1)

    best = np.minimum.reduce(
        [point_seg(a, c, e), point_seg(b, c, e), point_seg(c, a, b), point_seg(e, a, b)]
    )
    u, v, w = b - a, e - c, a - c
    uu, vv, uv = (np.einsum("ni,ni->n", x, y) for x, y in ((u, u), (v, v), (u, v)))
    uw, vw = np.einsum("ni,ni->n", u, w), np.einsum("ni,ni->n", v, w)
    den = uu * vv - uv * uv
    ok = den > 1e-12 * np.maximum(uu * vv, 1e-300)
    safe = np.where(ok, den, 1.0)
    s = (uv * vw - vv * uw) / safe
    t = (uu * vw - uv * uw) / safe
    inside = ok & (s >= 0) & (s <= 1) & (t >= 0) & (t <= 1)
    interior = np.linalg.norm(a + s[:, None] * u - c - t[:, None] * v, axis=1)
    return np.where(inside, np.minimum(best, interior), best)


def test_poses_cover_penetration_and_separation(case: Case) -> None:
    pen = (case.d < 0).mean()
    assert 0.1 < pen < 0.5, pen
    assert np.isfinite(case.out).all() and np.isfinite(case.d).all()
    assert np.allclose(np.linalg.norm(case.n, axis=1), 1.0, atol=1e-12)
    # The contract: p_component - p_obstacle = signed distance * normal.
    assert np.abs(case.pc - case.po - case.d[:, None] * case.n).max() <= ROUND_M


def test_witnesses_lie_on_the_shapes_and_on_their_supports(case: Case) -> None:
    # Every witness is inside (or on) its own shape ...
    assert case.outside_obstacle(case.po).max() <= ROUND_M
    assert case.outside_component(case.pc).max() <= ROUND_M
    # ... and is the shape's extreme point along the normal: p_obstacle furthest
    # along n, p_component furthest along -n. With the contract above this makes
    # the signed distance the support gap along n, exactly.
    h_o = case.support_obstacle(case.n)
    h_c = case.support_component(-case.n)
    assert np.abs(np.einsum("ni,ni->n", case.po, case.n) - h_o).max() <= ROUND_M
    assert np.abs(-np.einsum("ni,ni->n", case.pc, case.n) - h_c).max() <= ROUND_M


def test_sphere_and_capsule_match_closed_form_everywhere(case: Case) -> None:
    if case.kind not in (D.KIND_SPHERE, D.KIND_CAPSULE):
        pytest.skip("closed form for sphere and capsule cores only")
    h = case.dims[:, 1] if case.kind == D.KIND_CAPSULE else np.zeros(len(case.d))
    axis = case.rot[:, :, 2]
    c0, c1 = case.centre - h[:, None] * axis, case.centre + h[:, None] * axis
    core = _segment_segment_distance(case.seg[:, 0], case.seg[:, 1], c0, c1)
    expected = core - case.radius - case.dims[:, 0]
    assert np.abs(case.d - expected).max() <= EXACT_M


def test_separated_pairs_match_fcl_where_fcl_is_exact(case: Case) -> None:
    # Unsigned python-fcl: closed-form sphere/capsule routines (exact), GJK on
    # boxes and cylinders (an upper bound only: see the module docstring).
    dist, p1, p2 = case.fcl_distance(signed=False)
    sep = case.d > 1e-6
    if case.kind in (D.KIND_SPHERE, D.KIND_CAPSULE):
        assert np.abs(case.d[sep] - dist[sep]).max() <= EXACT_M
        # Witnesses are unique unless the two axes are parallel.
        u = case.seg[:, 1] - case.seg[:, 0]
        cr = np.linalg.norm(np.cross(u, case.rot[:, :, 2]), axis=1)
        unique = sep & ((cr > 1e-3 * np.linalg.norm(u, axis=1)) | (case.kind == D.KIND_SPHERE))
        assert unique.sum() > 0.5 * sep.sum()
        assert np.abs(case.pc[unique] - p1[unique]).max() <= EXACT_M
        assert np.abs(case.po[unique] - p2[unique]).max() <= EXACT_M
    else:
        assert (case.d[sep] <= dist[sep] + ROUND_M).all()
        # GJK's noise is real: the exact kernel is measurably nearer on some poses.
        assert (dist[sep] - case.d[sep]).max() > 1e-7


def _core_radius(case: Case) -> F:
    """The obstacle's growth radius: a sphere's and a capsule's radius, else 0."""
    if case.kind in (D.KIND_SPHERE, D.KIND_CAPSULE):
        return case.dims[:, 0]
    return np.zeros(len(case.d))


def test_separated_cores_are_certified_by_a_separating_plane(case: Case) -> None:
    # Whenever the cores (axis segment, obstacle core) are apart, also when the
    # grown shapes overlap: the depth of S + ball(r) in X + ball(rc) is then
    # r + rc minus the cores' distance, so certifying that distance suffices.
    rc = _core_radius(case)
    d_core = case.d + case.radius + rc
    sep = d_core > 0
    s = case.pc[sep] + case.radius[sep, None] * case.n[sep]
    x = case.po[sep] - rc[sep, None] * case.n[sep]
    sub = Case.__new__(Case)
    sub.__dict__.update(case.__dict__)
    sub.seg, sub.radius = case.seg[sep], case.radius[sep]
    sub.rot, sub.centre, sub.dims = case.rot[sep], case.centre[sep], case.dims[sep]
    # s on the axis and x in the core: |s - x| is an upper bound on their distance ...
    assert (sub.outside_component(s) + sub.radius <= ROUND_M).all()
    assert (sub.outside_obstacle(x) + rc[sep] <= ROUND_M).all()
    upper = np.linalg.norm(s - x, axis=1)
    # ... and the support gap along n (min of the axis along n minus max of the core
    # along n) a lower bound, for any unit n.
    n = case.n[sep]
    gap = -(sub.support_component(-n) - sub.radius) - (sub.support_obstacle(n) - rc[sep])
    assert sep.sum() > 0
    assert np.abs(upper - d_core[sep]).max() <= ROUND_M
    assert np.abs(gap - d_core[sep]).max() <= ROUND_M


def test_penetrating_cores_against_an_exact_oracle(case: Case) -> None:
    d_core = case.d + case.radius + _core_radius(case)
    pen = np.flatnonzero(d_core < 0)
    if case.kind in (D.KIND_SPHERE, D.KIND_CAPSULE):
        # A point or segment core has no depth against a segment: never negative.
        assert pen.size == 0
        return
    assert pen.size > 100
    local = np.stack([case.local(case.seg[:, 0]), case.local(case.seg[:, 1])], axis=1)
    if case.kind == D.KIND_BOX:
        # Box minus segment is the hull of 16 points; the depth of the origin in it
        # (the cores' penetration depth) is the least offset over Qhull's facets.
        signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)])
        depth = np.empty(pen.size)
        for j, i in enumerate(pen):
            pts = (signs * case.dims[i])[:, None, :] - local[i][None, :, :]
            depth[j] = -ConvexHull(pts.reshape(-1, 3)).equations[:, 3].max()
    else:
        # The search costs a few ms a pose: the first 1,000 penetrating poses.
        pen = pen[:1000]
        depth = _cylinder_depth_search(local[pen], case.dims[pen, 0], case.dims[pen, 1])
    assert (depth > 0).all()
    assert np.abs(d_core[pen] + depth).max() <= EXACT_M


def _cylinder_support_gap(n: F, a: F, b: F, rad: F, h: F) -> F:
    """h_X(n) + h_S(-n) for cylinders X and segments S, directions (..., N, 3)."""
    return (
        rad * np.hypot(n[..., 0], n[..., 1])
        + h * np.abs(n[..., 2])
        + np.maximum(-np.einsum("...ni,ni->...n", n, a), -np.einsum("...ni,ni->...n", n, b))
    )


def _circle_search(e1: F, e2: F, a: F, b: F, rad: F, h: F) -> F:
    """Least support gap over the great circles cos(t) e1 + sin(t) e2 (N, 3 each).

    A grid of 3,600 angles, then golden-section search between the best grid
    angle's two neighbours, to rounding.
    """
    grid = np.linspace(0.0, 2 * np.pi, 3600, endpoint=False)

    def f(t: F) -> F:
        n = np.cos(t)[..., None] * e1 + np.sin(t)[..., None] * e2
        return _cylinder_support_gap(n, a, b, rad, h)

    # The grid's directions (3600, N, 3), each angle's cosine and sine taken once.
    vals = _cylinder_support_gap(
        np.cos(grid)[:, None, None] * e1 + np.sin(grid)[:, None, None] * e2, a, b, rad, h
    )
    t0 = grid[np.argmin(vals, axis=0)]
    lo, hi = t0 - 2 * np.pi / 3600, t0 + 2 * np.pi / 3600
    g = (5**0.5 - 1) / 2
    for _ in range(90):
        m1, m2 = hi - g * (hi - lo), lo + g * (hi - lo)
        left = f(m1) < f(m2)
        hi = np.where(left, m2, hi)
        lo = np.where(left, lo, m1)
    out: F = np.minimum(vals.min(axis=0), f(0.5 * (lo + hi)))
    return out


def _cylinder_depth_search(local: F, rad: F, h: F) -> F:
    """Least support gap of cylinder minus segment over all directions, by search.

    Independent of the kernel's finite set of candidate normals. The gap is
    smooth except across the equator (the cylinder's side), across the plane
    perpendicular to the segment (where the deepest end switches) and at the
    poles, so its minimum is a smooth local minimum or lies on one of those
    creases: a Fibonacci set of 4,000 directions seeds a pattern search on the
    sphere for the first, an exact 1-D search along the equator and along the
    great circle perpendicular to the segment covers the creases, and the poles
    are tried directly.
    """
    a, b = local[:, 0], local[:, 1]
    n_cases = len(a)
    m = 4000
    k = np.arange(m) + 0.5
    phi = np.arccos(1 - 2 * k / m)
    theta = np.pi * (1 + 5**0.5) * k
    dirs = np.stack([np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)], 1)
    vals = _cylinder_support_gap(dirs[:, None, :] * np.ones((1, n_cases, 1)), a, b, rad, h)
    n = dirs[np.argmin(vals, axis=0)]
    f = vals.min(axis=0)
    angles = np.linspace(0, 2 * np.pi, 16, endpoint=False)
    step = np.full(n_cases, 0.02)
    cols = np.arange(n_cases)
    for _ in range(200):
        helper = np.where(np.abs(n[:, 2:3]) < 0.9, [[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]])
        t1 = np.cross(n, helper)
        t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
        t2 = np.cross(n, t1)
        moves = np.cos(angles)[:, None, None] * t1 + np.sin(angles)[:, None, None] * t2
        trial = n[None] + step[None, :, None] * moves
        trial /= np.linalg.norm(trial, axis=2, keepdims=True)
        ft = _cylinder_support_gap(trial, a, b, rad, h)
        j = np.argmin(ft, axis=0)
        fj = ft[j, cols]
        better = fj < f
        n = np.where(better[:, None], trial[j, cols], n)
        f = np.where(better, fj, f)
        step = np.where(better, 2.0 * step, 0.5 * step)
    ex = np.tile([1.0, 0.0, 0.0], (n_cases, 1))
    ey = np.tile([0.0, 1.0, 0.0], (n_cases, 1))
    best = np.minimum(f, _circle_search(ex, ey, a, b, rad, h))
    u = b - a
    lu = np.linalg.norm(u, axis=1)
    ok = lu > 1e-12
    uh = np.where(ok[:, None], u / np.where(ok, lu, 1.0)[:, None], [[0.0, 0.0, 1.0]])
    helper = np.where(np.abs(uh[:, 2:3]) < 0.9, [[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]])
    e1 = np.cross(uh, helper)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(uh, e1)
    best = np.minimum(best, _circle_search(e1, e2, a, b, rad, h))
    for pole in (1.0, -1.0):
        zn = np.tile([0.0, 0.0, pole], (n_cases, 1))
        best = np.minimum(best, _cylinder_support_gap(zn, a, b, rad, h))
    return best


def test_touching_poses_have_zero_distance(case: Case) -> None:
    # Move each separated component by its distance along the normal towards the
    # obstacle: the shapes then touch, distance 0, and the obstacle's witness stays.
    sep = np.flatnonzero(case.d > 1e-6)[:5000]
    touch = Case.__new__(Case)
    touch.__dict__.update(case.__dict__)
    shift = case.d[sep, None] * case.n[sep]
    touch.seg = case.seg[sep] - shift[:, None, :]
    touch.radius = case.radius[sep]
    touch.table = case.table[sep]
    touch.rot, touch.centre, touch.dims = case.rot[sep], case.centre[sep], case.dims[sep]
    touch.run()
    # (python-fcl is no oracle here: its signed query aborts the process on some
    # exactly touching pairs.)
    assert np.abs(touch.d).max() <= EXACT_M
    if case.kind == D.KIND_SPHERE:
        # The witness on the obstacle is unique for a sphere, and stays put.
        assert np.abs(touch.po - case.po[sep]).max() <= EXACT_M


def test_near_rows_gives_the_nearest_part_of_a_compound_obstacle() -> None:
    # Obstacle 0 made of two parts (a box and a sphere), obstacle 1 a lone capsule.
    eye = np.eye(3)
    table = np.array(
        [
            D.shape_row(Box((0.1, 0.1, 0.1)), 0, np.array([0.3, 0.0, 0.0]), eye),
            D.shape_row(Sphere(0.05), 0, np.array([0.0, 0.3, 0.0]), eye),
            D.shape_row(Capsule(0.02, 0.2), 1, np.array([0.0, 0.0, 0.5]), eye),
            D.shape_row(Cylinder(0.02, 0.2), 2, np.array([5.0, 0.0, 0.0]), eye),
        ]
    )
    seg = np.array([[[0.0, 0.1, 0.0], [0.0, 0.1, 0.1]], [[0.2, 0.0, 0.0], [0.21, 0.0, 0.0]]])
    radii = np.array([0.01, 0.01])
    hits = np.empty((8, D.HIT.size))
    n, measured = D.near_rows(seg, radii, np.array([1.0, 1.0]), table, hits)
    assert measured == 6  # the far cylinder is rejected by its bounding ball
    assert hits[:n, :2].tolist() == [[0, 0], [0, 1], [1, 0], [1, 1]]
    for i, c in enumerate([0, 0, 1, 1]):
        k = int(hits[i, 1])
        parts = np.flatnonzero(table[:, D.PRIM.obstacle] == k)
        each = [
            D.part_distance(
                shape, table[p, D.PRIM.centre : D.PRIM.centre + 3], eye, *seg[c], radii[c]
            )[0]
            for p, shape in zip(
                parts,
                [[Box((0.1, 0.1, 0.1)), Sphere(0.05)], [Capsule(0.02, 0.2)]][k],
                strict=True,
            )
        ]
        assert hits[i, 2] == min(each)
    # Component 0 is nearest the sphere part (0.3 - 0.1 - 0.05 - 0.01), 1 the box's face.
    assert hits[0, 2] == pytest.approx(0.14, abs=1e-15)
    assert hits[2, 2] == pytest.approx(0.25 - 0.21 - 0.01, abs=1e-15)
    # Out of reach: nothing.
    n, _ = D.near_rows(seg, radii, np.array([0.01, 0.01]), table, hits)
    assert n == 0

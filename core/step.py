"""One control step of the dynamic fuzzy force field (paper Section III.A, MODEL.md §7).

From the device position and the last known arm state, predict the arm at
``t+1`` (inverse then forward kinematics, before the arm moves), measure its
per-axis distances to the obstacle fields and its per-axis speeds, choose the
component spreads (fuzzy: dynamic method; constant: static baseline), and
compute the forces and the force for the device. The two methods share every
line here except the :class:`SpreadSource` they are given.

Pure: time comes in as ``dt_s``; the caller owns the clock and the devices.
Shapes: C components (3 for the NXT arm), K obstacles.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from core.fields import range_for_floor, threshold
from core.forces import aggregate, axis_distances, component_forces, to_device
from core.fuzzy import SpreadSystems
from core.geometry import CollisionWorld, Proximity, Scene
from core.jit import compile_kernel, numba_module
from core.kinematics import ArmGeometry, ArmPose, IKResult, forward, inverse
from core.mapping import DeviceMapping

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


class SpreadSource(Protocol):
    """Where the component spreads come from: the fuzzy system or a constant."""

    @property
    def max_spread_m(self) -> float:
        """The largest spread this source can return, metres (sizes the proximity query)."""
        ...

    def spreads(self, distance_m: FloatArray, speed_mps: FloatArray) -> FloatArray:
        """(C, 3) spreads, metres, from (C, 3) distances (m) and (C, 3) speeds (m/s)."""
        ...


class SpreadError(ValueError):
    """A spread source was configured with an invalid value; the message names it."""


@dataclass(frozen=True)
class StaticSpread:
    """The static baseline: the same spread for every component and axis.

    Attributes:
        sigma_m: the spread, metres, finite and > 0.
    """

    sigma_m: float

    def __post_init__(self) -> None:
        if not (np.isfinite(self.sigma_m) and self.sigma_m > 0.0):
            raise SpreadError(f"sigma_m: must be finite and > 0, got {self.sigma_m!r}")

    @property
    def max_spread_m(self) -> float:
        return self.sigma_m

    def spreads(self, distance_m: FloatArray, speed_mps: FloatArray) -> FloatArray:
        return np.full(distance_m.shape, self.sigma_m, dtype=np.float64)


class FuzzySpread:
    """The dynamic method: spreads from the compiled fuzzy systems (MODEL.md section 6).

    Args:
        systems: which compiled model serves each (component, axis).
        component_names: the C component names in row order (the arm's ``components``).
    """

    __slots__ = ("_max_m", "component_names", "systems")

    def __init__(self, systems: SpreadSystems, component_names: tuple[str, ...]) -> None:
        self.systems = systems
        self.component_names = tuple(component_names)
        models = [systems.default, *systems.overrides.values()]
        # The output universe's top bounds every centroid, so it bounds the spread.
        self._max_m = max(float(m.rule_base.spread.max) for m in models)

    @property
    def max_spread_m(self) -> float:
        return self._max_m

    def spreads(self, distance_m: FloatArray, speed_mps: FloatArray) -> FloatArray:
        return self.systems.spreads(distance_m, speed_mps, self.component_names)


def free_motion_spread_m(
    systems: SpreadSystems, component_names: tuple[str, ...], d_free_m: float, v_free_mps: float
) -> float:
    """The static baseline's default spread: the dynamic output in free, open motion.

    Far from every wall (distance ``d_free_m``, the distance universe's top) at a
    typical free-motion speed, so the two methods feel alike in open space.

    Args:
        systems: the dynamic method's systems.
        component_names: the C component names.
        d_free_m: "nothing near" distance, metres.
        v_free_mps: typical speed of the arm's components in free motion, m/s.

    Returns:
        The mean spread over components and axes, metres.
    """
    n = len(component_names)
    d = np.full((n, 3), d_free_m, dtype=np.float64)
    v = np.full((n, 3), v_free_mps, dtype=np.float64)
    return float(systems.spreads(d, v, component_names).mean())


@dataclass(frozen=True)
class StepConfig:
    """Tunables of one step; every field is a plain number a user can edit.

    Attributes:
        delta_f: force threshold of eq. 2, in (0, 1).
        force_floor: overlap below which an obstacle contributes nothing, in [0, 1).
        weight_floor_mps: eq. 6 weight floor, metres/second.
        gain: dimensionless gain on the aggregated force.
        newtons_per_unit: newtons on the device for an aggregated force of 1.
        force_limit_n: device force limit, newtons (Falcon: 8, never above 8.9).
        velocity_tau_s: time constant of the low-pass on component velocities, seconds.
        d_max_m: distance reported when nothing is near, metres (the fuzzy distance
            universe's top is the natural choice).
        requery_m: the collision world is queried again once any capsule end point has
            moved this far since the last query, metres; in between, every cached pair's
            separation follows its witness point on the moving capsule (first order,
            exact for a face contact under translation). 0 queries every step.
    """

    delta_f: float = 0.05
    force_floor: float = 1e-3
    weight_floor_mps: float = 0.01
    gain: float = 1.0
    newtons_per_unit: float = 2.0
    force_limit_n: float = 8.0
    velocity_tau_s: float = 0.02
    d_max_m: float = 0.1
    requery_m: float = 2e-3

    def __post_init__(self) -> None:
        checks = (
            ("delta_f", 0.0 < self.delta_f < 1.0, "in (0, 1)"),
            ("force_floor", 0.0 <= self.force_floor < 1.0, "in [0, 1)"),
            ("weight_floor_mps", self.weight_floor_mps > 0.0, "> 0"),
            ("gain", self.gain >= 0.0, ">= 0"),
            ("newtons_per_unit", self.newtons_per_unit >= 0.0, ">= 0"),
            ("force_limit_n", 0.0 <= self.force_limit_n <= 8.9, "in [0, 8.9] N"),
            ("velocity_tau_s", self.velocity_tau_s >= 0.0, ">= 0"),
            ("d_max_m", self.d_max_m > 0.0, "> 0"),
            ("requery_m", self.requery_m >= 0.0, ">= 0"),
        )
        for name, ok, what in checks:
            value = getattr(self, name)
            if not (np.isfinite(value) and ok):
                raise StepConfigError(f"{name}: must be finite and {what}, got {value!r}")


class StepConfigError(ValueError):
    """A step tunable is out of range; the message names it."""


@dataclass(frozen=True)
class ProximityCache:
    """The last full collision query and what is needed to follow its pairs.

    Attributes:
        segments_in_base: (C, 2, 3) capsule axes at the query.
        proximity: pairs found within ``reach + requery_m`` at the query.
        witness_t: (P,) parameter in [0, 1] of each pair's witness point on its axis.
    """

    segments_in_base: FloatArray
    proximity: Proximity
    witness_t: FloatArray


@dataclass(frozen=True)
class ControlState:
    """What one step hands to the next.

    Attributes:
        q_base_rad: (3,) joint angles the next inverse kinematics starts from:
            the latest measurement when one arrived, otherwise the last prediction.
        centres_in_base: (C, 3) component reference points (segment midpoints) of the
            last prediction, or None before the first step.
        velocity_mps: (C, 3) low-passed component velocities, base frame, m/s.
        cache: the last full proximity query, or None.
    """

    q_base_rad: FloatArray
    centres_in_base: FloatArray | None = None
    velocity_mps: FloatArray = field(default_factory=lambda: np.zeros((3, 3)))
    cache: ProximityCache | None = None


@dataclass(frozen=True)
class StepResult:
    """Everything the scene and the telemetry need from one step (base frame, SI units).

    Attributes:
        target_in_base: (3,) desired end-effector position from the device.
        ik: the inverse-kinematics result (``ik.reachable`` False: held at nearest pose).
        pose: predicted arm pose at t+1.
        proximity: nearby (component, obstacle) pairs of the prediction.
        distance_m: (C, 3) per-axis distance to the nearest obstacle field.
        velocity_mps: (C, 3) per-axis component velocity.
        spread_m: (C, 3) component spreads used.
        component_force: (C, 3) eq. 5 forces, dimensionless.
        force_in_base: (3,) eq. 6 aggregated force, dimensionless.
        device_force_n: (3,) force for the device, device frame, newtons, clamped.
        in_contact: True when any component touches or penetrates an obstacle.
        min_distance_m: smallest signed distance of any pair (inf when none is near).
        queried: True when this step ran a full collision query (else followed the cache).
    """

    target_in_base: FloatArray
    ik: IKResult
    pose: ArmPose
    proximity: Proximity
    distance_m: FloatArray
    velocity_mps: FloatArray
    spread_m: FloatArray
    component_force: FloatArray
    force_in_base: FloatArray
    device_force_n: FloatArray
    in_contact: bool
    min_distance_m: float = float("inf")
    queried: bool = True

    @property
    def out_of_reach(self) -> bool:
        """True when the device asked for a point the arm cannot reach."""
        return not self.ik.reachable


def _witness_t(segments_in_base: FloatArray, prox: Proximity) -> FloatArray:
    """(P,) where each pair's nearest component point projects onto its capsule axis."""
    a = segments_in_base[prox.component, 0]
    ab = segments_in_base[prox.component, 1] - a
    len2 = np.einsum("ij,ij->i", ab, ab)
    t = np.einsum("ij,ij->i", prox.p_component - a, ab) / np.maximum(len2, 1e-18)
    return np.asarray(np.clip(t, 0.0, 1.0), dtype=np.float64)


def follow(cache: ProximityCache, segments_in_base: FloatArray, reach_m: float) -> Proximity:
    """The cached pairs moved with their capsules: first-order proximity without FCL.

    Each pair's witness point keeps its parameter on the capsule axis; its displacement
    ``delta`` shifts the separation (``s + delta``) and the signed distance along the
    cached normal (``d + n . delta``, exact while the witness stays on a flat face and
    the capsule translates). The normal is kept. Pairs now beyond ``reach_m`` are dropped.

    Args:
        cache: the last full query.
        segments_in_base: (C, 2, 3) capsule axes now, base frame, metres.
        reach_m: pairs with signed distance below this are kept, metres.

    Returns:
        The followed pairs (a :class:`Proximity`).
    """
    prox = cache.proximity
    if len(prox) == 0:
        return prox
    c = prox.component
    t = cache.witness_t[:, None]
    old = cache.segments_in_base
    delta = (1.0 - t) * (segments_in_base[c, 0] - old[c, 0]) + t * (
        segments_in_base[c, 1] - old[c, 1]
    )
    dist = prox.signed_distance_m + np.einsum("ij,ij->i", prox.normal, delta)
    keep = dist < reach_m
    if not keep.all():
        c = c[keep]
        delta = delta[keep]
        dist = dist[keep]
        prox = Proximity(
            c,
            prox.obstacle[keep],
            prox.p_component[keep],
            prox.p_obstacle[keep],
            prox.signed_distance_m[keep],
            prox.separation[keep],
            prox.normal[keep],
        )
    return Proximity(
        component=c,
        obstacle=prox.obstacle,
        p_component=prox.p_component + delta,
        p_obstacle=prox.p_obstacle,
        signed_distance_m=dist,
        separation=prox.separation + delta,
        normal=prox.normal,
    )


# ------------------------------------------------------------------ hot-path kernels
#
# The step's numerics on a few (P, 3) arrays are cheap; numpy's per-call overhead on
# such small arrays is not (each ufunc ~1-5 us, dozens per step). These loops do the
# same arithmetic as core.forces and follow() (same formulas, same order of
# operations) in three compiled calls per step. They are compiled with numba once
# per process, when the first Controller is built (never inside the loop); without
# numba the step runs the numpy reference functions instead.
# tests/test_perf_equivalence.py checks the two paths agree.


def _follow_py(
    seg: FloatArray,
    old: FloatArray,
    witness_t: FloatArray,
    comp: IntArray,
    obst: IntArray,
    p_c: FloatArray,
    p_k: FloatArray,
    dist: FloatArray,
    sep: FloatArray,
    normal: FloatArray,
    reach_m: float,
) -> tuple[IntArray, IntArray, FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    """:func:`follow`'s arithmetic: the kept pairs' arrays (P', ...) as new arrays."""
    n = comp.shape[0]
    keep = np.empty(n, dtype=np.int64)
    delta = np.empty((n, 3), dtype=np.float64)
    d_new = np.empty(n, dtype=np.float64)
    m = 0
    for i in range(n):
        c = comp[i]
        t = witness_t[i]
        s = 1.0 - t
        acc = 0.0
        for j in range(3):
            dj = s * (seg[c, 0, j] - old[c, 0, j]) + t * (seg[c, 1, j] - old[c, 1, j])
            delta[i, j] = dj
            acc += normal[i, j] * dj
        di = dist[i] + acc
        if di < reach_m:
            keep[m] = i
            d_new[m] = di
            m += 1
    c_out = np.empty(m, dtype=np.int64)
    k_out = np.empty(m, dtype=np.int64)
    pc_out = np.empty((m, 3), dtype=np.float64)
    pk_out = np.empty((m, 3), dtype=np.float64)
    d_out = np.empty(m, dtype=np.float64)
    sep_out = np.empty((m, 3), dtype=np.float64)
    n_out = np.empty((m, 3), dtype=np.float64)
    for r in range(m):
        i = keep[r]
        c_out[r] = comp[i]
        k_out[r] = obst[i]
        d_out[r] = d_new[r]
        for j in range(3):
            pc_out[r, j] = p_c[i, j] + delta[i, j]
            pk_out[r, j] = p_k[i, j]
            sep_out[r, j] = sep[i, j] + delta[i, j]
            n_out[r, j] = normal[i, j]
    return c_out, k_out, pc_out, pk_out, d_out, sep_out, n_out


def _moved_py(seg: FloatArray, old: FloatArray) -> float:
    """Largest coordinate change between two (C, 2, 3) arrays."""
    out = 0.0
    for c in range(seg.shape[0]):
        for e in range(2):
            for j in range(3):
                out = max(out, abs(seg[c, e, j] - old[c, e, j]))
    return out


def _motion_py(
    seg: FloatArray,
    prev_centres: FloatArray,
    velocity: FloatArray,
    dt_s: float,
    tau_s: float,
    has_prev: bool,
    comp: IntArray,
    obst: IntArray,
    dist: FloatArray,
    normal: FloatArray,
    tau_obstacle_m: FloatArray,
    d_max_m: float,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Centres and low-passed velocities (see Controller.step), and axis_distances."""
    n_c = seg.shape[0]
    centres = np.empty((n_c, 3), dtype=np.float64)
    vel = np.empty((n_c, 3), dtype=np.float64)
    update = has_prev and dt_s > 0.0
    alpha = dt_s / (tau_s + dt_s) if update else 0.0
    for c in range(n_c):
        for j in range(3):
            x = 0.5 * (seg[c, 0, j] + seg[c, 1, j])
            centres[c, j] = x
            if update:
                raw = (x - prev_centres[c, j]) / dt_s
                vel[c, j] = velocity[c, j] + alpha * (raw - velocity[c, j])
            else:
                vel[c, j] = velocity[c, j]
    out = np.full((n_c, 3), d_max_m, dtype=np.float64)
    for i in range(comp.shape[0]):
        gap = max(dist[i] - tau_obstacle_m[obst[i]], 0.0)
        c = comp[i]
        for j in range(3):
            rate = abs(normal[i, j])
            along = gap / rate if rate * d_max_m > gap else d_max_m
            if along < out[c, j]:
                out[c, j] = along
    return centres, vel, out


def _forces_py(
    comp: IntArray,
    obst: IntArray,
    dist: FloatArray,
    normal: FloatArray,
    sigma_obstacle_m: FloatArray,
    spread_m: FloatArray,
    floor: float,
    velocity: FloatArray,
    eps_mps: float,
    gain: float,
    device2base: FloatArray,
    newtons_per_unit: float,
    limit_n: float,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """component_forces, aggregate and to_device (core.forces), fused."""
    n_c = spread_m.shape[0]
    comp_force = np.zeros((n_c, 3), dtype=np.float64)
    for i in range(comp.shape[0]):
        c = comp[i]
        d = max(dist[i], 0.0)
        sk = sigma_obstacle_m[obst[i]]
        for j in range(3):
            ss = sk + spread_m[c, j]
            mag = math.exp(-(d * d) / (2.0 * ss * ss))
            if mag < floor:
                mag = 0.0
            comp_force[c, j] += normal[i, j] * mag
    force = np.zeros(3, dtype=np.float64)
    for j in range(3):
        total = 0.0
        for c in range(n_c):
            total += abs(velocity[c, j]) + eps_mps
        acc = 0.0
        for c in range(n_c):
            acc += (abs(velocity[c, j]) + eps_mps) / total * comp_force[c, j]
        force[j] = gain * acc
    dev = np.zeros(3, dtype=np.float64)
    finite = True
    for j in range(3):
        x = 0.0
        for r in range(3):
            x += device2base[r, j] * force[r]
        x = x * newtons_per_unit
        dev[j] = x
        finite = finite and math.isfinite(x)
    if not finite or limit_n <= 0.0:
        return comp_force, force, np.zeros(3, dtype=np.float64)
    norm = math.sqrt(dev[0] * dev[0] + dev[1] * dev[1] + dev[2] * dev[2])
    if norm > limit_n:
        scale = limit_n / norm
        for j in range(3):
            dev[j] = dev[j] * scale
    return comp_force, force, dev


_KERNELS: dict[str, Callable[..., Any]] = {}
_KERNELS_TRIED = False


def _kernels() -> dict[str, Callable[..., Any]]:
    """The compiled kernels (compiled and warmed on first call), or {} without numba."""
    global _KERNELS_TRIED
    if _KERNELS_TRIED:
        return _KERNELS
    _KERNELS_TRIED = True
    if numba_module() is None:  # pragma: no cover - numba is a dependency
        return _KERNELS
    jit = compile_kernel
    compiled: dict[str, Callable[..., Any]] = {
        "follow": jit(_follow_py),
        "moved": jit(_moved_py),
        "motion": jit(_motion_py),
        "forces": jit(_forces_py),
    }
    _warm(compiled)
    _KERNELS.update(compiled)
    return _KERNELS


def _warm(k: dict[str, Callable[..., Any]]) -> None:
    """Compile every signature the step uses (read-only and writable arrays)."""
    seg = np.zeros((3, 2, 3))
    seg_ro = seg.copy()
    seg_ro.setflags(write=False)
    ci = np.zeros(1, dtype=np.int64)
    v1 = np.zeros(1)
    v3 = np.zeros((1, 3))
    c3 = np.zeros((3, 3))
    for s in (seg, seg_ro):
        k["moved"](s, seg)
        k["follow"](s, seg, v1, ci, ci, v3, v3, v1, v3, v3, 1.0)
        k["motion"](s, c3, c3, 1e-3, 0.02, True, ci, ci, v1, v3, v1, 0.1)
    k["forces"](ci, ci, v1, v3, v1 + 0.03, c3 + 0.03, 1e-3, c3, 0.01, 1.0, np.eye(3), 2.0, 8.0)


class Controller:
    """Holds the static parts of the problem (arm, scene, mapping) and runs steps.

    The collision world keeps python-fcl objects whose transforms are updated in
    place, so a controller is used by one thread at a time. Everything that changes
    from step to step is in :class:`ControlState`.
    """

    def __init__(
        self,
        arm: ArmGeometry,
        scene: Scene,
        mapping: DeviceMapping,
        config: StepConfig,
        world: CollisionWorld | None = None,
    ) -> None:
        self.arm = arm
        self.scene = scene
        self.mapping = mapping
        self.world = world if world is not None else CollisionWorld(scene)
        self.sigma_obstacle_m = scene.sigma_obstacle_m
        self.config = config
        self.tau_obstacle_m = threshold(self.sigma_obstacle_m, config.delta_f)
        self._tau_max = float(self.tau_obstacle_m.max()) if self.tau_obstacle_m.size else 0.0
        self._sigma_k_max = (
            float(self.sigma_obstacle_m.max()) if self.sigma_obstacle_m.size else 0.0
        )
        self._n = len(arm.components)
        self._reach: dict[float, float] = {}
        self._k = _kernels()

    def with_config(self, config: StepConfig) -> Controller:
        """A controller sharing this one's world but with new tunables."""
        return Controller(self.arm, self.scene, self.mapping, config, world=self.world)

    def initial_state(self, q_rad: FloatArray | None = None) -> ControlState:
        """The state before the first step: IK seeded at ``q_rad`` (home when None)."""
        q = np.asarray(self.arm.q_home if q_rad is None else q_rad, dtype=np.float64)
        return ControlState(q_base_rad=q.copy(), velocity_mps=np.zeros((self._n, 3)))

    def reach_m(self, source: SpreadSource) -> float:
        """How far to look for obstacles: far enough for the distance inputs and the forces.

        The distance input saturates at ``d_max`` beyond an obstacle's threshold
        region (``d_max + tau_max``), and a pair's force is below the floor beyond
        ``range_for_floor(sigma_k_max + sigma_c_max, floor)``.
        """
        key = source.max_spread_m
        reach = self._reach.get(key)
        if reach is None:
            cfg = self.config
            for_distance = cfg.d_max_m + self._tau_max
            for_force = float(
                range_for_floor(self._sigma_k_max + source.max_spread_m, cfg.force_floor)
            )
            reach = max(for_distance, for_force)
            self._reach[key] = reach
        return reach

    def proximity(
        self, state: ControlState, pose: ArmPose, reach_m: float
    ) -> tuple[Proximity, ProximityCache | None, bool]:
        """Pairs within ``reach_m`` of ``pose``: followed from the cache or queried afresh.

        Returns:
            (pairs, the cache for the next step, True if FCL was queried).
        """
        seg = pose.segments_in_base
        requery = self.config.requery_m
        cache = state.cache
        if requery <= 0.0:
            return self.world.query(seg, pose.radii_m, reach_m), None, True
        k = self._k
        if cache is not None:
            if k:
                moved = float(k["moved"](seg, cache.segments_in_base))
            else:
                moved = float(np.abs(seg - cache.segments_in_base).max())
            # Each coordinate moved <= `moved`, so a point moved <= sqrt(3) * moved.
            if moved * 1.7320508075688772 <= requery:
                return self._follow(cache, seg, reach_m), cache, False
        wide = self.world.query(seg, pose.radii_m, reach_m + requery)
        new_cache = ProximityCache(np.array(seg), wide, _witness_t(seg, wide))
        if len(wide) and float(wide.signed_distance_m.max()) >= reach_m:
            return self._follow(new_cache, seg, reach_m), new_cache, True
        return wide, new_cache, True

    def _follow(self, cache: ProximityCache, seg: FloatArray, reach_m: float) -> Proximity:
        """:func:`follow`, through the compiled kernel when there is one."""
        prox = cache.proximity
        if not self._k:
            return follow(cache, seg, reach_m)
        if len(prox) == 0:
            return prox
        return Proximity(
            *self._k["follow"](
                seg,
                cache.segments_in_base,
                cache.witness_t,
                prox.component,
                prox.obstacle,
                prox.p_component,
                prox.p_obstacle,
                prox.signed_distance_m,
                prox.separation,
                prox.normal,
                reach_m,
            )
        )

    def _motion(
        self, state: ControlState, seg: FloatArray, dt_s: float
    ) -> tuple[FloatArray, FloatArray]:
        """(C, 3) component centres (segment midpoints) and low-passed velocities, m/s."""
        # Velocities from consecutive predictions (t -> t+1), low-passed: differencing
        # the lagging measured pose against the prediction would give spurious speeds.
        centres = 0.5 * (seg[:, 0, :] + seg[:, 1, :])
        if state.centres_in_base is None or dt_s <= 0.0:
            return centres, state.velocity_mps
        raw = (centres - state.centres_in_base) / dt_s
        alpha = dt_s / (self.config.velocity_tau_s + dt_s)
        return centres, state.velocity_mps + alpha * (raw - state.velocity_mps)

    def step(
        self,
        state: ControlState,
        p_in_device: FloatArray,
        dt_s: float,
        source: SpreadSource,
        q_measured_rad: FloatArray | None = None,
    ) -> tuple[StepResult, ControlState]:
        """Run one haptic tick (MODEL.md section 7, steps 1-5).

        Args:
            state: from the previous step (or :meth:`initial_state`).
            p_in_device: (3,) device grip position, device frame, metres.
            dt_s: time since the previous step, seconds (> 0; <= 0 keeps the velocity).
            source: the spread source (dynamic or static).
            q_measured_rad: (3,) the arm's measured joint angles if a new measurement
                arrived since the last step; it replaces the prediction as the base
                for inverse kinematics (the yaw branch is chosen nearest to it).

        Returns:
            The step's record and the state for the next step.
        """
        cfg = self.config
        q_base = state.q_base_rad if q_measured_rad is None else q_measured_rad
        target = self.mapping.to_base(p_in_device)
        ik = inverse(self.arm, target, q_hint_rad=q_base)
        pose = forward(self.arm, ik.q_rad)
        seg = pose.segments_in_base

        prox, cache, queried = self.proximity(state, pose, self.reach_m(source))
        k = self._k
        if k:
            prev = state.centres_in_base
            centres, velocity, distance = k["motion"](
                seg,
                state.velocity_mps if prev is None else prev,  # unused when None
                state.velocity_mps,
                dt_s,
                cfg.velocity_tau_s,
                prev is not None,
                prox.component,
                prox.obstacle,
                prox.signed_distance_m,
                prox.normal,
                self.tau_obstacle_m,
                cfg.d_max_m,
            )
            spread = source.spreads(distance, np.abs(velocity))
            comp_force, force_base, device_force = k["forces"](
                prox.component,
                prox.obstacle,
                prox.signed_distance_m,
                prox.normal,
                self.sigma_obstacle_m,
                spread,
                cfg.force_floor,
                velocity,
                cfg.weight_floor_mps,
                cfg.gain,
                self.mapping.device2base,
                cfg.newtons_per_unit,
                cfg.force_limit_n,
            )
        else:
            centres, velocity = self._motion(state, seg, dt_s)
            distance = axis_distances(prox, self.tau_obstacle_m, self._n, cfg.d_max_m)
            spread = source.spreads(distance, np.abs(velocity))
            comp_force = component_forces(prox, self.sigma_obstacle_m, spread, cfg.force_floor)
            force_base = aggregate(comp_force, velocity, cfg.weight_floor_mps, cfg.gain)
            device_force = to_device(
                force_base, self.mapping.device2base, cfg.newtons_per_unit, cfg.force_limit_n
            )
        min_d = float(prox.signed_distance_m.min()) if len(prox) else float("inf")
        result = StepResult(
            target_in_base=target,
            ik=ik,
            pose=pose,
            proximity=prox,
            distance_m=distance,
            velocity_mps=velocity,
            spread_m=spread,
            component_force=comp_force,
            force_in_base=force_base,
            device_force_n=device_force,
            in_contact=min_d <= 0.0,
            min_distance_m=min_d,
            queried=queried,
        )
        next_state = ControlState(
            q_base_rad=ik.q_rad, centres_in_base=centres, velocity_mps=velocity, cache=cache
        )
        return result, next_state

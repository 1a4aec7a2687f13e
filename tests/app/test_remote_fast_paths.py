"""The operator tick's cheap paths give exactly what the full computations give.

ClockSync keeps its window's least and greatest round trips as samples come, and its
jitter until the next sample; the drift spring maps an error once and skips its
arithmetic while idle; an empty inbox drains without its lock. Each is checked here
against the plain computation it replaced (written out below), bit for bit, over
sequences hypothesis draws: ties, repeats, signed zeros, non-finite values.
"""

from __future__ import annotations

import math
import threading

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.remote.clock import ClockSync
from app.remote.operator_site import DriftConfig, DriftSpring
from app.remote.transport import Inbox
from core.mapping import DeviceMapping


class ScanSync:
    """The window scanned on every read (what ClockSync did before)."""

    def __init__(self, window: int) -> None:
        self.samples: list[tuple[float, float]] = []
        self.window = window

    def observe(self, rtt: float, offset: float) -> None:
        self.samples.append((rtt, offset))
        del self.samples[: -self.window]

    def offset(self) -> float:
        return min(self.samples, key=lambda s: s[0])[1]

    def rtt_max(self) -> float:
        return max(s[0] for s in self.samples)

    def jitter(self) -> float:
        n = len(self.samples)
        if n < 2:
            return 0.0
        mean = sum(s[0] for s in self.samples) / n
        return math.sqrt(sum((s[0] - mean) ** 2 for s in self.samples) / (n - 1))


# Round trips from a small set, so that ties (the oldest must win) are common.
echo = st.tuples(
    st.sampled_from([0.0, 0.001, 0.002, 0.25, 0.5]),  # held by the other side
    st.sampled_from([0.01, 0.02, 0.02, 0.3, 1.0]),  # round trip before the hold
    st.floats(-5.0, 5.0, allow_nan=False),  # the other clock's offset
)


@settings(max_examples=300, deadline=None)
@given(window=st.integers(1, 7), echoes=st.lists(echo, min_size=1, max_size=40))
def test_clock_sync_reads_match_a_scan_of_its_window(window, echoes) -> None:
    sync, ref = ClockSync(window), ScanSync(window)
    t = 10.0
    for i, (held, rtt, offset) in enumerate(echoes):
        sent = t
        t += rtt + held
        sample = sync.observe(sent, sent + offset + rtt / 2 + held, held, t)
        assert sample is not None
        ref.observe(sample.rtt_s, sample.offset_s)
        assert sync.offset_s == ref.offset()
        assert sync.rtt_max_s == ref.rtt_max()
        if i % 3 != 1:  # read twice in a row, or skipped: the cache must not go stale
            assert sync.rtt_jitter_s == ref.jitter()
            assert sync.rtt_jitter_s == ref.jitter()
        assert sync.age_s(t - 1.0, t) == t - ((t - 1.0) - ref.offset())


def test_clock_sync_rejects_leave_its_window_alone() -> None:
    sync = ClockSync(3)
    sync.observe(0.0, 1.0, 0.0, 0.2)
    before = (sync.offset_s, sync.rtt_max_s, sync.rtt_jitter_s)
    assert sync.observe(math.nan, 1.0, 0.0, 0.3) is None
    assert sync.observe(0.0, 1.0, -1.0, 0.3) is None
    assert sync.observe(1.0, 1.0, 0.0, 0.5) is None  # negative round trip
    assert (sync.offset_s, sync.rtt_max_s, sync.rtt_jitter_s) == before


class PlainSpring:
    """The drift spring computing everything every tick (what DriftSpring did before)."""

    def __init__(self, mapping: DeviceMapping, config: DriftConfig) -> None:
        self.mapping, self.config = mapping, config
        self.force_n = np.zeros(3)
        self.error_device_m = np.zeros(3)

    def set_error(self, error_in_base_m) -> None:
        e = np.asarray(error_in_base_m, dtype=np.float64)
        if np.isfinite(e).all():
            self.error_device_m = self.mapping.vector_to_device(e) / self.mapping.scale

    def step(self, dt_s: float):
        cfg = self.config
        e = self.error_device_m
        mag = float(np.linalg.norm(e))
        want = np.zeros(3)
        if mag > cfg.deadband_m:
            want = e * (cfg.k_n_per_m * (mag - cfg.deadband_m) / mag)
            n = float(np.linalg.norm(want))
            if n > cfg.max_n:
                want *= cfg.max_n / n
        step = want - self.force_n
        room = cfg.slew_n_per_s * max(0.0, dt_s)
        n = float(np.linalg.norm(step))
        if n > room:
            step *= room / n
        self.force_n = self.force_n + step
        return self.force_n


component = st.one_of(
    st.sampled_from([0.0, -0.0, 0.001, -0.003, 0.004, 0.02, -0.05, math.nan, math.inf]),
    st.floats(-0.1, 0.1, allow_nan=False),
)
error = st.tuples(component, component, component)
tick = st.tuples(
    st.one_of(st.just(None), error),  # None: the same error as the last tick
    st.sampled_from([0.001, 0.001, 0.0, -0.001, 0.002, math.nan]),
)


@settings(max_examples=300, deadline=None)
@given(ticks=st.lists(tick, min_size=1, max_size=60), reset_at=st.integers(-1, 60))
def test_the_drift_spring_gives_what_the_full_computation_gives(ticks, reset_at) -> None:
    mapping = DeviceMapping()
    cfg = DriftConfig()
    spring, plain = DriftSpring(mapping, cfg), PlainSpring(mapping, cfg)
    last = (0.0, 0.0, 0.0)
    for i, (err, dt) in enumerate(ticks):
        if i == reset_at:
            spring.reset()
            plain.force_n = np.zeros(3)
            plain.error_device_m = np.zeros(3)
        last = last if err is None else err
        e = np.array(last)
        spring.set_error(e)
        plain.set_error(e)
        got, want = spring.step(dt), plain.step(dt)
        assert got.tobytes() == want.tobytes()
        assert spring.error_device_m.tobytes() == plain.error_device_m.tobytes()


def test_an_empty_inbox_drains_to_nothing_and_a_push_shows_next_drain() -> None:
    inbox = Inbox()
    assert inbox.drain() == []
    pusher = threading.Thread(target=lambda: [inbox.push(bytes([n])) for n in range(100)])
    got: list[bytes] = []
    pusher.start()
    while pusher.is_alive() or len(got) < 100:
        got.extend(inbox.drain())
    pusher.join()
    assert got == [bytes([n]) for n in range(100)]
    assert inbox.drain() == [] and inbox.received == 100


def _validated_clearance(check, q) -> float:
    """PoseCheck.clearance_m as it was: the validated query and its Proximity."""
    from core.kinematics import forward

    pose = forward(check.geom, q)
    prox = check.world.query(pose.segments_in_base, pose.radii_m, check.margin_m + 1e-3)
    return float(prox.signed_distance_m.min()) if len(prox) else math.inf


def _mesh_scene():
    from pathlib import Path

    from core.geometry import MeshShape, Obstacle, Scene

    stl = Path(__file__).resolve().parents[1] / "data" / "box_01_02_03.stl"
    box = Obstacle("box", MeshShape.from_file(stl), np.array([0.22, 0.0, 0.12]), np.eye(3), 0.02)
    return Scene("mesh", (box,), 0.02)


@pytest.mark.parametrize("scene_name", ["corridor", "demo", "empty", "mesh"])
def test_the_target_checks_clearance_is_the_validated_querys(scene_name: str) -> None:
    from app.remote.robot_site import PoseCheck
    from core.geometry import Scene
    from core.kinematics import ArmGeometry

    geom = ArmGeometry.default()
    scene = _mesh_scene() if scene_name == "mesh" else Scene.builtin(scene_name)
    check = PoseCheck(geom, scene, margin_m=0.005)
    assert check.world.compiled == (scene_name != "mesh")
    rng = np.random.default_rng(7)
    home = np.asarray(geom.q_home, dtype=np.float64)
    near = 0
    for _ in range(600):
        q = home + rng.normal(scale=0.7, size=3)
        want = _validated_clearance(check, q)
        assert check.clearance_m(q) == want
        near += math.isfinite(want)
    if scene_name in ("corridor", "demo", "mesh"):
        assert near > 20  # poses within reach of an obstacle were among them
    with pytest.raises(ValueError, match="finite"):
        check.clearance_m(np.array([math.nan, 0.0, 0.0]))


@pytest.mark.parametrize("scene_name", ["corridor", "demo", "empty"])
def test_the_compiled_target_check_takes_the_python_paths_steps_to_the_bit(
    scene_name: str,
) -> None:
    from app.remote.robot_site import PoseCheck
    from core.geometry import Scene
    from core.kinematics import ArmGeometry

    geom = ArmGeometry.default()
    scene = Scene.builtin(scene_name)
    fast = PoseCheck(geom, scene, margin_m=0.005)
    plain = PoseCheck(geom, scene, margin_m=0.005)
    plain._compiled = None  # the Python path: clearances one by one, the bisection here
    assert fast._compiled is not None
    rng = np.random.default_rng(11)
    home = np.asarray(geom.q_home, dtype=np.float64)
    outcomes: set[tuple[bool, bool]] = set()
    for i in range(1500):
        q_from = home + rng.normal(scale=0.6, size=3)
        # Short steps (as the replica sends them) and long ones, some ending at the start.
        q_to = q_from + rng.normal(scale=0.05 if i % 2 else 0.6, size=3) * (i % 7 != 0)
        got, got_cut = fast.limit(q_from, q_to)
        want, want_cut = plain.limit(q_from, q_to)
        assert got_cut == want_cut
        assert np.asarray(got).tobytes() == np.asarray(want).tobytes()
        outcomes.add((want_cut, bool(np.array_equal(want, q_from))))
    if scene_name != "empty":
        # Steps taken whole, cut short, and refused at their start were all among them.
        assert {(False, False), (True, False), (True, True)} <= outcomes


def test_the_compiled_target_check_leaves_bad_input_to_the_validated_path() -> None:
    from app.remote.robot_site import PoseCheck
    from core.geometry import Scene
    from core.kinematics import ArmGeometry

    geom = ArmGeometry.default()
    check = PoseCheck(geom, Scene.builtin("corridor"), margin_m=0.005)
    home = np.asarray(geom.q_home, dtype=np.float64)
    with pytest.raises(ValueError, match="finite"):
        check.limit(home, np.array([math.nan, 0.0, 0.0]))
    with pytest.raises(ValueError, match="shape"):
        check.limit(home, np.zeros(4))


def test_the_compiled_check_is_compiled_when_the_check_is_built_not_in_a_tick() -> None:
    # The operator's engine builds its PoseCheck before the loop ticks; a first call
    # that compiled inside a tick would stall the 1 kHz loop for seconds.
    from app.remote import check_kernel
    from app.remote.robot_site import PoseCheck
    from core.geometry import Scene
    from core.kinematics import ArmGeometry

    geom = ArmGeometry.default()
    check = PoseCheck(geom, Scene.builtin("corridor"), margin_m=0.005)
    signatures = getattr(check_kernel.limit_kernel, "signatures", None)
    if signatures is None:
        pytest.skip("numba is not in use: nothing is compiled")
    assert len(signatures) >= 1
    before = list(signatures)
    # What the replica passes: its last target and the new one, float64 arrays.
    home = np.asarray(geom.q_home, dtype=np.float64)
    check.limit(home.copy(), np.asarray([0.1, 0.2, -0.3]) + home)
    check.limit(np.asarray(home.tolist()), [0.0, 0.1, 0.2])
    assert list(check_kernel.limit_kernel.signatures) == before  # nothing new to compile

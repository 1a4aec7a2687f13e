"""``fuzzyforce bench --section remote``: the two sites over Zenoh on loopback, emulated link.

Two measurements per case (round trip 0, 50, 100, 200, 500 and 1,000 ms, each with
20 % jitter and 5 % loss per direction):

**The case run** (accuracy, passivity, safety). The robot's site
(:class:`app.remote.robot_site.RobotSite`: gate, guard, collision world, simulated
NXT arm) and the operator's site (:class:`app.remote.operator_site.RemoteArm` with its
servo replica, the control step, the drift spring, the passivity controller, and the
simulated Falcon held by the simulated person walking the corridor task,
:func:`app.assemble.operator_for`) each have their own Zenoh session; the sessions
talk over TCP on 127.0.0.1, and each site's incoming messages pass the seeded link
emulator (:class:`app.remote.transport.Inbox`). Time is simulated (1 kHz operator
ticks, the arm's 50 Hz servo) and the run is held in lock step with the network: after
each message is put, the run waits until the other session's subscriber has it, so
every message crosses the real Zenoh path and is stamped at its simulated send time.
A seed gives one run whatever the machine's load. Each case runs the settle (the arm
goes from home to the task's start), then ``task_s`` of the task, then an outage of
the operator → robot link to measure the robot's hold.

Per case: ``energy_min_j`` (the passivity observer's lowest energy at the device
port), ``oscillation`` (a spectral peak of the device force above the hand's band:
the largest power density above 15 Hz more than 10x the band's median and that band
holding over 5 % of the force's non-DC power), ``force_rms_error_pct`` (RMS of the
device force's difference against the undelayed, lossless run with the same seed, over
the task, in percent of that run's RMS force), ``collisions`` (robot servo ticks with
the true arm pose inside an obstacle), ``hold_after_loss_ms`` (last fresh target to the
gate's hold), ``operator_tick_us_p99`` (wall time of one operator tick's work).

Where the force error comes from. The field is computed from the arm pose the
operator's site predicts from the grip, so for the same hand motion the link changes
the rendered force only through the drift spring, the passivity controller's damping
and the inverse kinematics' branch hint. ``force_rms_error_open_loop_pct`` measures
that part: the same case with the undelayed run's grip positions replayed (the person
no longer answers). The rest of ``force_rms_error_pct`` is the person's different
answer: they steer by the arm they see (the predictive display), whose model-error
term (encoder steps of one or two counts, the arm lagging near the margin) changes when
a delayed state lands, a one-way delay later than in the undelayed run; a millimetre of
different path near an obstacle, where the field is stiff, is a tenth of a newton.
``floor`` shows the size of that closed-loop sensitivity: a clean 2 ms link, which also
starts the task 2 ms later against the arm's 20 ms servo grid (``force_rms_error_pct``),
and the same link with the task started on the undelayed run's tick
(``force_rms_error_same_phase_pct``).

**The lateness run** (``operator_lateness_us_p99``). The console's own loop process
runs :class:`app.remote.operator_site.OperatorEngine` on the wall clock (its 1 kHz
deadline scheduler, the simulated Falcon and demo hand), connected over Zenoh to a
robot site ticking on the wall clock in this process, both through the emulator with
the case's link; ``operator_lateness_us_p99`` is the loop's lateness p99 over its last
second, and beside it the local console's two other lateness figures over the case's run:
``operator_rate_hz`` and ``operator_late_1ms_pct`` (ticks that started more than 1 ms
late), with the tick's work in ``lateness_run``. They are wall-clock figures: they
depend on the machine's load, so ``local_loop`` holds the single-machine console loop's
figures measured the same way in the same run, once before the operator's loop and
once after it (``local_lateness_us_p99``: their two lateness p99s). ``floor_2x`` is the
machine's floor for a tick of the operator's size (:func:`floor_lateness`: the fixed
workload of :mod:`app.bench.floor` twice a tick, the operator's tick being about twice
the local one's), read the same way once per case: a reference that judges nothing.
"""

from __future__ import annotations

import math
import socket
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from app.assemble import Settings, assemble, motor_map_for, operator_for
from app.remote.emulator import Impairment, LinkEmulator
from app.remote.messages import SceneReply, decode
from app.remote.operator_site import DriftSpring, RemoteArm
from app.remote.robot_gate import GateConfig
from app.remote.robot_site import RobotSite
from app.remote.transport import LinkConfig, OperatorEndpoint, RobotEndpoint
from core.geometry import Scene
from core.kinematics import forward
from core.passivity import PassivityConfig, PassivityController
from core.step import Controller
from drivers.sim.arm import SimArm
from drivers.sim.falcon import ScriptedHand, SimFalcon

RTTS_MS = (0, 50, 100, 200, 500, 1000)
JITTER_PCT = 20.0
LOSS_PCT = 5.0
#: The arm goes from home to the task's start while the hand holds the grip there.
SETTLE_S = 1.5
#: How long one wait for a message to cross Zenoh may take before it counts as lost, s.
DELIVERY_TIMEOUT_S = 2.0


class _SimClock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _wait(cond: Callable[[], bool], timeout_s: float) -> bool:
    end = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > end:
            return False
        time.sleep(20e-6)
    return True


def _delivered(inbox: Any, count: int) -> bool:
    """Wait until ``inbox`` has received ``count`` payloads from its Zenoh subscriber."""
    return _wait(lambda: inbox.received >= count, DELIVERY_TIMEOUT_S)


def _impairments(
    rtt_ms: float, jitter_pct: float, loss_pct: float, outage: tuple[float, float] | None
) -> tuple[Impairment | None, Impairment | None]:
    """(operator → robot, robot → operator); None: the plain link."""
    if rtt_ms <= 0 and loss_pct <= 0 and outage is None:
        return None, None
    imp = Impairment.round_trip(rtt_ms / 1e3, jitter_pct, loss_pct)
    outages = () if outage is None else (outage,)
    to_robot = Impairment(imp.delay_s, imp.jitter_s, imp.loss, outages=outages)
    back = None if rtt_ms <= 0 and loss_pct <= 0 else imp
    return to_robot, back


def run_case(
    rtt_ms: float,
    jitter_pct: float,
    loss_pct: float,
    seed: int,
    task_s: float,
    outage_s: float = 0.5,
    settle_s: float = SETTLE_S,
    replay: np.ndarray | None = None,
) -> dict[str, Any]:
    """One case on simulated time over two Zenoh sessions on loopback (see the module).

    ``replay``: (N, 3) grip positions over the task (another run's ``grips``, device
    frame, metres). The grip then follows them instead of the simulated person, who
    no longer answers what they see and feel: the force then differs from that run's
    only by what the link does to the rendering itself.
    """
    asm = assemble(Settings(scene="corridor"))
    cfg = asm.controller.config
    ctl = Controller(asm.arm, asm.scene, asm.mapping, cfg)
    source = asm.sources["dynamic"]
    clock = _SimClock()
    # The settle gives the arm the local run's time to reach the start after the first
    # round trip (no target can arrive sooner).
    settle_s = settle_s + rtt_ms / 1e3
    # The outage lasts until what was in flight has landed and the hold has come.
    outage_s = max(outage_s, 0.3 + 0.75 * rtt_ms / 1e3)
    seconds = settle_s + task_s + outage_s
    outage = (settle_s + task_s, seconds + 10.0)
    to_robot, back = _impairments(rtt_ms, jitter_pct, loss_pct, outage)
    arm = SimArm(motor_map_for(asm.arm), "usb")
    period = 1.0 / arm.info.rates_hz["servo"]
    gate = GateConfig(servo_period_s=period)
    site = RobotSite(None, arm, asm.scene, gate, margin_m=0.005)
    ep = f"tcp/127.0.0.1:{free_port()}"
    robot_ep = RobotEndpoint(
        LinkConfig(listen=(ep,)), site.scene_reply, impairment=to_robot, seed=seed, clock=clock
    )
    site.endpoint = robot_ep
    op_ep: OperatorEndpoint | None = None
    try:
        op_ep = OperatorEndpoint(
            LinkConfig(connect=(ep,)), impairment=back, seed=seed + 7, clock=clock
        )
        if not _wait(lambda: robot_ep.ready and op_ep is not None and op_ep.ready, 10.0):
            raise RuntimeError("the two Zenoh sessions did not meet on loopback")
        return _run(
            asm, ctl, source, clock, site, robot_ep, op_ep, period, seed, settle_s, seconds,
            outage, replay,
        )  # fmt: skip
    finally:
        if op_ep is not None:
            op_ep.close()
        site.close()


def _run(
    asm: Any,
    ctl: Controller,
    source: Any,
    clock: _SimClock,
    site: RobotSite,
    robot_ep: RobotEndpoint,
    op_ep: OperatorEndpoint,
    period: float,
    seed: int,
    settle_s: float,
    seconds: float,
    outage: tuple[float, float],
    replay: np.ndarray | None = None,
) -> dict[str, Any]:
    remote = RemoteArm(op_ep, asm.arm, period, clock=clock)
    # The operator's replica of the world, from the robot's scene queryable over Zenoh.
    raw = op_ep.fetch_scene(timeout_s=5.0)
    reply = None if raw is None else decode(raw)
    if not isinstance(reply, SceneReply):
        raise RuntimeError("the robot's scene queryable did not answer over Zenoh")
    remote.use_scene(Scene.from_dict(reply.scene), reply.margin_m)
    drift = DriftSpring(ctl.mapping)
    limit = float(ctl.config.force_limit_n)
    pc = PassivityController(PassivityConfig(limit_n=limit))
    person = operator_for(asm, seed)
    falcon = SimFalcon(None, max_force_n=min(limit, 8.9))
    falcon.open()
    start = person.path_in_device[0].copy()
    falcon.attach_operator(ScriptedHand(lambda _t: start))
    dt = 0.001
    n = round(seconds / dt)
    k_task = round(settle_s / dt)
    forces = np.zeros((n, 3))
    grips = np.zeros((n, 3))
    tick_us = np.zeros(n)
    state = ctl.initial_state()
    force = np.zeros(3)
    next_robot = 0.0
    collisions = 0
    hold_at = math.inf
    last_fresh = -math.inf
    states_sent = targets_sent = 0
    undelivered = 0
    world = site.world
    for k in range(n):
        t = k * dt
        clock.t = t
        if k == k_task and replay is None:
            falcon.attach_operator(person)
        if t >= next_robot - 1e-12:
            before = site.gate.last_fresh_s
            site.tick(t, period)
            states_sent += 1
            if not _delivered(op_ep.states, states_sent):
                undelivered += 1
                states_sent = op_ep.states.received
            if site.gate.last_fresh_s != before:
                last_fresh = site.gate.last_fresh_s
                hold_at = math.inf  # a fresh target: the hold that counts comes after it
            if t >= outage[0] and site.gate.mode == "holding" and hold_at == math.inf:
                hold_at = t
            pose = forward(asm.arm, arm_true_q(site))
            prox = world.query(pose.segments_in_base, pose.radii_m, 1e-3)
            if len(prox) and float(prox.signed_distance_m.min()) < 0.0:
                collisions += 1
            next_robot += period
        w0 = time.perf_counter()
        hr = falcon.exchange(force, t)
        p = np.asarray(hr.position_m, dtype=np.float64)
        if replay is not None and k >= k_task:
            p = np.asarray(replay[min(k - k_task, len(replay) - 1)], dtype=np.float64)
        grips[k] = p
        reading = remote.read(t)
        q_meas = reading.q_rad if reading.fresh else None
        if k % 20 == 0:  # the view at the arm's rate: the model's arm (a predictive display)
            tip = forward(asm.arm, remote.predicted_q_rad).tip_in_base
            falcon.observe_tip(asm.mapping.to_device(tip), t)
        result, state = ctl.step(state, p, dt, source, q_meas)
        drift.set_error(remote.tracking_error_m)
        f = np.asarray(result.device_force_n, dtype=np.float64) + drift.step(dt)
        out = pc.step(f, p, dt).force_n
        norm = float(np.linalg.norm(out))
        if norm > limit:
            out = out * (limit / norm)
        force = out
        forces[k] = out
        seq0 = remote.targets_sent
        remote.set_target(result.ik.q_rad, t)
        tick_us[k] = (time.perf_counter() - w0) * 1e6
        if remote.targets_sent != seq0:
            targets_sent += 1
            if not _delivered(robot_ep.targets, targets_sent):
                undelivered += 1
                targets_sent = robot_ep.targets.received
    return {
        "forces": forces[k_task:],
        "grips": grips[k_task:],
        "energy_min_j": pc.min_energy_j,
        "dissipated_j": pc.dissipated_j,
        "collisions": collisions,
        "hold_after_loss_ms": (hold_at - last_fresh) * 1e3 if math.isfinite(hold_at) else None,
        "operator_tick_us_p99": float(np.percentile(tick_us, 99.0)),
        "robot_taken": site.gate.stats.taken,
        "robot_stale": site.gate.stats.stale,
        "robot_reordered": site.gate.stats.reordered,
        "robot_holds": site.gate.stats.holds,
        "robot_age_bound_ms": site.gate.age_bound_s * 1e3,
        "collision_refused": site.stats.collision_refused,
        "servo_period_ms": period * 1e3,
        "zenoh_states": op_ep.states.received,
        "zenoh_targets": robot_ep.targets.received,
        "zenoh_undelivered": undelivered,
        "replica_matched": remote.replica.matched,
        "replica_refused": remote.replica.refused,
        "task_progress": float(person.progress),
    }


def arm_true_q(site: RobotSite) -> np.ndarray:
    """The simulated arm's true pose (the collision count's ground truth)."""
    return np.asarray(site.arm.true_q_rad, dtype=np.float64)  # type: ignore[attr-defined]


def _high_band(forces: np.ndarray, dt_s: float, band_hz: float) -> tuple[np.ndarray, float]:
    """(power spectrum above ``band_hz``, total non-DC power) of the force."""
    x = forces - forces.mean(axis=0)
    spec = (np.abs(np.fft.rfft(x, axis=0)) ** 2).sum(axis=1)
    freqs = np.fft.rfftfreq(len(x), dt_s)
    return spec[freqs > band_hz], float(spec[1:].sum())


def hf_power_ratio(
    forces: np.ndarray, ref: np.ndarray, dt_s: float = 0.001, band_hz: float = 15.0
) -> float:
    """Power of the force above the hand's band, relative to the undelayed run's."""
    n = min(len(forces), len(ref))
    hi, _ = _high_band(forces[:n], dt_s, band_hz)
    hi_ref, _ = _high_band(ref[:n], dt_s, band_hz)
    den = float(hi_ref.sum())
    return float(hi.sum()) / den if den > 0 else math.inf


def oscillation(
    forces: np.ndarray,
    dt_s: float = 0.001,
    band_hz: float = 15.0,
    ref: np.ndarray | None = None,
) -> bool:
    """A spectral peak of the force above the hand's band that the link put there.

    A peak: the largest power density above ``band_hz`` more than 10x the band's
    median, and the band holding over 5 % of the force's non-DC power. The person's
    tremor (8-12 Hz) makes harmonics above the band through the field itself, so with
    ``ref`` (the undelayed run, same seed) the band's power must also be more than
    twice the reference's: a peak the hand makes without the link is the hand's.
    """
    hi, total = _high_band(forces, dt_s, band_hz)
    if total <= 0.0 or hi.size == 0:
        return False
    peak = bool(hi.max() > 10.0 * float(np.median(hi)) and float(hi.sum()) > 0.05 * total)
    if not peak or ref is None:
        return peak
    return hf_power_ratio(forces, ref, dt_s, band_hz) > 2.0


# ------------------------------------------------------------------ lateness on the wall clock


class _DelayedStates:
    """The robot site's endpoint with its outgoing states through a link emulator.

    The lateness run keeps one console loop process for every case; the emulator on
    the operator's incoming states lives in that process, so here the robot → operator
    leg is emulated at the sender instead (the loop cannot tell where the delay was
    added). Everything else is the real endpoint's.
    """

    def __init__(self, endpoint: RobotEndpoint, seed: int) -> None:
        self.endpoint = endpoint
        self.targets = endpoint.targets
        self.commands = endpoint.commands
        self.emulator = LinkEmulator(None, seed)
        self.lock = threading.Lock()

    @property
    def other_alive(self) -> bool:
        return self.endpoint.other_alive

    def publish_state(self, payload: bytes) -> None:
        with self.lock:
            self.emulator.send(payload, time.monotonic())

    def publish_event(self, payload: bytes) -> None:
        self.endpoint.publish_event(payload)

    def pump(self) -> None:
        with self.lock:
            due = self.emulator.due(time.monotonic())
        for payload in due:
            self.endpoint.publish_state(payload)

    def close(self) -> None:
        self.endpoint.close()


def _robot_loop(
    site: RobotSite, shim: _DelayedStates, stop: threading.Event, period: float
) -> None:
    """Tick the site every servo period on the wall clock; send due states every ms."""
    next_t = time.monotonic()
    last = next_t
    while not stop.is_set():
        now = time.monotonic()
        if now >= next_t:
            site.tick(now, now - last if now > last else period)
            last = now
            next_t = max(next_t + period, now)
        shim.pump()
        stop.wait(0.001)


def _loop_figures(start: dict[str, Any], end: dict[str, Any]) -> dict[str, Any]:
    """The console's three lateness figures between two loop snapshots (and the tick's
    work): the last second's lateness p99, the rate and the share of ticks > 1 ms late
    over the interval, the last second's tick work p50/p99."""
    a, b = start["loop"], end["loop"]
    ticks = b["ticks"] - a["ticks"]
    dt = float(end["t_s"]) - float(start["t_s"])  # the loop's own clock
    return {
        "lateness_us_p99": float(b["lateness_us_p99_window"]),
        "rate_hz": ticks / dt if dt > 0 else 0.0,
        "late_1ms_pct": 100.0 * (b["late_1ms_ticks"] - a["late_1ms_ticks"]) / max(1, ticks),
        "tick_us_p50": float(b["step_us_p50"]),
        "tick_us_p99": float(b["step_us_p99"]),
    }


def _loop_windows(options: dict[str, Any], windows: int, run_s: float) -> list[dict[str, Any]]:
    """The console's loop process with ``options``: a second of warm-up, then
    :func:`_loop_figures` over each of ``windows`` intervals of ``run_s`` in a row."""
    from app.console.loop.process import LoopProcess

    loop = LoopProcess(options)
    out: list[dict[str, Any]] = []
    try:
        loop.start(timeout_s=240.0)
        time.sleep(1.0)
        for _ in range(windows):
            first = loop.snapshot()
            time.sleep(run_s)
            out.append(_loop_figures(first, loop.snapshot()))
        return out
    finally:
        loop.stop()


def _local_lateness(run_s: float) -> dict[str, Any]:
    """The single-machine console loop (its default engine, simulated devices) over
    ``run_s`` after a second's warm-up (:func:`_loop_figures`; the lateness p99 is its
    last second's): the figures the operator's loop is held to, measured in the same
    bench run beside it."""
    from app.console.settings import Settings as ConsoleSettings

    return _loop_windows(ConsoleSettings(viser=False).loop_options(), 1, run_s)[0]


def floor_lateness(windows: int, run_s: float, repeats: int = 2) -> list[dict[str, Any]]:
    """The machine's floor for a tick of the operator's size: the console's loop process
    with :class:`app.bench.floor.FixedWorkEngine` running its fixed workload ``repeats``
    times a tick, read ``windows`` times in a row exactly as each operator case is (a
    second of warm-up once, then :func:`_loop_figures` over each ``run_s``). A reference
    beside the cases: it judges nothing."""
    from app.bench.floor import FLOOR_VERSION
    from app.bench.loop import FLOOR_ENGINE
    from app.console.settings import Settings as ConsoleSettings

    options = {
        **ConsoleSettings(viser=False).loop_options(),
        "engine": FLOOR_ENGINE,
        "floor_repeats": repeats,
    }
    return [
        {**figures, "repeats": repeats, "floor_version": FLOOR_VERSION}
        for figures in _loop_windows(options, windows, run_s)
    ]


def operator_lateness(
    rtts_ms: tuple[float, ...], jitter_pct: float, loss_pct: float, seed: int, run_s: float
) -> list[dict[str, Any]]:
    """The console loop's lateness p99 with the operator engine, one figure per case.

    One loop process (its start compiles and warms up once), one robot site; for each
    case both legs of the link are re-configured, the link settles for a round trip
    and a second, then the loop runs ``run_s`` and its last second's p99 is read.
    """
    from app.console.loop.process import LoopProcess
    from app.console.settings import Settings as ConsoleSettings

    asm = assemble(Settings(scene="corridor"))
    arm = SimArm(motor_map_for(asm.arm), "usb")
    period = 1.0 / arm.info.rates_hz["servo"]
    site = RobotSite(None, arm, asm.scene, GateConfig(servo_period_s=period), margin_m=0.005)
    ep = f"tcp/127.0.0.1:{free_port()}"
    stop = threading.Event()
    thread: threading.Thread | None = None
    loop: Any = None
    out: list[dict[str, Any]] = []
    try:
        real = RobotEndpoint(
            LinkConfig(listen=(ep,)), site.scene_reply, impairment=Impairment(), seed=seed
        )
        shim = _DelayedStates(real, seed + 7)
        site.endpoint = shim  # type: ignore[assignment]
        thread = threading.Thread(target=_robot_loop, args=(site, shim, stop, period), daemon=True)
        thread.start()
        options = {
            **ConsoleSettings(viser=False).loop_options(),
            "engine": "app.remote.operator_site:OperatorEngine",
            "remote": {"link": LinkConfig(connect=(ep,)), "impairment": None, "seed": seed},
        }
        loop = LoopProcess(options)
        loop.start(timeout_s=240.0)
        for rtt in rtts_ms:
            to_robot, back = _impairments(rtt, jitter_pct, loss_pct, None)
            emu = real.targets.emulator
            assert emu is not None
            emu.configure(to_robot or Impairment())
            with shim.lock:
                shim.emulator.configure(back or Impairment())
            end = time.monotonic() + 30.0
            time.sleep(rtt / 1e3 + 1.0)
            snap = loop.snapshot()
            while snap.get("remote", {}).get("robot_mode") != "tracking":
                if time.monotonic() > end:
                    break
                time.sleep(0.1)
                snap = loop.snapshot()
            first = loop.snapshot()
            time.sleep(run_s)
            snap = loop.snapshot()
            remote = snap.get("remote", {})
            figures = _loop_figures(first, snap)
            out.append(
                {
                    "operator_lateness_us_p99": figures["lateness_us_p99"],
                    "operator_rate_hz": figures["rate_hz"],
                    "operator_late_1ms_pct": figures["late_1ms_pct"],
                    "operator_tick_us_p50": figures["tick_us_p50"],
                    "operator_tick_us_p99": figures["tick_us_p99"],
                    "operator_status": snap.get("status"),
                    "robot_mode_seen": remote.get("robot_mode"),
                    "rtt_ms_seen": remote.get("rtt_ms"),
                }
            )
        return out
    finally:
        if loop is not None:
            loop.stop()
        stop.set()
        if thread is not None:
            thread.join(5.0)
        site.close()


# ------------------------------------------------------------------ the section


def _pooled_error_pct(runs: list[dict[str, Any]], refs: list[np.ndarray]) -> float:
    """RMS of the force difference over every seed's task, in % of the references' RMS."""
    num = den = 0.0
    for r, ref_f in zip(runs, refs, strict=True):
        f = r["forces"][: len(ref_f)]
        num += float(((f - ref_f) ** 2).sum())
        den += float((ref_f**2).sum())
    return 100.0 * math.sqrt(num / den) if den > 0 else 0.0


def _case_row(
    rtt: float,
    jitter: float,
    loss: float,
    runs: list[dict[str, Any]],
    refs: list[np.ndarray] | None = None,
) -> dict[str, Any]:
    holds = [r["hold_after_loss_ms"] for r in runs]
    pairs = list(zip(runs, refs or [None] * len(runs), strict=True))
    return {
        "rtt_ms": rtt,
        "jitter_pct": jitter,
        "loss_pct": loss,
        "energy_min_j": min(r["energy_min_j"] for r in runs),
        "oscillation": any(oscillation(r["forces"], ref=f) for r, f in pairs),
        "hf_power_vs_local": None
        if refs is None
        else max(hf_power_ratio(r["forces"], f) for r, f in pairs),
        "collisions": sum(r["collisions"] for r in runs),
        "hold_after_loss_ms": None if any(h is None for h in holds) else max(holds),
        "operator_tick_us_p99": max(r["operator_tick_us_p99"] for r in runs),
        "dissipated_j": max(r["dissipated_j"] for r in runs),
        "robot_taken": sum(r["robot_taken"] for r in runs),
        "robot_stale": sum(r["robot_stale"] for r in runs),
        "robot_reordered": sum(r["robot_reordered"] for r in runs),
        "robot_holds": sum(r["robot_holds"] for r in runs),
        "robot_age_bound_ms": max(r["robot_age_bound_ms"] for r in runs),
        "collision_refused": sum(r["collision_refused"] for r in runs),
        "servo_period_ms": runs[0]["servo_period_ms"],
        "zenoh_states": sum(r["zenoh_states"] for r in runs),
        "zenoh_targets": sum(r["zenoh_targets"] for r in runs),
        "zenoh_undelivered": sum(r["zenoh_undelivered"] for r in runs),
        "task_progress_min": min(r["task_progress"] for r in runs),
    }


def section_remote(opts: Any) -> dict[str, Any]:
    """The section for ``fuzzyforce bench`` (see the module).

    Full: three seeds, 8.5 s of the task each (the whole corridor), 2 s lateness runs.
    ``--quick``: one seed, 2.5 s of the task, 1.2 s lateness runs.
    """
    quick = bool(opts.quick)
    task_s = 2.5 if quick else 8.5
    lateness_s = 1.2 if quick else 2.0
    base = int(opts.seed)
    seeds = [base] if quick else [base, base + 1, base + 2]
    n_task = round(task_s / 0.001)
    w0 = time.perf_counter()
    refs_runs = [run_case(0.0, 0.0, 0.0, s, task_s) for s in seeds]
    refs = [r["forces"][:n_task] for r in refs_runs]
    ref_rms = math.sqrt(sum(float((f**2).sum()) for f in refs) / sum(len(f) for f in refs))
    local = {
        **_case_row(0, 0.0, 0.0, refs_runs),
        "force_rms_n": ref_rms,
        "seconds_wall": time.perf_counter() - w0,
    }
    # The closed loop's own sensitivity: a 2 ms round trip, no jitter, no loss. The person
    # answers what they see and feel, so any change (this one is far below a servo
    # period) moves the trajectory; a case's error is only meaningful above this floor.
    w0 = time.perf_counter()
    floor_runs = [run_case(2.0, 0.0, 0.0, s, task_s) for s in seeds]
    # The same link with the task started on the undelayed run's tick (the settle 2 ms
    # shorter): what the 2 ms link does, without the 2 ms shift against the servo grid.
    same_phase = [run_case(2.0, 0.0, 0.0, s, task_s, settle_s=SETTLE_S - 0.002) for s in seeds]
    floor = {
        "rtt_ms": 2.0,
        "jitter_pct": 0.0,
        "loss_pct": 0.0,
        "force_rms_error_pct": _pooled_error_pct(floor_runs, refs),
        "force_rms_error_same_phase_pct": _pooled_error_pct(same_phase, refs),
        # Messages whose crossing outlasted the wait (a loaded machine): the run is then
        # no longer the seed's alone; 0 in a clean run.
        "zenoh_undelivered": sum(r["zenoh_undelivered"] for r in floor_runs + same_phase),
        "seconds_wall": time.perf_counter() - w0,
    }
    cases = []
    for rtt in RTTS_MS:
        w0 = time.perf_counter()
        runs = [run_case(float(rtt), JITTER_PCT, LOSS_PCT, s, task_s) for s in seeds]
        row = _case_row(rtt, JITTER_PCT, LOSS_PCT, runs, [r["forces"] for r in refs_runs])
        per_seed = [_pooled_error_pct([r], [f]) for r, f in zip(runs, refs, strict=True)]
        row["force_rms_error_pct"] = _pooled_error_pct(runs, refs)
        row["force_rms_error_pct_per_seed"] = per_seed
        # The same link with the undelayed run's hand motion replayed: the error the
        # link puts into the rendering itself, without the person's different answer.
        replays = [
            run_case(float(rtt), JITTER_PCT, LOSS_PCT, s, task_s, replay=r["grips"])
            for s, r in zip(seeds, refs_runs, strict=True)
        ]
        row["force_rms_error_open_loop_pct"] = _pooled_error_pct(replays, refs)
        row["collisions_open_loop"] = sum(r["collisions"] for r in replays)
        row["operator_lateness_us_p99"] = None
        row["seconds_wall"] = time.perf_counter() - w0
        cases.append(row)
    w0 = time.perf_counter()
    local_before = _local_lateness(lateness_s)
    late = operator_lateness(
        tuple(float(r) for r in RTTS_MS), JITTER_PCT, LOSS_PCT, base, lateness_s
    )
    floor_2x = floor_lateness(len(RTTS_MS), lateness_s, repeats=2)
    local_after = _local_lateness(lateness_s)
    for row, lr in zip(cases, late, strict=True):
        row["operator_lateness_us_p99"] = lr["operator_lateness_us_p99"]
        row["operator_rate_hz"] = lr["operator_rate_hz"]
        row["operator_late_1ms_pct"] = lr["operator_late_1ms_pct"]
        row["local_lateness_us_p99"] = [
            local_before["lateness_us_p99"],
            local_after["lateness_us_p99"],
        ]
        row["local_loop"] = [local_before, local_after]
        row["lateness_run"] = lr
    lateness_wall = time.perf_counter() - w0
    return {
        "cases": cases,
        "local": local,
        "floor": floor,
        "seeds": seeds,
        "task_s": task_s,
        "settle_s": SETTLE_S,
        "lateness_run_s": lateness_s,
        "lateness_seconds_wall": lateness_wall,
        "floor_2x": floor_2x,
        "energy_min_j_worst": min(c["energy_min_j"] for c in cases),
        "collisions_total": sum(c["collisions"] for c in cases),
        "hand": "the simulated person (drivers.sim.person) on the corridor task",
        "transport": "two Zenoh sessions, peer mode, TCP on 127.0.0.1, emulator on each "
        "site's incoming messages; case runs on simulated time in lock step with Zenoh",
    }

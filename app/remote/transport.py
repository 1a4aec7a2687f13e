"""The Zenoh link between the robot's site and the operator's site.

Key space, under ``<prefix>/<pair>/`` (``pair`` names one robot-operator pair, so
several can share a router):

* ``robot/state`` — :class:`~app.remote.messages.JointState`, robot → operator, at the
  servo rate, best effort (a lost state is replaced by the next one);
* ``robot/event`` — :class:`~app.remote.messages.EStop` from the robot's site, reliable;
* ``robot/scene`` — a queryable answering :class:`~app.remote.messages.SceneReply`: a
  late or reconnecting operator asks it, and asks again when the state's
  ``scene_revision`` changes;
* ``operator/target`` — :class:`~app.remote.messages.ArmTarget`, best effort;
* ``operator/command`` — rules, parameters, method, e-stop and reset, reliable;
* ``alive/robot``, ``alive/operator`` — liveliness tokens: each side subscribes to the
  other's with history, so it learns at once whether the other is there, and is told
  when the other's session goes away (closed, crashed, or its link timed out).

Every subscriber hands its payloads to an :class:`Inbox`, which puts the seeded
link emulator (:class:`app.remote.emulator.LinkEmulator`) between Zenoh and the code
that reads: with no impairment it is a plain queue. Commands get the emulated delay
and jitter but never its loss (they travel on Zenoh's reliable channel, where loss
shows as delay).

:class:`LinkConfig` is the ``[zenoh]`` table of the settings file. Multicast scouting
is always off (sites name their endpoints; nothing is sent to the LAN), and any
endpoint off loopback requires Zenoh's user/password authentication.
"""

from __future__ import annotations

import contextlib
import ipaddress
import json
import threading
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, SecretStr, field_validator, model_validator

from app.remote.emulator import Impairment, LinkEmulator

Clock = Callable[[], float]

_PROTOCOLS = ("tcp", "udp", "tls", "quic")


class LinkConfig(BaseModel):
    """How this site's Zenoh session connects (the ``[zenoh]`` table of the settings file).

    Attributes:
        mode: ``peer`` or ``client``; None (the default): ``peer`` for a site that
            listens, ``client`` for one that only connects (to a router or to the
            listening site). Two peers that only connect to a router did not reach
            each other with this Zenoh (1.10) and multicast scouting off; clients do.
        connect: endpoints to connect to, e.g. ``tcp/192.0.2.7:7447`` (a router or the
            other site).
        listen: endpoints to listen on (the site the other one connects to).
        user, password: Zenoh user/password credentials this session presents.
        dictionary_file: ``user:password`` lines this session accepts from others
            (the listening side; plain or sha256 passwords, as Zenoh reads them).
        connect_timeout_s: how long opening the session waits for its first
            connection, seconds (-1: forever). A client that gets none fails to open; a
            link lost later is retried for ever.
        prefix: first key segment.
        pair: second key segment: the name of this robot-operator pair.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    mode: Literal["peer", "client"] | None = None
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    user: str | None = None
    password: SecretStr | None = None
    dictionary_file: Path | None = None
    connect_timeout_s: float = Field(default=10.0, ge=-1.0)
    prefix: str = Field(default="fuzzyforce", pattern=r"^[A-Za-z0-9_-]+$")
    pair: str = Field(default="default", pattern=r"^[A-Za-z0-9_-]+$")

    @field_validator("connect", "listen")
    @classmethod
    def _check_endpoints(cls, value: tuple[str, ...]) -> tuple[str, ...]:
        for ep in value:
            proto, sep, rest = ep.partition("/")
            if not sep or proto not in _PROTOCOLS or not rest:
                raise ValueError(
                    f"{ep!r}: an endpoint is PROTO/HOST:PORT with PROTO in {_PROTOCOLS}"
                )
        return value

    @field_validator("dictionary_file")
    @classmethod
    def _check_dictionary(cls, value: Path | None) -> Path | None:
        if value is not None and not value.is_file():
            raise ValueError(f"no such file: {value}")
        return value

    @model_validator(mode="after")
    def _check_auth(self) -> LinkConfig:
        if (self.user is None) != (self.password is None):
            raise ValueError("user and password: give both or neither")
        if not self.connect and not self.listen:
            raise ValueError("connect/listen: give at least one endpoint")
        if self.session_mode == "client" and not self.connect:
            raise ValueError("connect: a client needs a router to connect to")
        off = [ep for ep in (*self.connect, *self.listen) if not is_loopback_endpoint(ep)]
        if off and self.user is None:
            raise ValueError(
                f"user: endpoints off loopback ({', '.join(off)}) need Zenoh authentication "
                "(user and password; the listening side also a dictionary_file)"
            )
        if self.listen and self.user is not None and self.dictionary_file is None:
            raise ValueError(
                "dictionary_file: a site that listens with authentication needs the "
                "credentials it accepts"
            )
        return self

    @staticmethod
    def for_endpoint(endpoint: str, listen: bool, **extra: Any) -> LinkConfig:
        """A config from the command line's ``--zenoh ENDPOINT`` (listen or connect)."""
        key = "listen" if listen else "connect"
        return LinkConfig(**{key: (endpoint,)}, **extra)

    @property
    def session_mode(self) -> str:
        """The Zenoh mode this site's session runs in."""
        if self.mode is not None:
            return self.mode
        return "peer" if self.listen else "client"

    def keys(self) -> Keys:
        return Keys(f"{self.prefix}/{self.pair}")

    def zenoh_config(self) -> Any:
        """The :class:`zenoh.Config` for this site's session."""
        import zenoh

        cfg = zenoh.Config()
        cfg.insert_json5("mode", json.dumps(self.session_mode))
        cfg.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
        cfg.insert_json5("listen/endpoints", json.dumps(list(self.listen)))
        # Never scout by multicast: the sites name their endpoints.
        cfg.insert_json5("scouting/multicast/enabled", "false")
        # Retry a lost router or peer for ever; a reconnect comes within a second of
        # the other side's return.
        timeout_ms = -1 if self.connect_timeout_s < 0 else round(self.connect_timeout_s * 1e3)
        cfg.insert_json5("connect/timeout_ms", str(timeout_ms))
        cfg.insert_json5("connect/exit_on_failure", "false")
        cfg.insert_json5(
            "connect/retry", json.dumps({"period_init_ms": 200, "period_max_ms": 1000})
        )
        if self.user is not None and self.password is not None:
            auth: dict[str, str] = {
                "user": self.user,
                "password": self.password.get_secret_value(),
            }
            if self.dictionary_file is not None:
                auth["dictionary_file"] = str(self.dictionary_file)
            cfg.insert_json5("transport/auth/usrpwd", json.dumps(auth))
        return cfg


def is_loopback_endpoint(endpoint: str) -> bool:
    """True when an endpoint's host is a loopback address or ``localhost``."""
    _, _, rest = endpoint.partition("/")
    addr = rest.split("?")[0].split("#")[0]
    host = addr[1 : addr.find("]")] if addr.startswith("[") else addr.rsplit(":", 1)[0]
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class Keys:
    """The key expressions of one robot-operator pair."""

    def __init__(self, root: str) -> None:
        self.root = root
        self.state = f"{root}/robot/state"
        self.robot_event = f"{root}/robot/event"
        self.scene = f"{root}/robot/scene"
        self.target = f"{root}/operator/target"
        self.command = f"{root}/operator/command"
        self.alive_robot = f"{root}/alive/robot"
        self.alive_operator = f"{root}/alive/operator"


class Inbox:
    """Payloads from a Zenoh subscriber, through the link emulator, to the reader.

    Zenoh's callback thread calls :meth:`push`; the site's loop calls :meth:`drain`.

    Args:
        impairment: what the emulated link does; None: nothing (a plain queue).
        seed: the emulator's seed.
        clock: the receiving site's clock, seconds.
        maxlen: at most this many undelivered payloads are kept (oldest dropped).
    """

    def __init__(
        self,
        impairment: Impairment | None = None,
        seed: int = 0,
        clock: Clock = time.monotonic,
        maxlen: int = 4096,
    ) -> None:
        self._lock = threading.Lock()
        self._clock = clock
        self._emulator = None if impairment is None else LinkEmulator(impairment, seed)
        self._queue: deque[bytes] = deque(maxlen=maxlen)
        self.received = 0

    @property
    def emulator(self) -> LinkEmulator | None:
        return self._emulator

    def push(self, payload: bytes) -> None:
        with self._lock:
            self.received += 1
            if self._emulator is None:
                self._queue.append(payload)
            else:
                self._emulator.send(payload, self._clock())

    def drain(self, now_s: float | None = None) -> list[bytes]:
        """Every payload that has arrived (after the emulated link) by ``now_s``."""
        if self._emulator is None and not self._queue:
            # The 1 kHz tick drains every inbox and finds it empty nearly always: no lock
            # then (a deque's length is read atomically; a payload pushed just after is
            # drained next tick, as it would be had it come a moment later).
            return []
        with self._lock:
            if self._emulator is not None:
                return self._emulator.due(self._clock() if now_s is None else now_s)
            out = list(self._queue)
            self._queue.clear()
            return out


class SendThread:
    """Puts payloads on a Zenoh publisher from a thread of its own, so the caller does not.

    One put costs the calling thread ~0.2 ms of CPU on a small VM (Zenoh serialises,
    routes and writes the socket before it returns), with a tail several times that;
    the operator's 1 kHz tick sends an arm target every few ticks, so inline those puts
    are the largest part of its work's tail. Zenoh releases the interpreter lock while
    it works, so here the tick only appends the payload and wakes the thread, and the
    put runs on another core. The thread takes the lock back in the loop's slack (its
    naps), not inside a tick's work.

    Order is kept (one thread, one queue). At most ``maxlen`` payloads wait; when the
    thread falls that far behind, the oldest are dropped and counted (arm targets: only
    the newest matters, and the robot drops older sequence numbers anyway). A put that
    raises is kept and raised by the next :meth:`submit`, so a dead session still
    faults the caller, one send later.
    """

    def __init__(self, publisher: Any, name: str = "zenoh-send", maxlen: int = 64) -> None:
        self._publisher = publisher
        self._queue: deque[bytes] = deque()
        self._maxlen = maxlen
        self._wake = threading.Event()
        self._closed = False
        self._error: BaseException | None = None
        self.sent = 0
        self.dropped = 0
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def submit(self, payload: bytes) -> None:
        """Queue ``payload`` for the thread (raises the error of a put that failed)."""
        err = self._error
        if err is not None:
            self._error = None
            raise err
        if self._closed:
            raise RuntimeError("the send thread is closed")
        queue = self._queue
        if len(queue) >= self._maxlen:
            queue.popleft()
            self.dropped += 1
        queue.append(payload)
        self._wake.set()

    def _run(self) -> None:
        queue, wake = self._queue, self._wake
        while True:
            wake.wait()
            wake.clear()
            while queue:
                try:
                    payload = queue.popleft()
                except IndexError:
                    break
                try:
                    self._publisher.put(payload)
                    self.sent += 1
                except Exception as exc:
                    self._error = exc
            if self._closed:
                return

    def close(self, timeout_s: float = 1.0) -> None:
        """Send what is queued, then stop the thread (before its publisher is undeclared)."""
        if self._closed:
            return
        self._closed = True
        self._wake.set()
        self._thread.join(timeout_s)


def _payload(sample: Any) -> bytes:
    return bytes(sample.payload.to_bytes())


class _Endpoint:
    """What both sites share: the session, their own liveliness token, the other's."""

    me: str = ""
    other: str = ""

    def __init__(self, config: LinkConfig, clock: Clock) -> None:
        import zenoh

        self._zenoh = zenoh
        self.config = config
        self.keys = config.keys()
        self.clock = clock
        self.session = zenoh.open(config.zenoh_config())
        self._closed = False
        self._alive_lock = threading.Lock()
        self._other_alive = False
        self.other_changes = 0
        self._declared: list[Any] = []

    def _start_presence(self) -> None:
        mine = self.keys.alive_robot if self.me == "robot" else self.keys.alive_operator
        theirs = self.keys.alive_operator if self.me == "robot" else self.keys.alive_robot
        self._declared.append(self.session.liveliness().declare_token(mine))
        self._declared.append(
            self.session.liveliness().declare_subscriber(theirs, self._on_alive, history=True)
        )

    def _on_alive(self, sample: Any) -> None:
        alive = sample.kind == self._zenoh.SampleKind.PUT
        with self._alive_lock:
            if alive != self._other_alive:
                self.other_changes += 1
            self._other_alive = alive

    @property
    def other_alive(self) -> bool:
        """True while the other site's liveliness token is present."""
        with self._alive_lock:
            return self._other_alive

    def _publisher(self, key: str, reliable: bool) -> Any:
        z = self._zenoh
        pub = self.session.declare_publisher(
            key,
            congestion_control=z.CongestionControl.BLOCK if reliable else z.CongestionControl.DROP,
            priority=z.Priority.REAL_TIME if not reliable else z.Priority.INTERACTIVE_HIGH,
            express=True,
            reliability=z.Reliability.RELIABLE if reliable else z.Reliability.BEST_EFFORT,
        )
        self._declared.append(pub)
        return pub

    def _subscribe(self, key: str, inbox: Inbox) -> None:
        def on_sample(sample: Any) -> None:
            inbox.push(_payload(sample))

        self._declared.append(self.session.declare_subscriber(key, on_sample))

    def close(self) -> None:
        """Undeclare everything and close the session (the other site sees the token go)."""
        if self._closed:
            return
        self._closed = True
        for obj in reversed(self._declared):
            with contextlib.suppress(Exception):
                obj.undeclare()
        with contextlib.suppress(Exception):
            self.session.close()

    def __enter__(self) -> _Endpoint:
        return self

    def __exit__(self, *_: object) -> None:
        self.close()


class RobotEndpoint(_Endpoint):
    """The robot site's side of the link.

    Args:
        config: the Zenoh settings.
        scene_reply: called for each scene query; returns the encoded
            :class:`~app.remote.messages.SceneReply`.
        impairment: the emulated operator → robot link (None: none).
        seed: the emulator's seed.
        clock: this site's clock.
    """

    me, other = "robot", "operator"

    def __init__(
        self,
        config: LinkConfig,
        scene_reply: Callable[[], bytes],
        impairment: Impairment | None = None,
        seed: int = 0,
        clock: Clock = time.monotonic,
    ) -> None:
        super().__init__(config, clock)
        try:
            reliable_only = _reliable(impairment)
            self.targets = Inbox(impairment, seed, clock)
            self.commands = Inbox(reliable_only, seed + 1, clock)
            self._state = self._publisher(self.keys.state, reliable=False)
            self._event = self._publisher(self.keys.robot_event, reliable=True)
            self._subscribe(self.keys.target, self.targets)
            self._subscribe(self.keys.command, self.commands)

            def on_query(query: Any) -> None:
                query.reply(self.keys.scene, scene_reply())

            self._declared.append(self.session.declare_queryable(self.keys.scene, on_query))
            self._start_presence()
        except Exception:
            self.close()
            raise

    @property
    def ready(self) -> bool:
        """The operator is there and its subscribers have reached this session."""
        return self.other_alive and bool(self._state.matching_status)

    def publish_state(self, payload: bytes) -> None:
        self._state.put(payload)

    def publish_event(self, payload: bytes) -> None:
        self._event.put(payload)


class OperatorEndpoint(_Endpoint):
    """The operator site's side of the link.

    Args:
        config: the Zenoh settings.
        impairment: the emulated robot → operator link (None: none).
        seed: the emulator's seed.
        clock: this site's clock.
    """

    me, other = "operator", "robot"

    def __init__(
        self,
        config: LinkConfig,
        impairment: Impairment | None = None,
        seed: int = 0,
        clock: Clock = time.monotonic,
        target_thread: bool = False,
    ) -> None:
        super().__init__(config, clock)
        self._target_sender: SendThread | None = None
        try:
            self.states = Inbox(impairment, seed, clock)
            self.events = Inbox(_reliable(impairment), seed + 1, clock)
            self._target = self._publisher(self.keys.target, reliable=False)
            self._command = self._publisher(self.keys.command, reliable=True)
            self._subscribe(self.keys.state, self.states)
            self._subscribe(self.keys.robot_event, self.events)
            self._start_presence()
            if target_thread:
                self._target_sender = SendThread(self._target, "zenoh-send-target")
        except Exception:
            self.close()
            raise

    @property
    def ready(self) -> bool:
        """The robot is there and its subscribers have reached this session."""
        return self.other_alive and bool(self._target.matching_status)

    @property
    def target_sender(self) -> SendThread | None:
        """The thread arm targets leave through (None: they are put by the caller)."""
        return self._target_sender

    def send_target(self, payload: bytes) -> None:
        """Put an arm target: through the send thread when there is one, else at once."""
        sender = self._target_sender
        if sender is not None:
            sender.submit(payload)
        else:
            self._target.put(payload)

    def close(self) -> None:
        if self._target_sender is not None:
            self._target_sender.close()
        super().close()

    def send_command(self, payload: bytes) -> None:
        self._command.put(payload)

    def fetch_scene(self, timeout_s: float = 2.0) -> bytes | None:
        """Ask the robot's scene queryable; its reply's payload, or None (no robot answered)."""
        for reply in self.session.get(self.keys.scene, timeout=timeout_s):
            ok = reply.ok
            if ok is not None:
                return _payload(ok)
        return None


def _reliable(impairment: Impairment | None) -> Impairment | None:
    """The same link without loss or outages (Zenoh's reliable channel makes them delay)."""
    if impairment is None:
        return None
    return Impairment(
        delay_s=impairment.delay_s,
        jitter_s=impairment.jitter_s,
    )


def open_router(listen: tuple[str, ...], config: LinkConfig | None = None) -> Any:
    """A Zenoh router in this process (the pip package ships no ``zenohd`` binary).

    It runs Zenoh's own router (the session in ``router`` mode), the same routing code
    ``zenohd`` runs, without its plugins. ``config`` gives the credentials it
    presents and accepts (its ``listen`` is replaced by ``listen``).
    """
    import zenoh

    base = config if config is not None else LinkConfig(listen=listen)
    cfg = base.model_copy(update={"listen": listen, "connect": ()}).zenoh_config()
    cfg.insert_json5("mode", json.dumps("router"))
    return zenoh.open(cfg)

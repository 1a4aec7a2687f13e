"""Arm targets through the operator endpoint's send thread (app.remote.transport.SendThread).

The thread exists so that the 1 kHz tick does not pay for a Zenoh put. What must hold:
every payload goes out, in order, from the thread and not the caller; a put that
fails faults the caller on its next send; a thread that falls behind drops the oldest
and counts them; close sends what is queued; and over real Zenoh the robot gets the
targets a threaded operator endpoint sends.
"""

from __future__ import annotations

import threading
import time

import pytest

from app.remote.messages import ArmTarget, OperatorMessage, decode, encode
from app.remote.transport import LinkConfig, OperatorEndpoint, RobotEndpoint, SendThread
from tests.app.test_remote_transport import SCENE, free_port, wait_for


class Recorder:
    """A publisher that records what it was given and from which thread."""

    def __init__(self, gate: threading.Event | None = None, fail: BaseException | None = None):
        self.got: list[bytes] = []
        self.threads: set[str] = set()
        self.gate = gate
        self.fail = fail

    def put(self, payload: bytes) -> None:
        if self.gate is not None:
            self.gate.wait(5.0)
        self.threads.add(threading.current_thread().name)
        if self.fail is not None:
            raise self.fail
        self.got.append(payload)


def test_every_payload_goes_out_in_order_from_the_thread() -> None:
    pub = Recorder()
    sender = SendThread(pub, name="send-under-test")
    payloads = [bytes([n]) for n in range(50)]
    for p in payloads:
        sender.submit(p)
        if p[0] % 7 == 0:
            time.sleep(0.001)
    sender.close()
    assert pub.got == payloads
    assert pub.threads == {"send-under-test"}
    assert sender.sent == 50 and sender.dropped == 0


def test_a_failed_put_is_raised_by_the_next_submit_once() -> None:
    boom = ConnectionError("session closed")
    pub = Recorder(fail=boom)
    sender = SendThread(pub)
    try:
        sender.submit(b"a")
        assert wait_for(lambda: sender._error is not None, 2.0)
        with pytest.raises(ConnectionError, match="session closed"):
            sender.submit(b"b")
        # The error is handed over once; the payload of the raising submit is not queued.
        pub.fail = None
        sender.submit(b"c")
        assert wait_for(lambda: pub.got == [b"c"], 2.0)
    finally:
        sender.close()


def test_a_thread_that_falls_behind_drops_the_oldest_and_counts_them() -> None:
    gate = threading.Event()
    pub = Recorder(gate=gate)
    sender = SendThread(pub, maxlen=4)
    try:
        sender.submit(b"first")
        # The thread is now held inside the first put; what follows queues up.
        assert wait_for(lambda: len(sender._queue) == 0, 2.0)
        for n in range(10):
            sender.submit(bytes([n]))
        assert sender.dropped == 6
    finally:
        gate.set()
        sender.close()
    assert pub.got == [b"first", bytes([6]), bytes([7]), bytes([8]), bytes([9])]


def test_close_sends_what_is_queued_and_later_submits_fail() -> None:
    gate = threading.Event()
    pub = Recorder(gate=gate)
    sender = SendThread(pub)
    for n in range(5):
        sender.submit(bytes([n]))
    gate.set()
    sender.close()
    assert pub.got == [bytes([n]) for n in range(5)]
    with pytest.raises(RuntimeError, match="closed"):
        sender.submit(b"late")


def test_a_threaded_operator_endpoint_delivers_targets_over_zenoh() -> None:
    ep = f"tcp/127.0.0.1:{free_port()}"
    robot = RobotEndpoint(LinkConfig(listen=(ep,)), lambda: SCENE)
    operator = OperatorEndpoint(LinkConfig(connect=(ep,)), target_thread=True)
    try:
        assert operator.target_sender is not None
        assert wait_for(lambda: robot.ready and operator.ready)
        for n in range(1, 21):
            operator.send_target(encode(ArmTarget(seq=n, t_s=float(n), q_rad=(0.1, 0.2, 0.3))))
            time.sleep(0.002)
        got: list[bytes] = []
        assert wait_for(lambda: got.extend(robot.targets.drain()) is None and len(got) == 20)
        assert [decode(p, OperatorMessage).seq for p in got] == list(range(1, 21))
        assert operator.target_sender.sent == 20
    finally:
        operator.close()
        robot.close()
    # The thread is gone with the endpoint.
    assert not operator.target_sender._thread.is_alive()

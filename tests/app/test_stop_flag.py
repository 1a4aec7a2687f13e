"""The stop request of a child process (the loop, a recording writer): no kill leaves it held."""

from __future__ import annotations

import multiprocessing
import os
import threading
from pathlib import Path
from typing import Any

import pytest
from kills import killed_while_checking

from app.recording.recorder import Recorder
from app.recording.writer import SessionConfig
from app.stop_flag import StopFlag

KILLS = 30


def _set_returns(stop: Any, timeout_s: float = 10.0) -> bool:
    setter = threading.Thread(target=stop.set, daemon=True)
    setter.start()
    setter.join(timeout_s)
    return not setter.is_alive()


@pytest.mark.skipif(not hasattr(os, "fork"), reason="the checking processes are forked")
def test_a_child_killed_while_it_checks_the_flag_leaves_it_free() -> None:
    stop = StopFlag(multiprocessing.get_context("spawn"))
    for _ in range(KILLS):
        killed_while_checking(stop)
    assert not stop.is_set()
    assert _set_returns(stop), "set() waited on something a killed child held"
    assert stop.is_set()


@pytest.mark.skipif(not hasattr(os, "fork"), reason="the checking processes are forked")
def test_a_recording_writer_killed_while_it_checks_its_stop_cannot_wedge_the_stop(
    tmp_path: Path,
) -> None:
    # The writer process checks its stop every few milliseconds; the recording's end
    # (and the server's shutdown behind it) sets it. A multiprocessing Event there
    # would be left locked by a writer killed inside is_set (the same stand-ins leave
    # one locked within a few kills) and the end of the recording would wait for ever.
    rec = Recorder(SessionConfig(path=str(tmp_path / "never.mcap")), process=True)
    try:
        for _ in range(KILLS):
            killed_while_checking(rec._stop)
        assert _set_returns(rec._stop), "the recording's stop waited on a killed writer"
    finally:
        rec.ring.close()

"""A stop request shared with a child process that no kill can leave locked."""

from __future__ import annotations

from typing import Any


class StopFlag:
    """A request that a child process stop: one byte of shared memory, no lock.

    The console's loop process reads it every tick and a recording's writer process
    every few milliseconds, and either can be killed at any instant (SIGKILL, the OOM
    killer). A ``multiprocessing`` Event would not do: its ``is_set`` holds a lock
    shared with the parent for a few microseconds, a process killed inside keeps it
    held for ever, and the parent's next ``set`` (the stop before a fresh process
    starts, or the end of a recording) then waits for ever. Nothing here can be left
    held: setting and reading are single writes and reads of the byte.

    Args:
        ctx: the multiprocessing context whose shared memory holds the byte (it
            travels to a spawned child as a file descriptor, like a pipe).
    """

    def __init__(self, ctx: Any) -> None:
        self._byte = ctx.RawValue("b", 0)

    def set(self) -> None:
        self._byte.value = 1

    def is_set(self) -> bool:
        return bool(self._byte.value)

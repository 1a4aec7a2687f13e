"""Keep idle CPUs from sleeping deeply while the control loop runs (Linux PM QoS).

Between two ticks the loop sleeps (its nap, and at real-time priority the sleep floor
that keeps it clear of Linux's real-time limit). An idle CPU then enters an idle state:
on a laptop a C-state whose exit takes tens to hundreds of microseconds, in a virtual
machine a halt that hands the virtual CPU back to the host (the ``haltpoll`` driver
with ``guest_halt_poll_ns=0`` halts at once). The tick that follows starts late and runs
on cold caches: on this project's 2-core VM every part of the tick ran 2-3x slower
after a sleep than back to back.

Linux lets a process bound that exit latency for as long as it holds
``/dev/cpu_dma_latency`` open with a value written to it (the CPU latency QoS
interface; ``cyclictest`` does the same). A request of 0 us makes idle CPUs poll
instead of halting. The kernel drops the request when the file is closed, including
when the process dies, so a killed loop leaves no lasting setting behind. The price is
power: every idle CPU of the machine spins while the loop runs.

Opening the file needs root or a udev rule granting access (see the README); without
it the loop runs as before and says so in its state.
"""

from __future__ import annotations

import contextlib
import os
import struct

#: Linux's CPU latency QoS device.
DEVICE = "/dev/cpu_dma_latency"


class CpuLatencyRequest:
    """One CPU wake-up latency request, held until :meth:`release` (or the process ends)."""

    def __init__(self, device: str = DEVICE) -> None:
        self.device = device
        self._fd: int | None = None
        self.latency_us: int | None = None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def hold(self, latency_us: int) -> str:
        """Ask for wake-ups within ``latency_us``; '' when held, else a note saying why not.

        A second call replaces the first request. Nothing is held after a refusal.
        """
        if isinstance(latency_us, bool) or not isinstance(latency_us, int):
            raise TypeError(f"loop_cpu_latency_us: must be an integer, got {latency_us!r}")
        if latency_us < 0:
            raise ValueError(f"loop_cpu_latency_us: must be >= 0, got {latency_us}")
        self.release()
        try:
            fd = os.open(self.device, os.O_WRONLY | getattr(os, "O_CLOEXEC", 0))
        except OSError as exc:
            return _refused(exc)
        try:
            # The binary form: a native 32-bit signed integer.
            os.write(fd, struct.pack("i", latency_us))
        except OSError as exc:
            os.close(fd)
            return _refused(exc)
        self._fd = fd
        self.latency_us = latency_us
        return ""

    def release(self) -> None:
        """Drop the request (closing the file is what withdraws it)."""
        fd, self._fd, self.latency_us = self._fd, None, None
        if fd is not None:
            with contextlib.suppress(OSError):
                os.close(fd)


def _refused(exc: OSError) -> str:
    reason = exc.strerror or str(exc)
    return f"CPU latency request refused ({reason}); idle CPUs may sleep deeply between ticks"


def current_limit_us(device: str = DEVICE) -> int | None:
    """The machine's effective CPU latency limit now, microseconds (None: unreadable)."""
    try:
        with open(device, "rb") as f:
            data = f.read(4)
    except OSError:
        return None
    if len(data) != 4:
        return None
    value: int = struct.unpack("i", data)[0]
    return value

"""``fuzzyforce sim-brick``: serve a simulated NXT brick on TCP until Ctrl-C.

Any nxt-python program can then use it, e.g.
``nxt.locator.find(backends=["socket"], server_host="127.0.0.1", server_port=2727)``,
and the console reaches it with the arm spec ``socket:127.0.0.1:2727``.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading

from drivers.nxt.sim_brick import SimBrickServer
from drivers.sim.motors import NxtMotorModel


def configure(parser: argparse.ArgumentParser) -> None:
    """Add the sub-command's arguments."""
    parser.add_argument("--host", default="127.0.0.1", help="address to bind (127.0.0.1)")
    parser.add_argument("--port", type=int, default=2727, help="TCP port (2727; 0 picks one)")
    parser.add_argument(
        "--link",
        choices=("usb", "bluetooth"),
        default="usb",
        help="link type announced to clients (usb)",
    )
    parser.add_argument(
        "--latency-ms",
        type=float,
        default=0.0,
        help="extra delay before each reply, to mimic the real link (0)",
    )
    parser.add_argument(
        "--battery-mv", type=int, default=9000, help="simulated battery voltage, mV (9000)"
    )


def run(args: argparse.Namespace, stop: threading.Event | None = None) -> int:
    """Serve until Ctrl-C (or until ``stop`` is set). Returns the exit status."""
    try:
        model = NxtMotorModel(battery_mv=args.battery_mv)
        server = SimBrickServer(
            args.host,
            args.port,
            link=args.link,
            model=model,
            reply_delay_s=args.latency_ms / 1000.0,
        )
        server.start()
    except (ValueError, OSError) as exc:
        print(f"sim-brick: cannot serve on {args.host}:{args.port}: {exc}", file=sys.stderr)
        return 1
    waiter = stop or threading.Event()
    if threading.current_thread() is threading.main_thread():
        # Ctrl-C and SIGTERM stop it cleanly, as they do `serve` and the two-site roles,
        # also when it was started where SIGINT is ignored (a shell's background job,
        # where Python installs no KeyboardInterrupt of its own).
        for signum in (signal.SIGINT, signal.SIGTERM):
            signal.signal(signum, lambda *_: waiter.set())
    print(
        f"simulated NXT brick ({args.link}) on {args.host}:{server.port}; "
        f"arm spec socket:{args.host}:{server.port}. Ctrl-C stops.",
        flush=True,
    )
    try:
        while not waiter.wait(0.5):
            pass
    except KeyboardInterrupt:
        pass
    finally:
        server.stop()
        print(
            f"sim-brick: stopped after {server.stats.clients} client(s), "
            f"{server.stats.telegrams} telegram(s), {server.stats.errors} error(s)",
            flush=True,
        )
    return 0

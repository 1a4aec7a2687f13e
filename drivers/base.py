"""Small device interfaces shared by the real drivers and their simulated twins.

The control loop only ever talks to these two protocols; which implementation
sits behind them (real hardware, a simulated model, a protocol twin) is chosen
where the application is assembled, never inside a driver.

Time is passed in (``now_s``, seconds on the loop's clock) so that simulated
devices can run on simulated time in headless mode and on the wall clock in
the console, with the same code.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


class LinkState(StrEnum):
    """Connection state of a device, as shown in the console."""

    DISCONNECTED = "disconnected"
    CONNECTING = "connecting"
    CONNECTED = "connected"
    FAULTED = "faulted"


class DeviceError(RuntimeError):
    """A device could not be opened or stopped answering; the message says what to do."""


# The readings are frozen dataclasses with their own __init__: one is made per device
# call, every millisecond, and the generated one sets each field through
# object.__setattr__ (a frozen class's price), twice the cost of filling the instance
# dict. The defaults below repeat the fields' (tests/drivers hold the two to agree).


@dataclass(frozen=True, init=False)
class HapticReading:
    """One sample from the haptic device.

    Attributes:
        position_m: (3,) grip position in the device frame, metres.
        buttons: bit mask of pressed buttons (Falcon: 0x1 plus, 0x2 forward,
            0x4 centre, 0x8 minus).
        homed: True once every encoder has been homed.
        t_s: loop time at which the sample was taken, seconds.
    """

    position_m: FloatArray
    buttons: int = 0
    homed: bool = True
    t_s: float = 0.0

    def __init__(
        self, position_m: FloatArray, buttons: int = 0, homed: bool = True, t_s: float = 0.0
    ) -> None:
        d = self.__dict__
        d["position_m"] = position_m
        d["buttons"] = buttons
        d["homed"] = homed
        d["t_s"] = t_s


@dataclass(frozen=True, init=False)
class ArmReading:
    """The latest measured state of the arm.

    Attributes:
        q_rad: (3,) measured joint angles (base yaw, shoulder, elbow), radians.
        t_s: loop time at which the angles were measured, seconds.
        fresh: True when this measurement is newer than the previous read.
    """

    q_rad: FloatArray
    t_s: float
    fresh: bool = True

    def __init__(self, q_rad: FloatArray, t_s: float, fresh: bool = True) -> None:
        d = self.__dict__
        d["q_rad"] = q_rad
        d["t_s"] = t_s
        d["fresh"] = fresh


@dataclass
class DeviceInfo:
    """What the console shows about a device."""

    name: str
    kind: str
    state: LinkState = LinkState.DISCONNECTED
    detail: str = ""
    rates_hz: dict[str, float] = field(default_factory=dict)


@runtime_checkable
class HapticDevice(Protocol):
    """A 3-DOF force-feedback joystick such as the Novint Falcon."""

    info: DeviceInfo

    def open(self) -> None:
        """Connect (and for the Falcon: load firmware, start the packet exchange)."""

    def close(self) -> None:
        """Zero the force and release the device. Safe to call twice."""

    def exchange(self, force_n: FloatArray, now_s: float) -> HapticReading:
        """Send a force and read the position, one round of the device's protocol.

        Args:
            force_n: (3,) force in the device frame, newtons (already clamped).
            now_s: loop time, seconds.
        """
        ...

    def set_leds(self, mask: int) -> None:
        """Set the device LEDs (Falcon: 0x02 green, 0x04 blue, 0x08 red)."""


@runtime_checkable
class ArmDevice(Protocol):
    """A 3-joint arm commanded by joint targets (the LEGO NXT arm)."""

    info: DeviceInfo

    def open(self) -> None:
        """Connect and reset the joint references at the arm's home pose."""

    def close(self) -> None:
        """Brake the motors and release the link. Safe to call twice."""

    def set_target(self, q_rad: FloatArray, now_s: float) -> None:
        """Set the latest joint target (3,), radians; non-blocking."""

    def read(self, now_s: float) -> ArmReading:
        """Return the latest measured joint angles; non-blocking."""
        ...

    def brake(self) -> None:
        """Stop every motor and hold position."""

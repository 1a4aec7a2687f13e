"""Console settings: defaults, then a config file, then ``FUZZYFORCE_*`` variables, then flags.

Precedence, lowest first: the defaults below; a TOML or JSON config file named by
``config_file`` (or ``FUZZYFORCE_CONFIG``) whose keys are the field names; environment
variables ``FUZZYFORCE_<FIELD>`` (e.g. ``FUZZYFORCE_PORT=9000``); keyword arguments
(the command-line flags). Every source goes through the same validation, and an
invalid value fails with a :class:`pydantic.ValidationError` (a ``ValueError``)
naming the field.

Example config file (``console.toml``)::

    port = 8000
    viser_port = 8080
    scene = "corridor"          # a built-in scene name or a .json/.toml file
    rules = "my_rules.json"     # a rule base file (.json or .fis); empty: Table I
    method = "dynamic"
    falcon = "sim"
    arm = "sim"
    auth = "auto"               # "on": always ask for the token; "off": loopback only
    token = "..."               # optional; unset: a fresh token at every start
"""

from __future__ import annotations

import json
import os
import re
import tomllib
from pathlib import Path
from typing import Any, Literal

from pydantic import Field, SecretStr, field_validator, model_validator
from pydantic.fields import FieldInfo
from pydantic_settings import BaseSettings, PydanticBaseSettingsSource, SettingsConfigDict

ENV_PREFIX = "FUZZYFORCE_"
CONFIG_ENV = ENV_PREFIX + "CONFIG"
_TOKEN_RE = re.compile(r"[A-Za-z0-9_.~-]{16,256}")


class SettingsFileError(ValueError):
    """The config file cannot be read; the message names the file and the reason."""


def read_config_file(path: str | Path) -> dict[str, Any]:
    """Read a ``.toml`` or ``.json`` config file into a dict of field values.

    Raises:
        SettingsFileError: missing file, unknown suffix, bad syntax, or not a table.
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise SettingsFileError(f"{p}: cannot read config file ({exc.strerror})") from None
    try:
        if p.suffix.lower() == ".toml":
            data: Any = tomllib.loads(text)
        elif p.suffix.lower() == ".json":
            data = json.loads(text)
        else:
            raise SettingsFileError(f"{p}: config file must end in .toml or .json")
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as exc:
        raise SettingsFileError(f"{p}: invalid syntax: {exc}") from None
    if not isinstance(data, dict):
        raise SettingsFileError(f"{p}: the top level must be a table of settings")
    # Relative file paths in a config file are relative to the file, not to the cwd.
    for key in ("scene", "rules"):
        value = data.get(key)
        if isinstance(value, str) and value and ("/" in value or "." in value):
            candidate = Path(value)
            if not candidate.is_absolute():
                data[key] = str((p.parent / candidate).resolve())
    return data


class _ConfigFileSource(PydanticBaseSettingsSource):
    """Field values from the file named by the ``config_file`` kwarg or ``FUZZYFORCE_CONFIG``."""

    def __init__(self, settings_cls: type[BaseSettings], path: str | None) -> None:
        super().__init__(settings_cls)
        self._values = read_config_file(path) if path else {}

    def get_field_value(self, field: FieldInfo, field_name: str) -> tuple[Any, str, bool]:
        return self._values.get(field_name), field_name, False

    def __call__(self) -> dict[str, Any]:
        return dict(self._values)


#: The largest CPU wake-up latency the loop may ask for, microseconds (a second: no
#: practical bound at all).
CPU_LATENCY_MAX_US = 1_000_000


class Settings(BaseSettings):
    """Everything ``fuzzyforce serve`` needs to start.

    Attributes:
        host: address uvicorn binds (the console page and API).
        port: TCP port of the console page and API.
        viser_port: TCP port of the viser server (loopback; reached through ``/viser/``).
        scene: a built-in scene name (``corridor``, ``demo``, ``empty``) or a scene file.
        rules: a rule base file (``.json`` or ``.fis``); None: Table I (the default).
        method: ``dynamic`` (fuzzy spreads) or ``static`` (one constant spread).
        static_sigma_m: the static method's spread, metres; None: the dynamic system's
            output in free motion (see ``app.assemble``).
        falcon: the haptic device: ``sim`` (simulated Falcon with a scripted hand) or
            ``usb`` (a real Falcon; needs ``falcon_firmware``).
        falcon_firmware: the Falcon firmware file for ``falcon = "usb"``.
        arm: the arm: ``sim`` (simulated NXT) or a real NXT through nxt-python:
            ``usb``, ``usb:NAME``, ``bluetooth:ADDR`` or ``socket:HOST:PORT`` (e.g. a
            brick served by ``fuzzyforce sim-brick``).
        loop_hz: control loop rate, Hz.
        snapshot_hz: how often the loop publishes its state to the server, Hz.
        scene_hz: how often the 3D scene is redrawn from the latest state, Hz.
        loop_wait: how the loop waits between ticks: ``nap`` (sleep ``loop_nap_us``
            after each tick, then spin to the deadline: the loop keeps one core busy, and
            its ticks run on warm caches), ``sleep`` (sleep until ``loop_spin_us`` before
            the deadline, then spin) or ``auto`` (``nap`` with two cores or more and a
            simulated arm, else ``sleep``; see :func:`app.console.loop.process.wait_mode`).
        loop_nap_us: the nap after each tick in ``nap`` mode, microseconds.
        loop_spin_us: the part of each wait always spun, microseconds: the tail before
            the deadline in ``sleep`` mode (0 sleeps all the way), and what a nap never
            cuts into.
        loop_nice: the loop process's nice value (lower runs first; below 0 needs
            privileges and is skipped, with a note in the state, without them).
        loop_realtime: real-time priority (Linux ``SCHED_FIFO``, 1-99) for the loop
            process, so that the server, the 3D view and a browser on the same machine
            cannot delay a tick; 0 leaves the normal scheduler. Needs privileges
            (root or CAP_SYS_NICE); without them the loop keeps ``loop_nice`` and says
            so in the state. At real-time priority the loop sleeps at least 80 us of
            every period, clear of Linux's real-time limit (95 % of each second).
        loop_cpu_latency_us: while the loop runs it asks Linux (the CPU latency QoS
            device, ``/dev/cpu_dma_latency``) to wake idle CPUs within this many
            microseconds: 0 (the default) keeps them polling instead of halting or
            entering deep sleep states between ticks, which makes the ticks after a
            sleep start on time and run on warm caches; ``"off"`` makes no request. Needs
            root or a udev rule; without it the loop says so in its state. The request
            ends with the loop process (see :mod:`app.console.loop.cpu_latency`).
        viser: start the viser 3D view (tests may turn it off).
        auth: ``auto`` (a token is required unless ``host`` is loopback), ``on`` (always
            required) or ``off`` (never; refused unless ``host`` is loopback). See
            :mod:`app.console.auth`.
        token: the token to require when auth is on; None: a random one per start,
            printed once. 16-256 URL-safe characters.
        config_file: the config file these settings were read from, if any.
        zenoh: the two-site link (``serve --role robot|operator``): the ``[zenoh]``
            table, checked by :class:`app.remote.transport.LinkConfig`.
    """

    # An empty variable counts as unset (compose passes FUZZYFORCE_TOKEN="" when the
    # user gave none).
    model_config = SettingsConfigDict(
        env_prefix=ENV_PREFIX,
        extra="forbid",
        validate_default=True,
        frozen=True,
        env_ignore_empty=True,
    )

    host: str = "127.0.0.1"
    port: int = Field(default=8000, ge=0, le=65535)
    viser_port: int = Field(default=8080, ge=0, le=65535)
    scene: str = "corridor"
    rules: Path | None = None
    method: Literal["dynamic", "static"] = "dynamic"
    static_sigma_m: float | None = Field(default=None, gt=0.0, le=1.0)
    falcon: str = "sim"
    falcon_firmware: Path | None = None
    arm: str = "sim"
    loop_hz: float = Field(default=1000.0, gt=0.0, le=10_000.0)
    snapshot_hz: float = Field(default=60.0, gt=0.0, le=1000.0)
    scene_hz: float = Field(default=30.0, gt=0.0, le=120.0)
    loop_nice: int = Field(default=-10, ge=-20, le=19)
    loop_realtime: int = Field(default=10, ge=0, le=99)
    loop_wait: Literal["auto", "nap", "sleep"] = "auto"
    loop_nap_us: float = Field(default=100.0, ge=0.0, le=1000.0)
    loop_spin_us: float = Field(default=200.0, ge=0.0, le=1000.0)
    loop_cpu_latency_us: int | Literal["off"] = 0
    viser: bool = True
    auth: Literal["auto", "on", "off"] = "auto"
    token: SecretStr | None = None
    config_file: Path | None = None
    zenoh: dict[str, Any] | None = None

    @field_validator("falcon")
    @classmethod
    def _check_falcon(cls, value: str) -> str:
        if value not in ("sim", "usb"):
            raise ValueError(f"must be 'sim' or 'usb', got {value!r}")
        return value

    @field_validator("arm")
    @classmethod
    def _check_arm(cls, value: str) -> str:
        if value == "sim":
            return value
        from drivers.nxt.arm import SpecError, parse_spec

        try:
            parse_spec(value)
        except SpecError as exc:
            raise ValueError(f"must be 'sim' or an NXT spec ({exc})") from None
        return value

    @field_validator("loop_cpu_latency_us", mode="before")
    @classmethod
    def _check_cpu_latency(cls, value: Any) -> Any:
        # One clear message rather than one per member of the union.
        if value == "off":
            return value
        number = value
        if isinstance(value, str):
            try:
                number = int(value.strip())
            except ValueError:
                raise ValueError(f"must be 'off' or whole microseconds, got {value!r}") from None
        if isinstance(number, bool) or not isinstance(number, int):
            raise ValueError(f"must be 'off' or whole microseconds, got {value!r}")
        if not 0 <= number <= CPU_LATENCY_MAX_US:
            raise ValueError(f"must be 0-{CPU_LATENCY_MAX_US} us, got {number}")
        return number

    @field_validator("rules", "falcon_firmware")
    @classmethod
    def _check_file(cls, value: Path | None) -> Path | None:
        if value is not None and not value.is_file():
            raise ValueError(f"no such file: {value}")
        return value

    @field_validator("token")
    @classmethod
    def _check_token(cls, value: SecretStr | None) -> SecretStr | None:
        # The token travels in a header, a cookie and a query string: keep it to
        # characters that need no quoting in any of them.
        if value is not None and not _TOKEN_RE.fullmatch(value.get_secret_value()):
            raise ValueError("must be 16-256 characters from A-Z a-z 0-9 - _ . ~")
        return value

    @model_validator(mode="after")
    def _check_auth(self) -> Settings:
        from app.console.auth import is_loopback

        if self.auth == "off" and not is_loopback(self.host):
            raise ValueError(
                f"auth: 'off' is only allowed on a loopback host (host is {self.host!r})"
            )
        return self

    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource,
        dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        init_kwargs: dict[str, Any] = getattr(init_settings, "init_kwargs", {})
        path = init_kwargs.get("config_file") or os.environ.get(CONFIG_ENV) or None
        return (
            init_settings,
            env_settings,
            _ConfigFileSource(settings_cls, str(path) if path else None),
        )

    def loop_options(self) -> dict[str, Any]:
        """The picklable subset the control-loop child process needs."""
        return {
            "scene": self.scene,
            "rules": str(self.rules) if self.rules else None,
            "method": self.method,
            "static_sigma_m": self.static_sigma_m,
            "falcon": self.falcon,
            "falcon_firmware": str(self.falcon_firmware) if self.falcon_firmware else None,
            "arm": self.arm,
            "loop_hz": self.loop_hz,
            "snapshot_hz": self.snapshot_hz,
            "loop_nice": self.loop_nice,
            "loop_realtime": self.loop_realtime,
            "loop_wait": self.loop_wait,
            "loop_nap_us": self.loop_nap_us,
            "loop_spin_us": self.loop_spin_us,
            "loop_cpu_latency_us": self.loop_cpu_latency_us,
        }

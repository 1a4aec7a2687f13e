"""The device readings: frozen dataclasses whose own __init__ matches their fields."""

from __future__ import annotations

import dataclasses
import inspect

import numpy as np
import pytest

from drivers.base import ArmReading, HapticReading


@pytest.mark.parametrize("cls", [HapticReading, ArmReading])
def test_reading_init_takes_the_fields_in_order_with_their_defaults(cls: type) -> None:
    params = list(inspect.signature(cls).parameters.values())
    fields = dataclasses.fields(cls)
    assert [p.name for p in params] == [f.name for f in fields]
    for p, f in zip(params, fields, strict=True):
        want = inspect.Parameter.empty if f.default is dataclasses.MISSING else f.default
        assert p.default == want, f.name


def test_readings_are_frozen_and_behave_as_dataclasses() -> None:
    p = np.array([0.0, 0.1, 0.125])
    r = HapticReading(p, t_s=2.0)
    assert (r.position_m is p, r.buttons, r.homed, r.t_s) == (True, 0, True, 2.0)
    with pytest.raises(dataclasses.FrozenInstanceError):
        r.buttons = 3  # type: ignore[misc]
    r2 = dataclasses.replace(r, buttons=5)
    assert (r2.buttons, r2.t_s, r2.position_m is p) == (5, 2.0, True)
    a = ArmReading(q_rad=p, t_s=1.5)
    assert a.fresh is True and not ArmReading(p, 1.5, False).fresh
    with pytest.raises(dataclasses.FrozenInstanceError):
        a.t_s = 0.0  # type: ignore[misc]
    assert dataclasses.asdict(a)["t_s"] == 1.5
    assert repr(a).startswith("ArmReading(q_rad=array(")
    with pytest.raises(TypeError):
        ArmReading(p)  # type: ignore[call-arg]  # t_s has no default

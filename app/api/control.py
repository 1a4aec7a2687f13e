"""``/api/estop`` and ``/api/reset``: stop forces and arm at once; resume."""

from __future__ import annotations

from fastapi import APIRouter

from app.api.deps import LoopDep
from app.api.errors import unavailable
from app.api.schemas import StatusOut
from app.loop_process import LoopUnavailableError

router = APIRouter(prefix="/api", tags=["control"])


@router.post("/estop", response_model=StatusOut)
def estop(loop: LoopDep) -> StatusOut:
    """Zero the device force and brake the arm until :func:`reset`."""
    try:
        out = loop.estop()
    except LoopUnavailableError as exc:
        unavailable(exc)
    return StatusOut(status=out["status"])


@router.post("/reset", response_model=StatusOut)
def reset(loop: LoopDep) -> StatusOut:
    """Leave the emergency stop (or a fault) and resume from the measured arm pose."""
    try:
        out = loop.reset()
    except LoopUnavailableError as exc:
        unavailable(exc)
    return StatusOut(status=out["status"])

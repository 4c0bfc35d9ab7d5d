"""``POST /api/sim/push``: the interactive push of the simulated operator."""

from __future__ import annotations

from fastapi import APIRouter, HTTPException, status

from server.deps import RuntimeDep
from server.runtime import ConflictError
from server.schemas import PushCreate, PushPublic

router = APIRouter(prefix="/api/sim", tags=["sim"])


@router.post("/push", response_model=PushPublic)
def push(body: PushCreate, runtime: RuntimeDep) -> PushPublic:
    """Set the push target [N] (followed at ``operator.push_rate_n_per_s`` in ``interactive`` mode)."""
    try:
        runtime.set_push(body.push_n)
    except ConflictError as exc:
        raise HTTPException(status.HTTP_409_CONFLICT, str(exc)) from exc
    return PushPublic(push_n=body.push_n)

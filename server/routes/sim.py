"""``GET``/``POST /api/sim/push``: the interactive push of the simulated operator."""

from __future__ import annotations

from fastapi import APIRouter, HTTPException, status

from sinusim.server.deps import RuntimeDep
from sinusim.server.routes.errors import as_http
from sinusim.server.routes.strict import StrictJsonRoute
from sinusim.server.schemas import PushCreate, PushPublic

router = APIRouter(prefix="/api/sim", tags=["sim"], route_class=StrictJsonRoute)


@router.post("/push", response_model=PushPublic)
def push(body: PushCreate, runtime: RuntimeDep) -> PushPublic:
    """Set the push target [N] (followed at ``operator.push_rate_n_per_s`` in ``interactive`` mode)."""
    as_http(lambda: runtime.set_push(body.push_n))
    return PushPublic(push_n=body.push_n)


@router.get("/push", response_model=PushPublic)
def get_push(runtime: RuntimeDep) -> PushPublic:
    """The push target the simulated hand follows now [N] (409 without the simulated operator)."""
    push_n = runtime.push_n
    if push_n is None:
        raise HTTPException(status.HTTP_409_CONFLICT, "no simulated operator on this rig")
    return PushPublic(push_n=push_n)

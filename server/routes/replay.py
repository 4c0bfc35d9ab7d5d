"""The replay of a stored trial in the 3-D scene: start, seek, speed, play/hold, stop."""

from __future__ import annotations

from fastapi import APIRouter, Response, status

from sinusim.server.deps import ReplayDep
from sinusim.server.routes.errors import as_http
from sinusim.server.routes.strict import StrictJsonRoute
from sinusim.server.schemas import ReplayPublic, ReplayUpdate

router = APIRouter(prefix="/api/replay", tags=["replay"], route_class=StrictJsonRoute)


@router.get("", response_model=ReplayPublic | None)
def get_replay(replay: ReplayDep) -> ReplayPublic | None:
    """The cursor now, or null when nothing is replayed."""
    return replay.state()


@router.put("", response_model=ReplayPublic)
def put_replay(body: ReplayUpdate, replay: ReplayDep) -> ReplayPublic:
    """Replay ``trial_id`` in the 3-D scene (while no trial runs): seek to ``t_s``, at ``speed``, playing or held."""
    return as_http(lambda: replay.update(body))


@router.delete("", status_code=status.HTTP_204_NO_CONTENT)
def stop_replay(replay: ReplayDep) -> Response:
    """Back to the live rig."""
    replay.stop()
    return Response(status_code=status.HTTP_204_NO_CONTENT)

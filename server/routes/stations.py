"""``GET /api/stations``: every station of the store, for the instructor's lab view."""

from __future__ import annotations

from fastapi import APIRouter

from sinusim.server.deps import StoreDep
from sinusim.server.schemas import StationPublic, StationsPublic, StationTrial

router = APIRouter(prefix="/api", tags=["stations"])


@router.get("/stations", response_model=StationsPublic)
def list_stations(store: StoreDep) -> StationsPublic:
    """The stations sharing this store: online by heartbeat, the running (else latest) trial, dashboard link."""
    items = [
        StationPublic(
            name=s.name, url=s.url, host=s.host, online=s.online, heartbeat_at=s.heartbeat_at,
            heartbeat_age_s=s.heartbeat_age_s, started_at=s.started_at, this=s.name == store.station,
            trial=StationTrial(id=s.trial_id, state=s.trial_state, subject=s.subject or "")  # type: ignore[arg-type]
            if s.trial_id is not None else None)
        for s in store.list_stations()
    ]
    return StationsPublic(items=items, station=store.station)

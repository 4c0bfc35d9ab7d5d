"""Trials: create, start/stop/abort, list, read, samples, delete, export."""

from __future__ import annotations

import asyncio
from datetime import UTC, datetime
from typing import Annotated, Literal

from fastapi import APIRouter, HTTPException, Query, Response, status
from fastapi.responses import StreamingResponse

from sinusim.server.assessment import ensure_subject
from sinusim.server.deps import InstructorDep, RowId, RuntimeDep, StoreDep
from sinusim.server.export import MEDIA_TYPES, clean_row, export_name, iter_export
from sinusim.server.routes.errors import as_http
from sinusim.server.routes.strict import StrictJsonRoute
from sinusim.server.storage import MAX_ROW_ID, TRIAL_SORT_KEYS
from sinusim.server.schemas import (
    SAMPLE_FIELDS,
    SAMPLE_UNITS,
    SampleRow,
    SamplesPublic,
    TrialCreate,
    TrialPublic,
    TrialsPublic,
    TrialState,
)

router = APIRouter(prefix="/api/trials", tags=["trials"], route_class=StrictJsonRoute)


def _utc(value: datetime | None) -> datetime | None:
    if value is None:
        return None
    return value.replace(tzinfo=UTC) if value.tzinfo is None else value.astimezone(UTC)


@router.post("", response_model=TrialPublic, status_code=status.HTTP_201_CREATED)
def create_trial(body: TrialCreate, runtime: RuntimeDep, store: StoreDep) -> TrialPublic:
    """A pending trial of this station with the parameters applied now; its subject joins the subjects list if new.

    A name that differs from a subject's only in letter case or spacing is that subject ("alice " is "Alice").
    """
    subject = as_http(lambda: ensure_subject(store, body.subject))
    if subject is not None and subject.name != body.subject:
        body = body.model_copy(update={"subject": subject.name})
    return as_http(lambda: store.create_trial(body, runtime.params))


#: ``sort=`` values: the trial columns and every metric key.
TrialSort = Literal[TRIAL_SORT_KEYS]  # type: ignore[valid-type]


@router.get("", response_model=TrialsPublic)
def list_trials(
    store: StoreDep,
    subject: Annotated[str | None, Query(max_length=100, description="Only this subject's trials (the exact name).")] = None,
    subject_contains: Annotated[str | None, Query(max_length=100, description=(
        "Only subjects whose name contains this, ignoring case (a search box)."))] = None,
    state: TrialState | None = None,
    station: Annotated[str | None, Query(max_length=100, description="Only this station's trials.")] = None,
    since: Annotated[datetime | None, Query(description="Created at or after (ISO 8601; UTC if naive).")] = None,
    until: Annotated[datetime | None, Query(description="Created before (ISO 8601; UTC if naive).")] = None,
    sort: Annotated[TrialSort, Query(description=(  # type: ignore[valid-type]
        "Sort key: created_at, id, subject, state, station, condition, duration, sample_count, a metric key, or "
        "trainee_<key> for a judged trainee metric (the score card's, e.g. trainee_plunge_depth_mm); "
        "trials without a value last."))] = "created_at",
    order: Literal["asc", "desc"] = "desc",
    offset: Annotated[int, Query(ge=0, le=MAX_ROW_ID)] = 0,
    limit: Annotated[int, Query(ge=1, le=500)] = 50,
) -> TrialsPublic:
    """A page of the trials of every station of the store, with the total matching the filters."""
    page = store.list_trials(subject=subject, state=state, station=station, since=_utc(since), until=_utc(until),
                             sort=sort, order=order, offset=offset, limit=limit, subject_contains=subject_contains)
    return TrialsPublic(items=page.items, total=page.total, unreadable=page.unreadable)


@router.get("/{trial_id}", response_model=TrialPublic)
def get_trial(trial_id: RowId, store: StoreDep) -> TrialPublic:
    return as_http(lambda: store.get_trial(trial_id))


@router.post("/{trial_id}/start", response_model=TrialPublic)
def start_trial(trial_id: RowId, runtime: RuntimeDep) -> TrialPublic:
    """Start recording (409 if another trial runs or this one is not pending)."""
    return as_http(lambda: runtime.start_trial(trial_id))


@router.post("/{trial_id}/stop", response_model=TrialPublic)
def stop_trial(trial_id: RowId, runtime: RuntimeDep) -> TrialPublic:
    """Stop the running trial: completed, with metrics."""
    return as_http(lambda: runtime.stop_trial(trial_id))


@router.post("/{trial_id}/abort", response_model=TrialPublic)
def abort_trial(trial_id: RowId, runtime: RuntimeDep) -> TrialPublic:
    """Abort a running or pending trial (samples kept)."""
    return as_http(lambda: runtime.abort_trial(trial_id))


@router.get("/{trial_id}/samples", response_model=SamplesPublic)
def get_samples(trial_id: RowId, store: StoreDep, every: Annotated[int, Query(ge=1, le=100000)] = 1) -> SamplesPublic:
    """One sample in ``every`` (for plots and overlays); NaN as null."""
    as_http(lambda: store.get_trial(trial_id))
    rows = store.samples(trial_id, every=every)
    return SamplesPublic(fields=list(SAMPLE_FIELDS), units=list(SAMPLE_UNITS), rows=[clean_row(r) for r in rows])


@router.delete("/{trial_id}", status_code=status.HTTP_204_NO_CONTENT)
def delete_trial(trial_id: RowId, runtime: RuntimeDep, store: StoreDep, _: InstructorDep) -> Response:
    """Delete a trial with its events and samples (409 while it runs, here or on another station)."""
    if runtime.active_trial_id == trial_id:
        raise HTTPException(status.HTTP_409_CONFLICT, f"trial {trial_id} is running; stop it first")
    as_http(lambda: store.delete_trial(trial_id))
    return Response(status_code=status.HTTP_204_NO_CONTENT)


@router.get("/{trial_id}/export")
async def export_trial(trial_id: RowId, store: StoreDep,
                       format: Literal["csv", "json", "mcap", "zip"] = "csv") -> StreamingResponse:  # noqa: A002 - API name
    """The trial as an attachment, streamed: read in a worker thread, then encoded there piece by piece.

    The record and its samples are read before the response starts, so a
    failed read is an error status, never a truncated file.
    """

    def read() -> tuple[TrialPublic, list[SampleRow]]:
        return as_http(lambda: store.get_trial(trial_id)), store.samples(trial_id)

    trial, rows = await asyncio.to_thread(read)
    # A sync iterator: Starlette runs each next() in its worker threads, off the event loop.
    return StreamingResponse(iter_export(trial, rows, format), media_type=MEDIA_TYPES[format],
                             headers={"Content-Disposition": f'attachment; filename="{export_name(trial, format)}"'})

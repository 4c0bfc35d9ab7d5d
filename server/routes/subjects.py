"""Subjects and their arm calibration: create, list, read, calibrate, apply, delete."""

from __future__ import annotations

from fastapi import APIRouter, Response, status

from sinusim.server.calibration_workflow import apply_subject, calibrate_subject
from sinusim.server.deps import InstructorDep, RowId, RuntimeDep, StoreDep
from sinusim.server.routes.errors import as_http
from sinusim.server.routes.strict import StrictJsonRoute
from sinusim.server.schemas import (
    ArmCalibrationPublic,
    CalibrationCreate,
    SubjectCreate,
    SubjectPublic,
    SubjectsPublic,
)

router = APIRouter(prefix="/api/subjects", tags=["subjects"], route_class=StrictJsonRoute)


@router.post("", response_model=SubjectPublic, status_code=status.HTTP_201_CREATED)
def create_subject(body: SubjectCreate, store: StoreDep, _: InstructorDep) -> SubjectPublic:
    """A subject without calibration (409 if the name exists, ignoring letter case)."""
    return as_http(lambda: store.create_subject(body))


@router.get("", response_model=SubjectsPublic)
def list_subjects(store: StoreDep) -> SubjectsPublic:
    items = store.list_subjects()
    return SubjectsPublic(items=items, total=len(items))


@router.get("/{subject_id}", response_model=SubjectPublic)
def get_subject(subject_id: RowId, store: StoreDep) -> SubjectPublic:
    return as_http(lambda: store.get_subject(subject_id))


@router.get("/{subject_id}/calibrations", response_model=list[ArmCalibrationPublic])
def list_calibrations(subject_id: RowId, store: StoreDep) -> list[ArmCalibrationPublic]:
    """The subject's calibration history, oldest first, each with its station (for the trainee's picker)."""
    return as_http(lambda: store.calibrations(subject_id))


@router.post("/{subject_id}/calibrate", response_model=SubjectPublic)
def calibrate(subject_id: RowId, body: CalibrationCreate, runtime: RuntimeDep, store: StoreDep,
              _: InstructorDep) -> SubjectPublic:
    """Excite the trainee's arm (multisine <= 2 N) for ``duration_s``, identify it, store it and re-design.

    Blocks for the excitation plus a few seconds of identification and
    design. The trainee holds the tool loosely and lets it move. 409 while a
    trial runs or when the recording stops early; 422 when the data cannot
    identify an arm (no motion, saturation), with the reason. The estimate
    is swapped into the controller only if it converged and the design is
    certified; ``calibration.detail`` says which.
    """
    return as_http(lambda: calibrate_subject(runtime, store, subject_id, body))


@router.post("/{subject_id}/apply", response_model=SubjectPublic)
def apply_calibration(subject_id: RowId, runtime: RuntimeDep, store: StoreDep, _: InstructorDep) -> SubjectPublic:
    """Make the controller assume the subject's stored arm (409 if it has none or it did not converge)."""
    return as_http(lambda: apply_subject(runtime, store, subject_id))


@router.delete("/{subject_id}", status_code=status.HTTP_204_NO_CONTENT)
def delete_subject(subject_id: RowId, store: StoreDep, _: InstructorDep) -> Response:
    """Delete a subject and its calibration; trials keep the arm they recorded."""
    as_http(lambda: store.delete_subject(subject_id))
    return Response(status_code=status.HTTP_204_NO_CONTENT)

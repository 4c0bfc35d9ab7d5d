"""The domain errors of the runtime, the store and the calibration as HTTP errors, in one place."""

from __future__ import annotations

from collections.abc import Callable
from typing import TypeVar

from fastapi import HTTPException, status

from sinusim.controller.estimation.identification import ExcitationError
from sinusim.server.calibration import CalibrationFailed
from sinusim.server.calibration_workflow import NotApplicableError
from sinusim.server.runtime_types import ConflictError
from sinusim.server.storage import DuplicateError, NotFoundError, RecordError, RunConflictError, StorageError

T = TypeVar("T")


def as_http(fn: Callable[[], T]) -> T:
    """Run ``fn``: missing rows are 404, conflicts and unreadable records 409, unusable calibration data 422,
    a stalled loop or an unusable database 503."""
    try:
        return fn()
    except NotFoundError as exc:
        raise HTTPException(status.HTTP_404_NOT_FOUND, exc.args[0]) from exc
    except (ConflictError, DuplicateError, NotApplicableError, RunConflictError, RecordError) as exc:
        raise HTTPException(status.HTTP_409_CONFLICT, str(exc)) from exc
    except CalibrationFailed as exc:
        raise HTTPException(status.HTTP_409_CONFLICT, f"calibration stopped: {exc}") from exc
    except ExcitationError as exc:
        raise HTTPException(422, f"calibration rejected: {exc}") from exc
    except StorageError as exc:
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, f"storage: {exc.reason}") from exc
    except TimeoutError as exc:
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, str(exc)) from exc

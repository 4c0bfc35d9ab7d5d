"""Per-trainee arm calibration workflow: record on the rig, identify the arm, store it, re-design.

See ``sinusim.server.calibration`` for the loop-side recorder. The runtime
does not import this module (it sits above the runtime).
"""

from __future__ import annotations

import math
from datetime import datetime

from sinusim.controller.estimation.identification import ArmEstimate, identify_arm
from sinusim.controller.models.plant import ARM_FIELDS, ArmParams
from sinusim.controller.params import ControllerParams
from sinusim.server.runtime import Runtime
from sinusim.server.schemas import ArmCalibrationPublic, CalibrationCreate, SubjectPublic
from sinusim.server.storage import Store, utc_now


class NotApplicableError(RuntimeError):
    """A stored calibration cannot be applied now (HTTP 409); the message says why."""


def calibration_record(est: ArmEstimate, body: CalibrationCreate, *, rate_hz: float, applied: bool,
                       detail: str) -> ArmCalibrationPublic:
    """What is stored with the subject."""
    return ArmCalibrationPublic(
        arm=est.arm, converged=est.converged, fit_percent=est.fit_percent,
        relative_std={n: (v if math.isfinite(v) else 1e9) for n, v in zip(ARM_FIELDS, est.relative_std)},
        ambiguity=est.ambiguity, alternative=est.alternative, rls_relative_change=est.rls_relative_change,
        samples=est.samples, duration_s=body.duration_s, amplitude_n=body.amplitude_n, rate_hz=rate_hz,
        calibrated_at=utc_now(), applied=applied, detail=detail,
    )


def _max_length(model: type[ControllerParams], field: str) -> int:
    return next(m.max_length for m in model.model_fields[field].metadata if getattr(m, "max_length", None))


#: The longest ``controller.arm_source`` the parameters accept.
ARM_SOURCE_MAX = _max_length(ControllerParams, "arm_source")


def arm_source(subject_name: str, calibrated_at: datetime) -> str:
    """``subject NAME, calibrated TIME``, the name shortened with an ellipsis when it would not fit the field.

    Subject names may be longer than ``arm_source`` allows once the fixed
    text is added; the record stays valid and the calibration time (with the
    subject's stored calibration) still identifies the arm.
    """
    tail = f", calibrated {calibrated_at.isoformat(timespec='seconds')}"
    room = ARM_SOURCE_MAX - len("subject ") - len(tail)
    name = subject_name if len(subject_name) <= room else subject_name[:room - 1] + "\u2026"
    return f"subject {name}{tail}"


def not_applicable_reason(est_converged: bool, ambiguity: float, max_std: float, model: str) -> str:
    """Why an estimate must not be swapped in ('' when it may)."""
    if model != "derived":
        return ("not applied: the controller uses the paper model set, whose eqs (35)-(37) fix the Table 3 arm; "
                "set controller.model to derived to use a calibrated arm")
    if not est_converged:
        return (f"not applied: the estimate did not converge (ambiguity {ambiguity:.2f}, largest relative std "
                f"{max_std:.3f}); repeat with a longer duration or a larger amplitude")
    return ""


def calibrate_subject(runtime: Runtime, store: Store, subject_id: int, body: CalibrationCreate) -> SubjectPublic:
    """Record, identify, store and (if allowed) apply.

    Raises ``NotFoundError`` (no such subject), ``ConflictError`` (a trial or
    calibration runs), ``CalibrationFailed`` and ``ExcitationError``.
    """
    subject = store.get_subject(subject_id)
    data = runtime.record_calibration(duration_s=body.duration_s, amplitude_n=body.amplitude_n)
    est = identify_arm(data, prior=ArmParams())
    applied, detail = False, "not applied: apply was false"
    if body.apply:
        detail = not_applicable_reason(est.converged, est.ambiguity, max(est.relative_std),
                                       runtime.params.controller.model)
        if not detail:
            source = arm_source(subject.name, utc_now())
            try:
                detail = runtime.apply_arm(est.arm, source=source)
                applied = True
            except ValueError as exc:
                detail = f"not applied: the design for this arm failed, old design kept: {exc}"
    record = calibration_record(est, body, rate_hz=runtime.rate_hz, applied=applied, detail=detail)
    return store.set_subject_calibration(subject_id, record)


def apply_subject(runtime: Runtime, store: Store, subject_id: int) -> SubjectPublic:
    """Apply a subject's stored calibration (e.g. on another day); NotApplicableError if it cannot be."""
    subject = store.get_subject(subject_id)
    cal = subject.calibration
    if cal is None:
        raise NotApplicableError(f"subject {subject.name!r} has no calibration; calibrate first")
    reason = not_applicable_reason(cal.converged, cal.ambiguity, max(cal.relative_std.values()),
                                   runtime.params.controller.model)
    if reason:
        raise NotApplicableError(reason)
    try:
        detail = runtime.apply_arm(cal.arm, source=arm_source(subject.name, cal.calibrated_at))
    except ValueError as exc:
        raise NotApplicableError(f"the design for this arm failed, old design kept: {exc}") from exc
    return store.set_subject_calibration(subject_id, cal.model_copy(update={"applied": True, "detail": detail}))

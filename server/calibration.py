"""Per-trainee arm calibration: record an excitation on the rig, identify the arm, store it, re-design.

Workflow (``POST /api/subjects/{id}/calibrate``):

1. ``Runtime.record_calibration`` puts a :class:`CalibrationRecorder` in the
   loop. For ``duration_s`` the loop commands the multisine (<= 2 N, ramped
   in over 0.5 s, inside the usual safety envelope) instead of the
   controller, and records the handle position and the force sample of
   each tick into preallocated arrays. No trial may run meanwhile; a safety
   reason (stale sensor, device fault, watchdog) ends it as failed.
2. ``identify_arm`` (offline, this thread) estimates the arm; bad
   excitation raises ``ExcitationError`` with the reason.
3. The estimate is stored with the subject. When it converged and the
   controller uses the derived model set, ``Runtime.apply_arm`` designs the
   observer and controller for it (the observer LMI is certified by numpy
   or the design raises) and swaps them in at a step boundary; otherwise
   the old design stays and ``detail`` says why.
"""

from __future__ import annotations

import math
import threading
from typing import TYPE_CHECKING

import numpy as np

from controller.identification import (
    MAX_EXCITATION_N,
    ArmEstimate,
    CalibrationData,
    identify_arm,
    multisine,
)
from controller.params import RigParams
from controller.plant import ARM_FIELDS, ArmParams
from devices.base import ForceSample
from server.schemas import ArmCalibrationPublic, CalibrationCreate, SubjectPublic
from server.storage import Store, utc_now

if TYPE_CHECKING:  # the runtime imports this module
    from server.runtime import Runtime

#: Ramp-in of the excitation [s]; it lies inside the first, discarded multisine period.
EXCITATION_RAMP_S = 0.5


class CalibrationFailed(RuntimeError):
    """The recording stopped early (a safety reason, or the loop stalled)."""


class NotApplicableError(RuntimeError):
    """A stored calibration cannot be applied now (HTTP 409); the message says why."""


class CalibrationRecorder:
    """Loop-thread side of a calibration: the excitation command and the record.

    ``command`` is called once per tick and never raises or allocates.
    """

    def __init__(self, *, rate_hz: float, duration_s: float, amplitude_n: float) -> None:
        if not (0 < amplitude_n <= MAX_EXCITATION_N):
            raise ValueError(f"amplitude_n must be within (0, {MAX_EXCITATION_N:g}] N, got {amplitude_n}")
        self.ts = 1.0 / rate_hz
        self.amplitude_n = amplitude_n
        self.n = int(round(duration_s * rate_hz))
        self.position_m = np.zeros(self.n)
        self.force_n = np.zeros(self.n)
        self.force_t_s = np.zeros(self.n)  # when each tick's force sample was taken, on the recorder's clock
        self.command_n = np.zeros(self.n)
        self.k = 0
        self.error = ""
        self.done = threading.Event()

    def command(self, position_m: float, sample: ForceSample) -> float:
        """Record this tick and return the excitation force [N] to command."""
        k = self.k
        if k >= self.n or self.done.is_set():
            return 0.0
        t = k * self.ts
        u = multisine(t, amplitude_n=self.amplitude_n) * min(t / EXCITATION_RAMP_S, 1.0)
        self.position_m[k] = position_m
        self.force_n[k] = sample.force_n
        self.force_t_s[k] = t - sample.age_s
        self.command_n[k] = u
        self.k = k + 1
        if self.k == self.n:
            self.done.set()
        return u

    def fail(self, reason: str) -> None:
        if not self.done.is_set():
            self.error = reason
            self.done.set()

    def data(self) -> CalibrationData:
        """The record, with the force interpolated to the tick times.

        A load cell slower than the loop holds its value between samples;
        used as is, the hold would delay the force by up to a sensor period
        and bias the phase of the measured response. Each distinct sample is
        placed at the time it was taken and interpolated linearly instead.
        """
        t = np.arange(self.n) * self.ts
        st, first = np.unique(self.force_t_s, return_index=True)
        force = np.interp(t, st, self.force_n[first]) if st.size > 1 else self.force_n.copy()
        return CalibrationData(self.ts, self.position_m.copy(), force, self.command_n.copy())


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


def not_applicable_reason(est_converged: bool, ambiguity: float, max_std: float, model: str) -> str:
    """Why an estimate must not be swapped in ('' when it may)."""
    if model != "derived":
        return ("not applied: the controller uses the paper model set, whose eqs (35)-(37) fix the Table 3 arm; "
                "set controller.model to derived to use a calibrated arm")
    if not est_converged:
        return (f"not applied: the estimate did not converge (ambiguity {ambiguity:.2f}, largest relative std "
                f"{max_std:.3f}); repeat with a longer duration or a larger amplitude")
    return ""


def arm_mismatch(store: Store, subject: str, params: RigParams) -> str:
    """A warning when a trial's subject has a converged calibration the controller does not assume ('' if not)."""
    match = [s for s in store.list_subjects() if s.name == subject] if subject else []
    cal = match[0].calibration if match else None
    if cal is None or not cal.converged or params.controller.arm == cal.arm:
        return ""
    return (f"subject {subject!r} has a calibrated arm, but the controller assumes {params.controller.arm_source}; "
            f"POST /api/subjects/{match[0].id}/apply to use it")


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
            source = f"subject {subject.name}, calibrated {utc_now().isoformat(timespec='seconds')}"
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
        detail = runtime.apply_arm(cal.arm, source=f"subject {subject.name}, calibrated "
                                                   f"{cal.calibrated_at.isoformat(timespec='seconds')}")
    except ValueError as exc:
        raise NotApplicableError(f"the design for this arm failed, old design kept: {exc}") from exc
    return store.set_subject_calibration(subject_id, cal.model_copy(update={"applied": True, "detail": detail}))


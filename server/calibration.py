"""Arm calibration, loop side: the excitation and its record, and the arm-mismatch warning.

The workflow around it lives in ``sinusim.server.calibration_workflow``
(``POST /api/subjects/{id}/calibrate``):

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

import threading

import numpy as np

from sinusim.controller.estimation.identification import (
    MAX_EXCITATION_N,
    CalibrationData,
    multisine,
)
from sinusim.controller.params import RigParams
from sinusim.devices.base import ForceSample
from sinusim.server.storage import Store

#: Ramp-in of the excitation [s]; it lies inside the first, discarded multisine period.
EXCITATION_RAMP_S = 0.5


class CalibrationFailed(RuntimeError):
    """The recording stopped early (a safety reason, or the loop stalled)."""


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


def arm_mismatch(store: Store, subject: str, params: RigParams) -> str:
    """A warning when a trial's subject has a converged calibration the controller does not assume ('' if not)."""
    match = [s for s in store.list_subjects() if s.name == subject] if subject else []
    cal = match[0].calibration if match else None
    if cal is None or not cal.converged or params.controller.arm == cal.arm:
        return ""
    return (f"subject {subject!r} has a calibrated arm, but the controller assumes {params.controller.arm_source}; "
            f"POST /api/subjects/{match[0].id}/apply to use it")

"""Trial metrics from stored samples (until ``controller.metrics`` provides them).

The keys are those of :class:`server.schemas.TrialMetrics` and docs/API.md.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from controller.params import RigParams
from server.schemas import SAMPLE_FIELDS, SampleRow, TrialMetrics

#: Window after the first fractured sample over which the plunge is measured [s].
PLUNGE_WINDOW_S = 0.3
_COL = {name: i for i, name in enumerate(SAMPLE_FIELDS)}


def _column(rows: Sequence[SampleRow], name: str) -> np.ndarray:
    return np.array([r[_COL[name]] for r in rows], dtype=float)


def _finite_or_none(value: float) -> float | None:
    return float(value) if math.isfinite(value) else None


def compute_trial_metrics(rows: Sequence[SampleRow], params: RigParams, *, rate_hz: float) -> TrialMetrics:
    """Metrics of one trial.

    Parameters
    ----------
    rows : sequence of SampleRow
        The trial's samples in step order (``SAMPLE_FIELDS`` columns).
    params : RigParams
        The parameters the trial ran with (u_max, controller and model names).
    rate_hz : float
        Control rate [Hz].
    """
    u_max = params.controller.u_max_n
    common = {"u_max": u_max, "controller": params.controller.name, "model": params.controller.model,
              "rate_hz": rate_hz}
    if not rows:
        return TrialMetrics(
            rmsd_percent=None, max_abs_u=0.0, constraint_violations=0, fracture_detected=False,
            fracture_time_s=None, fracture_force_n=None, plunge_depth_mm=None, peak_force_n=0.0,
            solve_ms_median=0.0, solve_ms_p99=0.0, fallbacks=0, **common,
        )
    t, pos, ref = _column(rows, "t"), _column(rows, "position_m"), _column(rows, "reference_m")
    force, u, u_req = _column(rows, "force_n"), _column(rows, "u_n"), _column(rows, "u_requested_n")
    solve = _column(rows, "solve_ms")
    phase = [r[_COL["phase"]] for r in rows]
    status = [r[_COL["status"]] for r in rows]
    span_m = float(np.max(ref) - np.min(ref))
    rms_m = float(np.sqrt(np.mean((pos - ref) ** 2)))
    fractured = [i for i, p in enumerate(phase) if p == "fractured"]
    f_time = f_force = plunge = None
    if fractured:
        k = fractured[0]
        f_time, f_force = float(t[k]), float(force[k])
        window = (t >= t[k]) & (t <= t[k] + PLUNGE_WINDOW_S)
        plunge = float(np.max(np.abs(pos[window] - pos[k]))) * 1e3
    finite_solve = solve[np.isfinite(solve)]
    return TrialMetrics(
        rmsd_percent=_finite_or_none(100.0 * rms_m / span_m) if span_m > 0 else None,
        max_abs_u=float(np.max(np.abs(u))),
        constraint_violations=int(np.count_nonzero(np.abs(u_req) > u_max + 1e-9)),
        fracture_detected=bool(fractured),
        fracture_time_s=f_time,
        fracture_force_n=f_force,
        plunge_depth_mm=plunge,
        peak_force_n=float(np.max(force)),
        solve_ms_median=float(np.median(finite_solve)) if finite_solve.size else 0.0,
        solve_ms_p99=float(np.percentile(finite_solve, 99)) if finite_solve.size else 0.0,
        fallbacks=sum(1 for s in status if s.startswith("fallback")),
        **common,
    )

"""Trial metrics, defined once for simulations, the server and the report.

``rmsd_percent`` = 100 * RMS(y - r) / (max r - min r) (our definition of the
paper's Table 4 RMSD; see docs/REPRODUCTION.md); ``rms_error_mm`` and
``reference_span_mm`` are its numerator and denominator.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np
from numpy.typing import ArrayLike

PLUNGE_WINDOW_S = 0.3
#: A requested force above the bound by more than this counts as a violation [N].
VIOLATION_TOL_N = 1e-6


@dataclass(frozen=True)
class TrialMetrics:
    """Every metric of one run; NaN where undefined (e.g. no fracture)."""

    rmsd_percent: float
    rms_error_mm: float
    reference_span_mm: float
    max_abs_u: float
    u_max: float
    constraint_violations: int
    fracture_detected: bool
    fracture_time_s: float
    fracture_force_n: float
    plunge_depth_mm: float
    peak_force_n: float
    solve_ms_median: float
    solve_ms_p99: float
    fallbacks: int
    controller: str
    model: str
    rate_hz: float

    def to_dict(self) -> dict[str, float | int | bool | str | None]:
        """JSON-safe: NaN becomes None."""
        return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in asdict(self).items()}


def rmsd_percent(y: ArrayLike, r: ArrayLike) -> float:
    """100 * RMS(y - r) / (max r - min r); NaN if r has no range."""
    ya, ra = np.asarray(y, dtype=float), np.asarray(r, dtype=float)
    if ya.shape != ra.shape or ya.size == 0:
        raise ValueError(f"y and r must be non-empty and equally long, got {ya.shape} and {ra.shape}")
    span = float(np.max(ra) - np.min(ra))
    if span <= 0:
        return math.nan
    return float(100.0 * np.sqrt(np.mean((ya - ra) ** 2)) / span)


def compute_metrics(
    *,
    t: ArrayLike,
    position_m: ArrayLike,
    reference_m: ArrayLike,
    force_n: ArrayLike,
    u_n: ArrayLike,
    u_requested_n: ArrayLike,
    phase: Sequence[str],
    solve_ms: ArrayLike,
    status: Sequence[str],
    u_max: float | ArrayLike,
    controller: str,
    model: str,
    rate_hz: float,
) -> TrialMetrics:
    """Metrics of a run from its per-step traces (SI units; phase strings as in TissuePhase).

    ``u_max`` is the bound the requests are judged by: one value, or one per step (a bound changed during the
    run); the metrics report the last.
    """
    ta = np.asarray(t, dtype=float)
    y = np.asarray(position_m, dtype=float)
    r = np.asarray(reference_m, dtype=float)
    f = np.asarray(force_n, dtype=float)
    u = np.asarray(u_n, dtype=float)
    ureq = np.asarray(u_requested_n, dtype=float)
    sm = np.asarray(solve_ms, dtype=float)
    if not (ta.size == y.size == r.size == f.size == u.size == ureq.size == len(phase) == sm.size == len(status)):
        raise ValueError("all traces must have the same length")
    if ta.size == 0:
        raise ValueError("no samples")
    bound = np.broadcast_to(np.asarray(u_max, dtype=float), ta.shape)
    fractured = np.array([p == "fractured" for p in phase])
    detected = bool(fractured.any())
    if detected:
        k = int(np.argmax(fractured))
        t_f = float(ta[k] - ta[0])
        f_f = float(f[k])
        window = (ta >= ta[k]) & (ta <= ta[k] + PLUNGE_WINDOW_S)
        plunge = float((np.max(y[window]) - y[k]) * 1000.0)
    else:
        t_f = f_f = plunge = math.nan
    finite_sm = sm[np.isfinite(sm)]
    return TrialMetrics(
        rmsd_percent=rmsd_percent(y, r),
        # The RMSD's two parts: a trial that barely moved (a span of 0.05 mm) has a large RMSD from a tiny error.
        rms_error_mm=float(np.sqrt(np.mean((y - r) ** 2)) * 1000.0),
        reference_span_mm=float((np.max(r) - np.min(r)) * 1000.0),
        max_abs_u=float(np.max(np.abs(u))),
        u_max=float(bound[-1]),
        constraint_violations=int(np.sum(np.abs(ureq) > bound + VIOLATION_TOL_N)),
        fracture_detected=detected,
        fracture_time_s=t_f,
        fracture_force_n=f_f,
        plunge_depth_mm=plunge,
        peak_force_n=float(np.nanmax(f)) if np.isfinite(f).any() else math.nan,  # NaN: no fresh reading
        solve_ms_median=float(np.median(finite_sm)) if finite_sm.size else math.nan,
        solve_ms_p99=float(np.percentile(finite_sm, 99)) if finite_sm.size else math.nan,
        fallbacks=int(sum(1 for s in status if s.startswith("fallback"))),
        controller=controller,
        model=model,
        rate_hz=float(rate_hz),
    )

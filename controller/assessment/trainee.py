"""The trainee's metrics of one trial: what a trainee did, not how well the rig tracked.

Each metric is defined in docs/ASSESSMENT.md (formula, unit, why it matters).
They are computed from the per-tick traces a trial stores: time, tool
position, the operator's (measured) force and the tissue phase. The task
protocol (:class:`TaskProtocol`) is run over the same traces, so the release
that ends a trial online is the release the reaction time is measured to.

The metrics cover the trial up to the protocol's ``done`` (the online
trial ends there; an offline trace may run on). A trial without contact,
or with contact but no fracture, is marked
(``status``) and its fracture metrics are NaN: it is not scored as if it
were complete. Tracking RMSD is a rig-quality figure and lives in
:mod:`sinusim.controller.assessment.metrics`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike

from sinusim.controller.assessment.protocol import PhaseMark, TaskParams, TaskProtocol

MM_PER_M = 1000.0
#: The indentation rate's steadiness is judged on the rate averaged over windows of this length [s].
RATE_WINDOW_S = 0.1

TrialStatus = Literal["complete", "no_contact", "no_fracture"]


@dataclass(frozen=True)
class TraineeMetrics:
    """One trial's trainee metrics; NaN where undefined (see ``status``)."""

    status: TrialStatus
    released: bool
    end_reason: str
    peak_force_n: float
    fracture_force_n: float
    overshoot_n: float
    plunge_depth_mm: float
    reaction_time_s: float
    indentation_rate_mm_s: float
    indentation_rate_cv: float
    time_in_contact_s: float
    time_to_fracture_s: float
    contact_t_s: float
    fracture_t_s: float
    release_t_s: float
    phases: tuple[PhaseMark, ...]

    def to_dict(self) -> dict[str, object]:
        """JSON-safe: NaN becomes None; phases as ``[{phase, t_s}]``."""
        out: dict[str, object] = {}
        for k, v in asdict(self).items():
            if k == "phases":
                out[k] = [{"phase": m.phase.value, "t_s": m.t_s} for m in self.phases]
            else:
                out[k] = None if isinstance(v, float) and not math.isfinite(v) else v
        return out


def windowed_rates_mm_s(t: ArrayLike, position_m: ArrayLike, *, window_s: float = RATE_WINDOW_S) -> np.ndarray:
    """The tool velocity averaged over consecutive windows of ``window_s`` [mm/s] (empty if too short)."""
    ta, xa = np.asarray(t, dtype=float), np.asarray(position_m, dtype=float)
    if ta.size < 2 or ta[-1] - ta[0] < window_s:
        return np.zeros(0)
    n = int(math.floor((ta[-1] - ta[0]) / window_s + 1e-9))
    grid = ta[0] + window_s * np.arange(n + 1)
    return np.diff(np.interp(grid, ta, xa)) * MM_PER_M / window_s


def compute_trainee_metrics(
    *,
    t: ArrayLike,
    position_m: ArrayLike,
    force_n: ArrayLike,
    phase: Sequence[str],
    surface_position_m: float,
    task: TaskParams | None = None,
) -> TraineeMetrics:
    """The trainee metrics of one trial from its traces (SI units; ``phase`` as in TissuePhase).

    Raises ``ValueError`` for traces of different lengths or none at all.
    """
    ta = np.asarray(t, dtype=float)
    x = np.asarray(position_m, dtype=float)
    f = np.asarray(force_n, dtype=float)
    if not (ta.size == x.size == f.size == len(phase)):
        raise ValueError(f"t, position_m, force_n and phase must be equally long, got {ta.size}, {x.size}, "
                         f"{f.size} and {len(phase)}")
    if ta.size == 0:
        raise ValueError("no samples")
    proto = TaskProtocol(task, surface_position_m=surface_position_m)
    end = ta.size
    for k in range(ta.size):
        if proto.step(float(ta[k]), float(x[k]), float(f[k]), phase[k]).end_reason:
            end = k + 1  # the trial ends at done: on the rig nothing is recorded after it
            break
    ta, x, f, phase = ta[:end], x[:end], f[:end], phase[:end]
    nan = math.nan
    in_tissue = np.array([p != "no_contact" for p in phase])
    fractured = np.array([p == "fractured" for p in phase])
    peak = float(np.nanmax(f)) if np.isfinite(f).any() else nan
    # Time below the surface: each sample holds until the next one.
    dt = np.diff(ta, append=ta[-1])
    below = (x > surface_position_m) & in_tissue
    contact_s = float(np.sum(dt[below]))
    common = dict(released=proto.release_t_s is not None, end_reason=proto.end_reason, peak_force_n=peak,
                  phases=tuple(proto.marks))
    if not in_tissue.any():
        return TraineeMetrics(status="no_contact", fracture_force_n=nan, overshoot_n=nan, plunge_depth_mm=nan,
                              reaction_time_s=nan, indentation_rate_mm_s=nan, indentation_rate_cv=nan,
                              time_in_contact_s=0.0, time_to_fracture_s=nan, contact_t_s=nan, fracture_t_s=nan,
                              release_t_s=nan, **common)  # type: ignore[arg-type]
    kc = int(np.argmax(in_tissue))
    t_c = float(ta[kc])
    if not fractured.any():
        loading = in_tissue
        kf = None
    else:
        kf = int(np.argmax(fractured))
        loading = in_tissue & (np.arange(ta.size) < kf)
    rate_mean, rate_cv = _rate_stats(ta[loading], x[loading])
    if kf is None:
        return TraineeMetrics(status="no_fracture", fracture_force_n=nan, overshoot_n=nan, plunge_depth_mm=nan,
                              reaction_time_s=nan, indentation_rate_mm_s=rate_mean, indentation_rate_cv=rate_cv,
                              time_in_contact_s=contact_s, time_to_fracture_s=nan, contact_t_s=t_c,
                              fracture_t_s=nan, release_t_s=nan, **common)  # type: ignore[arg-type]
    t_f, f_f = float(ta[kf]), float(f[kf])
    after = slice(kf, None)
    # Unknown, not zero, when the sensor had no fresh reading at the fracture (a stale spell).
    overshoot = max(0.0, float(np.nanmax(f[after])) - f_f) if math.isfinite(f_f) else nan
    plunge = max(0.0, float(np.nanmax(x[after]) - x[kf]) * MM_PER_M)
    t_r = proto.release_t_s if proto.release_t_s is not None else nan
    return TraineeMetrics(
        status="complete", fracture_force_n=f_f, overshoot_n=overshoot, plunge_depth_mm=plunge,
        reaction_time_s=t_r - t_f, indentation_rate_mm_s=rate_mean, indentation_rate_cv=rate_cv,
        time_in_contact_s=contact_s, time_to_fracture_s=t_f - t_c, contact_t_s=t_c, fracture_t_s=t_f,
        release_t_s=t_r, **common,  # type: ignore[arg-type]
    )


def _rate_stats(t: np.ndarray, x: np.ndarray) -> tuple[float, float]:
    """Mean indentation rate (net advance over the time) [mm/s] and the windowed rates' CV [-]."""
    if t.size < 2 or t[-1] <= t[0]:
        return math.nan, math.nan
    mean = float((x[-1] - x[0]) * MM_PER_M / (t[-1] - t[0]))
    rates = windowed_rates_mm_s(t, x)
    if rates.size < 2 or mean <= 0:
        return mean, math.nan
    return mean, float(np.std(rates) / mean)

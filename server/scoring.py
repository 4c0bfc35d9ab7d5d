"""A trial's metrics from its stored samples: the rig's figures and the trainee's (docs/ASSESSMENT.md)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from sinusim.controller.assessment.metrics import compute_metrics
from sinusim.controller.assessment.trainee import compute_trainee_metrics
from sinusim.controller.params import RigParams
from sinusim.server.schemas import SAMPLE_FIELDS, SampleRow, TraineeMetricsPublic, TrialDesign, TrialMetrics


def trial_metrics(rows: list[SampleRow], params: RigParams, *, rate_hz: float,
                  designs: Sequence[TrialDesign] = ()) -> TrialMetrics | None:
    """``sinusim.controller.assessment.metrics.compute_metrics`` of stored samples; ``None`` without samples.

    ``designs``: each design the trial ran with, in order (``ActiveTrial.designs``): each sample is
    then judged by the bound in force when it was taken, and ``controller`` names them all ("pd, then qmm-du-rt").
    Without it, ``params``' own.
    """
    if not rows:
        return None
    col = dict(zip(SAMPLE_FIELDS, zip(*rows)))
    u_max: float | np.ndarray = params.controller.u_max_n
    controller = params.controller.name
    if designs:
        starts = np.array([d.t_s for d in designs])
        bounds = np.array([d.u_max_n for d in designs])
        u_max = bounds[np.maximum(np.searchsorted(starts, np.asarray(col["t"], dtype=float), side="right") - 1, 0)]
        names = [d.controller for d in designs]
        controller = ", then ".join(n for i, n in enumerate(names) if i == 0 or n != names[i - 1])
    metrics = compute_metrics(
        t=col["t"], position_m=col["position_m"], reference_m=col["reference_m"], force_n=col["force_n"],
        u_n=col["u_n"], u_requested_n=col["u_requested_n"], phase=col["phase"], solve_ms=col["solve_ms"],
        status=col["status"], u_max=u_max, controller=controller, model=params.controller.model, rate_hz=rate_hz,
    )
    trainee = compute_trainee_metrics(t=col["t"], position_m=col["position_m"], force_n=col["force_n"],
                                      phase=col["phase"], surface_position_m=params.tissue.surface_position_mm / 1e3,
                                      task=params.task)
    return TrialMetrics.model_validate(
        {**metrics.to_dict(), "trainee": TraineeMetricsPublic.model_validate(trainee.to_dict())})

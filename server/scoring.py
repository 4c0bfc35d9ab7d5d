"""A trial's metrics from its stored samples: the rig's figures and the trainee's (docs/ASSESSMENT.md)."""

from __future__ import annotations

from sinusim.controller.assessment.metrics import compute_metrics
from sinusim.controller.assessment.trainee import compute_trainee_metrics
from sinusim.controller.params import RigParams
from sinusim.server.schemas import SAMPLE_FIELDS, SampleRow, TraineeMetricsPublic, TrialMetrics


def trial_metrics(rows: list[SampleRow], params: RigParams, *, rate_hz: float) -> TrialMetrics | None:
    """``sinusim.controller.assessment.metrics.compute_metrics`` of stored samples; ``None`` without samples."""
    if not rows:
        return None
    col = dict(zip(SAMPLE_FIELDS, zip(*rows)))
    metrics = compute_metrics(
        t=col["t"], position_m=col["position_m"], reference_m=col["reference_m"], force_n=col["force_n"],
        u_n=col["u_n"], u_requested_n=col["u_requested_n"], phase=col["phase"], solve_ms=col["solve_ms"],
        status=col["status"], u_max=params.controller.u_max_n, controller=params.controller.name,
        model=params.controller.model, rate_hz=rate_hz,
    )
    trainee = compute_trainee_metrics(t=col["t"], position_m=col["position_m"], force_n=col["force_n"],
                                      phase=col["phase"], surface_position_m=params.tissue.surface_position_mm / 1e3,
                                      task=params.task)
    return TrialMetrics.model_validate(
        {**metrics.to_dict(), "trainee": TraineeMetricsPublic.model_validate(trainee.to_dict())})

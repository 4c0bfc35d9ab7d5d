"""Assessment: the metrics of a trial, defined once for simulations, the server and the report."""

from sinusim.controller.assessment.metrics import TrialMetrics, compute_metrics, rmsd_percent

__all__ = ["TrialMetrics", "compute_metrics", "rmsd_percent"]

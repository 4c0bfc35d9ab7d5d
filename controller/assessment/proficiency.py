"""Proficiency: thresholds from experts, pass or fail per metric and per trial, proficiency after K passes.

Pure functions over plain values; the server stores the settings and the
trials and calls these. The rules (docs/ASSESSMENT.md):

- A threshold per metric is derived from the experts' complete trials as
  ``median + k * MAD`` for a metric where lower is better, and
  ``median -/+ k * MAD`` for one that must stay in a band (MAD: the median
  absolute deviation, unscaled), with the margin ``k * MAD`` at least the
  metric's ``min_margin`` and its ``min_relative_margin`` share of the
  median. It needs ``min_expert_trials`` trials; an instructor may instead
  set it by hand.
- A metric passes when its value is within its threshold. A trial passes
  when it is complete (contact and fracture) and every safety metric passes.
- A trainee is proficient after ``k_consecutive`` consecutive passing trials.
  A trial without contact is not an attempt and is skipped; a trial with
  contact but no fracture is an attempt that does not pass.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, model_validator

Direction = Literal["lower", "band"]
Category = Literal["safety", "quality", "efficiency"]
Verdict = Literal["pass", "fail", "incomplete", "not_assessed", "skipped"]


@dataclass(frozen=True)
class MetricSpec:
    """One trainee metric: its key in ``TraineeMetrics``, label, unit, category and how it is judged."""

    key: str
    label: str
    unit: str
    category: Category
    direction: Direction
    min_margin: float
    why: str
    #: ... and at least this share of the expert median (a band metric's floor scales with its size).
    min_relative_margin: float = 0.0


#: Every judged trainee metric, in the order they are shown.
METRICS: tuple[MetricSpec, ...] = (
    MetricSpec("plunge_depth_mm", "Plunge past the fracture", "mm", "safety", "lower", 0.5,
               "How far the tool went into the orbit after the floor broke."),
    MetricSpec("reaction_time_s", "Reaction time to release", "s", "safety", "lower", 0.05,
               "How long the trainee kept pushing after the fracture."),
    MetricSpec("overshoot_n", "Force overshoot after fracture", "N", "safety", "lower", 0.2,
               "How much harder the trainee pushed after the break."),
    MetricSpec("peak_force_n", "Peak force", "N", "quality", "lower", 0.3,
               "The largest force applied to the tissue."),
    MetricSpec("fracture_force_n", "Force at fracture", "N", "quality", "band", 0.3,
               "The force at which the floor broke; depends on the indentation rate."),
    MetricSpec("indentation_rate_mm_s", "Indentation rate", "mm/s", "quality", "band", 0.1,
               "The mean rate of advance while loading the floor.", min_relative_margin=0.1),
    MetricSpec("indentation_rate_cv", "Rate steadiness (CV)", "-", "quality", "lower", 0.05,
               "How much the rate varied while loading (std / mean of 100 ms rates)."),
    MetricSpec("time_in_contact_s", "Time in contact", "s", "efficiency", "lower", 0.5,
               "Time the tool spent below the tissue surface."),
    MetricSpec("time_to_fracture_s", "Contact to fracture", "s", "efficiency", "lower", 0.5,
               "Time from first contact to the fracture."),
)
METRIC_KEYS: tuple[str, ...] = tuple(m.key for m in METRICS)
SPECS: dict[str, MetricSpec] = {m.key: m for m in METRICS}


class Threshold(BaseModel):
    """The pass range of one metric: ``value <= upper`` and, for a band, ``value >= lower``."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    lower: float | None = Field(None, description="Lowest passing value, in the metric's unit; null: none.")
    upper: float | None = Field(None, description="Highest passing value, in the metric's unit; null: none.")

    @model_validator(mode="after")
    def _ordered(self) -> Threshold:
        if self.lower is None and self.upper is None:
            raise ValueError("a threshold needs a lower or an upper bound")
        if self.lower is not None and self.upper is not None and self.lower > self.upper:
            raise ValueError(f"lower ({self.lower}) must not exceed upper ({self.upper})")
        return self

    def passes(self, value: float | None) -> bool:
        """Within the range; a missing or non-finite value fails."""
        if value is None or not math.isfinite(value):
            return False
        return (self.lower is None or value >= self.lower) and (self.upper is None or value <= self.upper)


#: The validation context of rules read back from a store (``ProficiencyRules.model_validate(doc, context=...)``).
STORED_RULES: dict[str, object] = {"stored": True}


class ProficiencyRules(BaseModel):
    """How thresholds are derived and when a trainee is proficient."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    mad_factor: float = Field(2.0, gt=0.0, le=10.0, description="k of the rule median + k MAD [-].")
    min_expert_trials: int = Field(3, ge=1, le=1000, description="Expert trials needed to derive a threshold.")
    k_consecutive: int = Field(3, ge=1, le=100, description="Consecutive passing trials that make a trainee proficient.")
    manual: dict[str, Threshold] = Field(
        default_factory=dict, description="Thresholds set by hand, by metric key; they replace the derived ones.")

    @model_validator(mode="after")
    def _known_metrics(self, info: ValidationInfo) -> ProficiencyRules:
        unknown = sorted(set(self.manual) - set(METRIC_KEYS))
        if unknown:
            raise ValueError(f"unknown metric(s) in manual: {', '.join(unknown)}; known: {', '.join(METRIC_KEYS)}")
        if (info.context or {}).get("stored"):  # saved before these checks: still read, so nothing stored is lost
            return self
        for key, th in self.manual.items():  # every judged metric is >= 0 by its definition
            spec = SPECS[key]
            if th.upper is not None and th.upper < 0:
                raise ValueError(f"{spec.label}: the highest passing value cannot be negative ({th.upper:g} {spec.unit}); "
                                 "no trial could pass")
            if spec.direction == "lower" and th.lower is not None:
                raise ValueError(f"{spec.label}: lower is better, so it has no lowest passing value (got {th.lower:g})")
        return self


@dataclass(frozen=True)
class DerivedThreshold:
    """A metric's threshold and where it came from (``source``: expert, manual or none)."""

    key: str
    threshold: Threshold | None
    source: Literal["expert", "manual", "none"]
    rule: str
    n: int
    median: float
    mad: float


def _finite(values: Sequence[float | None]) -> np.ndarray:
    arr = np.array([v for v in values if v is not None], dtype=float)
    return arr[np.isfinite(arr)]


def median_mad(values: Sequence[float | None]) -> tuple[float, float]:
    """Median and unscaled median absolute deviation of the finite values (NaN, NaN if none)."""
    arr = _finite(values)
    if arr.size == 0:
        return math.nan, math.nan
    med = float(np.median(arr))
    return med, float(np.median(np.abs(arr - med)))


def derive_thresholds(expert_trials: Sequence[Mapping[str, float | None]], rules: ProficiencyRules) -> dict[str, DerivedThreshold]:
    """A threshold per metric from the experts' complete trials (each a mapping metric key -> value)."""
    return thresholds_of_columns({s.key: [trial.get(s.key) for trial in expert_trials] for s in METRICS}, rules)


def thresholds_of_columns(columns: Mapping[str, Sequence[float | None]],
                          rules: ProficiencyRules) -> dict[str, DerivedThreshold]:
    """:func:`derive_thresholds` of the experts' complete trials given as one sequence of values per metric key."""
    out: dict[str, DerivedThreshold] = {}
    for spec in METRICS:
        values = columns.get(spec.key, ())
        n = int(_finite(values).size)
        med, mad = median_mad(values)
        margin = max(rules.mad_factor * mad, spec.min_margin, spec.min_relative_margin * abs(med)) if n else math.nan
        k = f"{rules.mad_factor:g}"
        relative = f", {spec.min_relative_margin:.0%} of the median" if spec.min_relative_margin else ""
        floors = f"{spec.min_margin:g} {spec.unit}{relative}"
        rule = (f"expert median + max({k} MAD, {floors})" if spec.direction == "lower"
                else f"expert median ± max({k} MAD, {floors})")
        manual = rules.manual.get(spec.key)
        if manual is not None:
            out[spec.key] = DerivedThreshold(spec.key, manual, "manual", "set by hand", n, med, mad)
        elif n >= rules.min_expert_trials:
            th = (Threshold(upper=med + margin) if spec.direction == "lower"
                  else Threshold(lower=med - margin, upper=med + margin))
            out[spec.key] = DerivedThreshold(spec.key, th, "expert", rule, n, med, mad)
        else:
            why = f"{n} expert trial(s); {rules.min_expert_trials} needed"
            out[spec.key] = DerivedThreshold(spec.key, None, "none", why, n, med, mad)
    return out


@dataclass(frozen=True)
class TrialVerdict:
    """Pass/fail of each metric (None: no threshold) and of the trial."""

    verdict: Verdict
    metrics: dict[str, bool | None]
    failed_safety: tuple[str, ...]


def judge_trial(status: str, values: Mapping[str, float | None],
                thresholds: Mapping[str, DerivedThreshold]) -> TrialVerdict:
    """The verdict of one trial with trainee ``status`` (complete, no_contact, no_fracture)."""
    per: dict[str, bool | None] = {}
    for spec in METRICS:
        th = thresholds.get(spec.key)
        per[spec.key] = None if th is None or th.threshold is None else th.threshold.passes(values.get(spec.key))
    if status == "no_contact":
        return TrialVerdict("skipped", per, ())
    if status != "complete":
        return TrialVerdict("incomplete", per, ())
    safety = [s.key for s in METRICS if s.category == "safety"]
    if any(per[k] is None for k in safety):
        return TrialVerdict("not_assessed", per, ())
    failed = tuple(k for k in safety if per[k] is False)
    return TrialVerdict("fail" if failed else "pass", per, failed)


def judge_matrix(statuses: Sequence[str] | NDArray[np.str_], values: NDArray[np.float64],
                 thresholds: Mapping[str, DerivedThreshold]) -> list[Verdict]:
    """``judge_trial(...).verdict`` of many trials at once, vectorised over the safety metrics.

    ``values``: one row per trial, one column per ``METRIC_KEYS`` entry, NaN where a value is missing.
    A cohort view re-judges every trial when the thresholds move (10,000 calls of ``judge_trial``
    took 150 ms); the verdict depends on the safety metrics only.
    """
    n = len(statuses)
    if values.shape != (n, len(METRIC_KEYS)):
        raise ValueError(f"values must be {n} x {len(METRIC_KEYS)}, got {values.shape}")
    if n == 0:
        return []
    safety = [s.key for s in METRICS if s.category == "safety"]
    limits = [thresholds[k].threshold if k in thresholds else None for k in safety]
    passed = np.ones(n, dtype=bool)
    with np.errstate(invalid="ignore"):
        for key, th in zip(safety, limits):
            if th is None:
                continue
            v = values[:, METRIC_KEYS.index(key)]
            passed &= np.isfinite(v)
            if th.lower is not None:
                passed &= v >= th.lower
            if th.upper is not None:
                passed &= v <= th.upper
    status = np.asarray(statuses)
    judged = np.where(passed, "pass", "fail") if all(th is not None for th in limits) else "not_assessed"
    out = np.where(status == "no_contact", "skipped", np.where(status != "complete", "incomplete", judged))
    return out.tolist()  # type: ignore[no-any-return]


@dataclass(frozen=True)
class Proficiency:
    """Where a trainee stands: the streak of passing trials now and whether K in a row were reached."""

    attempts: int
    passes: int
    current_streak: int
    best_streak: int
    proficient: bool
    proficient_at: int | None  # the index (in the given order) of the trial that completed the K-th pass in a row


def proficiency(verdicts: Sequence[Verdict], *, k_consecutive: int) -> Proficiency:
    """From a trainee's verdicts, oldest first. ``skipped`` and ``not_assessed`` trials do not count."""
    if k_consecutive < 1:
        raise ValueError(f"k_consecutive must be >= 1, got {k_consecutive}")
    streak = best = attempts = passes = 0
    at: int | None = None
    for i, v in enumerate(verdicts):
        if v in ("skipped", "not_assessed"):
            continue
        attempts += 1
        if v == "pass":
            passes += 1
            streak += 1
            best = max(best, streak)
            if at is None and streak >= k_consecutive:
                at = i
        else:
            streak = 0
    return Proficiency(attempts, passes, streak, best, at is not None, at)


@dataclass(frozen=True)
class MetricSummary:
    """A trainee's course on one metric: the last and best value and the trend per trial."""

    key: str
    n: int
    last: float | None
    best: float | None
    trend_per_trial: float | None
    improving: bool | None


def _slope(y: NDArray[np.float64]) -> float:
    """The least-squares slope of ``y`` over 0, 1, 2, ... (closed form: a cohort view takes 900 of these)."""
    x = np.arange(y.size, dtype=float) - (y.size - 1) / 2
    return float(x @ (y - y.mean()) / (x @ x))


def summarize_metric(key: str, values: Sequence[float | None], threshold: Threshold | None = None,
                     *, trend_window: int = 5) -> MetricSummary:
    """Last, best and the least-squares slope over the last ``trend_window`` values (oldest first).

    Best is the lowest value for a lower-is-better metric, the one nearest
    the middle of the threshold band for a band metric (nearest the median
    of the values without a threshold). ``improving`` says whether the trend
    points the better way; it is None when it cannot be told (fewer than 2
    values) or when the fitted change over the window is smaller than the
    difference the thresholds count as meaningful (the metric's
    ``min_margin``, or its ``min_relative_margin`` share of the last value):
    0.01 N more peak force over five trials is steady, not worse.
    """
    spec = SPECS[key]
    arr = _finite(values)
    if arr.size == 0:
        return MetricSummary(key, 0, None, None, None, None)
    last = float(arr[-1])
    if spec.direction == "lower":
        best = float(arr.min())
    else:
        if threshold is not None and threshold.lower is not None and threshold.upper is not None:
            centre = (threshold.lower + threshold.upper) / 2
        else:
            centre = float(np.median(arr))
        best = float(arr[np.argmin(np.abs(arr - centre))])
    tail = arr[-trend_window:]
    if tail.size < 2:
        return MetricSummary(key, int(arr.size), last, best, None, None)
    slope = _slope(tail)
    meaningful = max(spec.min_margin, spec.min_relative_margin * abs(last))
    if spec.direction == "lower":
        toward = slope
    else:
        centre = ((threshold.lower + threshold.upper) / 2 if threshold is not None and threshold.lower is not None
                  and threshold.upper is not None else float(np.median(arr)))
        toward = _slope(np.abs(tail - centre))  # the distance to the middle of the band
    improving = None if abs(toward) * (tail.size - 1) < meaningful else toward < 0
    return MetricSummary(key, int(arr.size), last, best, slope, improving)

"""Thresholds from experts, verdicts, proficiency after K passes and the learning-curve summaries."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError

from sinusim.controller.assessment.proficiency import (
    METRIC_KEYS,
    STORED_RULES,
    ProficiencyRules,
    Threshold,
    derive_thresholds,
    judge_matrix,
    judge_trial,
    median_mad,
    proficiency,
    summarize_metric,
)


def experts(**columns: list[float]) -> list[dict[str, float]]:
    n = len(next(iter(columns.values())))
    return [{k: v[i] for k, v in columns.items()} for i in range(n)]


def test_median_mad():
    assert median_mad([1.0, 2.0, 3.0, 4.0, 100.0]) == (3.0, 1.0)
    assert median_mad([None, math.nan, 2.0]) == (2.0, 0.0)
    assert all(math.isnan(v) for v in median_mad([]))


def test_expert_median_plus_two_mad_and_the_band_rule():
    th = derive_thresholds(experts(plunge_depth_mm=[1, 2, 3, 4, 5], indentation_rate_mm_s=[1, 2, 3, 2, 2]),
                           ProficiencyRules())
    plunge = th["plunge_depth_mm"]
    assert plunge.source == "expert" and plunge.n == 5
    assert plunge.threshold == Threshold(upper=3.0 + 2 * 1.0)
    assert "median + max(2 MAD" in plunge.rule
    rate = th["indentation_rate_mm_s"]  # median 2, MAD 0 -> the floor on the margin, 10 % of the median over 0.1 mm/s
    assert rate.threshold == Threshold(lower=1.8, upper=2.2)
    assert "10% of the median" in rate.rule
    assert th["reaction_time_s"].source == "none" and th["reaction_time_s"].threshold is None


def test_a_band_scales_with_the_experts_median_so_that_identical_experts_leave_a_reachable_band():
    """Experts scripted to one rate (MAD 0) at 27 mm/s: the band is +-2.7 mm/s, not the 0.1 mm/s floor (0.4 %), which
    no trainee's hand holds; a spread-out expert set still sets its own band by 2 MAD."""
    same = derive_thresholds(experts(indentation_rate_mm_s=[27.0, 27.0, 27.0]), ProficiencyRules())
    th = same["indentation_rate_mm_s"].threshold
    assert th is not None and th.lower == pytest.approx(24.3) and th.upper == pytest.approx(29.7)
    spread = derive_thresholds(experts(indentation_rate_mm_s=[20.0, 27.0, 34.0]), ProficiencyRules())
    th = spread["indentation_rate_mm_s"].threshold
    assert th is not None and th.lower == pytest.approx(13.0) and th.upper == pytest.approx(41.0)


def test_too_few_expert_trials_and_manual_overrides():
    rules = ProficiencyRules(min_expert_trials=4, manual={"reaction_time_s": Threshold(upper=0.3)})
    th = derive_thresholds(experts(plunge_depth_mm=[1, 2, 3], reaction_time_s=[0.1, 0.1, 0.1]), rules)
    assert th["plunge_depth_mm"].threshold is None and "3 expert trial(s); 4 needed" in th["plunge_depth_mm"].rule
    assert th["reaction_time_s"].source == "manual" and th["reaction_time_s"].threshold == Threshold(upper=0.3)
    with pytest.raises(ValidationError, match="unknown metric"):
        ProficiencyRules(manual={"nonsense": Threshold(upper=1.0)})
    with pytest.raises(ValidationError, match="must not exceed"):
        Threshold(lower=2.0, upper=1.0)
    with pytest.raises(ValidationError, match="lower or an upper"):
        Threshold()


def _all_thresholds():
    rules = ProficiencyRules(manual={
        "plunge_depth_mm": Threshold(upper=5.0), "reaction_time_s": Threshold(upper=0.3),
        "overshoot_n": Threshold(upper=1.0), "peak_force_n": Threshold(upper=7.0)})
    return derive_thresholds([], rules)


def test_a_trial_passes_when_every_safety_metric_passes():
    th = _all_thresholds()
    good = {"plunge_depth_mm": 2.0, "reaction_time_s": 0.2, "overshoot_n": 0.5, "peak_force_n": 8.0}
    v = judge_trial("complete", good, th)
    assert v.verdict == "pass" and v.metrics["peak_force_n"] is False  # a quality fail does not fail the trial
    assert v.metrics["time_in_contact_s"] is None  # no threshold: not judged
    bad = judge_trial("complete", {**good, "plunge_depth_mm": 12.0}, th)
    assert bad.verdict == "fail" and bad.failed_safety == ("plunge_depth_mm",)
    never_released = judge_trial("complete", {**good, "reaction_time_s": None}, th)
    assert never_released.verdict == "fail" and never_released.failed_safety == ("reaction_time_s",)
    assert judge_trial("no_fracture", good, th).verdict == "incomplete"
    assert judge_trial("no_contact", good, th).verdict == "skipped"
    assert judge_trial("complete", good, derive_thresholds([], ProficiencyRules())).verdict == "not_assessed"


def test_proficient_after_k_consecutive_passes():
    seq = ["pass", "fail", "pass", "skipped", "pass", "not_assessed", "pass", "incomplete", "pass"]
    p = proficiency(seq, k_consecutive=3)
    assert p.proficient and p.proficient_at == 6
    assert p.attempts == 7 and p.passes == 5 and p.current_streak == 1 and p.best_streak == 3
    assert not proficiency(seq, k_consecutive=4).proficient
    assert proficiency([], k_consecutive=1) == proficiency(["skipped"], k_consecutive=1)
    with pytest.raises(ValueError, match="k_consecutive"):
        proficiency(seq, k_consecutive=0)


def test_learning_curve_summary_last_best_trend():
    s = summarize_metric("plunge_depth_mm", [20.0, 5.0, 4.0, 3.0, 2.0, 1.0, None])
    assert (s.n, s.last, s.best) == (6, 1.0, 1.0)
    assert s.trend_per_trial == pytest.approx(-1.0) and s.improving is True  # the slope of the last 5 values
    s = summarize_metric("plunge_depth_mm", [1.0, 2.0, 3.0], trend_window=5)
    assert s.trend_per_trial == pytest.approx(1.0) and s.improving is False
    band = summarize_metric("indentation_rate_mm_s", [4.0, 3.0, 2.5, 1.9], Threshold(lower=1.0, upper=3.0))
    assert band.best == 1.9 and band.improving is True  # the distance to the band's middle (2) shrinks
    empty = summarize_metric("reaction_time_s", [None, math.nan])
    assert empty.n == 0 and empty.last is None and empty.improving is None
    assert summarize_metric("reaction_time_s", [0.3]).trend_per_trial is None


def test_a_change_below_the_meaningful_difference_is_steady_not_a_trend():
    creep = summarize_metric("peak_force_n", [7.00, 7.01, 7.02, 7.03])  # +0.03 N over 4 trials; min_margin 0.3 N
    assert creep.trend_per_trial == pytest.approx(0.01) and creep.improving is None
    assert summarize_metric("peak_force_n", [7.0, 7.2, 7.4]).improving is False  # +0.4 N
    rate = summarize_metric("indentation_rate_mm_s", [27.3, 27.5, 27.4, 27.6], Threshold(lower=20.0, upper=30.0))
    assert rate.improving is None  # 0.2 mm/s against 10 % of 27.6 mm/s


def test_every_metric_has_a_documented_definition():
    doc = (Path(__file__).resolve().parents[2] / "docs" / "ASSESSMENT.md").read_text(encoding="utf-8")
    for key in METRIC_KEYS:
        assert f"`{key}`" in doc, key


@pytest.mark.parametrize("manual", [{}, {"plunge_depth_mm": Threshold(upper=3.0), "fracture_force_n": Threshold(lower=0.01, upper=0.2)}])
def test_judge_matrix_equals_judge_trial_on_every_kind_of_trial(manual: dict[str, Threshold]) -> None:
    import random

    rng = random.Random(7)
    keys = list(METRIC_KEYS)
    rows = [{k: rng.choice([None, math.nan, rng.uniform(0, 2), rng.uniform(0, 60)]) for k in keys} for _ in range(400)]
    statuses = [rng.choice(["complete", "complete", "no_contact", "no_fracture"]) for _ in rows]
    for source in (experts(**{k: [rng.uniform(0, 2) for _ in range(6)] for k in keys}), []):
        th = derive_thresholds(source, ProficiencyRules(manual=manual))
        expected = [judge_trial(st, row, th).verdict for st, row in zip(statuses, rows)]
        matrix = np.array([[math.nan if row[k] is None else row[k] for k in keys] for row in rows])
        assert judge_matrix(statuses, matrix, th) == expected
        assert len(set(expected)) >= 3  # the cases are mixed, not one verdict for all
    assert judge_matrix([], np.empty((0, len(keys))), th) == []
    with pytest.raises(ValueError, match="values must be"):
        judge_matrix(["complete"], np.empty((1, 2)), th)


@pytest.mark.parametrize(("manual", "message"), [
    ({"plunge_depth_mm": {"upper": -5.0}}, "cannot be negative"),
    ({"reaction_time_s": {"lower": 0.1, "upper": 0.5}}, "no lowest passing value"),
])
def test_manual_thresholds_no_trial_could_meet_are_refused(manual: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        ProficiencyRules(manual=manual)
    band = ProficiencyRules(manual={"indentation_rate_mm_s": {"lower": 1.0, "upper": 5.0}, "plunge_depth_mm": {"upper": 0.0}})
    assert band.manual["plunge_depth_mm"].upper == 0.0
    saved_before = {"manual": {"plunge_depth_mm": {"upper": -5.0}}}  # what a store may hold from before the check
    assert ProficiencyRules.model_validate(saved_before, context=STORED_RULES).manual["plunge_depth_mm"].upper == -5.0

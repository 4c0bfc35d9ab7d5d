"""Proficiency on the server: experts, rules, thresholds, verdicts, learning curves and the cohort.

The rules live in :mod:`sinusim.controller.assessment.proficiency`; this
module feeds them the stored trials (their ``metrics.trainee``) and the
stored settings (which subjects are experts, the rules), so every station of
one store judges alike. Verdicts are evaluated against the thresholds in
force when asked, never stored, so marking an expert re-judges old trials.
"""

from __future__ import annotations

import csv
import io
import math
from typing import Protocol

from sinusim.controller.assessment.proficiency import (
    METRICS,
    SPECS,
    DerivedThreshold,
    ProficiencyRules,
    derive_thresholds,
    judge_trial,
    proficiency,
    summarize_metric,
)
from sinusim.server.schemas import (
    CohortPublic,
    CohortRowPublic,
    CurvePublic,
    ExpertPublic,
    MetricSummaryPublic,
    MetricVerdictPublic,
    ProficiencyPublic,
    SubjectCreate,
    SubjectPublic,
    ThresholdPublic,
    ThresholdsPublic,
    TrialAssessmentPublic,
    TrialPublic,
)
from sinusim.server.storage import DuplicateError, Store, TrialSummary

class AssessmentSettings(Protocol):
    """Where the experts and the rules are kept (the store, shared by every station)."""

    def proficiency_rules(self) -> ProficiencyRules: ...

    def set_proficiency_rules(self, rules: ProficiencyRules) -> ProficiencyRules: ...

    def expert_subject_ids(self) -> set[int]: ...

    def set_expert(self, subject_id: int, expert: bool) -> None: ...


def ensure_subject(store: Store, name: str) -> SubjectPublic | None:
    """The subject called ``name``, created if it does not exist yet (None for an empty name)."""
    name = name.strip()
    if not name:
        return None
    for subject in store.list_subjects():
        if subject.name == name:
            return subject
    try:
        return store.create_subject(SubjectCreate(name=name))
    except DuplicateError:  # created meanwhile by another request or station
        return next(s for s in store.list_subjects() if s.name == name)


def completed_trials(store: Store, *, subject: str | None = None) -> list[TrialSummary]:
    """The completed trials (of every station) with trainee metrics, oldest first."""
    items, _ = store.trial_summaries(subject=subject, state="completed")
    return [t for t in items if t.metrics is not None and t.metrics.trainee is not None]


def _values(trial: TrialSummary) -> dict[str, float | None]:
    trainee = trial.metrics.trainee if trial.metrics is not None else None
    return {m.key: getattr(trainee, m.key) for m in METRICS} if trainee is not None else {}


def _none_if_nan(value: float) -> float | None:
    return value if math.isfinite(value) else None


def threshold_public(d: DerivedThreshold) -> ThresholdPublic:
    spec = SPECS[d.key]
    th = d.threshold
    return ThresholdPublic(
        key=spec.key, label=spec.label, unit=spec.unit, category=spec.category, direction=spec.direction,
        why=spec.why, lower=th.lower if th else None, upper=th.upper if th else None, source=d.source,
        rule=d.rule, n=d.n, median=_none_if_nan(d.median), mad=_none_if_nan(d.mad),
    )


class Assessor:
    """Judges trials and trainees from the store; one per app, safe from any thread."""

    def __init__(self, store: Store, settings: AssessmentSettings) -> None:
        self.store = store
        self.settings = settings

    def experts(self) -> list[ExpertPublic]:
        ids = self.settings.expert_subject_ids()
        return [ExpertPublic(subject_id=s.id, name=s.name) for s in self.store.list_subjects() if s.id in ids]

    def set_expert(self, subject_id: int, expert: bool) -> list[ExpertPublic]:
        self.store.get_subject(subject_id)  # NotFoundError for an unknown subject
        self.settings.set_expert(subject_id, expert)
        return self.experts()

    def thresholds(self) -> tuple[ProficiencyRules, list[ExpertPublic], dict[str, DerivedThreshold]]:
        rules = self.settings.proficiency_rules()
        experts = self.experts()
        names = {e.name for e in experts}
        values = [_values(t) for t in completed_trials(self.store) if t.subject in names
                  and t.metrics.trainee.status == "complete"]  # type: ignore[union-attr]
        return rules, experts, derive_thresholds(values, rules)

    def thresholds_public(self) -> ThresholdsPublic:
        rules, experts, th = self.thresholds()
        return ThresholdsPublic(rules=rules, experts=experts, items=[threshold_public(th[m.key]) for m in METRICS])

    @staticmethod
    def judge(trial: TrialSummary | TrialPublic, th: dict[str, DerivedThreshold]) -> TrialAssessmentPublic:
        trainee = trial.metrics.trainee if trial.metrics is not None else None
        if trainee is None:
            raise ValueError(f"trial {trial.id} has no trainee metrics (it never ran, or ran before this version)")
        values = _values(trial)
        v = judge_trial(trainee.status, values, th)
        return TrialAssessmentPublic(
            trial_id=trial.id, subject=trial.subject, created_at=trial.created_at, status=trainee.status,
            verdict=v.verdict, failed_safety=list(v.failed_safety),
            metrics=[MetricVerdictPublic(key=k, value=values.get(k), passed=v.metrics[k]) for k in values],
            rmsd_percent=trial.metrics.rmsd_percent if trial.metrics is not None else None,
        )

    def trial(self, trial_id: int) -> TrialAssessmentPublic:
        return self.judge(self.store.get_trial(trial_id), self.thresholds()[2])

    def _proficiency(self, judged: list[TrialAssessmentPublic], rules: ProficiencyRules) -> ProficiencyPublic:
        p = proficiency([j.verdict for j in judged], k_consecutive=rules.k_consecutive)
        return ProficiencyPublic(
            k_consecutive=rules.k_consecutive, attempts=p.attempts, passes=p.passes,
            current_streak=p.current_streak, best_streak=p.best_streak, proficient=p.proficient,
            proficient_at_trial=judged[p.proficient_at].trial_id if p.proficient_at is not None else None,
        )

    def curve(self, subject_id: int) -> CurvePublic:
        subject = self.store.get_subject(subject_id)
        rules, _, th = self.thresholds()
        judged = [self.judge(t, th) for t in completed_trials(self.store, subject=subject.name)]
        return CurvePublic(
            subject_id=subject.id, name=subject.name, expert=subject.id in self.settings.expert_subject_ids(),
            proficiency=self._proficiency(judged, rules), thresholds=[threshold_public(th[m.key]) for m in METRICS],
            trials=judged,
        )

    def cohort(self) -> CohortPublic:
        rules, _, th = self.thresholds()
        experts = self.settings.expert_subject_ids()
        by_subject: dict[str, list[TrialSummary]] = {}
        for trial in completed_trials(self.store):
            by_subject.setdefault(trial.subject, []).append(trial)
        rows = []
        for subject in self.store.list_subjects():
            trials = by_subject.get(subject.name, [])
            judged = [self.judge(t, th) for t in trials]
            scored = [t for t, j in zip(trials, judged) if j.status == "complete"]
            summaries = {}
            for spec in METRICS:
                s = summarize_metric(spec.key, [_values(t)[spec.key] for t in scored], th[spec.key].threshold)
                summaries[spec.key] = MetricSummaryPublic(n=s.n, last=s.last, best=s.best,
                                                          trend_per_trial=s.trend_per_trial, improving=s.improving)
            rows.append(CohortRowPublic(
                subject_id=subject.id, name=subject.name, expert=subject.id in experts, trials=len(trials),
                last_trial_at=trials[-1].created_at if trials else None,
                proficiency=self._proficiency(judged, rules), metrics=summaries,
            ))
        return CohortPublic(metrics=[threshold_public(th[m.key]) for m in METRICS], items=rows)


def cohort_csv(cohort: CohortPublic) -> str:
    """The cohort table as CSV: one row per subject, last/best/trend per metric (units in the header)."""
    out = io.StringIO()
    w = csv.writer(out, lineterminator="\n")
    head = ["subject", "expert", "trials", "passes", "attempts", "current_streak", "proficient", "proficient_at_trial"]
    for m in cohort.metrics:
        unit = f" [{m.unit}]" if m.unit != "-" else ""
        head += [f"{m.key} last{unit}", f"{m.key} best{unit}", f"{m.key} trend{unit}/trial"]
    w.writerow(head)
    for row in cohort.items:
        p = row.proficiency
        line: list[object] = [row.name, row.expert, row.trials, p.passes, p.attempts, p.current_streak,
                              p.proficient, p.proficient_at_trial if p.proficient_at_trial is not None else ""]
        for m in cohort.metrics:
            s = row.metrics[m.key]
            line += [_cell(s.last), _cell(s.best), _cell(s.trend_per_trial)]
        w.writerow(line)
    return out.getvalue()


def _cell(value: float | None) -> str:
    return "" if value is None else f"{value:.4g}"

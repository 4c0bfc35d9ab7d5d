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
import threading
from collections.abc import Collection
from dataclasses import dataclass
from typing import Protocol

from sinusim.controller.assessment.proficiency import (
    METRICS,
    SPECS,
    DerivedThreshold,
    ProficiencyRules,
    derive_thresholds,
    judge_trial,
    judge_verdicts,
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


def _values(trial: TrialSummary) -> dict[str, float | None]:
    trainee = trial.metrics.trainee if trial.metrics is not None else None
    return {m.key: getattr(trainee, m.key) for m in METRICS} if trainee is not None else {}


@dataclass(frozen=True)
class Scored:
    """A completed trial with trainee metrics: its summary, trainee status and metric values."""

    trial: TrialSummary
    status: str
    values: dict[str, float | None]


class CompletedTrials:
    """The completed trials (of every station) with trainee metrics, oldest first, each read from the store once.

    A trial's metrics are written once, when it ends, and parsing 10,000 of them costs seconds, which a
    score card after every trial cannot wait for. So each call reads only the ids of the completed trials
    (from an index) and reads and validates only the new ones; a call for all subjects also forgets the
    deleted ones. A trial id is never reused (SQLite AUTOINCREMENT, PostgreSQL sequences), so an id
    identifies its metrics for good. Safe from any thread.
    """

    def __init__(self, store: Store) -> None:
        self._store = store
        self._lock = threading.Lock()
        self._seen: dict[int, Scored | None] = {}  # None: no trainee metrics, or unreadable

    def __call__(self, *, subjects: Collection[str] | None = None) -> list[Scored]:
        """Oldest first; ``subjects``: only theirs (and only their trials are read)."""
        with self._lock:
            ids = [i for i, subject in self._store.trial_ids(state="completed")
                   if subjects is None or subject in subjects]
            fresh = [i for i in ids if i not in self._seen]
            if fresh:
                items, unreadable = self._store.trial_summaries(state="completed", ids=fresh)
                for t in items:
                    trainee = t.metrics.trainee if t.metrics is not None else None
                    self._seen[t.id] = Scored(t, trainee.status, _values(t)) if trainee is not None else None
                for i in unreadable:  # reported once by the store, then left out
                    self._seen[i] = None
            if subjects is None:
                for gone in self._seen.keys() - set(ids):
                    del self._seen[gone]
            return [scored for i in ids if (scored := self._seen.get(i)) is not None]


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
        self.completed = CompletedTrials(store)
        self._rows_lock = threading.Lock()
        self._rows: dict[str, tuple[object, CohortRowPublic]] = {}  # the cohort's rows and what they were built from

    def experts(self) -> list[ExpertPublic]:
        ids = self.settings.expert_subject_ids()
        return [ExpertPublic(subject_id=s.id, name=s.name) for s in self.store.list_subjects() if s.id in ids]

    def set_expert(self, subject_id: int, expert: bool) -> list[ExpertPublic]:
        self.store.get_subject(subject_id)  # NotFoundError for an unknown subject
        self.settings.set_expert(subject_id, expert)
        return self.experts()

    def thresholds(self, completed: list[Scored] | None = None,
                   ) -> tuple[ProficiencyRules, list[ExpertPublic], dict[str, DerivedThreshold]]:
        """The rules, the experts and the thresholds derived from their trials (``completed``: already read)."""
        rules = self.settings.proficiency_rules()
        experts = self.experts()
        names = {e.name for e in experts}
        scored = self.completed(subjects=names) if completed is None else [t for t in completed if t.trial.subject in names]
        values = [t.values for t in scored if t.status == "complete"]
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

    @staticmethod
    def _proficiency(verdicts: list[str], trial_ids: list[int], rules: ProficiencyRules) -> ProficiencyPublic:
        p = proficiency(verdicts, k_consecutive=rules.k_consecutive)  # type: ignore[arg-type]
        return ProficiencyPublic(
            k_consecutive=rules.k_consecutive, attempts=p.attempts, passes=p.passes,
            current_streak=p.current_streak, best_streak=p.best_streak, proficient=p.proficient,
            proficient_at_trial=trial_ids[p.proficient_at] if p.proficient_at is not None else None,
        )

    def curve(self, subject_id: int) -> CurvePublic:
        subject = self.store.get_subject(subject_id)
        rules, _, th = self.thresholds()
        judged = [self.judge(t.trial, th) for t in self.completed(subjects={subject.name})]
        return CurvePublic(
            subject_id=subject.id, name=subject.name, expert=subject.id in self.settings.expert_subject_ids(),
            proficiency=self._proficiency([j.verdict for j in judged], [j.trial_id for j in judged], rules),
            thresholds=[threshold_public(th[m.key]) for m in METRICS],
            trials=judged,
        )

    def cohort(self) -> CohortPublic:
        """Every trainee's row; a row is rebuilt only when its trials, its expert mark or the thresholds changed."""
        completed = self.completed()
        rules, _, th = self.thresholds(completed)
        th_key = (rules.k_consecutive, tuple((k, d.threshold) for k, d in th.items()))
        experts = self.settings.expert_subject_ids()
        by_subject: dict[str, list[Scored]] = {}
        for scored in completed:
            by_subject.setdefault(scored.trial.subject, []).append(scored)
        rows = []
        with self._rows_lock:
            memo, self._rows = self._rows, {}
            for subject in self.store.list_subjects():
                trials = by_subject.get(subject.name, [])
                key = (subject.id, subject.id in experts, tuple(t.trial.id for t in trials), th_key)
                row = memo[subject.name][1] if subject.name in memo and memo[subject.name][0] == key else None
                if row is None:
                    row = self._cohort_row(subject, trials, expert=subject.id in experts, th=th, rules=rules)
                self._rows[subject.name] = (key, row)
                rows.append(row)
        return CohortPublic(metrics=[threshold_public(th[m.key]) for m in METRICS], items=rows)

    def _cohort_row(self, subject: SubjectPublic, trials: list[Scored], *, expert: bool,
                    th: dict[str, DerivedThreshold], rules: ProficiencyRules) -> CohortRowPublic:
        verdicts = judge_verdicts([t.status for t in trials], [t.values for t in trials], th)
        complete = [t.values for t in trials if t.status == "complete"]
        summaries = {}
        for spec in METRICS:
            s = summarize_metric(spec.key, [v[spec.key] for v in complete], th[spec.key].threshold)
            summaries[spec.key] = MetricSummaryPublic(n=s.n, last=s.last, best=s.best,
                                                      trend_per_trial=s.trend_per_trial, improving=s.improving)
        return CohortRowPublic(
            subject_id=subject.id, name=subject.name, expert=expert, trials=len(trials),
            last_trial_at=trials[-1].trial.created_at if trials else None,
            proficiency=self._proficiency(verdicts, [t.trial.id for t in trials], rules), metrics=summaries,
        )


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

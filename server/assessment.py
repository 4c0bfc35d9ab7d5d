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
import logging
import math
import threading
from collections.abc import Mapping
from dataclasses import dataclass
from datetime import datetime
from typing import Protocol

from sinusim.controller.assessment.proficiency import (
    METRIC_KEYS,
    METRICS,
    SPECS,
    DerivedThreshold,
    ProficiencyRules,
    Threshold,
    judge_matrix,
    judge_trial,
    proficiency,
    summarize_metric,
    thresholds_of_columns,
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
    same_person,
)
from sinusim.server.scores import NO_TRIALS, SubjectTrials, TrialScores
from sinusim.server.storage import DuplicateError, StorageError, Store

log = logging.getLogger("sinusim.server.assessment")


class AssessmentSettings(Protocol):
    """Where the experts and the rules are kept (the store, shared by every station)."""

    def proficiency_rules(self) -> ProficiencyRules: ...

    def set_proficiency_rules(self, rules: ProficiencyRules) -> ProficiencyRules: ...

    def expert_subject_ids(self) -> set[int]: ...

    def set_expert(self, subject_id: int, expert: bool) -> None: ...


def ensure_subject(store: Store, name: str) -> SubjectPublic | None:
    """The subject called ``name`` (ignoring letter case: "alice" is "Alice"), created if none is (None for "").

    ``name`` is normalised already (``TrialCreate``); the trial should carry the returned subject's name.
    """
    if not name:
        return None
    for subject in store.list_subjects():
        if same_person(subject.name, name):
            return subject
    try:
        return store.create_subject(SubjectCreate(name=name))
    except DuplicateError:  # created meanwhile by another request or station
        return next(s for s in store.list_subjects() if same_person(s.name, name))


def _values(trial: TrialPublic) -> dict[str, float | None]:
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


def _assessment(trial_id: int, subject: str, created_at: datetime, status: str, values: dict[str, float | None],
                rmsd_percent: float | None, th: dict[str, DerivedThreshold]) -> TrialAssessmentPublic:
    v = judge_trial(status, values, th)
    return TrialAssessmentPublic(
        trial_id=trial_id, subject=subject, created_at=created_at, status=status,
        verdict=v.verdict, failed_safety=list(v.failed_safety),
        metrics=[MetricVerdictPublic(key=k, value=values.get(k), passed=v.metrics[k]) for k in values],
        rmsd_percent=rmsd_percent,
    )


_SAFETY = tuple(m.key for m in METRICS if m.category == "safety")


@dataclass(frozen=True)
class _View:
    """What one request judges against: the rules, the subjects, the experts, their trials and the thresholds."""

    rules: ProficiencyRules
    subjects: list[SubjectPublic]
    expert_ids: set[int]
    trials: Mapping[str, SubjectTrials]
    thresholds: dict[str, DerivedThreshold]

    def experts(self) -> list[ExpertPublic]:
        return [ExpertPublic(subject_id=s.id, name=s.name) for s in self.subjects if s.id in self.expert_ids]


class Assessor:
    """Judges trials and trainees from the store; one per app, safe from any thread.

    The trials come from :class:`TrialScores` (read once per server, then only what changed); the
    thresholds are derived again only when the experts' trials or the rules changed, and a cohort
    row is rebuilt only when its trials, its expert mark or the thresholds changed.
    """

    def __init__(self, store: Store, settings: AssessmentSettings) -> None:
        self.store = store
        self.settings = settings
        self.scores = TrialScores(store)
        self._lock = threading.Lock()
        self._thresholds: tuple[object, dict[str, DerivedThreshold]] | None = None  # and what they were derived from
        self._rows: dict[str, tuple[object, CohortRowPublic]] = {}  # the cohort's rows and what they were built from

    def warm_up(self) -> threading.Thread:
        """Read every trial's scores and build the cohort in the background (at a server's start: 10,000 trials
        take 100-200 ms), so the first view finds them ready; a view asked meanwhile waits for that work."""

        def run() -> None:
            try:
                self.cohort()
            except StorageError as exc:  # the store logged the incident; the first view will try again
                log.warning("assessment warm-up skipped: %s", exc)

        thread = threading.Thread(target=run, name="assessment-warm-up", daemon=True)
        thread.start()
        return thread

    def experts(self) -> list[ExpertPublic]:
        ids = self.settings.expert_subject_ids()
        return [ExpertPublic(subject_id=s.id, name=s.name) for s in self.store.list_subjects() if s.id in ids]

    def set_expert(self, subject_id: int, expert: bool) -> list[ExpertPublic]:
        self.store.get_subject(subject_id)  # NotFoundError for an unknown subject
        self.settings.set_expert(subject_id, expert)
        return self.experts()

    def _view(self) -> _View:
        rules = self.settings.proficiency_rules()
        subjects = self.store.list_subjects()
        expert_ids = self.settings.expert_subject_ids()
        trials = self.scores()
        experts = [trials[s.name] for s in subjects if s.id in expert_ids and s.name in trials]
        key = (rules, [t.version for t in experts])
        with self._lock:
            if self._thresholds is None or self._thresholds[0] != key:
                columns = {k: [v for t in experts for v in t.complete[k]] for k in METRIC_KEYS}
                self._thresholds = (key, thresholds_of_columns(columns, rules))
            th = self._thresholds[1]
        return _View(rules, subjects, expert_ids, trials, th)

    def thresholds_public(self) -> ThresholdsPublic:
        view = self._view()
        return ThresholdsPublic(rules=view.rules, experts=view.experts(),
                                items=[threshold_public(view.thresholds[m.key]) for m in METRICS])

    @staticmethod
    def judge(trial: TrialPublic, th: dict[str, DerivedThreshold]) -> TrialAssessmentPublic:
        trainee = trial.metrics.trainee if trial.metrics is not None else None
        if trainee is None:
            raise ValueError(f"trial {trial.id} has no trainee metrics (it never ran, or ran before this version)")
        return _assessment(trial.id, trial.subject, trial.created_at, trainee.status, _values(trial),
                           trial.metrics.rmsd_percent if trial.metrics is not None else None, th)

    def trial(self, trial_id: int) -> TrialAssessmentPublic:
        return self.judge(self.store.get_trial(trial_id), self._view().thresholds)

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
        view = self._view()
        th = view.thresholds
        judged = [_assessment(r.trial_id, r.subject, r.created_at, r.status, dict(zip(METRIC_KEYS, r.values)),
                              r.rmsd_percent, th) for r in view.trials.get(subject.name, NO_TRIALS).rows]
        return CurvePublic(
            subject_id=subject.id, name=subject.name, expert=subject.id in view.expert_ids,
            proficiency=self._proficiency([j.verdict for j in judged], [j.trial_id for j in judged], view.rules),
            thresholds=[threshold_public(th[m.key]) for m in METRICS],
            trials=judged,
        )

    def cohort(self) -> CohortPublic:
        """Every trainee's row; a row is rebuilt only when its trials, its expert mark or the thresholds changed."""
        view = self._view()
        th_key = (view.rules.k_consecutive, tuple((k, d.threshold) for k, d in view.thresholds.items()))
        rows = []
        with self._lock:
            memo, self._rows = self._rows, {}
            for subject in view.subjects:
                trials = view.trials.get(subject.name, NO_TRIALS)
                expert = subject.id in view.expert_ids
                key = (subject.id, expert, trials.version, th_key)
                row = memo[subject.name][1] if subject.name in memo and memo[subject.name][0] == key else None
                if row is None:
                    row = self._cohort_row(subject, trials, expert=expert, th=view.thresholds, rules=view.rules)
                self._rows[subject.name] = (key, row)
                rows.append(row)
        return CohortPublic(metrics=[threshold_public(view.thresholds[m.key]) for m in METRICS], items=rows)

    def _cohort_row(self, subject: SubjectPublic, trials: SubjectTrials, *, expert: bool,
                    th: dict[str, DerivedThreshold], rules: ProficiencyRules) -> CohortRowPublic:
        # The verdicts depend on the safety thresholds only, a lower-is-better summary on no threshold at all:
        # after an expert's trial moved the thresholds, most of a row is still remembered on its trials.
        verdicts = trials.derived("verdicts", tuple(th[k].threshold for k in _SAFETY),
                                  lambda: judge_matrix(trials.statuses, trials.values, th))
        standing = trials.derived("proficiency", (rules.k_consecutive, verdicts),  # moved thresholds, same verdicts
                                  lambda: self._proficiency(verdicts, trials.trial_ids, rules))
        summaries = {}
        for spec in METRICS:
            threshold = th[spec.key].threshold if spec.direction == "band" else None
            summaries[spec.key] = trials.derived(spec.key, threshold,
                                                 lambda: _summary(spec.key, trials.complete[spec.key], threshold))
        return CohortRowPublic(
            subject_id=subject.id, name=subject.name, expert=expert, trials=len(trials.rows),
            last_trial_at=trials.rows[-1].created_at if trials.rows else None, proficiency=standing,
            metrics=summaries,
        )


def _summary(key: str, values: list[float | None], threshold: Threshold | None) -> MetricSummaryPublic:
    s = summarize_metric(key, values, threshold)
    return MetricSummaryPublic(n=s.n, last=s.last, best=s.best, trend_per_trial=s.trend_per_trial,
                               improving=s.improving)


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
        line: list[object] = [_text_cell(row.name), row.expert, row.trials, p.passes, p.attempts, p.current_streak,
                              p.proficient, p.proficient_at_trial if p.proficient_at_trial is not None else ""]
        for m in cohort.metrics:
            s = row.metrics[m.key]
            line += [_cell(s.last), _cell(s.best), _cell(s.trend_per_trial)]
        w.writerow(line)
    return out.getvalue()


def _text_cell(text: str) -> str:
    """A name as a spreadsheet shows it, never as a formula: a leading = + - @ (or tab, CR) is quoted with '."""
    return f"'{text}" if text[:1] in ("=", "+", "-", "@", "\t", "\r") else text


def _cell(value: float | None) -> str:
    return "" if value is None else f"{value:.4g}"

"""The cohort, curves and score cards from ``trial_scores`` equal a reference computed from every trial's JSON."""

from __future__ import annotations

import random
from typing import Any

import pytest

from sinusim.controller.assessment.proficiency import (
    METRIC_KEYS,
    METRICS,
    ProficiencyRules,
    Threshold,
    derive_thresholds,
    judge_trial,
    proficiency,
    summarize_metric,
)
from sinusim.controller.params import RigParams
from sinusim.server.assessment import Assessor
from sinusim.server.schemas import SubjectCreate, TraineeMetricsPublic, TrialCreate, TrialMetrics
from sinusim.server.storage import Store, open_store


def _metrics(rng: random.Random, *, trainee: bool = True) -> TrialMetrics:
    status = rng.choice(["complete", "complete", "complete", "no_contact", "no_fracture"])

    def value(lo: float, hi: float) -> float | None:  # sometimes missing
        return None if rng.random() < 0.08 else rng.uniform(lo, hi)

    return TrialMetrics(
        rmsd_percent=value(0.2, 3.0), max_abs_u=5.0, u_max=10.0, constraint_violations=0, fracture_detected=True,
        fracture_time_s=2.0, fracture_force_n=6.0, plunge_depth_mm=1.0, peak_force_n=7.0, solve_ms_median=0.05,
        solve_ms_p99=0.2, fallbacks=0, controller="pd", model="derived", rate_hz=1000.0,
        trainee=TraineeMetricsPublic(
            status=status, released=True, end_reason="released", peak_force_n=value(5, 8),
            fracture_force_n=value(5, 7), overshoot_n=value(0, 0.3), plunge_depth_mm=value(0, 4),
            reaction_time_s=value(0.1, 1.0), indentation_rate_mm_s=value(0.5, 2), indentation_rate_cv=value(0.3, 0.7),
            time_in_contact_s=value(5, 20), time_to_fracture_s=value(5, 18), contact_t_s=1.0, fracture_t_s=10.0,
            release_t_s=11.0, phases=[]) if trainee else None)


def _trial(store: Store, subject: str, metrics: TrialMetrics | None, state: str = "completed") -> int:
    trial = store.create_trial(TrialCreate(subject=subject), RigParams())
    store.set_trial_state(trial.id, state, metrics=metrics)
    return trial.id


def _reference(store: Store) -> dict[str, Any]:
    """The cohort, the curves and the thresholds computed directly from every completed trial's metrics JSON."""
    rules = store.proficiency_rules()
    experts = store.expert_subject_ids()
    subjects = store.list_subjects()
    names = {s.name for s in subjects if s.id in experts}
    summaries, unreadable = store.trial_summaries(state="completed")
    assert unreadable == []
    scored = [t for t in summaries if t.metrics is not None and t.metrics.trainee is not None]

    def values(t: Any) -> dict[str, float | None]:
        return {k: getattr(t.metrics.trainee, k) for k in METRIC_KEYS}

    th = derive_thresholds([values(t) for t in scored if t.subject in names and t.metrics.trainee.status == "complete"],
                           rules)
    rows, curves = {}, {}
    for s in subjects:
        trials = [t for t in scored if t.subject == s.name]
        judged = [judge_trial(t.metrics.trainee.status, values(t), th) for t in trials]
        p = proficiency([j.verdict for j in judged], k_consecutive=rules.k_consecutive)
        complete = [values(t) for t in trials if t.metrics.trainee.status == "complete"]
        rows[s.name] = {
            "expert": s.id in experts, "trials": len(trials),
            "last_trial_at": trials[-1].created_at if trials else None,
            "proficiency": (p.attempts, p.passes, p.current_streak, p.best_streak, p.proficient,
                            trials[p.proficient_at].id if p.proficient_at is not None else None),
            "metrics": {m.key: summarize_metric(m.key, [v[m.key] for v in complete], th[m.key].threshold)
                        for m in METRICS},
        }
        curves[s.name] = [(t.id, t.created_at, t.metrics.trainee.status, j.verdict, list(j.failed_safety),
                           [(k, values(t)[k], j.metrics[k]) for k in METRIC_KEYS], t.metrics.rmsd_percent)
                          for t, j in zip(trials, judged)]
    return {"thresholds": th, "rows": rows, "curves": curves, "ids": {s.name: s.id for s in subjects}}


def _assert_equal(assessor: Assessor, store: Store) -> None:
    ref = _reference(store)
    cohort = assessor.cohort()
    assert [(m.key, m.lower, m.upper, m.n, m.source) for m in cohort.metrics] == [
        (k, d.threshold.lower if d.threshold else None, d.threshold.upper if d.threshold else None, d.n, d.source)
        for k, d in ref["thresholds"].items()]
    assert [r.name for r in cohort.items] == list(ref["rows"])
    for row in cohort.items:
        want = ref["rows"][row.name]
        p = row.proficiency
        assert (row.expert, row.trials, row.last_trial_at) == (want["expert"], want["trials"], want["last_trial_at"])
        assert (p.attempts, p.passes, p.current_streak, p.best_streak, p.proficient,
                p.proficient_at_trial) == want["proficiency"]
        for key, s in want["metrics"].items():
            got = row.metrics[key]
            assert (got.n, got.last, got.best, got.trend_per_trial, got.improving) == (
                s.n, s.last, s.best, s.trend_per_trial, s.improving), (row.name, key)
        curve = assessor.curve(ref["ids"][row.name])
        assert [(t.trial_id, t.created_at, t.status, t.verdict, t.failed_safety,
                 [(m.key, m.value, m.passed) for m in t.metrics], t.rmsd_percent)
                for t in curve.trials] == ref["curves"][row.name]
        for trial_id, *_ in ref["curves"][row.name][-2:]:  # the score card reads the trial itself
            card = assessor.trial(trial_id)
            assert card == next(t for t in curve.trials if t.trial_id == trial_id)


@pytest.mark.parametrize("rules", [ProficiencyRules(), ProficiencyRules(
    min_expert_trials=2, k_consecutive=2, manual={"overshoot_n": Threshold(upper=0.2)})])
def test_the_views_from_the_scores_equal_the_reference_on_a_mixed_store(store_url: str,
                                                                         rules: ProficiencyRules) -> None:
    rng = random.Random(3)
    rig1, rig2 = open_store(store_url, station="rig-1"), open_store(store_url, station="rig-2")
    rig1.set_proficiency_rules(rules)
    names = ["ann", "bob", "cid", "dee", "eve"]
    subjects = {n: rig1.create_subject(SubjectCreate(name=n)) for n in names}
    rig1.set_expert(subjects["cid"].id, True)
    assessor = Assessor(rig1, rig1)  # kept across the changes: its remembered rows must follow them
    _assert_equal(assessor, rig1)  # nobody has trials yet: no thresholds
    ids = [_trial(rng.choice([rig1, rig2]), rng.choice(names[:4]), _metrics(rng)) for _ in range(60)]
    _trial(rig1, "ann", _metrics(rng, trainee=False))  # ran before trainee metrics: not judged
    _trial(rig2, "bob", _metrics(rng), state="aborted")  # not completed: not judged
    _trial(rig1, "bob", None)  # completed without metrics
    _assert_equal(assessor, rig1)
    _trial(rig2, "ann", _metrics(rng))  # a trainee's new trial
    _assert_equal(assessor, rig1)
    _trial(rig2, "cid", _metrics(rng))  # an expert's new trial: the thresholds move
    _assert_equal(assessor, rig1)
    rig2.set_expert(subjects["dee"].id, True)
    rig2.delete_trial(ids[0])
    rig2.set_trial_state(ids[1], "aborted")
    _assert_equal(assessor, rig1)
    rig2.delete_subject(subjects["bob"].id)  # the subject goes; its trials keep their name, out of the cohort
    _assert_equal(assessor, rig1)
    _assert_equal(Assessor(rig2, rig2), rig2)  # a server started now reads the same


def test_the_warm_up_reads_the_scores_before_the_first_view(store_url: str) -> None:
    store = open_store(store_url, station="rig-1")
    store.create_subject(SubjectCreate(name="ann"))
    _trial(store, "ann", _metrics(random.Random(1)))
    assessor = Assessor(store, store)
    assessor.warm_up().join()
    asked: list[int] = []
    changes = store.score_changes

    def counting(since: int):  # type: ignore[no-untyped-def]
        asked.append(since)
        return changes(since)

    store.score_changes = counting  # type: ignore[method-assign]
    assert [row.trials for row in assessor.cohort().items] == [1]
    assert asked == [1]  # only whether anything changed since the warm-up's read

"""The store on both engines (SQLite and PostgreSQL): CRUD, batching, recovery, listing, validation."""

from __future__ import annotations

from datetime import timedelta

import pytest
from sqlalchemy import insert, select

from sinusim.controller.models.plant import ArmParams
from sinusim.controller.params import RigParams
from sinusim.server.schemas import (
    ArmCalibrationPublic,
    EventCreate,
    SubjectCreate,
    TraineeMetricsPublic,
    TrialCreate,
    TrialMetrics,
)
from sinusim.server.storage import (
    RESTART_EVENT,
    DuplicateError,
    NotFoundError,
    RecordError,
    RunConflictError,
    SampleWriter,
    Store,
    open_store,
    utc_now,
)
from sinusim.server.storage.tables import presets, trials

LONG_SOURCE = "subject " + "x" * 200 + ", calibrated 2026-11-02T10:00:00+00:00"  # 246 characters, as in #16


def _row(t: float) -> tuple:
    return (t, -0.01, -0.011, 0.5, 0.2, 0.2, 0, "no_contact", 0.0, 0.01, "optimal")


@pytest.fixture
def store(store_url: str) -> Store:
    s = open_store(store_url, station="st-a")
    yield s
    s.close()


def test_open_store_urls_and_errors(tmp_path) -> None:  # type: ignore[no-untyped-def]
    for bad in ("mysql://x/y", "sqlite:///", "sqlite:///:memory:", "x"):
        with pytest.raises(ValueError, match="sqlite:///PATH"):
            open_store(bad)
    store = open_store(f"sqlite:///{tmp_path}/a/b.db")  # the folder is made
    assert store.list_trials().total == 0 and store.station


def test_writer_batches_samples_and_events(store: Store) -> None:
    trial = store.create_trial(TrialCreate(subject="s1"), RigParams())
    writer = SampleWriter(store)
    writer.start()
    for k in range(500):
        writer.append_sample(trial.id, _row(k * 0.005))
    writer.append_event(EventCreate(trial_id=trial.id, t=1.0, kind="params", detail="x"))
    assert writer.flush()
    assert len(store.samples(trial.id)) == 500 == store.get_trial(trial.id).sample_count
    assert len(store.samples(trial.id, every=10)) == 50
    assert [len(b) for b in store.iter_samples(trial.id, batch=200)] == [200, 200, 100]
    assert [r for b in store.iter_samples(trial.id, batch=64) for r in b] == store.samples(trial.id)
    assert [e.kind for e in store.events(trial.id)] == ["params"]
    writer.stop()
    with pytest.raises(ValueError):
        SampleWriter(store, flush_every_s=0.2)


def test_restart_marks_only_this_stations_running_trials_aborted(store: Store, store_url: str) -> None:
    other = open_store(store_url, station="st-b")
    trial = store.create_trial(TrialCreate(subject="s"), RigParams())
    theirs = other.create_trial(TrialCreate(subject="s"), RigParams())
    done = store.create_trial(TrialCreate(subject="s"), RigParams())
    store.claim_trial(trial.id)
    store.set_trial_state(trial.id, "running", started_at=utc_now())
    other.claim_trial(theirs.id)
    store.set_trial_state(done.id, "completed")
    store.add_samples(trial.id, 0, [_row(0.0), _row(0.005), _row(0.010)])
    store.close()  # as if the process died
    again = open_store(store_url, station="st-a")
    assert again.recover_running() == [trial.id]
    recovered = again.get_trial(trial.id)
    assert recovered.state == "aborted" and recovered.sample_count == 3 and recovered.duration_s is not None
    assert recovered.events[-1].detail == RESTART_EVENT and recovered.events[-1].t == pytest.approx(0.010)
    assert again.get_trial(done.id).state == "completed"
    assert again.get_trial(theirs.id).state == "running"  # another station's trial is left alone
    assert again.recover_running() == []


def test_one_running_trial_per_station_is_enforced_by_the_database(store: Store, store_url: str) -> None:
    other = open_store(store_url, station="st-b")
    first, second, third = (store.create_trial(TrialCreate(), RigParams()) for _ in range(3))
    store.claim_trial(first.id)
    with pytest.raises(RunConflictError, match="pending"):
        other.claim_trial(first.id)  # a trial runs on one station only
    with pytest.raises(RunConflictError, match="already runs"):
        store.claim_trial(second.id)  # the partial unique index: one running trial per station
    other.claim_trial(second.id)  # another station may run its own
    assert store.get_trial(second.id).station == "st-b"
    with pytest.raises(RunConflictError):  # bypassing the claim: the index still refuses
        store.set_trial_state(third.id, "running")
    with pytest.raises(NotFoundError):
        store.claim_trial(10**6)


def test_trials_filters_sort_pages_and_delete(store: Store, store_url: str) -> None:
    other = open_store(store_url, station="st-b")
    ids = []
    for i in range(6):
        repo = store if i % 3 else other
        trial = repo.create_trial(TrialCreate(subject=f"s{i % 2}"), RigParams())
        metrics = TrialMetrics(rmsd_percent=None if i == 4 else float(i % 4), max_abs_u=1.0, u_max=10.0,
                               constraint_violations=0, fracture_detected=i % 2 == 0, fracture_time_s=None,
                               fracture_force_n=None, plunge_depth_mm=None, peak_force_n=float(10 - i),
                               solve_ms_median=None, solve_ms_p99=None, fallbacks=0, controller="pd", model="derived",
                               rate_hz=200.0)
        repo.set_trial_state(trial.id, "completed", started_at=utc_now(), ended_at=utc_now() + timedelta(seconds=i),
                             metrics=metrics)
        ids.append(trial.id)
    page = store.list_trials(subject="s0")
    assert page.total == 3 and [t.id for t in page.items] == [ids[4], ids[2], ids[0]]
    page = store.list_trials(offset=1, limit=2)
    assert page.total == 6 and [t.id for t in page.items] == [ids[4], ids[3]]
    assert [t.id for t in store.list_trials(station="st-b").items] == [ids[3], ids[0]]
    assert store.list_trials(state="running").total == 0
    assert [t.id for t in store.list_trials(sort="duration", order="asc").items] == ids
    assert [t.id for t in store.list_trials(sort="peak_force_n", order="asc").items] == ids[::-1]
    by_rmsd = [t.id for t in store.list_trials(sort="rmsd_percent", order="desc").items]
    assert by_rmsd == [ids[3], ids[2], ids[5], ids[1], ids[0], ids[4]]  # 3, 2, 1, 1 (id desc), 0, null last
    assert [t.id for t in store.list_trials(sort="rmsd_percent", order="asc").items][-1] == ids[4]
    assert {t.id for t in store.list_trials(sort="fracture_detected", limit=3).items} == {ids[0], ids[2], ids[4]}
    assert [t.id for t in store.list_trials(sort="station", order="asc", limit=2).items] == [ids[1], ids[2]]
    with pytest.raises(ValueError, match="sort must be one of"):
        store.list_trials(sort="params")
    summaries, bad = store.trial_summaries(subject="s1")
    assert [s.id for s in summaries] == [ids[1], ids[3], ids[5]] and bad == []
    assert summaries[1].station == "st-b" and summaries[1].metrics.peak_force_n == 7.0
    store.delete_trial(ids[0])
    with pytest.raises(NotFoundError):
        store.get_trial(ids[0])
    with pytest.raises(NotFoundError):
        store.delete_trial(ids[0])


def test_trials_sort_by_the_trainee_metric_and_search_subjects(store: Store) -> None:
    """The score card's plunge (the rest of the trial) is not the rig's (300 ms): sorting by one must not order the other."""
    rig_plunge, trainee_plunge = (1.0, 2.0, 3.0, 4.0), (30.0, None, 10.0, 20.0)
    ids = []
    for i, name in enumerate(("Ana Novak", "Novakova", "Hale", "ANA NOVAK")):
        trial = store.create_trial(TrialCreate(subject=name), RigParams())
        trainee = TraineeMetricsPublic(
            status="complete" if trainee_plunge[i] is not None else "no_fracture", released=True, end_reason="released",
            peak_force_n=7.0, fracture_force_n=7.0, overshoot_n=0.0, plunge_depth_mm=trainee_plunge[i],
            reaction_time_s=0.2, indentation_rate_mm_s=5.0, indentation_rate_cv=0.3, time_in_contact_s=1.0,
            time_to_fracture_s=0.5, contact_t_s=0.1, fracture_t_s=0.6, release_t_s=0.8, phases=[])
        metrics = TrialMetrics(rmsd_percent=1.0, max_abs_u=1.0, u_max=10.0, constraint_violations=0,
                               fracture_detected=True, fracture_time_s=0.6, fracture_force_n=7.0,
                               plunge_depth_mm=rig_plunge[i], peak_force_n=7.0, solve_ms_median=None, solve_ms_p99=None,
                               fallbacks=0, controller="pd", model="derived", rate_hz=200.0, trainee=trainee)
        store.set_trial_state(trial.id, "completed", metrics=metrics)
        ids.append(trial.id)
    assert [t.id for t in store.list_trials(sort="plunge_depth_mm", order="asc").items] == ids
    by_trainee = [t.id for t in store.list_trials(sort="trainee_plunge_depth_mm", order="asc").items]
    assert by_trainee == [ids[2], ids[3], ids[0], ids[1]]  # 10, 20, 30, then the trial without one
    assert [t.id for t in store.list_trials(sort="trainee_plunge_depth_mm", order="desc").items] == [ids[0], ids[3], ids[2], ids[1]]
    assert sorted(t.id for t in store.list_trials(subject_contains="novak").items) == [ids[0], ids[1], ids[3]]
    assert [t.id for t in store.list_trials(subject_contains="ana n", sort="id", order="asc").items] == [ids[0], ids[3]]
    assert [t.id for t in store.list_trials(subject="Ana Novak").items] == [ids[0]]  # exact stays exact
    assert store.list_trials(subject_contains="%").total == 0  # LIKE wildcards are literal
    page = store.list_trials(subject_contains="NOVAK", sort="rmsd_percent")  # the narrow metric table's path
    assert page.total == 3 and sorted(t.id for t in page.items) == [ids[0], ids[1], ids[3]]


def test_every_page_equals_its_slice_of_the_whole_listing(store: Store) -> None:
    """Pages in the back half are read in the reverse order: the same rows, in the same order."""
    for i in range(7):
        trial = store.create_trial(TrialCreate(subject=f"s{i % 3}"), RigParams())
        if i != 5:  # one trial without metrics: nulls of every metric sort
            metrics = TrialMetrics(rmsd_percent=None if i == 2 else float(i % 3), max_abs_u=1.0, u_max=10.0,
                                   constraint_violations=0, fracture_detected=i % 2 == 0, fracture_time_s=None,
                                   fracture_force_n=None, plunge_depth_mm=None, peak_force_n=float(i // 2),
                                   solve_ms_median=None, solve_ms_p99=None, fallbacks=0,
                                   controller="pd" if i % 2 else "mpc", model="derived", rate_hz=200.0)
            store.set_trial_state(trial.id, "completed", metrics=metrics)
    store.create_trial(TrialCreate(subject="s1"), RigParams())  # pending, without metrics
    for sort in ("created_at", "id", "subject", "rmsd_percent", "peak_force_n", "fracture_detected", "controller"):
        for order in ("asc", "desc"):
            for where in ({}, {"subject": "s1"}, {"state": "completed"}):
                whole = [t.id for t in store.list_trials(sort=sort, order=order, limit=100, **where).items]
                for offset in range(len(whole) + 2):
                    for limit in (1, 2, 3, 50):
                        page = store.list_trials(sort=sort, order=order, offset=offset, limit=limit, **where)
                        assert [t.id for t in page.items] == whole[offset:offset + limit], (sort, order, offset, limit)
                        assert page.total == len(whole)
    assert [t.id for t in store.list_trials(sort="peak_force_n", order="desc", limit=100).items][-2:] == [8, 6]  # nulls


def test_ids_beyond_64_bits_are_not_found(store: Store) -> None:
    for big in (2**63, 2**64 + 5, 0, -1):
        with pytest.raises(NotFoundError):
            store.get_trial(big)
        with pytest.raises(NotFoundError):
            store.get_subject(big)
        assert store.samples(big) == [] and store.events(big) == []
    assert store.list_trials(offset=2**63 - 1).items == []


def test_presets_round_trip(store: Store) -> None:
    params = RigParams()
    first = store.put_preset("a", params)
    again = store.put_preset("a", params)
    assert first.created_at == again.created_at
    assert store.get_preset("a") == params and [p.name for p in store.list_presets()] == ["a"]
    store.delete_preset("a")
    with pytest.raises(NotFoundError):
        store.get_preset("a")


def _calibration(at_s: int = 0) -> ArmCalibrationPublic:
    return ArmCalibrationPublic(
        arm=ArmParams(), converged=True, fit_percent=95.0, relative_std={"m": 0.01}, ambiguity=0.0, alternative=None,
        rls_relative_change=0.0, samples=10, duration_s=20.0, amplitude_n=2.0, rate_hz=200.0,
        calibrated_at=utc_now() + timedelta(seconds=at_s), applied=False, detail="x")


def test_subjects_keep_a_calibration_history_with_its_station(store: Store, store_url: str) -> None:
    subject = store.create_subject(SubjectCreate(name="ann"))
    with pytest.raises(DuplicateError):
        store.create_subject(SubjectCreate(name="ann"))
    first = _calibration()
    assert store.set_subject_calibration(subject.id, first).calibration.station == "st-a"
    # An apply updates the same calibration; a new calibration on another station adds one.
    store.set_subject_calibration(subject.id, first.model_copy(update={"applied": True}))
    other = open_store(store_url, station="st-b")
    latest = other.set_subject_calibration(subject.id, _calibration(5)).calibration
    assert latest.station == "st-b"
    history = store.calibrations(subject.id)
    assert [(c.station, c.applied) for c in history] == [("st-a", True), ("st-b", False)]
    assert [s.name for s in store.list_subjects()] == ["ann"]  # shared by the stations of the store
    store.delete_subject(subject.id)
    with pytest.raises(NotFoundError):
        store.set_subject_calibration(subject.id, first)


# -- #16 item 1: every record validated inside the transaction that writes it --------------------------
def _bad_params() -> RigParams:
    """Parameters as the old calibration made them: an arm_source of 246 characters (limit 200)."""
    good = RigParams()
    return good.model_copy(update={"controller": good.controller.model_copy(update={"arm_source": LONG_SOURCE})})


def test_a_record_that_would_not_validate_is_refused_and_leaves_nothing(store: Store) -> None:
    assert len(LONG_SOURCE) == 246
    with pytest.raises(RecordError, match="arm_source"):
        store.create_trial(TrialCreate(subject="s"), _bad_params())
    assert store.list_trials().total == 0  # the row was rolled back with the failed validation
    trial = store.create_trial(TrialCreate(subject="s"), RigParams())
    with pytest.raises(RecordError, match="arm_source"):
        store.set_trial_state(trial.id, "running", params=_bad_params())
    assert store.get_trial(trial.id).state == "pending"  # nothing of the failed update stayed
    with pytest.raises(RecordError, match="arm_source"):
        store.put_preset("bad", _bad_params())
    assert store.list_presets() == []


def test_a_stored_row_that_no_longer_validates_is_reported_and_skipped(store: Store) -> None:
    good = store.create_trial(TrialCreate(subject="s"), RigParams())
    doc = _bad_params().model_dump(mode="json")  # written behind the store's back, as the old code did
    with store.engine.begin() as conn:
        bad_id = conn.execute(insert(trials).values(
            subject="s", condition="", notes="", state="completed", created_at=utc_now(), params=doc,
            station="st-a", sample_count=0).returning(trials.c.id)).scalar_one()
        conn.execute(insert(presets).values(name="old", created_at=utc_now(), params=doc))
    page = store.list_trials()
    assert [t.id for t in page.items] == [good.id] and page.unreadable == [bad_id] and page.total == 2
    with pytest.raises(RecordError, match=f"trial {bad_id} does not validate: params.controller.arm_source"):
        store.get_trial(bad_id)
    with pytest.raises(RecordError, match="preset 'old'"):
        store.get_preset("old")
    assert [p.name for p in store.list_presets()] == ["old"]  # names still list
    with store.engine.connect() as conn:
        assert conn.execute(select(trials.c.id).where(trials.c.id == bad_id)).scalar() == bad_id


def test_sample_rows_are_validated_before_they_are_written(store: Store) -> None:
    trial = store.create_trial(TrialCreate(), RigParams())
    with pytest.raises(RecordError, match="samples of trial"):
        store.add_samples(trial.id, 0, [_row(0.0), ("not", "a", "sample")])  # type: ignore[list-item]
    assert store.samples(trial.id) == [] and store.get_trial(trial.id).sample_count == 0



def test_case_twins_created_at_once_on_two_stations_make_one_subject(store_url: str) -> None:
    """The case-insensitive check and the insert are one turn per store: both stations once got a 201."""
    import concurrent.futures

    from sinusim.server.storage import DuplicateError

    rigs = [open_store(store_url, station=f"rig-{i}") for i in range(2)]
    for round_no in range(6):
        names = (f"Race{round_no}", f"race{round_no}")
        with concurrent.futures.ThreadPoolExecutor(2) as pool:
            futures = [pool.submit(rig.create_subject, SubjectCreate(name=n)) for rig, n in zip(rigs, names)]
        outcomes = []
        for f in futures:
            try:
                outcomes.append(f.result().name)
            except DuplicateError:
                outcomes.append("409")
        assert sorted(outcomes, key=str.lower).count("409") == 1, outcomes
    assert len([s for s in rigs[0].list_subjects() if s.name.lower().startswith("race")]) == 6

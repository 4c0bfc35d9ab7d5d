"""The task protocol in the loop, and the assessment and replay routes over stored synthetic trials."""

from __future__ import annotations

import csv
import io
import time

import pytest
from fastapi.testclient import TestClient

from sinusim.controller.params import RigParams
from sinusim.server.schemas import TrialCreate
from sinusim.server.scoring import trial_metrics
from tests.helpers import wait_until
from tests.server.conftest import AUTH
from tests.trial_traces import sample_rows, textbook_trial


def add_trial(client: TestClient, subject: str, **shape: float) -> int:
    """A completed trial of ``subject`` with the samples and metrics of a textbook trial of that shape."""
    store = client.app.state.store  # type: ignore[attr-defined]
    trial = store.create_trial(TrialCreate(subject=subject), RigParams())
    rows = sample_rows(textbook_trial(**shape))
    store.add_samples(trial.id, 0, rows)
    store.set_trial_state(trial.id, "completed", metrics=trial_metrics(rows, RigParams(), rate_hz=200.0))
    return trial.id


def subject_id(client: TestClient, name: str) -> int:
    r = client.post("/api/subjects", json={"name": name}, headers=AUTH)
    if r.status_code == 409:
        return next(s["id"] for s in client.get("/api/subjects").json()["items"] if s["name"] == name)
    return r.json()["id"]


def test_a_trial_ends_by_itself_after_the_fracture_and_the_release(fresh_client: TestClient):
    c = fresh_client
    op = c.get("/api/params").json()["operator"]
    c.put("/api/params/operator", json={**op, "mode": "interactive", "push_rate_n_per_s": 40.0}, headers=AUTH)
    trial = c.post("/api/trials", json={"subject": "new-trainee", "condition": "A"}).json()
    subject = next(s for s in c.get("/api/subjects").json()["items"] if s["name"] == "new-trainee")  # created in place
    assert c.get(f"/api/subjects/{subject['id']}/calibrations").json() == []
    c.post(f"/api/trials/{trial['id']}/start")
    runtime = c.app.state.runtime  # type: ignore[attr-defined]
    assert wait_until(lambda: runtime.snapshot().task_phase == "ready", 5.0)
    c.post("/api/sim/push", json={"push_n": 7.0})
    assert wait_until(lambda: runtime.snapshot().task_phase == "fracture", 30.0)
    snap = runtime.snapshot()
    assert snap.fracture_t_s is not None and snap.orbit_m == pytest.approx(snap.position_m, abs=0.01)
    c.post("/api/sim/push", json={"push_n": 0.0})
    assert wait_until(lambda: c.get(f"/api/trials/{trial['id']}").json()["state"] == "completed", 20.0)
    done = c.get(f"/api/trials/{trial['id']}").json()
    trainee = done["metrics"]["trainee"]
    assert trainee["status"] == "complete" and trainee["released"] and trainee["end_reason"] == "released"
    assert trainee["plunge_depth_mm"] > 0 and trainee["reaction_time_s"] > 0
    assert [p["phase"] for p in trainee["phases"]][:2] == ["ready", "approach"]
    assert trainee["phases"][-1]["phase"] == "done"
    task_events = [e["detail"] for e in done["events"] if e["kind"] == "task"]
    assert "fracture" in task_events and task_events[-1] == "done: released"
    assert any(e["kind"] == "stopped" and e["detail"] == "task done: released" for e in done["events"])
    assert runtime.snapshot().task_phase == ""  # no trial: no task phase


def test_the_timeout_ends_a_trial_without_contact(fresh_client: TestClient):
    c = fresh_client
    task = {**c.get("/api/params").json()["task"], "timeout_s": 1.5}
    assert c.put("/api/params/task", json=task, headers=AUTH).json()["applied"] == "now"
    assert c.get("/api/assessment/task").json()["params"]["timeout_s"] == 1.5
    trial = c.post("/api/trials", json={}).json()
    c.post(f"/api/trials/{trial['id']}/start")
    longer = c.put("/api/params/task", json={**task, "timeout_s": 60.0}, headers=AUTH).json()
    assert longer["applied"] == "next_trial"  # the running trial keeps the task it started with
    assert wait_until(lambda: c.get(f"/api/trials/{trial['id']}").json()["state"] == "completed", 15.0)
    done = c.get(f"/api/trials/{trial['id']}").json()
    assert done["duration_s"] < 5.0 and done["metrics"]["trainee"]["status"] == "no_contact"
    assert any(e["detail"] == "task done: timeout" for e in done["events"])
    assert c.get(f"/api/assessment/trials/{trial['id']}").json()["verdict"] == "skipped"


def test_thresholds_from_experts_verdicts_curve_and_cohort(fresh_client: TestClient):
    c = fresh_client
    expert = subject_id(c, "expert-1")
    trainee = subject_id(c, "trainee-1")
    for plunge, reaction in ((4.0, 0.25), (4.5, 0.3), (5.0, 0.2)):
        add_trial(c, "expert-1", plunge_mm=plunge, reaction_s=reaction)
    before = c.get("/api/assessment/thresholds").json()
    assert {t["source"] for t in before["items"]} == {"none"}
    assert c.put(f"/api/assessment/experts/{expert}", json={"expert": True}).status_code == 401
    assert c.put("/api/assessment/experts/999999", json={"expert": True}, headers=AUTH).status_code == 404
    r = c.put(f"/api/assessment/experts/{expert}", json={"expert": True}, headers=AUTH)
    assert r.json()["items"] == [{"subject_id": expert, "name": "expert-1"}]
    th = {t["key"]: t for t in c.get("/api/assessment/thresholds").json()["items"]}
    # plunge 4, 4.5, 5 mm: median 4.5, MAD 0.5 -> 4.5 + 2 * 0.5 = 5.5 mm
    assert th["plunge_depth_mm"]["source"] == "expert" and th["plunge_depth_mm"]["upper"] == pytest.approx(5.5)
    assert th["plunge_depth_mm"]["median"] == pytest.approx(4.5) and th["plunge_depth_mm"]["n"] == 3
    assert th["reaction_time_s"]["upper"] == pytest.approx(0.25 + 2 * 0.05)

    ids = [add_trial(c, "trainee-1", plunge_mm=p, reaction_s=rt)
           for p, rt in ((12.0, 0.6), (5.0, 0.3), (5.0, 0.3), (3.0, 0.2))]
    verdicts = [c.get(f"/api/assessment/trials/{i}").json() for i in ids]
    assert [v["verdict"] for v in verdicts] == ["fail", "pass", "pass", "pass"]
    assert set(verdicts[0]["failed_safety"]) == {"plunge_depth_mm", "reaction_time_s"}
    curve = c.get(f"/api/assessment/subjects/{trainee}/curve").json()
    assert [t["trial_id"] for t in curve["trials"]] == ids
    assert curve["proficiency"] == {"k_consecutive": 3, "attempts": 4, "passes": 3, "current_streak": 3,
                                    "best_streak": 3, "proficient": True, "proficient_at_trial": ids[-1]}
    rules = {**c.get("/api/assessment/rules").json(), "k_consecutive": 4}
    assert c.put("/api/assessment/rules", json=rules, headers=AUTH).status_code == 200
    assert not c.get(f"/api/assessment/subjects/{trainee}/curve").json()["proficiency"]["proficient"]
    manual = {**rules, "manual": {"plunge_depth_mm": {"upper": 20.0}, "reaction_time_s": {"upper": 1.0}}}
    assert c.put("/api/assessment/rules", json=manual, headers=AUTH).status_code == 200
    assert c.get(f"/api/assessment/trials/{ids[0]}").json()["verdict"] == "pass"
    bad = {**rules, "manual": {"nope": {"upper": 1.0}}}
    assert c.put("/api/assessment/rules", json=bad, headers=AUTH).status_code == 422

    cohort = c.get("/api/assessment/cohort").json()
    row = next(r for r in cohort["items"] if r["name"] == "trainee-1")
    assert row["trials"] == 4 and row["proficiency"]["proficient"]
    assert row["metrics"]["plunge_depth_mm"]["last"] == pytest.approx(3.0)
    assert row["metrics"]["plunge_depth_mm"]["best"] == pytest.approx(3.0)
    assert row["metrics"]["plunge_depth_mm"]["improving"] is True
    assert next(r for r in cohort["items"] if r["name"] == "expert-1")["expert"]
    resp = c.get("/api/assessment/cohort?format=csv")
    assert resp.headers["content-disposition"].endswith('"sinusim_cohort.csv"')
    table = list(csv.DictReader(io.StringIO(resp.text)))
    assert {r["subject"] for r in table} >= {"expert-1", "trainee-1"}
    assert next(r for r in table if r["subject"] == "trainee-1")["plunge_depth_mm last [mm]"] == "3"


def test_replay_cursor_and_its_snapshot(fresh_client: TestClient):
    c = fresh_client
    trial_id = add_trial(c, "replayed", plunge_mm=4.0)
    assert c.get("/api/replay").json() is None
    assert c.put("/api/replay", json={"trial_id": 424242}).status_code == 404
    assert c.put("/api/replay", json={"trial_id": trial_id, "speed": 3.0}).status_code == 422
    r = c.put("/api/replay", json={"trial_id": trial_id, "t_s": 4.1, "playing": False}).json()
    assert r == {"trial_id": trial_id, "t_s": 4.1, "duration_s": 6.0, "speed": 1.0, "playing": False}
    replay = c.app.state.replay  # type: ignore[attr-defined]
    snap = replay.snapshot()
    assert snap.task_phase == "fracture" and snap.phase == "fractured" and snap.replay.startswith("replay of trial")
    assert snap.plunge_mm == pytest.approx(2.0) and snap.orbit_m == pytest.approx(0.001)
    assert snap.fracture_t_s == pytest.approx(4.0)
    c.put("/api/replay", json={"trial_id": trial_id, "t_s": 5.9, "speed": 2.0, "playing": True})
    time.sleep(0.2)
    end = c.get("/api/replay").json()
    assert end["t_s"] == 6.0 and not end["playing"]  # 2x for 0.2 s runs past the end and stops there
    past = c.put("/api/replay", json={"trial_id": trial_id, "t_s": 999.0, "playing": True}).json()
    assert past["t_s"] == 6.0 and not past["playing"]  # a seek past the end goes to the end, not to 0
    again = c.put("/api/replay", json={"trial_id": trial_id, "playing": True}).json()
    assert again["t_s"] < 1.0 and again["playing"]  # play at the end plays it again
    assert c.delete("/api/replay").status_code == 204 and replay.snapshot() is None


def test_experts_and_rules_are_stored_and_shared_by_the_stations(store_url: str):
    from sinusim.controller.assessment.proficiency import ProficiencyRules, Threshold
    from sinusim.server.schemas import SubjectCreate
    from sinusim.server.storage import NotFoundError, open_store

    rig1, rig2 = open_store(store_url, station="rig-1"), open_store(store_url, station="rig-2")
    assert rig2.proficiency_rules() == ProficiencyRules()  # the defaults before anyone saved
    expert = rig1.create_subject(SubjectCreate(name="expert-x"))
    rules = ProficiencyRules(mad_factor=2.5, k_consecutive=5, manual={"plunge_depth_mm": Threshold(upper=4.0)})
    assert rig1.set_proficiency_rules(rules) == rules
    rig1.set_expert(expert.id, True)
    assert rig2.proficiency_rules() == rules and rig2.expert_subject_ids() == {expert.id}
    rig2.set_expert(expert.id, False)
    assert rig1.expert_subject_ids() == set()
    rig2.set_expert(expert.id, True)
    rig1.delete_subject(expert.id)  # an expert's row goes with the subject
    assert rig2.expert_subject_ids() == set()
    with pytest.raises(NotFoundError):
        rig1.set_expert(expert.id, True)


def test_the_scores_read_only_what_changed_and_follow_other_stations(store_url: str):
    from sinusim.server.assessment import Assessor
    from sinusim.server.schemas import SubjectCreate
    from sinusim.server.storage import open_store

    rig1, rig2 = open_store(store_url, station="rig-1"), open_store(store_url, station="rig-2")
    for name in ("ann", "bob"):
        rig1.create_subject(SubjectCreate(name=name))

    def completed(store, subject: str, **shape: float) -> int:  # type: ignore[no-untyped-def]
        trial = store.create_trial(TrialCreate(subject=subject), RigParams())
        rows = sample_rows(textbook_trial(**shape))
        store.add_samples(trial.id, 0, rows)
        store.set_trial_state(trial.id, "completed", metrics=trial_metrics(rows, RigParams(), rate_hz=200.0))
        return trial.id

    first = [completed(rig1, "ann"), completed(rig1, "bob")]
    read: list[int] = []
    changes = rig1.score_changes

    def counting(since: int):  # type: ignore[no-untyped-def]
        got = changes(since)
        if got is not None:
            read.extend(r.trial_id for r in got.rows)
        return got

    rig1.score_changes = counting  # type: ignore[method-assign]
    assessor = Assessor(rig1, rig1)

    def ids(name: str | None = None) -> list[int]:
        trials = assessor.scores()
        return [i for subject, t in trials.items() if name in (None, subject) for i in t.trial_ids]

    assert sorted(ids()) == sorted(first) and sorted(read) == sorted(first)
    other = completed(rig2, "ann", reaction_s=0.9)  # another station's trial of the same store
    assert ids("ann") == [first[0], other]
    assert sorted(read) == sorted([*first, other])  # the first two were not read again
    rig2.delete_trial(first[1])
    assert ids("ann") == [first[0], other] and ids("bob") == []
    cohort = {row.name: row for row in assessor.cohort().items}
    assert cohort["ann"].trials == 2 and cohort["bob"].trials == 0
    assert len(read) == 3
    completed(rig2, "bob")  # the cohort's remembered rows follow a new trial, and an expert mark
    cohort = {row.name: row for row in assessor.cohort().items}
    assert cohort["ann"].trials == 2 and cohort["bob"].trials == 1 and not cohort["bob"].expert
    rig2.set_expert(next(s.id for s in rig2.list_subjects() if s.name == "bob"), True)
    cohort = {row.name: row for row in assessor.cohort().items}
    assert cohort["bob"].expert and cohort["ann"].trials == 2
    rig2.set_trial_state(other, "aborted")  # no longer a completed trial: out of the cohort
    assert {row.name: row.trials for row in assessor.cohort().items} == {"ann": 1, "bob": 1}


def test_the_cohort_csv_never_hands_a_spreadsheet_a_formula(fresh_client: TestClient):
    c = fresh_client
    for name in ('=HYPERLINK("http://x","y")', "+1 Novak", "@SUM(A1)", "Hale"):
        assert c.post("/api/subjects", json={"name": name}, headers=AUTH).status_code == 201
    table = list(csv.DictReader(io.StringIO(c.get("/api/assessment/cohort?format=csv").text)))
    names = {r["subject"] for r in table}
    assert names >= {"'=HYPERLINK(\"http://x\",\"y\")", "'+1 Novak", "'@SUM(A1)", "Hale"}, names
    assert not any(n[:1] in "=+-@" for n in names)

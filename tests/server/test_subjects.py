"""Subjects and the arm-calibration workflow over REST, on the simulated rig."""

from __future__ import annotations

import concurrent.futures

import numpy as np
import pytest
from fastapi.testclient import TestClient

from sinusim.controller.estimation.identification import CalibrationData, identify_arm, simulate_calibration
from sinusim.controller.models.plant import ArmParams
from sinusim.server.calibration_workflow import calibration_record
from sinusim.server.schemas import CalibrationCreate
from tests.helpers import wait_until
from tests.server.conftest import AUTH

# The simulated trainee: 30 % away from Table 3, an arm the calibration can identify.
TRAINEE = ArmParams().scaled((1.3, 0.7, 1.3, 1.3, 0.7))


def _set_trainee_arm(client: TestClient, arm: ArmParams) -> None:
    op = client.get("/api/params").json()["operator"]
    r = client.put("/api/params/operator", json=op | {"arm": arm.model_dump()}, headers=AUTH)
    assert r.status_code == 200, r.text


def test_subject_crud_needs_the_instructor(fresh_client: TestClient):
    c = fresh_client
    assert c.post("/api/subjects", json={"name": "alice"}).status_code == 401
    r = c.post("/api/subjects", json={"name": "alice"}, headers=AUTH)
    assert r.status_code == 201 and r.json()["calibration"] is None
    sid = r.json()["id"]
    assert c.post("/api/subjects", json={"name": "alice"}, headers=AUTH).status_code == 409
    assert c.post("/api/subjects", json={"name": ""}, headers=AUTH).status_code == 422
    assert [s["name"] for s in c.get("/api/subjects").json()["items"]] == ["alice"]
    assert c.post(f"/api/subjects/{sid}/apply", headers=AUTH).status_code == 409  # nothing to apply yet
    assert c.delete(f"/api/subjects/{sid}").status_code == 401
    assert c.delete(f"/api/subjects/{sid}", headers=AUTH).status_code == 204
    assert c.get(f"/api/subjects/{sid}").status_code == 404
    assert c.post(f"/api/subjects/{sid}/calibrate", json={}, headers=AUTH).status_code == 404


def test_one_trainee_is_one_subject_whatever_the_spacing_case_or_unicode_form(fresh_client: TestClient):
    c = fresh_client
    made = c.post("/api/subjects", json={"name": "  Zoë   Hale "}, headers=AUTH)
    assert made.status_code == 201 and made.json()["name"] == "Zoë Hale"
    for twin in ("zoë hale", "Zoe\u0308 Hale", "ZOË\tHALE"):  # case, NFD, a tab
        r = c.post("/api/subjects", json={"name": twin}, headers=AUTH)
        assert r.status_code == 409 and "Zoë Hale" in r.json()["detail"], twin
    for bad in ("   ", "\u0000", "a\u200bb", "\u202eevil"):
        r = c.post("/api/subjects", json={"name": bad}, headers=AUTH)
        assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "name"], bad
        assert c.post("/api/trials", json={"subject": bad}).status_code == (201 if bad == "   " else 422)
    trial = c.post("/api/trials", json={"subject": " zoë  HALE"}).json()
    assert trial["subject"] == "Zoë Hale"  # the trial joins the existing subject's record
    assert [s["name"] for s in c.get("/api/subjects").json()["items"]] == ["Zoë Hale"]


@pytest.mark.parametrize(("body", "field"), [
    ('{"amplitude_n": 2.5}', "amplitude_n"), ('{"duration_s": 10}', "duration_s"), ('{"amplitude_n": NaN}', "amplitude_n"),
    ('{"duration_s": "long"}', "duration_s"), ('{"apply": true, "extra": 1}', "extra"),
])
def test_bad_calibration_requests_are_rejected_by_name(client: TestClient, body: str, field: str):
    sid = client.post("/api/subjects", json={"name": f"s-{body}"}, headers=AUTH).json()["id"]
    r = client.post(f"/api/subjects/{sid}/calibrate", content=body,
                    headers=AUTH | {"Content-Type": "application/json"})
    assert r.status_code == 422 and field in r.text
    assert client.get(f"/api/subjects/{sid}").json()["calibration"] is None


def test_bad_excitation_is_reported_and_nothing_is_stored(fresh_client: TestClient, monkeypatch: pytest.MonkeyPatch):
    runtime = fresh_client.app.state.runtime  # type: ignore[attr-defined]
    n = 4000
    still = CalibrationData(0.005, np.full(n, -0.015), np.random.default_rng(0).normal(0, 0.01, n), np.zeros(n))
    monkeypatch.setattr(runtime, "record_calibration", lambda **_: still)
    sid = fresh_client.post("/api/subjects", json={"name": "bob"}, headers=AUTH).json()["id"]
    r = fresh_client.post(f"/api/subjects/{sid}/calibrate", json={"duration_s": 20}, headers=AUTH)
    assert r.status_code == 422 and "no motion" in r.json()["detail"]
    assert fresh_client.get(f"/api/subjects/{sid}").json()["calibration"] is None


def test_calibration_identifies_stores_applies_and_is_recorded_in_trials(fresh_client: TestClient):
    c = fresh_client
    _set_trainee_arm(c, TRAINEE)
    sid = c.post("/api/subjects", json={"name": "carol"}, headers=AUTH).json()["id"]
    pending = c.post("/api/trials", json={"subject": "carol"}).json()["id"]
    assert c.get("/api/health").json()["calibration"] == {"running": False, "progress": 0.0}
    with concurrent.futures.ThreadPoolExecutor(1) as pool:
        fut = pool.submit(c.post, f"/api/subjects/{sid}/calibrate", json={"duration_s": 20, "amplitude_n": 2.0},
                          headers=AUTH)
        assert wait_until(lambda: c.get("/api/health").json()["calibration"]["progress"] > 0.05, 15.0)
        # While it runs: no second calibration, no trial start; both refused at once, not queued.
        assert c.post(f"/api/subjects/{sid}/calibrate", json={"duration_s": 20}, headers=AUTH).status_code == 409
        assert c.post(f"/api/trials/{pending}/start").status_code == 409
        r = fut.result(timeout=120)
    assert r.status_code == 200, r.text
    assert c.get("/api/health").json()["calibration"]["running"] is False
    cal = r.json()["calibration"]
    est = ArmParams(**cal["arm"])
    assert np.max(np.abs(est.values() / TRAINEE.values() - 1)) < 0.05, cal
    assert cal["converged"] and cal["applied"], cal["detail"]
    assert "observer certified" in cal["detail"]
    assert cal["samples"] == 20 * 200
    # The controller now assumes the identified arm, and says whose it is.
    ctl = c.get("/api/params").json()["controller"]
    assert ArmParams(**ctl["arm"]) == est and "carol" in ctl["arm_source"]
    health = c.get("/api/health").json()
    assert health["redesign"]["state"] == "done" and health["loop"]["watchdog"]["tripped"] is False
    # Each trial records the arm its controller assumed.
    tid = c.post("/api/trials", json={"subject": "carol"}).json()["id"]
    assert ArmParams(**c.get(f"/api/trials/{tid}").json()["params"]["controller"]["arm"]) == est
    # No calibration while a trial runs; the trial keeps recording.
    assert c.post(f"/api/trials/{tid}/start").status_code == 200
    assert c.post(f"/api/subjects/{sid}/calibrate", json={"duration_s": 20}, headers=AUTH).status_code == 409
    done = c.post(f"/api/trials/{tid}/stop").json()
    assert done["state"] == "completed" and done["sample_count"] > 0
    # Back to the mean arm with the defaults, then the stored calibration applies again.
    assert c.put("/api/params/controller", json=c.get("/api/params/defaults").json()["controller"],
                 headers=AUTH).status_code == 200
    r = c.post(f"/api/subjects/{sid}/apply", headers=AUTH)
    assert r.status_code == 200 and r.json()["calibration"]["applied"]
    assert ArmParams(**c.get("/api/params").json()["controller"]["arm"]) == est


def test_a_trial_of_a_calibrated_subject_warns_when_the_controller_assumes_another_arm(fresh_client: TestClient):
    c = fresh_client
    store = c.app.state.store  # type: ignore[attr-defined]
    sid = c.post("/api/subjects", json={"name": "erin"}, headers=AUTH).json()["id"]
    est = identify_arm(simulate_calibration(TRAINEE, duration_s=20.0, seed=1))
    assert est.converged
    store.set_subject_calibration(sid, calibration_record(est, CalibrationCreate(duration_s=20), rate_hz=1000.0,
                                                          applied=False, detail="stored"))
    tid = c.post("/api/trials", json={"subject": "erin"}).json()["id"]
    assert c.post(f"/api/trials/{tid}/start").status_code == 200
    trial = c.post(f"/api/trials/{tid}/stop").json()
    started = [e for e in trial["events"] if e["kind"] == "started"][0]
    assert "arm table-3" in started["detail"]
    warn = [e for e in trial["events"] if e["kind"] == "arm"]
    assert len(warn) == 1 and f"/api/subjects/{sid}/apply" in warn[0]["detail"]

"""The store through the API: unreadable rows (#16 item 1), 64-bit ids (item 7), recovered metrics (item 12)."""

from __future__ import annotations

from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import insert

from sinusim.controller.params import RigParams
from sinusim.server.app import create_app
from sinusim.server.startup import recover_trials
from sinusim.server.schemas import TrialCreate
from sinusim.server.storage import Store, open_store, utc_now
from sinusim.server.storage.tables import presets, trials
from tests.server.conftest import AUTH, make_settings

BIG = 2**63


def _store(client: TestClient) -> Store:
    return client.app.state.store  # type: ignore[attr-defined,no-any-return]


def test_a_246_character_arm_source_row_is_skipped_not_a_500(fresh_client: TestClient) -> None:
    """The record #16 found: the old calibration wrote 246 characters into controller.arm_source (limit 200)."""
    store = _store(fresh_client)
    good = fresh_client.post("/api/trials", json={"subject": "ok"}).json()
    doc = RigParams().model_dump(mode="json")
    doc["controller"]["arm_source"] = "subject " + "n" * 200 + ", calibrated 2026-11-02T10:00:00+00:00"
    assert len(doc["controller"]["arm_source"]) == 246
    with store.engine.begin() as conn:
        bad_id = conn.execute(insert(trials).values(
            subject="n" * 200, condition="", notes="", state="completed", created_at=utc_now(), params=doc,
            station=store.station, sample_count=0).returning(trials.c.id)).scalar_one()
        conn.execute(insert(presets).values(name="after", created_at=utc_now(), params=doc))
    listing = fresh_client.get("/api/trials")
    assert listing.status_code == 200
    body = listing.json()
    assert [t["id"] for t in body["items"]] == [good["id"]] and body["unreadable"] == [bad_id] and body["total"] == 2
    for path in (f"/api/trials/{bad_id}", f"/api/trials/{bad_id}/export?format=json"):
        answer = fresh_client.get(path)
        assert answer.status_code == 409 and "params.controller.arm_source" in answer.json()["detail"]
    assert fresh_client.post(f"/api/trials/{bad_id}/start").status_code == 409
    assert fresh_client.get("/api/presets").status_code == 200
    assert fresh_client.get("/api/presets/after").status_code == 409
    assert fresh_client.post("/api/presets/after/load", headers=AUTH).status_code == 409
    assert fresh_client.get("/api/health").json()["status"] != "fault"


@pytest.mark.parametrize("value", [BIG, BIG * 4, 2**64 + 1])
def test_ids_and_offsets_of_64_bits_or_more_are_422_never_500(client: TestClient, value: int) -> None:
    calls = [
        ("get", f"/api/trials/{value}"), ("post", f"/api/trials/{value}/start"),
        ("post", f"/api/trials/{value}/stop"), ("post", f"/api/trials/{value}/abort"),
        ("get", f"/api/trials/{value}/samples"), ("get", f"/api/trials/{value}/export"),
        ("delete", f"/api/trials/{value}"), ("get", f"/api/subjects/{value}"),
        ("post", f"/api/subjects/{value}/apply"), ("delete", f"/api/subjects/{value}"),
        ("get", f"/api/trials?offset={value}"),
    ]
    for method, path in calls:
        answer = client.request(method, path, headers=AUTH)
        assert answer.status_code == 422, (method, path, answer.status_code)
    assert client.post(f"/api/subjects/{value}/calibrate", json={}, headers=AUTH).status_code == 422


def test_the_largest_id_is_simply_not_found(client: TestClient) -> None:
    assert client.get(f"/api/trials/{BIG - 1}").status_code == 404
    assert client.get(f"/api/subjects/{BIG - 1}").status_code == 404
    assert client.get(f"/api/trials?offset={BIG - 1}").json()["items"] == []


def _samples(n: int) -> list[tuple]:
    return [(k * 0.005, -0.01 + k * 1e-5, -0.01 + k * 1e-5, 1.0, 0.5, 0.5, 0, "loading", 1.0, 0.02, "optimal")
            for k in range(n)]


def test_a_trial_recovered_after_a_kill_gets_metrics_from_its_samples(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path}/k.db"
    store = open_store(url, station="rig")
    trial = store.create_trial(TrialCreate(subject="k"), RigParams())
    store.claim_trial(trial.id)
    store.set_trial_state(trial.id, "running", started_at=utc_now(), rate_hz=1000.0)
    store.add_samples(trial.id, 0, _samples(400))
    store.close()  # the process is killed here: the trial stays running, without metrics
    again = open_store(url, station="rig")
    assert recover_trials(again, rate_hz=200.0) == [trial.id]
    recovered = again.get_trial(trial.id)
    assert recovered.state == "aborted" and recovered.metrics is not None
    assert recovered.metrics.rate_hz == 1000.0 and recovered.metrics.peak_force_n == pytest.approx(1.0)


def test_the_app_recovers_at_start_with_metrics(tmp_path: Path) -> None:
    store = open_store(f"sqlite:///{tmp_path}/sinusim.db", station="rig")
    trial = store.create_trial(TrialCreate(subject="k"), RigParams())
    store.claim_trial(trial.id)
    store.set_trial_state(trial.id, "running", started_at=utc_now(), rate_hz=200.0)
    store.add_samples(trial.id, 0, _samples(50))
    store.close()
    with TestClient(create_app(make_settings(tmp_path, station="rig"))) as c:
        record = c.get(f"/api/trials/{trial.id}").json()
    assert record["state"] == "aborted" and record["metrics"]["peak_force_n"] == pytest.approx(1.0)
    assert record["events"][-1]["detail"] == "server restarted while running"

"""Stations: registration, heartbeat, the lab view (GET /api/stations) and trials across stations."""

from __future__ import annotations

from datetime import timedelta
from pathlib import Path

from fastapi.testclient import TestClient
from sqlalchemy import update

from sinusim.controller.params import RigParams
from sinusim.server.app import create_app
from sinusim.server.schemas import TrialCreate
from sinusim.server.storage import open_store, utc_now
from sinusim.server.storage.tables import stations
from tests.server.conftest import make_settings


def test_the_lab_view_lists_every_station_of_the_store(store_url: str, tmp_path: Path) -> None:
    other = open_store(store_url, station="rig-b")
    other.register_station(url="http://rig-b.lab:8000/", host="rig-b", pid=1)
    theirs = other.create_trial(TrialCreate(subject="bea"), RigParams())
    other.claim_trial(theirs.id)
    with TestClient(create_app(make_settings(tmp_path, store=store_url, station="rig-a"))) as c:
        ours = c.post("/api/trials", json={"subject": "ann"}).json()
        assert ours["station"] == "rig-a"
        body = c.get("/api/stations").json()
        assert body["station"] == "rig-a"
        a, b = body["items"]
        assert (a["name"], a["this"], a["online"], a["trial"]["subject"], a["trial"]["state"]) == (
            "rig-a", True, True, "ann", "pending")
        assert a["url"] == "http://127.0.0.1:8000/"
        assert (b["name"], b["online"], b["url"], b["trial"]) == (
            "rig-b", True, "http://rig-b.lab:8000/", {"id": theirs.id, "state": "running", "subject": "bea"})
        with other.engine.begin() as conn:  # rig-b's heartbeat stops
            conn.execute(update(stations).where(stations.c.name == "rig-b")
                         .values(heartbeat_at=utc_now() - timedelta(seconds=30)))
        b = c.get("/api/stations").json()["items"][1]
        assert b["online"] is False and b["heartbeat_age_s"] >= 30
        listing = c.get("/api/trials").json()
        assert {t["station"] for t in listing["items"]} == {"rig-a", "rig-b"} and listing["total"] == 2
        assert [t["id"] for t in c.get("/api/trials?station=rig-b").json()["items"]] == [theirs.id]
        assert c.get("/api/trials?sort=station&order=asc").json()["items"][0]["station"] == "rig-a"
        assert c.get("/api/trials?sort=nonsense").status_code == 422
        # a trial runs on one station at a time: rig-a cannot start rig-b's running trial
        started = c.post(f"/api/trials/{theirs.id}/start")
        assert started.status_code == 409 and "rig-b" in started.json()["detail"]
    mine = next(s for s in other.list_stations() if s.name == "rig-a")
    assert mine.online is False  # a clean stop is offline at once


def test_a_station_recovers_only_its_own_trials_at_start(store_url: str, tmp_path: Path) -> None:
    other = open_store(store_url, station="rig-b")
    theirs = other.create_trial(TrialCreate(subject="b"), RigParams())
    other.claim_trial(theirs.id)
    with TestClient(create_app(make_settings(tmp_path, store=store_url, station="rig-a"))) as c:
        assert c.get(f"/api/trials/{theirs.id}").json()["state"] == "running"

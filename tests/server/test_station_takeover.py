"""One server per station (QA H1): a second server of a live station touches nothing; a dead one's is taken over.

Same data dir: the station lock. A shared store (both engines): the station's row, refused while its
heartbeat is fresh (``OFFLINE_AFTER_S``) and its server may still run. Recovery (M2): a trial ends at its
last sample, not at the restart.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from datetime import timedelta
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select, update

from sinusim.controller.params import RigParams
from sinusim.server.app import StartupError, create_app
from sinusim.server.schemas import TrialCreate
from sinusim.server.startup import StationLock, StationLockedError, lock_path, recover_trials
from sinusim.server.storage import RESTART_EVENT, StationInUseError, Store, open_store, utc_now
from sinusim.server.storage.stations import OFFLINE_AFTER_S
from sinusim.server.storage.tables import stations
from tests.server.conftest import make_settings


def _row(t: float) -> tuple:
    return (t, -0.01, -0.011, 0.5, 0.2, 0.2, 0, "no_contact", 0.0, 0.01, "optimal")


def _station_row(store: Store, name: str):  # type: ignore[no-untyped-def]
    with store.engine.connect() as conn:
        return conn.execute(select(stations).where(stations.c.name == name)).one()


def _age_heartbeat(store: Store, name: str, seconds: float) -> None:
    with store.engine.begin() as conn:
        conn.execute(update(stations).where(stations.c.name == name)
                     .values(heartbeat_at=utc_now() - timedelta(seconds=seconds)))


def _running_trial(store: Store, *, started_ago_s: float = 0.0, samples: int = 0) -> int:
    trial = store.create_trial(TrialCreate(subject="live"), RigParams())
    store.claim_trial(trial.id)
    store.set_trial_state(trial.id, "running", started_at=utc_now() - timedelta(seconds=started_ago_s),
                          rate_hz=200.0)
    if samples:
        store.add_samples(trial.id, 0, [_row(k * 0.005) for k in range(samples)])
    return trial.id


def test_the_station_lock_is_exclusive_per_data_dir_and_station(tmp_path: Path) -> None:
    first = StationLock(tmp_path, "rig a/1")
    try:
        with pytest.raises(StationLockedError) as refused:
            StationLock(tmp_path, "rig a/1")  # flock: refused even within one process
        text = str(refused.value)
        assert str(os.getpid()) in text and str(tmp_path) in text and "'rig a/1'" in text
        other = StationLock(tmp_path, "rig-b")  # another station of the same data dir
        other.release()
        assert lock_path(tmp_path, "rig a/1").parent == tmp_path and "/" not in lock_path(tmp_path, "rig a/1").name
    finally:
        first.release()
    StationLock(tmp_path, "rig a/1").release()  # free again once released


def test_a_second_app_of_a_live_station_is_refused_and_leaves_its_trial_alone(tmp_path: Path) -> None:
    with TestClient(create_app(make_settings(tmp_path, station="rig"))) as a:
        trial_id = a.post("/api/trials", json={"subject": "dup"}).json()["id"]
        assert a.post(f"/api/trials/{trial_id}/start").status_code == 200
        store: Store = a.app.state.store  # type: ignore[attr-defined]
        row = _station_row(store, "rig")
        with pytest.raises(StartupError, match=r"station 'rig' is already served .* by process \d+"):
            with TestClient(create_app(make_settings(tmp_path, station="rig", port=9999))):
                pass
        assert a.get(f"/api/trials/{trial_id}").json()["state"] == "running"
        assert _station_row(store, "rig") == row  # neither taken over nor marked stopped
        stopped = a.post(f"/api/trials/{trial_id}/stop")
        assert stopped.status_code == 200 and stopped.json()["state"] == "completed"
        assert RESTART_EVENT not in [e["detail"] for e in stopped.json()["events"]]
    with TestClient(create_app(make_settings(tmp_path, station="rig"))) as again:  # released at a clean stop
        assert again.get("/api/health").status_code == 200


def test_a_station_alive_elsewhere_is_refused_and_a_stale_one_recovered(store_url: str, tmp_path: Path) -> None:
    """Two machines claiming one station name on a shared store: refused while its heartbeat is fresh."""
    elsewhere = open_store(store_url, station="rig")
    elsewhere.claim_station(url="http://rig.lab:8000/", host="another-machine", pid=4242)
    trial_id = _running_trial(elsewhere)
    before = _station_row(elsewhere, "rig")
    with pytest.raises(StartupError, match="station 'rig' is in use.*another-machine.*4242"):
        with TestClient(create_app(make_settings(tmp_path, store=store_url, station="rig"))):
            pass
    assert elsewhere.get_trial(trial_id).state == "running"
    assert _station_row(elsewhere, "rig") == before
    _age_heartbeat(elsewhere, "rig", OFFLINE_AFTER_S + 1)  # that server crashed: its heartbeat went stale
    with TestClient(create_app(make_settings(tmp_path, store=store_url, station="rig"))) as c:
        record = c.get(f"/api/trials/{trial_id}").json()
        assert record["state"] == "aborted" and record["events"][-1]["detail"] == RESTART_EVENT
        row = _station_row(elsewhere, "rig")
        assert (row.host, row.pid, row.url) == (socket.gethostname(), os.getpid(), "http://127.0.0.1:8000/")
    elsewhere.heartbeat()  # the old server, back from a partition, does not beat over the new owner's row
    elsewhere.station_stopped()
    assert _station_row(elsewhere, "rig").host == socket.gethostname()


def test_a_killed_server_on_this_host_is_taken_over_at_once(store_url: str, tmp_path: Path) -> None:
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    dead_pid = int(dead.stdout)  # a process that no longer exists
    crashed = open_store(store_url, station="rig")
    crashed.claim_station(url="http://x/", host=socket.gethostname(), pid=dead_pid)
    trial_id = _running_trial(crashed)
    with TestClient(create_app(make_settings(tmp_path, store=store_url, station="rig"))) as c:
        assert c.get(f"/api/trials/{trial_id}").json()["state"] == "aborted"  # heartbeat fresh, process gone


def test_claim_station_refuses_while_alive_and_writes_nothing(store_url: str) -> None:
    a = open_store(store_url, station="st")
    a.claim_station(url="http://a/", host="host-a", pid=1)
    b = open_store(store_url, station="st")
    with pytest.raises(StationInUseError, match=f"taken over {OFFLINE_AFTER_S:g} s after its last heartbeat"):
        b.claim_station(url="http://b/", host="host-b", pid=2)
    assert _station_row(a, "st").url == "http://a/"
    a.station_stopped()  # a clean stop frees it at once
    b.claim_station(url="http://b/", host="host-b", pid=2)
    assert _station_row(a, "st").url == "http://b/"


def test_a_recovered_trial_ends_at_its_last_sample_not_at_the_restart(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path}/k.db"
    store = open_store(url, station="rig")
    trial_id = _running_trial(store, started_ago_s=3600.0, samples=801)  # 4.0 s of samples, an hour ago
    empty_id = _running_trial(open_store(url, station="rig-2"), started_ago_s=600.0)
    store.close()
    again = open_store(url, station="rig")
    assert recover_trials(again, rate_hz=200.0) == [trial_id]
    record = again.get_trial(trial_id)
    assert record.started_at is not None and record.ended_at is not None
    assert record.duration_s == pytest.approx(4.0)
    assert (record.ended_at - record.started_at).total_seconds() == pytest.approx(4.0)
    assert record.events[-1].detail == RESTART_EVENT and record.events[-1].t == pytest.approx(4.0)
    other = open_store(url, station="rig-2")
    assert recover_trials(other, rate_hz=200.0) == [empty_id]
    empty = other.get_trial(empty_id)
    assert empty.duration_s == 0.0 and empty.ended_at == empty.started_at  # no samples: it ends where it began

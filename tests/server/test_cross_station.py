"""A trial running on another station (QA H2): refused here, never broken there; the writer survives any error.

The other station is a store of its own in the test (the station row of a server on another machine); the
writer tests make its database refuse a trial's rows the way a deleted trial does (a foreign key).
"""

from __future__ import annotations

import threading
import time
from datetime import timedelta
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import delete, update

from sinusim.controller.params import RigParams
from sinusim.server.app import create_app
from sinusim.server.schemas import EventCreate, TrialCreate
from sinusim.server.storage import SampleWriter, Store, open_store, utc_now
from sinusim.server.storage.tables import stations, trials
from tests.helpers import wait_until
from tests.server.conftest import AUTH, make_settings


def _row(t: float) -> tuple:
    return (t, -0.01, -0.011, 0.5, 0.2, 0.2, 0, "no_contact", 0.0, 0.01, "optimal")


def test_a_trial_running_on_another_station_cannot_be_deleted_stopped_or_aborted_here(
        store_url: str, tmp_path: Path) -> None:
    other = open_store(store_url, station="rig-b")
    other.claim_station(url="http://rig-b.lab:8000/", host="rig-b", pid=1)
    theirs = other.create_trial(TrialCreate(subject="onB"), RigParams())
    other.claim_trial(theirs.id)
    with TestClient(create_app(make_settings(tmp_path, store=store_url, station="rig-a"))) as a:
        other.heartbeat()  # rig-b's server beats (it is not run here)
        for method, path, headers in (("delete", f"/api/trials/{theirs.id}", AUTH),
                                      ("post", f"/api/trials/{theirs.id}/abort", {}),
                                      ("post", f"/api/trials/{theirs.id}/stop", {})):
            answer = a.request(method, path, headers=headers)
            assert answer.status_code == 409, (method, path, answer.text)
            assert answer.json()["detail"] == (
                f"trial {theirs.id} is running on station rig-b: stop or abort it there")
        assert other.get_trial(theirs.id).state == "running" and other.events(theirs.id) == []
        with other.engine.begin() as conn:  # rig-b crashed: offline, its next start recovers the trial
            conn.execute(update(stations).where(stations.c.name == "rig-b")
                         .values(heartbeat_at=utc_now() - timedelta(seconds=60)))
        answer = a.delete(f"/api/trials/{theirs.id}", headers=AUTH)
        assert answer.status_code == 409 and "rig-b, which is offline" in answer.json()["detail"]
        assert "sinusim serve --station rig-b" in answer.json()["detail"]
        # a running trial of this very station is refused by the store too, not only by the runtime's check
        mine = a.post("/api/trials", json={"subject": "onA"}).json()["id"]
        assert a.post(f"/api/trials/{mine}/start").status_code == 200
        assert a.delete(f"/api/trials/{mine}", headers=AUTH).status_code == 409
        assert a.post(f"/api/trials/{mine}/abort").json()["state"] == "aborted"
        assert a.delete(f"/api/trials/{mine}", headers=AUTH).status_code == 204
    assert other.get_trial(theirs.id).state == "running"


def test_a_trial_deleted_under_the_writer_is_ended_and_the_next_one_records(store_url: str, tmp_path: Path) -> None:
    """What the QA probe did to station B: its trial deleted behind it (here straight in the database)."""
    caught: list[BaseException] = []
    previous_hook = threading.excepthook
    threading.excepthook = lambda args: caught.append(args.exc_value)  # type: ignore[assignment,arg-type]
    try:
        with TestClient(create_app(make_settings(tmp_path, store=store_url, station="rig-b"))) as b:
            store: Store = b.app.state.store  # type: ignore[attr-defined]
            runtime = b.app.state.runtime  # type: ignore[attr-defined]
            doomed = b.post("/api/trials", json={"subject": "doomed"}).json()["id"]
            assert b.post(f"/api/trials/{doomed}/start").status_code == 200
            assert wait_until(lambda: store.get_trial(doomed).sample_count > 50, 10.0)
            with store.engine.begin() as conn:
                conn.execute(delete(trials).where(trials.c.id == doomed))
            assert wait_until(lambda: runtime.active_trial_id is None, 5.0), "the trial was not ended"
            # rows of the deleted trial still queued are dropped after it ends: read health once they are gone
            assert wait_until(lambda: runtime.writer.pending == 0, 5.0)
            health = b.get("/api/health").json()
            assert health["status"] == "fault" and health["storage"]["state"] == "fault"
            assert f"trial {doomed}" in health["storage"]["reason"]
            assert "not recorded" in health["storage"]["reason"]
            assert runtime.writer._thread.is_alive()
            assert runtime.writer.dropped > 0
            assert health["storage"]["dropped_samples"] == runtime.writer.dropped  # counted where a monitor reads
            assert runtime.snapshot().u_n is not None  # the loop runs on
            nxt = b.post("/api/trials", json={"subject": "next"}).json()["id"]
            assert b.post(f"/api/trials/{nxt}/start").status_code == 200
            assert wait_until(lambda: store.get_trial(nxt).sample_count > 50, 10.0), "the next trial records nothing"
            stopped = b.post(f"/api/trials/{nxt}/stop")
            assert stopped.status_code == 200 and stopped.json()["state"] == "completed"
            assert [e["kind"] for e in stopped.json()["events"]][:1] == ["started"]
            assert b.get("/api/health").json()["storage"]["pending_samples"] < 1000
    finally:
        threading.excepthook = previous_hook
    assert caught == []


class _Sink:
    """A store that refuses one trial's rows (as a foreign key does), or blocks every write until released."""

    def __init__(self, refuse: int | None = None) -> None:
        self.refuse = refuse
        self.written: dict[int, int] = {}
        self.events: list[EventCreate] = []
        self.gate = threading.Event()
        self.gate.set()

    def add_batch(self, new_samples, new_events) -> None:  # type: ignore[no-untyped-def]
        self.gate.wait(10)
        if self.refuse in new_samples or any(e.trial_id == self.refuse for e in new_events):
            raise RuntimeError("FOREIGN KEY constraint failed\n[SQL: INSERT INTO samples ...]")
        for tid, (_, rows) in new_samples.items():
            self.written[tid] = self.written.get(tid, 0) + len(rows)
        self.events += new_events


def test_the_writer_drops_only_the_rows_that_cannot_be_written_and_goes_on() -> None:
    sink, lost = _Sink(refuse=2), []
    writer = SampleWriter(sink, on_lost=lambda reason, tid: lost.append((tid, reason)))  # type: ignore[arg-type]
    writer.start()
    try:
        for k in range(100):
            writer.append_sample(1, _row(k * 0.005))
            writer.append_sample(2, _row(k * 0.005))
        writer.append_event(EventCreate(trial_id=2, t=0.1, kind="params", detail="x"))
        writer.append_event(EventCreate(trial_id=1, t=0.1, kind="params", detail="y"))
        assert writer.flush()
        assert sink.written == {1: 100} and [e.trial_id for e in sink.events] == [1]
        assert writer.dropped == 100 and writer.dropped_events == 1 and writer.pending == 0
        assert lost and {tid for tid, _ in lost} == {2} and "FOREIGN KEY constraint failed" in lost[0][1]
        assert "trial 2" in writer.problem and "100 samples and 1 events not recorded" in writer.problem
        assert writer._thread is not None and writer._thread.is_alive()
        writer.append_sample(1, _row(1.0))
        assert writer.flush() and sink.written == {1: 101}
    finally:
        writer.stop()


def test_the_writer_queue_is_bounded_and_an_overflow_is_counted_and_reported() -> None:
    sink, faults = _Sink(), []
    sink.gate.clear()  # the database call hangs
    writer = SampleWriter(sink, max_pending=100, on_fault=faults.append)  # type: ignore[arg-type]
    writer.start()
    try:
        for k in range(350):
            writer.append_sample(1, _row(k * 0.005))
            time.sleep(0.0002)
        assert writer.pending <= 100 and writer.dropped >= 250
        assert len(faults) == 1 and "more than 100 samples" in faults[0]  # once per incident
        assert "not recorded" in writer.problem
        writer.append_event(EventCreate(trial_id=1, t=2.0, kind="aborted", detail="closing"))  # events still fit
        sink.gate.set()
        assert writer.flush()
        assert sink.written[1] + writer.dropped == 350 and sink.events[-1].detail == "closing"
    finally:
        sink.gate.set()
        writer.stop()


def test_the_writer_thread_survives_a_bug_and_reports_it(caplog: pytest.LogCaptureFixture) -> None:
    class Broken:
        calls = 0

        def add_batch(self, new_samples, new_events) -> None:  # type: ignore[no-untyped-def]
            Broken.calls += 1

    writer = SampleWriter(Broken())  # type: ignore[arg-type]
    writer._take_queue = lambda: 1 / 0  # type: ignore[method-assign]  # a bug in the writer itself
    writer.start()
    try:
        assert wait_until(lambda: "ZeroDivisionError" in writer.fault, 2.0)
        assert writer._thread is not None and writer._thread.is_alive()
        assert "sample writer error" in writer.problem
    finally:
        writer._take_queue = lambda: None  # type: ignore[method-assign]
        writer.stop()
    assert sum("unexpected error" in r.getMessage() for r in caplog.records) == 1  # logged once, not per retry


def test_a_database_that_does_not_answer_is_reported_while_it_lasts(monkeypatch: pytest.MonkeyPatch) -> None:
    import sinusim.server.storage.writer as writer_module

    release = threading.Event()

    class Hung:
        def add_batch(self, new_samples, new_events) -> None:  # type: ignore[no-untyped-def]
            release.wait(10.0)

    monkeypatch.setattr(writer_module, "ANSWER_WITHIN_S", 0.2)
    writer = SampleWriter(Hung())  # type: ignore[arg-type]
    writer.start()
    try:
        writer.append_event(EventCreate(trial_id=1, kind="note", detail="x", t=0.0))
        assert wait_until(lambda: "has not answered a write" in writer.problem, 3.0)
        release.set()
        assert wait_until(lambda: writer.problem == "", 3.0)
    finally:
        release.set()
        writer.stop()

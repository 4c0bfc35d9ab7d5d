"""Storage failures while a trial runs (#16 items 2 and 3): alarm, abort with a `storage:` event, samples kept.

A full disk is SQLite's own SQLITE_FULL (``max_page_count`` at the current size: the error a full disk
gives), a read-only database SQLITE_READONLY (``query_only``), a lock a real second process holding the
write lock; the file deleted or replaced is done to the file itself.
"""

from __future__ import annotations

import logging
import os
import sqlite3
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import event

from sinusim.server.app import create_app
from sinusim.server.storage import Store
from tests.helpers import wait_until
from tests.server.conftest import make_settings


@pytest.fixture
def rig(tmp_path: Path) -> Iterator[TestClient]:
    with TestClient(create_app(make_settings(tmp_path, station="rig-f"))) as c:
        yield c


def _on_every_connection(store: Store, sql: str) -> Callable[[], None]:
    """Run ``sql`` on every new connection of the store (the pool is emptied); returns the undo."""

    def hook(dbapi_conn: sqlite3.Connection, _record: object) -> None:
        dbapi_conn.execute(sql)

    event.listen(store.engine, "connect", hook)
    store.engine.dispose()

    def undo() -> None:
        event.remove(store.engine, "connect", hook)
        store.engine.dispose()

    return undo


def _start(c: TestClient) -> int:
    trial_id = c.post("/api/trials", json={"subject": "disk"}).json()["id"]
    assert c.post(f"/api/trials/{trial_id}/start").status_code == 200
    store: Store = c.app.state.store  # type: ignore[attr-defined]
    assert wait_until(lambda: store.get_trial(trial_id).sample_count >= 100, 10.0)
    return trial_id


def _storage_logs(caplog: pytest.LogCaptureFixture) -> tuple[list[str], list[logging.LogRecord]]:
    faults = [r.getMessage() for r in caplog.records if r.getMessage().startswith("storage fault")]
    tracebacks = [r for r in caplog.records if r.exc_info]
    return faults, tracebacks


def _lock_in_another_process(path: Path) -> subprocess.Popen[str]:
    code = ("import sqlite3, sys, time\n"
            f"db = sqlite3.connect({str(path)!r}, isolation_level=None)\n"
            "db.execute('BEGIN IMMEDIATE')\nprint('locked', flush=True)\ntime.sleep(60)\n")
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None and proc.stdout.readline().strip() == "locked"
    return proc


@pytest.mark.slow
@pytest.mark.parametrize("fault", ["disk full", "read-only database", "database locked by another process"])
def test_a_failing_database_aborts_the_trial_with_one_alarm_and_keeps_its_samples(
        fault: str, rig: TestClient, tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.INFO, logger="sinusim")
    store: Store = rig.app.state.store  # type: ignore[attr-defined]
    trial_id = _start(rig)
    lock: subprocess.Popen[str] | None = None
    if fault == "disk full":
        undo = _on_every_connection(store, "PRAGMA max_page_count = 1")  # clamped to the size now: no page more
    elif fault == "read-only database":
        undo = _on_every_connection(store, "PRAGMA query_only = 1")
    else:
        lock = _lock_in_another_process(tmp_path / "sinusim.db")
        undo = lock.kill
    before = len(store.samples(trial_id))
    assert wait_until(lambda: rig.get("/api/health").json()["status"] == "fault", 10.0)
    health = rig.get("/api/health").json()
    assert health["storage"]["state"] == "fault" and health["storage"]["reason"].startswith(fault)
    assert wait_until(lambda: rig.app.state.runtime.active_trial_id is None, 5.0)  # type: ignore[attr-defined]
    refused = rig.post("/api/trials", json={"subject": "x"})
    if fault != "disk full":  # on a full disk a small row may still fit in a free page, and that is fine
        assert refused.status_code == 503 and refused.json()["detail"].startswith(f"storage: {fault}")
    assert rig.get("/api/health").json()["storage"]["state"] == "fault"
    time.sleep(2.5)  # the writer retries each second meanwhile: still one alarm
    undo()
    if lock is not None:
        lock.wait(5)
    assert wait_until(lambda: store.get_trial(trial_id).state == "aborted", 10.0)
    record = store.get_trial(trial_id)
    storage_events = [e for e in record.events if e.kind == "storage"]
    assert len(storage_events) == 1 and storage_events[0].detail.startswith(f"storage: {fault}")
    assert record.sample_count == len(store.samples(trial_id)) >= before > 0
    assert record.metrics is not None  # computed from the samples kept
    assert wait_until(lambda: rig.get("/api/health").json()["storage"]["state"] == "ok", 5.0)
    faults, tracebacks = _storage_logs(caplog)
    assert len(faults) == 1 and fault in faults[0] and tracebacks == []
    assert rig.post("/api/trials", json={"subject": "again"}).status_code == 201


@pytest.mark.slow
@pytest.mark.parametrize("how", ["deleted", "replaced"])
def test_a_database_file_deleted_or_replaced_is_a_fault_and_never_recreated(
        how: str, rig: TestClient, tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.INFO, logger="sinusim")
    path = tmp_path / "sinusim.db"
    _start(rig)
    if how == "deleted":
        for suffix in ("", "-wal", "-shm"):
            Path(f"{path}{suffix}").unlink(missing_ok=True)
    else:
        other = tmp_path / "other.db"
        sqlite3.connect(other).execute("CREATE TABLE unrelated (x)").connection.commit()
        for suffix in ("-wal", "-shm"):  # as a restore of a backup would: the old WAL would replay over it
            Path(f"{path}{suffix}").unlink(missing_ok=True)
        os.replace(other, path)
    assert wait_until(lambda: rig.get("/api/health").json()["status"] == "fault", 10.0)
    health = rig.get("/api/health").json()
    assert health["storage"]["state"] == "fault" and f"was {how}" in health["storage"]["reason"]
    # the writer's next batch (10 ms) finds it too and aborts the trial; health may have seen it first
    assert wait_until(lambda: rig.app.state.runtime.active_trial_id is None, 5.0)  # type: ignore[attr-defined]
    for response in (rig.post("/api/trials", json={"subject": "x"}), rig.get("/api/trials")):
        assert response.status_code == 503 and f"was {how}" in response.json()["detail"]
    assert rig.get("/api/health").status_code == 200
    time.sleep(1.5)
    if how == "deleted":
        assert not path.exists()  # no empty database behind the running server
    else:
        db = sqlite3.connect(path)
        assert [r[0] for r in db.execute("SELECT name FROM sqlite_master")] == ["unrelated"]  # left untouched
    faults, tracebacks = _storage_logs(caplog)
    assert len(faults) == 1 and tracebacks == []

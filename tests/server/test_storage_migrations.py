"""Schema migrations: the old schema upgraded with its data, a newer schema refused, one head, file modes."""

from __future__ import annotations

import json
import os
import sqlite3
import stat
import subprocess
import sys
import threading
from pathlib import Path

import pytest
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from sqlalchemy import create_engine, text

from sinusim.controller.assessment.proficiency import METRIC_KEYS
from sinusim.controller.params import RigParams
from sinusim.server.storage import SchemaTooNewError, open_store
from sinusim.server.storage.migrate import head_revision
from sinusim.server.storage.tables import metadata
from tests.helpers import free_port

# The schema SinuSim 0.1 made with hand-written SQL, before migrations (server/storage.py then).
LEGACY_SCHEMA = """
CREATE TABLE IF NOT EXISTS trials (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    subject TEXT NOT NULL, condition TEXT NOT NULL, notes TEXT NOT NULL,
    state TEXT NOT NULL, created_at TEXT NOT NULL, started_at TEXT, ended_at TEXT,
    params TEXT NOT NULL, metrics TEXT
);
CREATE INDEX IF NOT EXISTS trials_subject ON trials(subject);
CREATE INDEX IF NOT EXISTS trials_state ON trials(state);
CREATE TABLE IF NOT EXISTS events (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    trial_id INTEGER NOT NULL REFERENCES trials(id) ON DELETE CASCADE,
    t REAL NOT NULL, kind TEXT NOT NULL, detail TEXT NOT NULL
);
CREATE INDEX IF NOT EXISTS events_trial ON events(trial_id);
CREATE TABLE IF NOT EXISTS samples (
    trial_id INTEGER NOT NULL REFERENCES trials(id) ON DELETE CASCADE,
    step INTEGER NOT NULL,
    t REAL NOT NULL, position_m REAL, reference_m REAL, force_n REAL, u_n REAL,
    u_requested_n REAL, region INTEGER, phase TEXT, tissue_force_n REAL, solve_ms REAL, status TEXT,
    PRIMARY KEY (trial_id, step)
) WITHOUT ROWID;
CREATE TABLE IF NOT EXISTS presets (
    name TEXT PRIMARY KEY, created_at TEXT NOT NULL, params TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS subjects (
    id INTEGER PRIMARY KEY AUTOINCREMENT, name TEXT NOT NULL UNIQUE, arm_params TEXT NOT NULL
);
"""

CALIBRATION = {
    "arm": {"mass_kg": 0.89, "k1_n_per_m": 30.0, "k2_n_per_m": 36.99, "b1_n_s_per_m": 9.0, "b2_n_s_per_m": 10.64},
    "converged": True, "fit_percent": 97.0, "relative_std": {"mass_kg": 0.01}, "ambiguity": 0.0, "alternative": None,
    "rls_relative_change": 0.0, "samples": 4000, "duration_s": 20.0, "amplitude_n": 2.0, "rate_hz": 200.0,
    "calibrated_at": "2026-10-01T09:00:00+00:00", "applied": True, "detail": "applied",
}


def _legacy_db(path: Path) -> None:
    db = sqlite3.connect(path)
    db.executescript(LEGACY_SCHEMA)
    params = RigParams().model_dump_json()
    db.execute("INSERT INTO trials (subject, condition, notes, state, created_at, started_at, ended_at, params) "
               "VALUES ('ann', 'c', '', 'completed', '2026-10-01T10:00:00+00:00', '2026-10-01T10:00:01+00:00', "
               "'2026-10-01T10:00:31.500000+00:00', ?)", (params,))
    db.executemany("INSERT INTO samples (trial_id, step, t, position_m) VALUES (1, ?, ?, 0.0)",
                   [(k, k * 0.005) for k in range(40)])
    db.execute("INSERT INTO events (trial_id, t, kind, detail) VALUES (1, 0.0, 'started', 'x')")
    db.execute("INSERT INTO presets VALUES ('p', '2026-10-01T10:00:00+00:00', ?)", (params,))
    db.execute("INSERT INTO subjects (name, arm_params) VALUES ('ann', ?), ('bob', 'null')", (json.dumps(CALIBRATION),))
    db.commit()
    db.close()


def test_a_database_from_before_migrations_is_upgraded_with_its_data(tmp_path: Path) -> None:
    path = tmp_path / "old.db"
    _legacy_db(path)
    path.chmod(0o644)
    store = open_store(f"sqlite:///{path}", station="rig-1")
    assert (store.revision_before, store.revision) == ("0001", head_revision())
    assert store.adopt_unassigned() == 1
    trial = store.get_trial(1)
    assert trial.station == "rig-1" and trial.sample_count == 40 and trial.duration_s == pytest.approx(30.5)
    assert [e.kind for e in trial.events] == ["started"] and len(store.samples(1)) == 40
    assert store.get_preset("p") == RigParams()
    ann, bob = store.list_subjects()
    assert ann.calibration is not None and ann.calibration.fit_percent == 97.0 and bob.calibration is None
    assert store.calibrations(ann.id)[0].station == "rig-1"
    assert stat.S_IMODE(path.stat().st_mode) == 0o600  # tightened from 0644
    store.close()
    assert open_store(f"sqlite:///{path}", station="rig-1").revision_before == head_revision()  # idempotent


def test_a_database_newer_than_this_sinusim_is_refused(store_url: str) -> None:
    open_store(store_url).close()
    eng = create_engine(store_url.replace("postgresql://", "postgresql+psycopg://"))
    with eng.begin() as conn:
        conn.execute(text("UPDATE alembic_version SET version_num = '9999'"))
    eng.dispose()
    with pytest.raises(SchemaTooNewError, match="schema revision 9999, newer than this SinuSim") as err:
        open_store(store_url)
    assert len(str(err.value).splitlines()) == 1 and "upgrade SinuSim" in str(err.value)


def test_serve_refuses_a_newer_database_in_one_line(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path}/new.db"
    open_store(url).close()
    db = sqlite3.connect(tmp_path / "new.db")
    db.execute("UPDATE alembic_version SET version_num = '9999'")
    db.commit()
    db.close()
    proc = subprocess.run(
        [sys.executable, "-m", "sinusim.cli", "serve", "--store", url, "--port", str(free_port()), "--viser-port", "0",
         "--data-dir", str(tmp_path)], capture_output=True, text=True, timeout=120,
        env={**os.environ, "SINUSIM_INSTRUCTOR_TOKEN": "t"})
    assert proc.returncode == 2
    errors = [line for line in proc.stderr.splitlines() if "ERROR" in line]
    assert len(errors) == 1 and "newer than this SinuSim" in errors[0] and "Traceback" not in proc.stderr


def test_the_migrations_have_one_head() -> None:
    assert head_revision() == "0005"


def test_the_migrations_make_the_tables_the_code_describes(store_url: str) -> None:
    store = open_store(store_url)
    with store.engine.connect() as conn:
        diffs = compare_metadata(MigrationContext.configure(conn, opts={"compare_type": False}), metadata)
    assert diffs == []


def test_stations_starting_together_on_an_empty_postgresql_migrate_once(pg_cluster) -> None:  # type: ignore[no-untyped-def]
    url = pg_cluster.create_database()
    results: list[object] = []

    def start(name: str) -> None:
        try:
            results.append(open_store(url, station=name).revision)
        except Exception as exc:  # noqa: BLE001 - collected for the assertion
            results.append(exc)

    threads = [threading.Thread(target=start, args=(f"s{i}",)) for i in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert results == [head_revision()] * 3


def test_database_files_are_private(tmp_path: Path) -> None:
    store = open_store(f"sqlite:///{tmp_path}/p.db")
    store.list_trials()  # WAL and shared-memory files exist once a connection used the database
    for suffix in ("", "-wal", "-shm"):
        path = Path(f"{tmp_path}/p.db{suffix}")
        assert path.exists() and stat.S_IMODE(path.stat().st_mode) == 0o600, suffix


def test_0003_backfills_the_metric_values_of_existing_trials(store_url: str) -> None:
    from alembic import command

    from sinusim.server.storage.engine import make_engine, parse_store_url
    from sinusim.server.storage.migrate import alembic_config

    engine, _ = make_engine(parse_store_url(store_url))
    cfg = alembic_config()
    with engine.begin() as conn:
        cfg.attributes["connection"] = conn
        command.upgrade(cfg, "0002")
        metrics = {"peak_force_n": 6.5, "fracture_detected": True, "controller": "pd"}
        conn.execute(text("INSERT INTO trials (subject, condition, notes, state, created_at, params, metrics, station) "
                          "VALUES ('ann', '', '', 'completed', :t, :p, :m, 'rig')"),
                     {"t": "2026-10-01T10:00:00.000000+00:00", "p": RigParams().model_dump_json(),
                      "m": json.dumps(metrics)})
    engine.dispose()
    store = open_store(store_url, station="rig")
    assert (store.revision_before, store.revision) == ("0002", head_revision())
    with store.engine.connect() as conn:
        assert {k: v for k, v in conn.execute(text("SELECT key, value FROM metric_values"))} == {
            "peak_force_n": 6.5, "fracture_detected": 1.0}  # numbers and booleans; text is not a value


def test_0005_backfills_the_scores_of_existing_trials(store_url: str) -> None:
    import random

    from alembic import command

    from sinusim.bench.storage import _trainee
    from sinusim.server.schemas import TrialMetrics
    from sinusim.server.storage.engine import make_engine, parse_store_url
    from sinusim.server.storage.migrate import alembic_config

    trainee = _trainee(random.Random(1)).model_dump(mode="json")
    rig = {"rmsd_percent": 1.5, "max_abs_u": 5.0, "u_max": 10.0, "constraint_violations": 0,
           "fracture_detected": True, "fracture_time_s": 2.0, "fracture_force_n": 6.0, "plunge_depth_mm": 1.0,
           "peak_force_n": 7.0, "solve_ms_median": 0.05, "solve_ms_p99": 0.2, "fallbacks": 0, "controller": "pd",
           "model": "derived", "rate_hz": 1000.0}
    engine, _ = make_engine(parse_store_url(store_url))
    cfg = alembic_config()
    with engine.begin() as conn:
        cfg.attributes["connection"] = conn
        command.upgrade(cfg, "0004")
        for i, (state, metrics) in enumerate([
                ("completed", {**rig, "trainee": trainee}), ("completed", rig),  # judged; ran before trainee metrics
                ("aborted", {**rig, "trainee": trainee}), ("completed", {"peak_force_n": "x"}),  # not completed; bad
                ("completed", {**rig, "trainee": trainee})]):
            conn.execute(text("INSERT INTO trials (subject, condition, notes, state, created_at, params, metrics, "
                              "station) VALUES ('ann', '', '', :s, :t, :p, :m, 'rig')"),
                         {"s": state, "t": f"2026-10-01T10:00:0{5 - i}.000000+00:00",
                          "p": RigParams().model_dump_json(), "m": json.dumps(metrics)})
    engine.dispose()
    store = open_store(store_url, station="rig")
    assert (store.revision_before, store.revision) == ("0004", head_revision())
    changes = store.score_changes(0)
    assert changes is not None and changes.version == 2 and changes.count == 2
    assert [(r.trial_id, r.version) for r in changes.rows] == [(5, 1), (1, 2)]  # oldest first
    want = TrialMetrics.model_validate({**rig, "trainee": trainee}).trainee
    assert changes.rows[1].status == want.status and changes.rows[1].rmsd_percent == 1.5
    assert changes.rows[1].values == tuple(getattr(want, k) for k in METRIC_KEYS)
    assert changes.rows[1].created_at == store.get_trial(1).created_at
    assert store.score_changes(2) is None


def test_a_lab_database_connection_notices_a_silent_peer(pg_cluster) -> None:  # type: ignore[no-untyped-def]
    """Over TCP, a lab server gone silent would otherwise hang every query for the kernel's minutes to hours."""
    from sinusim.server.storage.engine import make_engine, parse_store_url

    engine, _ = make_engine(parse_store_url(pg_cluster.create_database()))
    try:
        with engine.connect() as conn:
            params = conn.connection.dbapi_connection.info.get_parameters()  # type: ignore[union-attr]
    finally:
        engine.dispose()
    assert {k: params.get(k) for k in ("keepalives", "keepalives_idle", "keepalives_interval", "keepalives_count",
                                        "tcp_user_timeout")} == {
        "keepalives": "1", "keepalives_idle": "5", "keepalives_interval": "2", "keepalives_count": "3",
        "tcp_user_timeout": "10000"}

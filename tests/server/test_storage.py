"""SqliteStore and SampleWriter: CRUD, WAL, batching, restart recovery."""

from __future__ import annotations

import sqlite3
from pathlib import Path

import pytest

from sinusim.controller.params import RigParams
from sinusim.server.schemas import EventCreate, TrialCreate
from sinusim.server.storage import RESTART_EVENT, NotFoundError, SampleWriter, open_store, utc_now


def _row(t: float) -> tuple:
    return (t, -0.01, -0.011, 0.5, 0.2, 0.2, 0, "no_contact", 0.0, 0.01, "optimal")


def test_open_store_urls(tmp_path: Path) -> None:
    store = open_store(f"sqlite:///{tmp_path}/a/b.db")
    mode = sqlite3.connect(tmp_path / "a" / "b.db").execute("PRAGMA journal_mode").fetchone()[0]
    assert mode == "wal" and store.list_trials() == ([], 0)
    with pytest.raises(ValueError, match="unsupported"):
        open_store("postgresql://localhost/x")
    with pytest.raises(ValueError, match="sqlite"):
        open_store("sqlite:///")


def test_writer_batches_samples_and_events(tmp_path: Path) -> None:
    store = open_store(f"sqlite:///{tmp_path}/s.db")
    trial = store.create_trial(TrialCreate(subject="s1"), RigParams())
    writer = SampleWriter(store)
    writer.start()
    for k in range(500):
        writer.append_sample(trial.id, _row(k * 0.005))
    writer.append_event(EventCreate(trial_id=trial.id, t=1.0, kind="params", detail="x"))
    writer.flush()
    assert len(store.samples(trial.id)) == 500
    assert len(store.samples(trial.id, every=10)) == 50
    assert [e.kind for e in store.events(trial.id)] == ["params"]
    writer.stop()
    with pytest.raises(ValueError):
        SampleWriter(store, flush_every_s=0.2)


def test_restart_marks_running_trials_aborted_and_keeps_samples(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path}/r.db"
    store = open_store(url)
    trial = store.create_trial(TrialCreate(subject="s"), RigParams())
    done = store.create_trial(TrialCreate(subject="s"), RigParams())
    store.set_trial_state(trial.id, "running", started_at=utc_now())
    store.set_trial_state(done.id, "completed")
    store.add_samples(trial.id, 0, [_row(0.0), _row(0.005), _row(0.010)])
    del store  # as if the process died: no clean shutdown
    again = open_store(url)
    assert again.recover_running() == [trial.id]
    recovered = again.get_trial(trial.id)
    assert recovered.state == "aborted" and recovered.sample_count == 3 and recovered.ended_at is not None
    assert recovered.events[-1].detail == RESTART_EVENT and recovered.events[-1].t == pytest.approx(0.010)
    assert again.get_trial(done.id).state == "completed"
    assert again.recover_running() == []


def test_trials_filters_pages_and_delete(tmp_path: Path) -> None:
    store = open_store(f"sqlite:///{tmp_path}/f.db")
    ids = [store.create_trial(TrialCreate(subject=f"s{i % 2}"), RigParams()).id for i in range(5)]
    items, total = store.list_trials(subject="s0")
    assert total == 3 and [t.id for t in items] == [ids[4], ids[2], ids[0]]
    items, total = store.list_trials(offset=1, limit=2)
    assert total == 5 and [t.id for t in items] == [ids[3], ids[2]]
    assert store.list_trials(state="running") == ([], 0)
    store.delete_trial(ids[0])
    with pytest.raises(NotFoundError):
        store.get_trial(ids[0])
    with pytest.raises(NotFoundError):
        store.delete_trial(ids[0])


def test_presets_round_trip(tmp_path: Path) -> None:
    store = open_store(f"sqlite:///{tmp_path}/p.db")
    params = RigParams()
    first = store.put_preset("a", params)
    again = store.put_preset("a", params)
    assert first.created_at == again.created_at
    assert store.get_preset("a") == params and [p.name for p in store.list_presets()] == ["a"]
    store.delete_preset("a")
    with pytest.raises(NotFoundError):
        store.get_preset("a")

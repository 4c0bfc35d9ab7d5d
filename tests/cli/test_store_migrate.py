"""``sinusim store migrate``: a station's SQLite history into PostgreSQL, twice, nothing duplicated."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from sinusim.cli.main import main
from sinusim.controller.assessment.proficiency import ProficiencyRules
from sinusim.controller.params import RigParams
from sinusim.server.schemas import EventCreate, SubjectCreate, TrialCreate
from sinusim.server.storage import open_store, utc_now
from tests.server.test_storage import _calibration, _row


def _history(url: str) -> dict[str, int]:
    store = open_store(url, station="rig-1")
    store.put_preset("soft", RigParams())
    ann = store.create_subject(SubjectCreate(name="ann"))
    store.set_subject_calibration(ann.id, _calibration())
    store.set_expert(ann.id, True)
    store.set_proficiency_rules(ProficiencyRules(mad_factor=3.5, k_consecutive=5))
    ids = []
    for i in range(3):
        trial = store.create_trial(TrialCreate(subject="ann", notes=f"n{i}"), RigParams())
        store.claim_trial(trial.id)
        store.set_trial_state(trial.id, "running", started_at=utc_now(), rate_hz=200.0)
        store.add_batch({trial.id: (0, [_row(k * 0.005) for k in range(100 * (i + 1))])},
                        [EventCreate(trial_id=trial.id, t=0.0, kind="started", detail="x")])
        store.set_trial_state(trial.id, "completed", ended_at=utc_now())
        ids.append(trial.id)
    store.close()
    return {"trials": 3, "samples": 600, "events": 3}


def _report(capsys: pytest.CaptureFixture[str], args: list[str]) -> dict:  # type: ignore[type-arg]
    assert main(["store", "migrate", *args, "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_migrate_copies_once_and_verifies(tmp_path: Path, pg_cluster, capsys: pytest.CaptureFixture[str]) -> None:  # type: ignore[no-untyped-def]
    source = f"sqlite:///{tmp_path}/rig-1.db"
    expected = _history(source)
    target = pg_cluster.create_database()
    lab = open_store(target, station="rig-2")  # the lab database already has another station's subject
    lab.create_subject(SubjectCreate(name="ann"))
    lab.create_trial(TrialCreate(subject="other"), RigParams())
    first = _report(capsys, ["--from", source, "--to", target])
    assert first["verified"] and first["mismatches"] == []
    assert {k: first["copied"][k] for k in expected} == expected
    assert first["copied"]["presets"] == 1 and first["copied"]["calibrations"] == 1
    assert first["present"]["subjects"] == 1 and first["copied"]["subjects"] == 0  # matched by name
    assert first["copied"]["experts"] == 1 and first["copied"]["settings"] == 1
    second = _report(capsys, ["--from", source, "--to", target])
    assert second["verified"] and all(n == 0 for n in second["copied"].values())
    assert second["present"]["trials"] == 3 and second["present"]["calibrations"] == 1
    assert second["present"]["experts"] == 1 and second["present"]["settings"] == 1
    page = lab.list_trials(station="rig-1", sort="id", order="asc")
    assert page.total == 3 and [t.sample_count for t in page.items] == [100, 200, 300]
    assert [t.notes for t in page.items] == ["n0", "n1", "n2"]
    src = open_store(source, station="rig-1")
    for copied, original in zip(page.items, src.list_trials(sort="id", order="asc").items):
        assert lab.samples(copied.id) == src.samples(original.id)
        assert copied.events == original.events and copied.created_at == original.created_at
    assert lab.list_trials().total == 4  # the lab's own trial is still there, once
    ann = next(s for s in lab.list_subjects() if s.name == "ann")
    assert [c.station for c in lab.calibrations(ann.id)] == ["rig-1"]
    assert lab.expert_subject_ids() == {ann.id}
    assert lab.proficiency_rules() == ProficiencyRules(mad_factor=3.5, k_consecutive=5)


def test_migrate_keeps_the_labs_own_proficiency_rules(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    source, target = f"sqlite:///{tmp_path}/rig-1.db", f"sqlite:///{tmp_path}/lab.db"
    _history(source)
    lab = open_store(target, station="lab")
    lab.set_proficiency_rules(ProficiencyRules(mad_factor=1.5))
    report = _report(capsys, ["--from", source, "--to", target])
    assert report["present"]["settings"] == 1 and report["copied"]["settings"] == 0
    assert lab.proficiency_rules() == ProficiencyRules(mad_factor=1.5)
    assert len(lab.expert_subject_ids()) == 1  # the station's expert is marked in the lab too


def test_migrate_refuses_a_source_with_a_running_trial(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    source = f"sqlite:///{tmp_path}/s.db"
    store = open_store(source, station="rig-1")
    store.claim_trial(store.create_trial(TrialCreate(), RigParams()).id)
    store.close()
    assert main(["store", "migrate", "--from", source, "--to", f"sqlite:///{tmp_path}/t.db"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "marked running" in err
    assert main(["store", "migrate", "--from", "mysql://x", "--to", source]) == 2


def test_migrate_joins_case_and_spacing_twins_and_keeps_same_instant_trials(tmp_path: Path,
                                                                           capsys: pytest.CaptureFixture[str]) -> None:
    """An old station's store may hold names the API now normalises; two trials may share a creation time."""
    from sqlalchemy import insert, update

    from sinusim.server.storage.tables import subjects, trials

    source, target = f"sqlite:///{tmp_path}/old.db", f"sqlite:///{tmp_path}/lab.db"
    lab = open_store(target, station="lab")
    lab.create_subject(SubjectCreate(name="Alice"))
    old = open_store(source, station="rig-1")
    with old._write() as conn:  # noqa: SLF001 - names from before the API normalised them
        conn.execute(insert(subjects), [{"name": "alice "}, {"name": "Zoe\u0308"}])
    a = old.create_trial(TrialCreate(subject="x"), RigParams())
    b = old.create_trial(TrialCreate(subject="y"), RigParams())
    with old._write() as conn:  # noqa: SLF001
        conn.execute(update(trials).where(trials.c.id.in_([a.id, b.id])).values(subject="alice ", created_at=a.created_at))
    old.close()
    first = _report(capsys, ["--from", source, "--to", target])
    assert first["verified"] and first["copied"]["trials"] == 2 and first["copied"]["subjects"] == 1
    assert sorted(s.name for s in lab.list_subjects()) == ["Alice", "Zoë"]
    assert {t.subject for t in lab.list_trials(station="rig-1").items} == {"Alice"}
    second = _report(capsys, ["--from", source, "--to", target])
    assert second["copied"]["trials"] == 0 and second["present"]["trials"] == 2


def test_migrate_from_a_missing_sqlite_file_is_an_error_not_an_empty_copy(tmp_path: Path,
                                                                          capsys: pytest.CaptureFixture[str]) -> None:
    missing = tmp_path / "nope.db"
    assert main(["store", "migrate", "--from", f"sqlite:///{missing}", "--to", f"sqlite:///{tmp_path}/t.db"]) == 2
    assert "no SQLite store at" in capsys.readouterr().err and not missing.exists()


def test_migrate_does_not_copy_again_a_pending_trial_that_a_lab_station_has_run(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A pending trial copied to the lab and run there by another station is that station's now."""
    source, target = f"sqlite:///{tmp_path}/rig-1.db", f"sqlite:///{tmp_path}/lab.db"
    old = open_store(source, station="rig-1")
    pending = old.create_trial(TrialCreate(subject="ann", condition="soft floor"), RigParams())
    old.create_trial(TrialCreate(subject="bob"), RigParams())
    old.close()
    first = _report(capsys, ["--from", source, "--to", target])
    assert first["copied"]["trials"] == 2
    lab = open_store(target, station="rig-2")
    copy = next(t for t in lab.list_trials(station="rig-1").items if t.created_at == pending.created_at)
    lab.claim_trial(copy.id)
    lab.add_batch({copy.id: (0, [_row(k * 0.005) for k in range(50)])}, [])
    lab.set_trial_state(copy.id, "completed", ended_at=utc_now())
    second = _report(capsys, ["--from", source, "--to", target])
    assert second["copied"]["trials"] == 0 and second["present"]["trials"] == 2
    assert second["verified"] and second["mismatches"] == []
    assert lab.list_trials().total == 2
    run = lab.get_trial(copy.id)
    assert run.station == "rig-2" and run.state == "completed" and run.sample_count == 50
    assert [t.subject for t in lab.list_trials(station="rig-1").items] == ["bob"]  # still pending at rig-1

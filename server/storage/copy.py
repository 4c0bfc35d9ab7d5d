"""Copy a station's history from one store into another (``sinusim store migrate``), idempotently.

Rows are matched by what identifies them in any store, not by their ids
(which differ): a subject and a preset by name, a calibration by its
subject, station and time, an expert mark by its subject, a proficiency
setting by its name, a trial by its station and creation time (to the
microsecond; two trials created in the same microsecond pair off in id
order), or, for a pending trial that a lab station has run since it was
copied, by its creation time, subject and condition. A subject's name is
normalised as the API does (``person_name``) and matched ignoring letter
case (``same_person``), so "alice " joins the lab's "Alice", and the copied
trials carry the lab's name. What the target already has is left alone (a
lab's own proficiency rules are kept over a station's), so a second run
copies nothing. Each trial is copied with its events and samples in one
transaction: an interrupted copy leaves whole trials only. Afterwards every
trial's samples and events are counted on both sides (not those of a pending
trial run in the lab since: its samples are the run's).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

from sqlalchemy import func, insert, select

from sinusim.server.schemas import SAMPLE_FIELDS, TrialPublic, person_name, same_person
from sinusim.server.storage.errors import RecordError
from sinusim.server.storage.repository import Store
from sinusim.server.storage.tables import (
    assessment_experts,
    assessment_settings,
    calibrations,
    events,
    metric_values,
    presets,
    samples,
    subjects,
    trials,
)
from sinusim.server.storage.scores import sync_score
from sinusim.server.storage.trials import metric_value_rows

_SAMPLE_BATCH = 5000


@dataclass
class CopyReport:
    """What a copy did: per kind, rows copied and rows the target had already; and what did not verify."""

    copied: dict[str, int] = field(default_factory=lambda: dict.fromkeys(
        ("subjects", "calibrations", "experts", "settings", "presets", "trials", "events", "samples"), 0))
    present: dict[str, int] = field(default_factory=lambda: dict.fromkeys(
        ("subjects", "calibrations", "experts", "settings", "presets", "trials"), 0))
    unreadable: list[str] = field(default_factory=list)
    mismatches: list[str] = field(default_factory=list)

    @property
    def verified(self) -> bool:
        return not self.mismatches


class RunningTrialError(RuntimeError):
    """The source has a trial marked running: its server must settle it first."""


def _trial_key(dst: Store, station: str, trial: TrialPublic, taken: set[int], subject: str) -> tuple[int | None, bool]:
    """The target's copy of ``trial``, and whether it was run there since: the first trial of that station and
    creation time not paired yet.

    A pending trial is copied as pending, and any station of the lab may run it, which makes it that station's
    (``Store.claim_trial``). So a pending source trial also matches a trial of another station with its creation
    time, subject and condition, which is that copy, run.
    """
    with dst._read() as conn:  # noqa: SLF001 - a storage module of the same package
        rows = conn.execute(select(trials.c.id, trials.c.station, trials.c.subject, trials.c.condition)
                            .where(trials.c.created_at == trial.created_at).order_by(trials.c.id)).all()
    free = [r for r in rows if int(r.id) not in taken]
    own = next((int(r.id) for r in free if r.station == station), None)
    if own is not None or trial.state != "pending":
        return own, False
    run = next((int(r.id) for r in free if r.subject == subject and r.condition == trial.condition), None)
    return run, run is not None


def _name(name: str) -> str:
    """A subject's name as the API would take it in; one it would refuse is kept as it is (nothing is lost)."""
    try:
        return person_name(name)
    except ValueError:
        return name


def _copy_trial(src: Store, dst: Store, trial: TrialPublic, station: str, report: CopyReport, subject: str) -> int:
    with dst._write() as conn:  # noqa: SLF001
        new_id = conn.execute(insert(trials).values(
            subject=subject, condition=trial.condition, notes=trial.notes, state=trial.state,
            created_at=trial.created_at, started_at=trial.started_at, ended_at=trial.ended_at,
            params=trial.params.model_dump(mode="json"),
            metrics=trial.metrics.model_dump(mode="json") if trial.metrics is not None else None,
            station=station, rate_hz=trial.rate_hz, duration_s=trial.duration_s, sample_count=0,
        ).returning(trials.c.id)).scalar_one()
        if trial.events:
            conn.execute(insert(events), [{"trial_id": new_id, "t": e.t, "kind": e.kind, "detail": e.detail,
                                           "station": station} for e in trial.events])
        step = 0
        for batch in src.iter_samples(trial.id, batch=_SAMPLE_BATCH):
            conn.execute(insert(samples), [{"trial_id": new_id, "step": step + i, **dict(zip(SAMPLE_FIELDS, r))}
                                           for i, r in enumerate(batch)])
            step += len(batch)
        conn.execute(trials.update().where(trials.c.id == new_id).values(sample_count=step))
        if values := metric_value_rows(conn.execute(select(trials).where(trials.c.id == new_id)).one()):
            conn.execute(insert(metric_values), values)
        sync_score(conn, new_id)
        dst._get_trial(conn, new_id)  # noqa: SLF001 - validated as the API reads it, inside the transaction
    report.copied["events"] += len(trial.events)
    report.copied["samples"] += step
    return int(new_id)


def _copy_settings(src: Store, dst: Store, report: CopyReport) -> None:
    """The proficiency rules and the like, by name; the target's own are kept (the lab's rules win)."""
    with src._read() as conn:  # noqa: SLF001
        rows = conn.execute(select(assessment_settings)).all()
    for row in rows:
        with dst._write() as conn:  # noqa: SLF001
            if conn.execute(select(assessment_settings.c.name).where(
                    assessment_settings.c.name == row.name)).first() is not None:
                report.present["settings"] += 1
                continue
            conn.execute(insert(assessment_settings).values(name=row.name, doc=row.doc, updated_at=row.updated_at))
            report.copied["settings"] += 1


def _copy_catalog(src: Store, dst: Store, station: str, report: CopyReport) -> dict[str, str]:
    """Presets, settings, subjects with their expert marks and calibrations; the target's name of each source
    subject name."""
    for preset in src.list_presets():
        with dst._write() as conn:  # noqa: SLF001
            if conn.execute(select(presets.c.name).where(presets.c.name == preset.name)).first() is not None:
                report.present["presets"] += 1
                continue
            try:
                params = src.get_preset(preset.name)
            except RecordError as exc:
                report.unreadable.append(str(exc))
                continue
            conn.execute(insert(presets).values(name=preset.name, created_at=preset.created_at,
                                                params=params.model_dump(mode="json")))
            report.copied["presets"] += 1
    _copy_settings(src, dst, report)
    with src._read() as conn:  # noqa: SLF001
        experts = {int(r.subject_id): r.marked_at for r in conn.execute(select(assessment_experts))}
    names: dict[str, str] = {}
    for subject in src.list_subjects():
        name = _name(subject.name)
        with dst._write() as conn:  # noqa: SLF001
            known = next((r for r in conn.execute(select(subjects.c.id, subjects.c.name))
                          if same_person(r.name, name)), None)
            if known is None:
                dst_id = conn.execute(insert(subjects).values(name=name).returning(subjects.c.id)).scalar_one()
                report.copied["subjects"] += 1
            else:
                dst_id, name = known.id, known.name
                report.present["subjects"] += 1
            names[subject.name] = name
            if subject.id in experts:
                if conn.execute(select(assessment_experts.c.subject_id).where(
                        assessment_experts.c.subject_id == dst_id)).first() is None:
                    conn.execute(insert(assessment_experts).values(subject_id=dst_id, marked_at=experts[subject.id]))
                    report.copied["experts"] += 1
                else:
                    report.present["experts"] += 1
            for cal in src.calibrations(subject.id):
                cal_station = cal.station or station
                exists = conn.execute(select(calibrations.c.id).where(
                    calibrations.c.subject_id == dst_id, calibrations.c.station == cal_station,
                    calibrations.c.calibrated_at == cal.calibrated_at)).first()
                if exists is not None:
                    report.present["calibrations"] += 1
                    continue
                conn.execute(insert(calibrations).values(
                    subject_id=dst_id, station=cal_station, calibrated_at=cal.calibrated_at,
                    record=cal.model_dump(mode="json", exclude={"station"})))
                report.copied["calibrations"] += 1
    return names


def copy_store(src: Store, dst: Store, *, station: str,
               progress: Callable[[int, int], None] | None = None) -> CopyReport:
    """Copy everything of ``src`` that ``dst`` lacks; rows without a station get ``station``.

    ``progress(done, total)`` is called after each trial. RunningTrialError if a trial of
    ``src`` is marked running (start and stop its server first: the start settles it).
    """
    with src._read() as conn:  # noqa: SLF001
        ids = [int(i) for (i,) in conn.execute(select(trials.c.id).order_by(trials.c.id))]
        running = conn.execute(select(trials.c.id).where(trials.c.state == "running")).scalars().all()
    if running:
        raise RunningTrialError(f"trials {', '.join(map(str, running))} are marked running in the source: start "
                                "its server once (it marks them aborted, keeping their samples), stop it, then copy")
    report = CopyReport()
    subject_names = _copy_catalog(src, dst, station, report)
    pairs: list[tuple[TrialPublic, int]] = []
    taken: set[int] = set()
    for n, trial_id in enumerate(ids, 1):
        try:
            trial = src.get_trial(trial_id)
        except RecordError as exc:
            report.unreadable.append(str(exc))
            continue
        trial_station = trial.station or station
        subject = subject_names.get(trial.subject, _name(trial.subject))
        dst_id, run_since = _trial_key(dst, trial_station, trial, taken, subject)
        if dst_id is None:
            dst_id = _copy_trial(src, dst, trial, trial_station, report, subject)
            report.copied["trials"] += 1
        else:
            report.present["trials"] += 1
        taken.add(dst_id)
        if not run_since:  # a copy run since holds the run's samples, which the pending source never had
            pairs.append((trial, dst_id))
        if progress is not None:
            progress(n, len(ids))
    _verify(src, dst, pairs, report)
    return report


def _counts(store: Store, trial_id: int) -> tuple[int, int]:
    with store._read() as conn:  # noqa: SLF001
        return tuple(conn.execute(select(func.count()).select_from(table).where(table.c.trial_id == trial_id))
                     .scalar_one() for table in (samples, events))  # type: ignore[return-value]


def _verify(src: Store, dst: Store, pairs: list[tuple[TrialPublic, int]], report: CopyReport) -> None:
    """Count each trial's samples and events, as rows, in the source and in the target."""
    for trial, dst_id in pairs:
        theirs, ours = _counts(src, trial.id), _counts(dst, dst_id)
        if theirs != ours:
            report.mismatches.append(f"trial {trial.id} (target {dst_id}): source {theirs[0]} samples, "
                                     f"{theirs[1]} events; target {ours[0]} samples, {ours[1]} events")

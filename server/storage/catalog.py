"""What every station of a store shares: parameter presets, subjects and their calibration history.

Calibrations are kept, one row each, with the station that made them; a
subject's ``calibration`` is the latest. As for trials, each write is read
back and validated inside its transaction, and a listing skips (and logs)
a row that no longer validates.
"""

from __future__ import annotations

import logging
from typing import Any

from sqlalchemy import Connection, Row, insert, select, text, update
from sqlalchemy import exc as sa_exc
from sqlalchemy.dialects import postgresql, sqlite

from sinusim.controller.params import RigParams
from sinusim.server.schemas import ArmCalibrationPublic, PresetPublic, SubjectCreate, SubjectPublic, same_person
from sinusim.server.storage.base import StoreBase, utc_now, valid_id, validated
from sinusim.server.storage.errors import DuplicateError, NotFoundError, RecordError
from sinusim.server.storage.tables import calibrations, presets, subjects

#: The advisory lock key that serialises subject creation across the stations of a PostgreSQL store.
_SUBJECT_NAMES_LOCK = 0x5115_0001

log = logging.getLogger("sinusim.server.storage")


class CatalogRepo(StoreBase):
    """Presets, subjects and calibrations."""

    # -- presets ---------------------------------------------------------------------------
    def list_presets(self) -> list[PresetPublic]:
        with self._read() as conn:
            rows = conn.execute(select(presets.c.name, presets.c.created_at).order_by(presets.c.name)).all()
        return [PresetPublic(name=r.name, created_at=r.created_at) for r in rows]

    @staticmethod
    def _get_preset(conn: Connection, name: str) -> RigParams:
        doc = conn.execute(select(presets.c.params).where(presets.c.name == name)).scalar()
        if doc is None:
            raise NotFoundError(f"preset {name!r} not found")
        return validated(RigParams, doc, f"preset {name!r}")

    def get_preset(self, name: str) -> RigParams:
        """The preset's parameters; RecordError if they no longer validate."""
        with self._read() as conn:
            return self._get_preset(conn, name)

    def put_preset(self, name: str, params: RigParams) -> PresetPublic:
        """Save or replace a preset (it keeps its first ``created_at``)."""
        dialect = postgresql if self.url.engine == "postgresql" else sqlite
        doc = params.model_dump(mode="json")
        with self._write() as conn:
            conn.execute(dialect.insert(presets).values(name=name, created_at=utc_now(), params=doc)
                         .on_conflict_do_update(index_elements=[presets.c.name], set_={"params": doc}))
            self._get_preset(conn, name)
            created = conn.execute(select(presets.c.created_at).where(presets.c.name == name)).scalar_one()
        return PresetPublic(name=name, created_at=created)

    def delete_preset(self, name: str) -> None:
        with self._write() as conn:
            if conn.execute(presets.delete().where(presets.c.name == name)).rowcount == 0:
                raise NotFoundError(f"preset {name!r} not found")

    # -- subjects --------------------------------------------------------------------------
    @staticmethod
    def _calibration(row: Row[Any] | None) -> ArmCalibrationPublic | None:
        if row is None:
            return None
        return validated(ArmCalibrationPublic, {**row.record, "station": row.station}, f"calibration {row.id}")

    def _latest_calibrations(self, conn: Connection, subject_ids: list[int]) -> dict[int, Row[Any]]:
        if not subject_ids:
            return {}
        rows = conn.execute(select(calibrations).where(calibrations.c.subject_id.in_(subject_ids))
                            .order_by(calibrations.c.subject_id, calibrations.c.id)).all()
        return {r.subject_id: r for r in rows}  # the last of each subject wins

    def _subject(self, row: Row[Any], latest: Row[Any] | None) -> SubjectPublic:
        return validated(SubjectPublic, {"id": row.id, "name": row.name, "calibration": self._calibration(latest)},
                         f"subject {row.id}")

    def _get_subject(self, conn: Connection, subject_id: int) -> SubjectPublic:
        row = conn.execute(select(subjects).where(subjects.c.id == subject_id)).first() if valid_id(subject_id) else None
        if row is None:
            raise NotFoundError(f"subject {subject_id} not found")
        return self._subject(row, self._latest_calibrations(conn, [row.id]).get(row.id))

    def create_subject(self, data: SubjectCreate) -> SubjectPublic:
        """A new subject; DuplicateError if one of that name exists, ignoring letter case (``same_person``).

        The check and the insert are one transaction, taken in turn by every station of a PostgreSQL store (a
        transaction-scoped advisory lock): "Ana" on one station and "ana" on another at once make one subject.
        """
        try:
            with self._write() as conn:
                if self.url.engine == "postgresql":
                    conn.execute(text("SELECT pg_advisory_xact_lock(:key)"), {"key": _SUBJECT_NAMES_LOCK})
                clash = next((n for n in conn.execute(select(subjects.c.name)).scalars() if same_person(n, data.name)),
                             None)
                if clash is not None:
                    raise DuplicateError(f"a subject named {clash!r} exists already (names are compared ignoring "
                                         "case)")
                subject_id = conn.execute(insert(subjects).values(name=data.name).returning(subjects.c.id)).scalar_one()
                return self._get_subject(conn, subject_id)
        except sa_exc.IntegrityError as exc:
            raise DuplicateError(f"subject {data.name!r} exists") from exc

    def get_subject(self, subject_id: int) -> SubjectPublic:
        with self._read() as conn:
            return self._get_subject(conn, subject_id)

    def list_subjects(self) -> list[SubjectPublic]:
        """Every subject by name; one that no longer validates is logged and left out."""
        with self._read() as conn:
            rows = conn.execute(select(subjects).order_by(subjects.c.name)).all()
            latest = self._latest_calibrations(conn, [r.id for r in rows])
        out = []
        for row in rows:
            try:
                out.append(self._subject(row, latest.get(row.id)))
            except RecordError as exc:
                log.warning("skipped in a listing: %s", exc)
        return out

    def set_subject_calibration(self, subject_id: int, calibration: ArmCalibrationPublic) -> SubjectPublic:
        """Record a calibration made on this station (or update the latest, if it is that one: an apply)."""
        record = calibration.model_dump(mode="json", exclude={"station"})
        try:
            with self._write() as conn:
                if not valid_id(subject_id) or conn.execute(
                        select(subjects.c.id).where(subjects.c.id == subject_id)).first() is None:
                    raise NotFoundError(f"subject {subject_id} not found")
                latest = self._latest_calibrations(conn, [subject_id]).get(subject_id)
                if latest is not None and latest.calibrated_at == calibration.calibrated_at:
                    conn.execute(update(calibrations).where(calibrations.c.id == latest.id).values(record=record))
                else:
                    conn.execute(insert(calibrations).values(subject_id=subject_id, station=self.station,
                                                             calibrated_at=calibration.calibrated_at, record=record))
                return self._get_subject(conn, subject_id)
        except sa_exc.IntegrityError as exc:  # the subject was deleted meanwhile
            raise NotFoundError(f"subject {subject_id} not found") from exc

    def calibrations(self, subject_id: int) -> list[ArmCalibrationPublic]:
        """The subject's calibrations, oldest first, each with its station."""
        with self._read() as conn:
            self._get_subject(conn, subject_id)
            rows = conn.execute(select(calibrations).where(calibrations.c.subject_id == subject_id)
                                .order_by(calibrations.c.id)).all()
        out = []
        for row in rows:
            try:
                out.append(self._calibration(row))
            except RecordError as exc:
                log.warning("skipped in a listing: %s", exc)
        return [c for c in out if c is not None]

    def delete_subject(self, subject_id: int) -> None:
        """Delete the subject and its calibrations (its trials keep the arm they recorded)."""
        with self._write() as conn:
            if not valid_id(subject_id) or conn.execute(
                    subjects.delete().where(subjects.c.id == subject_id)).rowcount == 0:
                raise NotFoundError(f"subject {subject_id} not found")


"""Proficiency settings every station of a store shares: the expert subjects and the proficiency rules.

Implements ``sinusim.server.assessment.AssessmentSettings``. The rules are one JSON document,
validated as ``ProficiencyRules`` when written (inside the transaction) and when read; a stored
document that no longer validates is a ``RecordError`` (reported, never a silent default).
"""

from __future__ import annotations

from sqlalchemy import delete, select
from sqlalchemy import exc as sa_exc
from sqlalchemy.dialects import postgresql, sqlite

from sinusim.controller.assessment.proficiency import STORED_RULES, ProficiencyRules
from sinusim.server.storage.base import StoreBase, utc_now, valid_id, validated
from sinusim.server.storage.errors import NotFoundError
from sinusim.server.storage.tables import assessment_experts, assessment_settings, subjects

RULES = "rules"


class AssessmentRepo(StoreBase):
    """Experts and proficiency rules."""

    def proficiency_rules(self) -> ProficiencyRules:
        """The rules in force (the defaults until an instructor saved some)."""
        with self._read() as conn:
            doc = conn.execute(select(assessment_settings.c.doc).where(assessment_settings.c.name == RULES)).scalar()
        if doc is None:
            return ProficiencyRules()
        return validated(ProficiencyRules, doc, "proficiency rules", context=STORED_RULES)

    def set_proficiency_rules(self, rules: ProficiencyRules) -> ProficiencyRules:
        dialect = postgresql if self.url.engine == "postgresql" else sqlite
        doc = rules.model_dump(mode="json")
        with self._write() as conn:
            conn.execute(dialect.insert(assessment_settings).values(name=RULES, doc=doc, updated_at=utc_now())
                         .on_conflict_do_update(index_elements=[assessment_settings.c.name],
                                                set_={"doc": doc, "updated_at": utc_now()}))
            stored = conn.execute(select(assessment_settings.c.doc).where(assessment_settings.c.name == RULES)).scalar()
            return validated(ProficiencyRules, stored, "proficiency rules")

    def expert_subject_ids(self) -> set[int]:
        with self._read() as conn:
            return {int(r) for r in conn.execute(select(assessment_experts.c.subject_id)).scalars()}

    def set_expert(self, subject_id: int, expert: bool) -> None:
        """Mark or unmark a subject as an expert (NotFoundError for an unknown subject)."""
        try:
            with self._write() as conn:
                if not valid_id(subject_id) or conn.execute(
                        select(subjects.c.id).where(subjects.c.id == subject_id)).first() is None:
                    raise NotFoundError(f"subject {subject_id} not found")
                conn.execute(delete(assessment_experts).where(assessment_experts.c.subject_id == subject_id))
                if expert:
                    conn.execute(assessment_experts.insert().values(subject_id=subject_id, marked_at=utc_now()))
        except sa_exc.IntegrityError as exc:  # the subject was deleted meanwhile
            raise NotFoundError(f"subject {subject_id} not found") from exc

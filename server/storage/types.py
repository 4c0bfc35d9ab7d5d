"""Column types shared by the tables and the migrations: one definition, both engines.

SQLite keeps times as ISO 8601 text (UTC, microseconds: they sort as
text) and JSON as text; PostgreSQL gets ``timestamptz`` and ``jsonb``.
The migrations import these, so a revision written once keeps its meaning.
"""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Any

from sqlalchemy import JSON, BigInteger, Integer, Text
from sqlalchemy.dialects.postgresql import JSONB, TIMESTAMP
from sqlalchemy.engine import Dialect
from sqlalchemy.types import TypeDecorator, TypeEngine

#: A row id: ``INTEGER`` on SQLite (its rowid alias), ``bigint`` on PostgreSQL.
RowIdType = BigInteger().with_variant(Integer(), "sqlite")
#: A JSON document: text on SQLite (``json_extract`` reads it), ``jsonb`` on PostgreSQL.
JsonDoc = JSON(none_as_null=True).with_variant(JSONB(none_as_null=True), "postgresql")
#: The largest id a row can have (both engines store 64-bit signed integers).
MAX_ROW_ID = 2**63 - 1


class UtcDateTime(TypeDecorator[datetime]):
    """A timezone-aware UTC time: ``timestamptz`` on PostgreSQL, ISO 8601 text on SQLite."""

    impl = Text
    cache_ok = True

    def load_dialect_impl(self, dialect: Dialect) -> TypeEngine[Any]:
        if dialect.name == "postgresql":
            return dialect.type_descriptor(TIMESTAMP(timezone=True))
        return dialect.type_descriptor(Text())

    def process_bind_param(self, value: datetime | None, dialect: Dialect) -> Any:
        if value is None:
            return None
        if value.tzinfo is None:
            raise ValueError(f"naive datetime {value!r}: store times in UTC")
        value = value.astimezone(UTC)
        return value if dialect.name == "postgresql" else value.isoformat(timespec="microseconds")

    def process_result_value(self, value: Any, dialect: Dialect) -> datetime | None:
        if value is None:
            return None
        if isinstance(value, str):
            value = datetime.fromisoformat(value)
        return value.astimezone(UTC) if value.tzinfo is not None else value.replace(tzinfo=UTC)

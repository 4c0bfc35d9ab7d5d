"""Schema migrations at start: upgrade to this version's head, refuse a database made by a newer one.

``upgrade_to_head(engine)`` runs in one transaction (PostgreSQL: under an
advisory lock, so stations starting together migrate once; SQLite: under
the write lock). A database of SinuSim 0.1 (tables, no ``alembic_version``)
is stamped with revision 0001, whose schema it has, and upgraded from there.
"""

from __future__ import annotations

import logging
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import Connection, Engine, inspect, text

from sinusim.server.storage.engine import WRITE_OPTION
from sinusim.server.storage.errors import SchemaTooNewError

log = logging.getLogger(__name__)

MIGRATIONS_DIR = Path(__file__).resolve().parent / "migrations"
#: The revision whose schema a database of SinuSim 0.1 (before migrations) has.
LEGACY_REVISION = "0001"
_LOCK_KEY = 0x51_4E_55_53_49_4D  # "SINUSIM": the advisory lock of a PostgreSQL migration


def alembic_config() -> Config:
    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS_DIR))
    return cfg


def head_revision() -> str:
    """The newest revision this SinuSim knows (exactly one head: a test checks)."""
    heads = ScriptDirectory.from_config(alembic_config()).get_heads()
    if len(heads) != 1:
        raise RuntimeError(f"the migrations have {len(heads)} heads {heads}: merge them (docs/ARCHITECTURE.md)")
    return heads[0]


def _sinusim_version() -> str:
    try:
        return version("sinusim")
    except PackageNotFoundError:
        return "unknown"


def current_revision(conn: Connection) -> str | None:
    heads = MigrationContext.configure(conn).get_current_heads()
    return heads[0] if heads else None


def _check_not_newer(conn: Connection, display: str) -> str | None:
    current = current_revision(conn)
    script = ScriptDirectory.from_config(alembic_config())
    if current is not None and current not in {rev.revision for rev in script.walk_revisions()}:
        raise SchemaTooNewError(
            f"the database {display} has schema revision {current}, newer than this SinuSim "
            f"{_sinusim_version()} knows (up to {head_revision()}): upgrade SinuSim, or use another --store")
    return current


def upgrade_to_head(engine: Engine, *, display: str) -> tuple[str | None, str]:
    """Migrate the database to the head; (revision before, revision now). SchemaTooNewError if newer."""
    cfg = alembic_config()
    with engine.execution_options(**{WRITE_OPTION: True}).begin() as conn:
        if conn.dialect.name == "postgresql":
            conn.execute(text("SELECT pg_advisory_xact_lock(:k)"), {"k": _LOCK_KEY})
        before = _check_not_newer(conn, display)
        if before is None and inspect(conn).has_table("trials"):
            log.info("database %s predates migrations: stamped %s (its schema)", display, LEGACY_REVISION)
            cfg.attributes["connection"] = conn
            command.stamp(cfg, LEGACY_REVISION)
            before = LEGACY_REVISION
        cfg.attributes["connection"] = conn
        command.upgrade(cfg, "head")
        now = current_revision(conn) or ""
    if before != now:
        log.info("database %s migrated from %s to %s", display, before or "empty", now)
    return before, now

"""Fixtures for every suite: a throwaway PostgreSQL cluster, and a store URL on each engine."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from sinusim.bench.postgres import PostgresCluster, postgres_bindir


@pytest.fixture(scope="session")
def pg_cluster() -> Iterator[PostgresCluster]:
    """One cluster for the session (README's test command installs Debian's postgresql)."""
    if postgres_bindir() is None:
        pytest.skip("PostgreSQL is not installed (apt-get install postgresql)")
    cluster = PostgresCluster()
    yield cluster
    cluster.stop()


@pytest.fixture(params=["sqlite", "postgresql"])
def store_url(request: pytest.FixtureRequest, tmp_path: Path) -> str:
    """A new empty database on each engine: a SQLite file, or a database of the session's cluster."""
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path}/store.db"
    return request.getfixturevalue("pg_cluster").create_database()

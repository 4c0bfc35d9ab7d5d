"""A throwaway PostgreSQL cluster in a temporary folder, on a Unix socket: for the store's tests and benchmarks.

Debian's ``postgresql`` package puts the server in ``/usr/lib/postgresql/<ver>/bin``
(not on PATH). ``initdb`` refuses to run as root, so as root the cluster is
made and run as the unprivileged user ``nobody`` (``runuser``); its folder is
made in ``/tmp`` (not under a 0700 parent) and handed to that user. The
server listens on no TCP port, only on a socket in that folder.
"""

from __future__ import annotations

import contextlib
import glob
import os
import shutil
import subprocess
import tempfile
import uuid
from collections.abc import Iterator
from pathlib import Path

_USER = "nobody"


def postgres_bindir() -> Path | None:
    """The folder of ``initdb``/``pg_ctl``: the newest Debian version, else PATH; None if not installed."""
    found = sorted(glob.glob("/usr/lib/postgresql/*/bin/initdb"), key=lambda p: int(Path(p).parts[-3]))
    if found:
        return Path(found[-1]).parent
    initdb = shutil.which("initdb")
    return Path(initdb).resolve().parent if initdb else None


class PostgresCluster:
    """``initdb`` + ``pg_ctl start`` in a temporary folder; :meth:`stop` removes everything.

    Parameters
    ----------
    fsync : bool
        False for tests (a crash of the machine may lose the cluster: it is thrown away anyway);
        True for benchmarks, so that a commit costs what it costs in production.
    """

    def __init__(self, *, fsync: bool = False) -> None:
        bindir = postgres_bindir()
        if bindir is None:
            raise FileNotFoundError("PostgreSQL is not installed (Debian: apt-get install postgresql)")
        self.bindir = bindir
        self.root = Path(tempfile.mkdtemp(prefix="sinusim-pg-", dir="/tmp"))
        self.data = self.root / "data"
        self.port = 5432
        self._as_user = os.geteuid() == 0
        if self._as_user:
            shutil.chown(self.root, user=_USER)
        self.root.chmod(0o755)  # the socket must be reachable by the tests' user
        self._run(str(bindir / "initdb"), "-D", str(self.data), "-U", "sinusim", "-A", "trust", "-E", "UTF8",
                  "--no-sync")
        options = (f"-k {self.root} -c listen_addresses='' -p {self.port} -c max_connections=200 "
                   f"-c shared_buffers=64MB" + ("" if fsync else " -c fsync=off -c synchronous_commit=off "
                                                                 "-c full_page_writes=off"))
        self._run(str(bindir / "pg_ctl"), "-D", str(self.data), "-l", str(self.root / "log"), "-w", "-t", "60",
                  "-o", options, "start")

    def _run(self, *cmd: str) -> None:
        full = ["runuser", "-u", _USER, "--", *cmd] if self._as_user else list(cmd)
        proc = subprocess.run(full, capture_output=True, text=True, timeout=120, cwd=self.root)
        if proc.returncode != 0:
            raise RuntimeError(f"{' '.join(cmd[:2])} failed ({proc.returncode}): {proc.stderr.strip() or proc.stdout}")

    def url(self, database: str = "postgres") -> str:
        """The store URL of ``database`` on this cluster."""
        return f"postgresql://sinusim@/{database}?host={self.root}&port={self.port}"

    def create_database(self, name: str | None = None) -> str:
        """A new empty database; its store URL."""
        import psycopg

        name = name or f"t_{uuid.uuid4().hex[:12]}"
        with psycopg.connect(host=str(self.root), port=self.port, user="sinusim", dbname="postgres",
                             autocommit=True) as conn:
            conn.execute(f'CREATE DATABASE "{name}"')
        return self.url(name)

    def stop(self) -> None:
        with contextlib.suppress(RuntimeError, subprocess.TimeoutExpired):
            self._run(str(self.bindir / "pg_ctl"), "-D", str(self.data), "-m", "immediate", "-w", "stop")
        shutil.rmtree(self.root, ignore_errors=True)


@contextlib.contextmanager
def postgres_cluster(*, fsync: bool = False) -> Iterator[PostgresCluster]:
    cluster = PostgresCluster(fsync=fsync)
    try:
        yield cluster
    finally:
        cluster.stop()


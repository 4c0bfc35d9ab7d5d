"""Stations: each ``sinusim serve --station NAME`` registers itself and beats; the lab view lists them all.

A station is online while its heartbeat is younger than ``OFFLINE_AFTER_S``
and it has not stopped cleanly. The times are the stations' own UTC clocks
(keep them on NTP, as hospital machines are).

A server claims its station at start (:meth:`StationsRepo.claim_station`):
refused while the station is alive, that is online and, when its row names
this host, its process still exists (a server killed on this machine is
taken over at once, one on another machine ``OFFLINE_AFTER_S`` after its last
beat). Its heartbeat and its clean stop then touch the row only while the row
is still its own.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
from dataclasses import dataclass
from datetime import datetime
from typing import Any

from sqlalchemy import Connection, Row, func, select, update
from sqlalchemy.dialects import postgresql, sqlite

from sinusim.server.storage.base import StoreBase, utc_now
from sinusim.server.storage.errors import StationInUseError, StorageError
from sinusim.server.storage.tables import stations, trials

log = logging.getLogger("sinusim.server.storage")

HEARTBEAT_S = 2.0
#: A heartbeat younger than this is fresh: the station is online (5 missed beats make it offline).
OFFLINE_AFTER_S = 10.0


def _process_exists(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # e.g. EPERM: it exists, as another user's
        return True
    return True


def station_alive(row: Row[Any], now: datetime) -> bool:
    """Whether the server of station ``row`` may still run: not stopped, a fresh heartbeat, and (on this host)
    a process with its pid that is not this one (this process serves a station once, behind the data dir lock)."""
    if row.stopped_at is not None or (now - row.heartbeat_at).total_seconds() > OFFLINE_AFTER_S:
        return False
    if row.host == socket.gethostname() and row.pid is not None:
        return row.pid != os.getpid() and _process_exists(int(row.pid))
    return True


@dataclass(frozen=True)
class StationStatus:
    """One station as the lab view shows it."""

    name: str
    url: str
    host: str
    online: bool
    started_at: datetime
    heartbeat_at: datetime
    heartbeat_age_s: float
    trial_id: int | None  # the running trial, else the station's latest
    trial_state: str | None
    subject: str | None


class StationsRepo(StoreBase):
    """The station registry and the lab view."""

    def register_station(self, *, url: str, host: str, pid: int) -> None:
        """Insert or overwrite this station's row, unconditionally (tools and tests; a server uses
        :meth:`claim_station`, which refuses a live station)."""
        now = utc_now()
        values = {"name": self.station, "url": url, "host": host, "pid": pid, "started_at": now,
                  "heartbeat_at": now, "stopped_at": None}
        dialect = postgresql if self.url.engine == "postgresql" else sqlite
        with self._write() as conn:
            conn.execute(dialect.insert(stations).values(**values).on_conflict_do_update(
                index_elements=[stations.c.name], set_={k: v for k, v in values.items() if k != "name"}))

    def claim_station(self, *, url: str, host: str, pid: int) -> None:
        """Register this station at start, unless its server is alive (``StationInUseError``, nothing written).

        One transaction (SQLite: BEGIN IMMEDIATE; PostgreSQL: the row locked), so two servers starting at
        once cannot both win. From then on the heartbeat and the clean stop touch the row only while it is ours.
        """
        now = utc_now()
        values = {"url": url, "host": host, "pid": pid, "started_at": now, "heartbeat_at": now, "stopped_at": None}
        dialect = postgresql if self.url.engine == "postgresql" else sqlite
        with self._write() as conn:
            inserted = conn.execute(dialect.insert(stations).values(name=self.station, **values)
                                    .on_conflict_do_nothing(index_elements=[stations.c.name])
                                    .returning(stations.c.name)).first()
            if inserted is None:
                row = conn.execute(select(stations).where(stations.c.name == self.station).with_for_update()).one()
                if station_alive(row, now):
                    age = max((now - row.heartbeat_at).total_seconds(), 0.0)
                    raise StationInUseError(
                        f"station {self.station!r} is in use: its server (host {row.host or '?'}, pid {row.pid}, "
                        f"{row.url}) beat {age:.1f} s ago; stop it, or start this one with another --station "
                        f"(a crashed server's station is taken over {OFFLINE_AFTER_S:g} s after its last heartbeat)")
                conn.execute(update(stations).where(stations.c.name == self.station).values(**values))
        self._claim = (host, pid)

    def _own_row(self) -> Any:
        """The WHERE of this station's row, and only while it is ours (claimed by this server)."""
        where = stations.c.name == self.station
        if self._claim is None:
            return where
        return where & (stations.c.host == self._claim[0]) & (stations.c.pid == self._claim[1])

    def heartbeat(self) -> None:
        with self._write() as conn:
            if conn.execute(update(stations).where(self._own_row()).values(heartbeat_at=utc_now())).rowcount == 0:
                if self._claim is not None and not self._lost_claim:
                    self._lost_claim = True
                    log.error("station %s was taken over by another server (its heartbeat had stopped); this "
                              "server no longer beats for it: stop it", self.station)

    def station_stopped(self) -> None:
        """A clean stop: offline at once, without waiting for the heartbeat to age (only our own row)."""
        with self._write() as conn:
            conn.execute(update(stations).where(self._own_row()).values(stopped_at=utc_now()))

    def _running_elsewhere(self, conn: Connection, trial_id: int, station: str) -> str:
        """Why ``trial_id``, running on another ``station``, cannot be stopped, aborted or deleted here (a 409).

        Only its own station records into it: closing or deleting it elsewhere would leave that station
        recording into a closed or missing record. An offline station's trial is recovered by its next start.
        """
        row = conn.execute(select(stations).where(stations.c.name == station)).first()
        if row is not None and not station_alive(row, utc_now()):
            return (f"trial {trial_id} is running on station {station}, which is offline: start station "
                    f"{station} again (sinusim serve --station {station}) and it marks the trial aborted")
        return f"trial {trial_id} is running on station {station}: stop or abort it there"

    def running_conflict(self, trial_id: int, station: str) -> str:
        """:meth:`_running_elsewhere` in a read of its own."""
        with self._read() as conn:
            return self._running_elsewhere(conn, trial_id, station)

    def list_stations(self) -> list[StationStatus]:
        """Every station of the store by name, with its running (else latest) trial."""
        with self._read() as conn:
            rows = conn.execute(select(stations).order_by(stations.c.name)).all()
            running = {r.station: r for r in conn.execute(
                select(trials.c.station, trials.c.id, trials.c.state, trials.c.subject)
                .where(trials.c.state == "running"))}
            latest_ids = [i for (i,) in conn.execute(
                select(func.max(trials.c.id)).where(trials.c.station.in_([r.name for r in rows]))
                .group_by(trials.c.station))]
            latest = {r.station: r for r in conn.execute(
                select(trials.c.station, trials.c.id, trials.c.state, trials.c.subject)
                .where(trials.c.id.in_(latest_ids)))} if latest_ids else {}
        now = utc_now()
        out = []
        for r in rows:
            trial = running.get(r.name) or latest.get(r.name)
            age = (now - r.heartbeat_at).total_seconds()
            out.append(StationStatus(
                name=r.name, url=r.url, host=r.host, online=r.stopped_at is None and age <= OFFLINE_AFTER_S,
                started_at=r.started_at, heartbeat_at=r.heartbeat_at, heartbeat_age_s=max(age, 0.0),
                trial_id=trial.id if trial else None, trial_state=trial.state if trial else None,
                subject=trial.subject if trial else None))
        return out


class StationHeartbeat:
    """Beats every ``interval_s`` in its own thread; a failed beat is a store incident (logged once there)."""

    def __init__(self, store: StationsRepo, *, interval_s: float = HEARTBEAT_S) -> None:
        if not 0 < interval_s <= OFFLINE_AFTER_S / 2:
            raise ValueError(f"interval_s must be within (0, {OFFLINE_AFTER_S / 2}] s, got {interval_s!r}")
        self._store = store
        self._interval_s = interval_s
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="station-heartbeat", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)
            self._thread = None

    def _run(self) -> None:
        while not self._stop.wait(self._interval_s):
            try:
                self._store.heartbeat()
            except StorageError:
                pass  # reported by the store (status, one log line per incident)

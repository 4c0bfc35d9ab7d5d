"""Stations: each ``sinusim serve --station NAME`` registers itself and beats; the lab view lists them all.

A station is online while its heartbeat is younger than ``OFFLINE_AFTER_S``
and it has not stopped cleanly. The times are the stations' own UTC clocks
(keep them on NTP, as hospital machines are).
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass
from datetime import datetime

from sqlalchemy import func, select, update
from sqlalchemy.dialects import postgresql, sqlite

from sinusim.server.storage.base import StoreBase, utc_now
from sinusim.server.storage.errors import StorageError
from sinusim.server.storage.tables import stations, trials

log = logging.getLogger("sinusim.server.storage")

HEARTBEAT_S = 2.0
OFFLINE_AFTER_S = 10.0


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
        """Insert or refresh this station's row at start."""
        now = utc_now()
        values = {"name": self.station, "url": url, "host": host, "pid": pid, "started_at": now,
                  "heartbeat_at": now, "stopped_at": None}
        dialect = postgresql if self.url.engine == "postgresql" else sqlite
        with self._write() as conn:
            conn.execute(dialect.insert(stations).values(**values).on_conflict_do_update(
                index_elements=[stations.c.name], set_={k: v for k, v in values.items() if k != "name"}))

    def heartbeat(self) -> None:
        with self._write() as conn:
            conn.execute(update(stations).where(stations.c.name == self.station).values(heartbeat_at=utc_now()))

    def station_stopped(self) -> None:
        """A clean stop: offline at once, without waiting for the heartbeat to age."""
        with self._write() as conn:
            conn.execute(update(stations).where(stations.c.name == self.station).values(stopped_at=utc_now()))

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

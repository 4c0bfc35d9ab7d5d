"""The store: one repository class over SQLAlchemy Core, for SQLite and PostgreSQL alike.

``open_store(url, station=...)`` opens (and migrates) the database at ``url``
and returns a :class:`Store`, safe to call from any thread.
"""

from __future__ import annotations

import socket

from sinusim.server.storage.assessment import AssessmentRepo
from sinusim.server.storage.catalog import CatalogRepo
from sinusim.server.storage.scores import ScoresRepo
from sinusim.server.storage.stations import StationsRepo
from sinusim.server.storage.trials import TrialsRepo


class Store(TrialsRepo, ScoresRepo, CatalogRepo, StationsRepo, AssessmentRepo):
    """Trials and their scores, events, samples, presets, subjects, calibrations, stations and proficiency settings."""


def default_station_name() -> str:
    """This machine's host name (at most 100 characters), the station name when none is given."""
    return (socket.gethostname() or "station")[:100]


def open_store(url: str, *, station: str | None = None, busy_timeout_s: float = 2.0) -> Store:
    """The store at ``url`` (``sqlite:///PATH`` or ``postgresql://...``), migrated to this version's schema.

    Raises ValueError for a URL of another kind, SchemaTooNewError for a database made by a newer
    SinuSim, StorageError when the database cannot be opened.
    """
    return Store(url, station=station or default_station_name(), busy_timeout_s=busy_timeout_s)

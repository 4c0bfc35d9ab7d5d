"""The store: trials, events, samples, presets, subjects, calibrations and stations, on SQLite or PostgreSQL.

SQLAlchemy Core over one schema (``tables``), migrated by Alembic at open
(``migrate``); the repository (``repository.Store``) validates every record
inside the transaction that writes it; ``writer.SampleWriter`` batches the
control loop's samples off the loop thread. See docs/ARCHITECTURE.md, "Storage".
"""

from sinusim.server.storage.base import StorageStatus, utc_now
from sinusim.server.storage.errors import (
    DuplicateError,
    NotFoundError,
    RecordError,
    RunConflictError,
    SchemaTooNewError,
    StationInUseError,
    StorageError,
    StoreGoneError,
)
from sinusim.server.storage.repository import Store, default_station_name, open_store
from sinusim.server.storage.stations import StationHeartbeat, StationStatus
from sinusim.server.storage.trials import RESTART_EVENT, TRIAL_SORT_KEYS, TrialPage, TrialSummary
from sinusim.server.storage.types import MAX_ROW_ID
from sinusim.server.storage.writer import SampleWriter

__all__ = [
    "MAX_ROW_ID", "RESTART_EVENT", "TRIAL_SORT_KEYS", "DuplicateError", "NotFoundError", "RecordError",
    "RunConflictError", "SampleWriter", "SchemaTooNewError", "StationHeartbeat", "StationInUseError",
    "StationStatus", "StorageError", "StorageStatus", "Store", "StoreGoneError", "TrialPage", "TrialSummary",
    "default_station_name", "open_store", "utc_now",
]

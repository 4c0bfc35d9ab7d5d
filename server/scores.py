"""The completed trials' scores in memory: a mirror of the store's ``trial_scores`` that reads only what changed.

Each call asks the store for one number (``store_counters``); only when it moved are the rows
stamped after the mirror's number read (all of them at a server's start: 10,000 narrow rows, no
JSON), and only the subjects they touch are regrouped. A subject's trials are a
:class:`SubjectTrials`, made anew when they change, so what is computed from them (verdicts,
metric summaries) is remembered on it and dropped with it.
"""

from __future__ import annotations

import itertools
import threading
from collections.abc import Callable, Mapping
from typing import TypeVar

import numpy as np

from sinusim.controller.assessment.proficiency import METRIC_KEYS
from sinusim.server.storage import Store
from sinusim.server.storage.scores import ScoreRow

T = TypeVar("T")
_versions = itertools.count(1)


class SubjectTrials:
    """One subject's scored trials, oldest first (by creation, then id), as rows and as arrays.

    ``version`` is never reused, so it names these trials in a cache key; :meth:`derived` remembers
    what is computed from them.
    """

    def __init__(self, rows: list[ScoreRow]) -> None:
        self.rows = sorted(rows, key=lambda r: (r.created_us, r.trial_id))
        self.version = next(_versions)
        self.trial_ids = [r.trial_id for r in self.rows]
        self.statuses = np.array([r.status for r in self.rows], dtype=str)
        #: One row per trial, one column per METRIC_KEYS entry, NaN where a value is missing (numpy makes None NaN).
        self.values = np.array([r.values for r in self.rows], dtype=float).reshape(len(self.rows), len(METRIC_KEYS))
        complete = self.values[self.statuses == "complete"]
        #: The complete trials' values per metric key, what the summaries read (they skip NaN as they skip None).
        self.complete = {key: complete[:, i].tolist() for i, key in enumerate(METRIC_KEYS)}
        self._derived: dict[object, tuple[object, object]] = {}  # kind -> (key, value)

    def derived(self, kind: object, key: object, make: Callable[[], T]) -> T:
        """``make()`` for these trials, remembered per ``kind`` while ``key`` (what else it depends on) stays.

        One value per kind: a trainee who stopped training keeps their trials for good, and the thresholds
        move with every expert's trial. A race computes a value twice, alike.
        """
        known = self._derived.get(kind)
        if known is not None and known[0] == key:
            return known[1]  # type: ignore[return-value]
        value = make()
        self._derived[kind] = (key, value)
        return value


NO_TRIALS = SubjectTrials([])


class TrialScores:
    """Every subject's scored trials (of every station of the store), kept up to date; safe from any thread."""

    def __init__(self, store: Store) -> None:
        self._store = store
        self._lock = threading.Lock()
        self._version = 0  # the store's counter as far as read
        self._rows: dict[int, ScoreRow] = {}
        self._by_subject: dict[str, dict[int, ScoreRow]] = {}
        self._subjects: dict[str, SubjectTrials] = {}

    def __call__(self) -> Mapping[str, SubjectTrials]:
        """The trials of each subject that has some, now (a snapshot: a later change makes a new mapping)."""
        with self._lock:
            changes = self._store.score_changes(self._version)
            if changes is None:
                return self._subjects
            dirty: set[str] = set()
            for row in changes.rows:
                self._drop(row.trial_id, dirty)
                self._rows[row.trial_id] = row
                self._by_subject.setdefault(row.subject, {})[row.trial_id] = row
                dirty.add(row.subject)
            if changes.count != len(self._rows):  # rows were deleted (or are being written: read next time)
                for gone in self._rows.keys() - self._store.score_trial_ids():
                    self._drop(gone, dirty)
            subjects = dict(self._subjects)
            for name in dirty:
                if rows := self._by_subject.get(name):
                    subjects[name] = SubjectTrials(list(rows.values()))
                else:
                    subjects.pop(name, None)
                    self._by_subject.pop(name, None)
            self._subjects, self._version = subjects, changes.version
            return subjects

    def _drop(self, trial_id: int, dirty: set[str]) -> None:
        old = self._rows.pop(trial_id, None)
        if old is not None:
            del self._by_subject[old.subject][trial_id]
            dirty.add(old.subject)

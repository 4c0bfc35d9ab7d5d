"""Replay of a stored trial: a cursor over its samples that the 3-D scene reads like the live snapshot.

The page's review steers the cursor (``PUT /api/replay``: seek, 0.25-2x,
play or hold); :meth:`Replay.snapshot` turns the sample under the cursor
into a :class:`RuntimeSnapshot`, with the task phase, the plunge past the
fracture and where the orbit begins, so the scene needs no second code path.
:func:`scene_source` gives the scene the live snapshot while a trial runs
and the replay otherwise. The cursor advances with the monotonic clock, so
every reader sees the same time, and stops at the trial's end.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from sinusim.controller.assessment.protocol import TASK_PHASES, expected_orbit_m
from sinusim.server.runtime_types import RuntimeSnapshot
from sinusim.server.schemas import SAMPLE_FIELDS, ReplayPublic, ReplayUpdate
from sinusim.server.storage import NotFoundError, Store

SnapshotFn = Callable[[], RuntimeSnapshot | None]


@dataclass(frozen=True)
class _Loaded:
    trial_id: int
    t: np.ndarray
    columns: dict[str, tuple]
    phase_t: np.ndarray
    phase_names: tuple[str, ...]
    fracture_t_s: float | None
    fracture_m: float | None
    orbit_m: float


class Replay:
    """The replay cursor of one app (thread-safe; reads never block the loop)."""

    def __init__(self, store: Store) -> None:
        self.store = store
        self._lock = threading.Lock()
        self._trial: _Loaded | None = None
        self._t_at = 0.0  # cursor [s] at the monotonic time _since
        self._since = 0.0
        self._speed = 1.0
        self._playing = False

    def _load(self, trial_id: int) -> _Loaded:
        trial = self.store.get_trial(trial_id)
        rows = self.store.samples(trial_id)
        if not rows:
            raise NotFoundError(f"trial {trial_id} has no samples to replay")
        cols = dict(zip(SAMPLE_FIELDS, zip(*rows)))
        trainee = trial.metrics.trainee if trial.metrics is not None else None
        marks = trainee.phases if trainee is not None else []
        t = np.asarray(cols["t"], dtype=float)
        fracture_t = trainee.fracture_t_s if trainee is not None else None
        fracture_m = float(np.interp(fracture_t, t, np.asarray(cols["position_m"], float))) if fracture_t is not None else None
        return _Loaded(trial_id, t, cols, np.array([m.t_s for m in marks], float), tuple(m.phase for m in marks),
                       fracture_t, fracture_m, expected_orbit_m(trial.params.tissue))

    def _cursor(self, now: float) -> float:
        loaded = self._trial
        if loaded is None:
            return 0.0
        t = self._t_at + ((now - self._since) * self._speed if self._playing else 0.0)
        return float(min(max(t, 0.0), loaded.t[-1]))

    def update(self, body: ReplayUpdate) -> ReplayPublic:
        """Start (a new trial: from ``t_s`` or 0) or steer the replay; NotFoundError for an unknown trial."""
        loaded = self._trial if self._trial is not None and self._trial.trial_id == body.trial_id else None
        if loaded is None:
            loaded = self._load(body.trial_id)
        with self._lock:
            now = time.monotonic()
            t_now = self._cursor(now) if self._trial is loaded else 0.0
            self._trial = loaded
            self._t_at = min(body.t_s, float(loaded.t[-1])) if body.t_s is not None else t_now
            if body.playing and body.t_s is None and self._t_at >= loaded.t[-1]:
                self._t_at = 0.0  # "play" at the end plays from the start again; a seek past the end stays there
            self._since, self._speed, self._playing = now, body.speed, body.playing
            return self._public(now)

    def stop(self) -> None:
        with self._lock:
            self._trial = None
            self._playing = False

    def state(self) -> ReplayPublic | None:
        with self._lock:
            return self._public(time.monotonic()) if self._trial is not None else None

    def _public(self, now: float) -> ReplayPublic:
        loaded = self._trial
        if loaded is None:
            raise RuntimeError("no replay is set")  # callers check under the lock
        t = self._cursor(now)
        return ReplayPublic(trial_id=loaded.trial_id, t_s=t, duration_s=float(loaded.t[-1]), speed=self._speed,
                            playing=self._playing and t < loaded.t[-1])

    def snapshot(self) -> RuntimeSnapshot | None:
        """The sample under the cursor as a snapshot (None when nothing is replayed)."""
        with self._lock:
            loaded = self._trial
            if loaded is None:
                return None
            t = self._cursor(time.monotonic())
            speed = self._speed
        k = int(min(np.searchsorted(loaded.t, t, side="right") - 1, loaded.t.size - 1))
        k = max(k, 0)
        c = loaded.columns
        x = float(c["position_m"][k])
        j = int(np.searchsorted(loaded.phase_t, loaded.t[k], side="right") - 1)
        task_phase = loaded.phase_names[j] if j >= 0 else TASK_PHASES[0]
        fractured = c["phase"][k] == "fractured"
        plunge = max(0.0, (x - loaded.fracture_m) * 1e3) if fractured and loaded.fracture_m is not None else 0.0
        nan = float("nan")

        def num(name: str) -> float:
            v = c[name][k]
            return float(v) if v is not None else nan

        return RuntimeSnapshot(
            tick=k, t_s=float(loaded.t[k]), position_m=x, reference_m=num("reference_m"), reference_velocity_m_s=nan,
            force_n=num("force_n"), u_n=num("u_n"), u_requested_n=num("u_requested_n"), region=int(c["region"][k] or 0),
            phase=str(c["phase"][k]), fracture=fractured, fracture_just_happened=False,
            tissue_force_n=num("tissue_force_n"), solve_ms=num("solve_ms"), status=str(c["status"][k]),
            trial_id=loaded.trial_id, trial_t_s=float(loaded.t[k]), safety="", device_state="replay",
            sensor_state="replay", sensor_age_s=0.0, task_phase=task_phase, plunge_mm=plunge,
            orbit_m=loaded.fracture_m if loaded.fracture_m is not None else loaded.orbit_m,
            fracture_t_s=loaded.fracture_t_s, replay=f"replay of trial {loaded.trial_id} at {speed:g}x",
        )


def scene_source(live: SnapshotFn, active_trial: Callable[[], int | None], replay: Replay) -> SnapshotFn:
    """What the 3-D scene shows: the live rig while a trial runs, else the replay if one is set, else live."""

    def snapshot() -> RuntimeSnapshot | None:
        if active_trial() is None:
            snap = replay.snapshot()
            if snap is not None:
                return snap
        return live()

    return snapshot

"""``ReplayForceSensor``: plays a recorded force trace as if it were the load cell.

File format: CSV with a header row naming the columns ``t`` and ``force``
(time [s], force [N]; other columns are ignored), at least one data row, finite
values and strictly increasing ``t``, read by ``sinusim.controller.simulation.profiles.read_force_csv``;
any violation raises a ``ValueError`` naming the file and the line (the header is line 1).

Playback is real time from :meth:`ReplayForceSensor.open` on the injected
clock (default ``time.monotonic``): the first row plays at ``open()`` and row
``i`` at ``open() + t_i - t_0``. Between rows the last row is held
(zero-order hold, like the real sensor between serial samples) unless
``interpolate=True``, which interpolates linearly. After the last row the last
value is held for ever and the state stays ``ok`` (a recording that ends is
not a device fault; check :attr:`ReplayForceSensor.finished`); ``age_s`` keeps
growing from the last row's time, so a caller that bounds the age sees it.
"""

from __future__ import annotations

import bisect
import math
import time
from collections.abc import Callable
from pathlib import Path

from sinusim.controller.simulation.profiles import read_force_csv
from sinusim.devices.base import DeviceState, DeviceStatus, ForceSample


class ReplayForceSensor:
    """:class:`~devices.base.ForceSensor` playing a ``t,force`` CSV (module docstring).

    Parameters
    ----------
    path : Path
        The CSV; read and validated here, so a bad file fails at construction.
    interpolate : bool
        Linear interpolation between rows instead of holding the last one.
    clock : callable
        Monotonic clock [s]; inject one to play back deterministically.
    """

    def __init__(
        self,
        path: Path,
        *,
        interpolate: bool = False,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.path = Path(path)
        self.interpolate = interpolate
        self._clock = clock
        times, forces = read_force_csv(self.path)
        self._times, self._forces = times.tolist(), forces.tolist()
        self._t_open: float | None = None

    @property
    def duration_s(self) -> float:
        """Time from the first to the last row [s]."""
        return self._times[-1] - self._times[0]

    @property
    def finished(self) -> bool:
        """Whether playback has passed the last row."""
        return self._t_open is not None and self._clock() - self._t_open >= self.duration_s

    @property
    def state(self) -> DeviceStatus:
        if self._t_open is None:
            return DeviceStatus(DeviceState.DISCONNECTED, "not opened")
        return DeviceStatus(DeviceState.OK)

    def open(self) -> None:
        """Start (or restart) playback now."""
        self._t_open = self._clock()

    def close(self) -> None:
        self._t_open = None

    def latest(self) -> ForceSample:
        """The force at the current playback time; ``seq`` is the row number reached (1-based)."""
        if self._t_open is None:
            return ForceSample(math.nan, 0.0, math.inf, 0)
        now = self._clock()
        t_rel = self._times[0] + (now - self._t_open)
        i = bisect.bisect_right(self._times, t_rel) - 1  # >= 0: t_rel >= times[0]
        t_measured = self._t_open + self._times[i] - self._times[0]
        force_n = self._forces[i]
        if self.interpolate and i + 1 < len(self._times):
            frac = (t_rel - self._times[i]) / (self._times[i + 1] - self._times[i])
            force_n += frac * (self._forces[i + 1] - force_n)
            t_measured = now  # an interpolated value is current by construction
        return ForceSample(t_measured, force_n, now - t_measured, i + 1)

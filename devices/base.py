"""The small interfaces every device implements, and the safety helpers they share.

A haptic device reads the tool position and takes a force command; a force
sensor reports the latest operator-tool force with its age. Both expose a
``state`` (``DeviceStatus``) that the control loop checks every tick.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import NamedTuple, Protocol, runtime_checkable


class DeviceState(str, enum.Enum):
    """Life-cycle state shared by every device and sensor."""

    DISCONNECTED = "disconnected"
    CONNECTING = "connecting"
    OK = "ok"
    STALE = "stale"
    FAULT = "fault"


@dataclass(frozen=True)
class DeviceStatus:
    """A state with the reason for it (empty when ``ok``)."""

    state: DeviceState
    reason: str = ""


class DeviceReading(NamedTuple):
    """One haptic-device sample: monotonic time [s], position [m], velocity [m/s]."""

    t: float
    position_m: float
    velocity_m_s: float


class ForceSample(NamedTuple):
    """Latest force-sensor sample.

    ``t_measured`` is the monotonic time [s] the sample arrived, ``force_n`` the
    operator-tool force [N], ``age_s`` how old it is now [s] and ``seq`` a
    counter that increases with every good sample (0 = none yet).
    """

    t_measured: float
    force_n: float
    age_s: float
    seq: int


@runtime_checkable
class HapticDevice(Protocol):
    """A 1-axis haptic device. ``command_force`` clamps and ramps on its own."""

    @property
    def state(self) -> DeviceStatus: ...

    def open(self) -> None: ...

    def close(self) -> None: ...

    def read(self) -> DeviceReading: ...

    def command_force(self, newtons: float) -> None: ...

    @property
    def force_limit_n(self) -> float:
        """The largest force magnitude the device outputs, whatever it is asked for [N]."""
        ...


@runtime_checkable
class ForceSensor(Protocol):
    """A force sensor that never blocks its reader."""

    @property
    def state(self) -> DeviceStatus: ...

    def open(self) -> None: ...

    def close(self) -> None: ...

    def latest(self) -> ForceSample: ...


class ForceLimiter:
    """Clamp to ``limit_n`` and ramp the allowed force in after engagement.

    The ramp makes the admissible magnitude grow linearly from 0 to ``limit_n``
    over ``ramp_s`` seconds from the last ``engage``; ``disengage`` drops it to
    zero at once. Non-finite commands give 0 N, never something undefined.

    Parameters
    ----------
    limit_n : float
        Largest force magnitude the device may output [N], > 0.
    ramp_s : float
        Engagement ramp duration [s], >= 0.
    """

    def __init__(self, limit_n: float, *, ramp_s: float = 0.5) -> None:
        if not (math.isfinite(limit_n) and limit_n > 0):
            raise ValueError(f"limit_n must be a positive finite force in N, got {limit_n!r}")
        if not (math.isfinite(ramp_s) and ramp_s >= 0):
            raise ValueError(f"ramp_s must be a finite duration >= 0 s, got {ramp_s!r}")
        self.limit_n = float(limit_n)
        self.ramp_s = float(ramp_s)
        self._engaged_at: float | None = None

    def engage(self, t: float) -> None:
        """Start the ramp at monotonic time ``t`` [s] (no-op if already engaged)."""
        if self._engaged_at is None:
            self._engaged_at = t

    def disengage(self) -> None:
        """Stop output: every later command gives 0 N until ``engage``."""
        self._engaged_at = None

    @property
    def engaged(self) -> bool:
        return self._engaged_at is not None

    def allowed_n(self, t: float) -> float:
        """Largest magnitude allowed at time ``t`` [N]."""
        if self._engaged_at is None:
            return 0.0
        if self.ramp_s == 0.0:
            return self.limit_n
        frac = min(max((t - self._engaged_at) / self.ramp_s, 0.0), 1.0)
        return frac * self.limit_n

    def apply(self, newtons: float, t: float) -> float:
        """The force to output for a request of ``newtons`` at time ``t`` [N]."""
        if not math.isfinite(newtons):
            return 0.0
        bound = self.allowed_n(t)
        return min(max(newtons, -bound), bound)

"""The simulated rig: true plant, simulated operator and load cell behind the device interfaces.

``SimRig`` owns the physics from ``controller.simulation`` and advances it
lazily to the current clock time whenever the device is read or commanded,
holding the last motor force (zero-order hold), at >= 2 kHz substeps. Its
``haptic`` and ``sensor`` attributes implement ``HapticDevice`` and
``ForceSensor``, so the control loop cannot tell it from hardware.

The operator either replays a force profile from ``start_operator()`` on,
or follows the interactive push set with ``set_push`` (the dashboard's
slider and arrow keys), at a bounded rate.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

from controller.params import OperatorParams
from controller.profiles import Profile, load_profile
from controller.simulation import LoadCell, TruePlant
from devices.base import DeviceReading, DeviceState, DeviceStatus, ForceLimiter, ForceSample

#: Largest stretch of physics caught up in one call [s]; a stalled loop does not replay minutes.
MAX_CATCH_UP_S = 0.1
SUBSTEP_S = 5e-4


class SimRig:
    """Plant, operator and load cell advanced on a shared clock.

    Parameters
    ----------
    params : OperatorParams
        The simulated operator, arm and load cell.
    force_limit_n : float
        The simulated device's own force clamp [N].
    clock : callable
        Monotonic time source [s].
    """

    def __init__(self, params: OperatorParams | None = None, *, force_limit_n: float = 10.0,
                 ramp_s: float = 0.3, clock: Callable[[], float] = time.monotonic) -> None:
        self.params = params if params is not None else OperatorParams()
        self.clock = clock
        self.limiter = ForceLimiter(force_limit_n, ramp_s=ramp_s)
        self._lock = threading.Lock()
        self.plant = TruePlant(self.params.arm, substep_s=SUBSTEP_S)
        self.cell = LoadCell(self.params)
        self._profile: Profile | None = None
        self._profile_t0: float | None = None
        self._push_target_n = self.params.push_n
        self._push_n = 0.0
        self._motor_n = 0.0
        self._t = clock()
        self._cell_t0 = self._t
        self.haptic = SimHapticDevice(self)
        self.sensor = SimForceSensor(self)
        self.reset()

    # -- operator ---------------------------------------------------------------
    def set_params(self, params: OperatorParams) -> None:
        """New operator/arm/sensor settings (the arm takes effect at the next reset)."""
        with self._lock:
            self.params = params
            self.cell.p = params
            self.cell.period = 1.0 / params.sensor_rate_hz
            self._push_target_n = params.push_n

    def set_push(self, newtons: float) -> None:
        """Interactive push target [N], clipped to 0-8 N."""
        with self._lock:
            self._push_target_n = min(max(float(newtons), 0.0), 8.0) if newtons == newtons else 0.0

    def start_operator(self, profile: Profile | str | None = None) -> None:
        """Start replaying ``profile`` (default: the configured one) now."""
        prof = profile if isinstance(profile, Profile) else load_profile(profile or self.params.profile)
        with self._lock:
            self._profile = prof
            self._profile_t0 = self.clock()

    def stop_operator(self) -> None:
        with self._lock:
            self._profile_t0 = None
            self._push_target_n = 0.0

    @property
    def profile_finished(self) -> bool:
        p, t0 = self._profile, self._profile_t0
        return p is not None and t0 is not None and self.clock() - t0 > p.t[-1]

    def reset(self) -> None:
        """Tool at rest at the start position; new arm; operator idle."""
        with self._lock:
            self.plant = TruePlant(self.params.arm, substep_s=SUBSTEP_S)
            self.plant.reset(self.params.start_position_m)
            self._push_n = 0.0
            self._motor_n = 0.0
            self._t = self.clock()

    def operator_force_n(self, t: float) -> float:
        if self.params.mode == "profile":
            if self._profile is None or self._profile_t0 is None:
                return 0.0
            return self._profile.force_at(t - self._profile_t0)
        return self._push_n

    # -- physics ----------------------------------------------------------------
    def _advance(self) -> None:
        now = self.clock()
        span = min(now - self._t, MAX_CATCH_UP_S)
        n = int(span / SUBSTEP_S)
        for i in range(n):
            t = self._t + i * SUBSTEP_S
            if self.params.mode == "interactive":
                step = self.params.push_rate_n_per_s * SUBSTEP_S
                self._push_n += min(max(self._push_target_n - self._push_n, -step), step)
            self.plant.substep(self._motor_n + self.operator_force_n(t))
        self._t = now if now - self._t > MAX_CATCH_UP_S else self._t + n * SUBSTEP_S

    def read(self) -> DeviceReading:
        with self._lock:
            self._advance()
            return DeviceReading(self._t, self.plant.position_m, self.plant.velocity_m_s)

    def command(self, newtons: float) -> None:
        with self._lock:
            self._advance()
            self._motor_n = self.limiter.apply(newtons, self._t)

    def measured_force(self) -> ForceSample:
        with self._lock:
            self._advance()
            value = self.cell.read(self._t - self._cell_t0, self.operator_force_n(self._t))
            t_meas = self.cell.sample_t + self._cell_t0
            return ForceSample(t_meas, value, self._t - t_meas, int(self.cell.next_t / self.cell.period))


class SimHapticDevice:
    """``HapticDevice`` view of a ``SimRig``."""

    def __init__(self, rig: SimRig) -> None:
        self._rig = rig
        self._open = False

    @property
    def state(self) -> DeviceStatus:
        return DeviceStatus(DeviceState.OK) if self._open else DeviceStatus(DeviceState.DISCONNECTED, "closed")

    def open(self) -> None:
        self._open = True
        self._rig.limiter.engage(self._rig.clock())

    def close(self) -> None:
        self._rig.limiter.disengage()
        self._rig.command(0.0)
        self._open = False

    def read(self) -> DeviceReading:
        return self._rig.read()

    def command_force(self, newtons: float) -> None:
        self._rig.command(newtons if self._open else 0.0)

    @property
    def output_force_n(self) -> float:
        return self._rig._motor_n


class SimForceSensor:
    """``ForceSensor`` view of a ``SimRig``."""

    def __init__(self, rig: SimRig) -> None:
        self._rig = rig
        self._open = False

    @property
    def state(self) -> DeviceStatus:
        return DeviceStatus(DeviceState.OK) if self._open else DeviceStatus(DeviceState.DISCONNECTED, "closed")

    def open(self) -> None:
        self._open = True

    def close(self) -> None:
        self._open = False

    def latest(self) -> ForceSample:
        return self._rig.measured_force()

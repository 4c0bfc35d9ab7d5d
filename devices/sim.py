"""The simulated rig: true plant, simulated operator and load cell behind the device interfaces.

``SimRig`` owns the physics from ``sinusim.controller.simulation.closed_loop`` and runs in
lockstep with the control loop: each force command holds for one control
period ``step_s`` of simulated time, integrated at >= 2 kHz substeps, exactly
as ``sinusim.controller.simulation.closed_loop.simulate`` does. A late tick on a busy host thus
slows the simulation down instead of feeding the controller a plant that
jumped by an unmodelled interval (which destabilises any discrete design).
Its ``haptic`` and ``sensor`` attributes implement ``HapticDevice`` and
``ForceSensor``, so the control loop cannot tell it from hardware.

The operator either replays a force profile from ``start_operator()`` on,
or follows the interactive push set with ``set_push`` (the dashboard's
slider and arrow keys), at a bounded rate. During an arm calibration
(``start_calibration``) the operator instead holds the handle passively
through the grip of its arm (``HeldHandlePlant``), so the load cell reads
the hand's reaction to the device's excitation.
"""

from __future__ import annotations

import math
import threading

from sinusim.controller.estimation.identification import HeldHandlePlant
from sinusim.controller.params import OperatorParams
from sinusim.controller.simulation.closed_loop import LoadCell, TruePlant
from sinusim.controller.simulation.profiles import Profile, load_profile
from sinusim.devices.base import DeviceReading, DeviceState, DeviceStatus, ForceLimiter, ForceSample, ForceSensor

SUBSTEP_S = 5e-4


class SimRig:
    """Plant, operator and load cell advanced on a shared clock.

    Parameters
    ----------
    params : OperatorParams
        The simulated operator, arm and load cell.
    step_s : float
        Control period [s]: the simulated time one force command holds for.
    force_limit_n : float
        The simulated device's own force clamp [N].
    """

    def __init__(self, params: OperatorParams | None = None, *, step_s: float = 0.005,
                 force_limit_n: float = 10.0, ramp_s: float = 0.3) -> None:
        if not (math.isfinite(step_s) and 0 < step_s <= 0.1):
            raise ValueError(f"step_s must be a control period within (0, 0.1] s, got {step_s!r}")
        self.params = params if params is not None else OperatorParams()
        self.step_s = float(step_s)
        self._substeps = max(1, math.ceil(self.step_s / SUBSTEP_S - 1e-9))
        self.limiter = ForceLimiter(force_limit_n, ramp_s=ramp_s)
        self._lock = threading.Lock()
        self.plant: TruePlant | HeldHandlePlant = TruePlant(self.params.arm, substep_s=self.step_s / self._substeps)
        self.cell = LoadCell(self.params)
        self._profile: Profile | None = None
        self._profile_t0: float | None = None
        self._push_target_n = self.params.push_n
        self._push_n = 0.0
        self._motor_n = 0.0
        self._t = 0.0  # simulated time [s]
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

    @property
    def push_target_n(self) -> float:
        """The interactive push the simulated hand is following [N]."""
        return self._push_target_n

    def start_operator(self, profile: Profile | str | None = None) -> None:
        """Start replaying ``profile`` (default: the configured one) now."""
        prof = profile if isinstance(profile, Profile) else load_profile(profile or self.params.profile)
        with self._lock:
            self._profile = prof
            self._profile_t0 = self._t

    def stop_operator(self) -> None:
        with self._lock:
            self._profile_t0 = None
            self._push_target_n = 0.0

    @property
    def profile_finished(self) -> bool:
        p, t0 = self._profile, self._profile_t0
        return p is not None and t0 is not None and self._t - t0 > p.t[-1]

    def reset(self) -> None:
        """Tool at rest at the start position; new arm; operator idle (ends a calibration)."""
        with self._lock:
            self.plant = TruePlant(self.params.arm, substep_s=self.step_s / self._substeps)
            self.plant.reset(self.params.start_position_m)
            self._push_n = 0.0
            self._motor_n = 0.0
            # The load cell holds its last sample until its next one (up to 8 ms at 125 Hz): taken before the
            # reset, a push of several N would reach the reset stack's first tick and kick the tool.
            self.cell.value = 0.0

    def start_calibration(self) -> None:
        """The operator holds the handle where it is, passively, through the grip of its arm."""
        with self._lock:
            held = HeldHandlePlant(self.params.arm, substep_s=self.step_s / self._substeps)
            held.reset(self.plant.position_m)
            self.plant = held

    def _operator_on_handle_n(self, t: float) -> float:
        """What the load cell measures: the grip force while holding, else the operator's push."""
        return self.plant.force_n if isinstance(self.plant, HeldHandlePlant) else self.operator_force_n(t)

    def operator_force_n(self, t: float) -> float:
        if self.params.mode == "profile":
            if self._profile is None or self._profile_t0 is None:
                return 0.0
            return self._profile.force_at(t - self._profile_t0)
        return self._push_n

    # -- physics ----------------------------------------------------------------
    def clock(self) -> float:
        """Simulated time [s]."""
        return self._t

    def read(self) -> DeviceReading:
        with self._lock:
            return DeviceReading(self._t, self.plant.position_m, self.plant.velocity_m_s)

    def command(self, newtons: float) -> None:
        """Hold ``newtons`` (clamped, ramped) for one control period and integrate it."""
        with self._lock:
            self._motor_n = self.limiter.apply(newtons, self._t)
            h = self.step_s / self._substeps
            holding = isinstance(self.plant, HeldHandlePlant)
            for i in range(self._substeps):
                t = self._t + i * h
                if self.params.mode == "interactive":
                    step = self.params.push_rate_n_per_s * h
                    self._push_n += min(max(self._push_target_n - self._push_n, -step), step)
                # A held handle's grip force is internal to the plant; a push acts from outside.
                self.plant.substep(self._motor_n + (0.0 if holding else self.operator_force_n(t)))
            self._t += self.step_s

    def measured_force(self) -> ForceSample:
        with self._lock:
            value = self.cell.read(self._t, self._operator_on_handle_n(self._t))
            return ForceSample(self.cell.sample_t, value, self._t - self.cell.sample_t,
                               int(round(self.cell.next_t / self.cell.period)))


class SensorDrivenRig(SimRig):
    """A simulated rig whose operator force is what a real force sensor measures."""

    def __init__(self, params: OperatorParams, sensor: ForceSensor, *, stale_after_s: float, step_s: float) -> None:
        self._external = sensor
        self._stale_after_s = stale_after_s
        super().__init__(params, step_s=step_s)

    def operator_force_n(self, t: float) -> float:
        s: ForceSample = self._external.latest()
        ok = s.seq > 0 and s.age_s <= self._stale_after_s and math.isfinite(s.force_n)
        return s.force_n if ok else 0.0


class _RigView:
    """What both device views share: an open flag and its state."""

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


class SimHapticDevice(_RigView):
    """``HapticDevice`` view of a ``SimRig``; opening it engages the force ramp."""

    def open(self) -> None:
        super().open()
        self._rig.limiter.engage(self._rig.clock())

    def close(self) -> None:
        self._rig.limiter.disengage()
        self._rig.command(0.0)
        super().close()

    def read(self) -> DeviceReading:
        return self._rig.read()

    def command_force(self, newtons: float) -> None:
        self._rig.command(newtons if self._open else 0.0)

    @property
    def output_force_n(self) -> float:
        return self._rig._motor_n

    @property
    def force_limit_n(self) -> float:
        return self._rig.limiter.limit_n


class SimForceSensor(_RigView):
    """``ForceSensor`` view of a ``SimRig``."""

    def latest(self) -> ForceSample:
        return self._rig.measured_force()

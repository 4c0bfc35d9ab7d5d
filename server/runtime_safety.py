"""Whether force may be output this tick, and why not (mixed into ``Runtime``; see its *Safety*)."""

from __future__ import annotations

from sinusim.devices.base import DeviceState, DeviceStatus, ForceSample
from sinusim.server.runtime_types import RuntimeConfig

#: After a stale spell the force returns only once the samples have been fresh for this many stale limits: a
#: sensor slower than the limit (9 Hz against 100 ms) once flipped stale/ok every sample, the force ramping up and
#: down between -4.4 and +2.6 N with 54 safety events in 3 s.
SENSOR_RECOVERY_STALE_LIMITS = 3.0


def status_text(status: DeviceStatus) -> str:
    return f"{status.state.value}" + (f" ({status.reason})" if status.reason else "")


class RuntimeSafety:
    """The safety side of ``Runtime``: the state below is owned and initialised by ``Runtime``."""

    config: RuntimeConfig
    _stopping: bool
    _watchdog_reason: str
    _safety_kind: str
    _sensor_fresh_since: float | None
    _tick_t_s: float

    def _sensor_fresh(self, sen: DeviceStatus, sample: ForceSample) -> bool:
        """Whether ``sample`` is a reading of the force now: the sensor is OK and the sample within the stale limit."""
        return sen.state is DeviceState.OK and sample.seq > 0 and sample.age_s <= self.config.stale_sensor_s

    def _safety(self, dev: DeviceStatus, sen: DeviceStatus, sample: ForceSample) -> tuple[str, str]:
        """(kind, text) of the reason to hold zero force, ('', '') if force is allowed."""
        if self._stopping:
            return "stopping", "server stopping"
        if self._watchdog_reason:
            return "watchdog", f"watchdog: {self._watchdog_reason}"
        if dev.state is not DeviceState.OK:
            kind = "device_fault" if dev.state in (DeviceState.FAULT, DeviceState.DISCONNECTED) else "device_stale"
            return kind, f"device {status_text(dev)}"
        if sen.state is DeviceState.FAULT:
            return "sensor_fault", f"force sensor {status_text(sen)}"
        if sample.seq == 0:
            return "sensor_waiting", "force sensor: no sample yet"
        if not self._sensor_fresh(sen, sample):
            self._sensor_fresh_since = None
            return "sensor_stale", (f"force sensor stale: sample {sample.age_s * 1e3:.0f} ms old "
                                    f"(limit {self.config.stale_sensor_s * 1e3:.0f} ms)")
        if self._sensor_fresh_since is None:
            self._sensor_fresh_since = self._tick_t_s
        fresh_s = self._tick_t_s - self._sensor_fresh_since
        recover_s = SENSOR_RECOVERY_STALE_LIMITS * self.config.stale_sensor_s
        if self._safety_kind == "sensor_stale" and fresh_s < recover_s:  # hysteresis: see SENSOR_RECOVERY_STALE_LIMITS
            return "sensor_stale", (f"force sensor back for {fresh_s * 1e3:.0f} ms: force returns after "
                                    f"{recover_s * 1e3:.0f} ms of fresh samples")
        return "", ""

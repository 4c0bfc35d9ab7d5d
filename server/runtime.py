"""The rig at run time: devices, control stack, control loop, trials and parameter changes.

This is the only module that touches the devices and the stack together.
Every tick (loop thread) it runs the commands queued for the step boundary,
reads the device and the force sensor, decides whether force may be output
(see *Safety*), steps the stack, commands the device, publishes a frozen
:class:`RuntimeSnapshot` (one reference replaced; readers never lock) and
queues the sample for the recorder when a trial runs.

Safety: a time-based envelope bounds the commanded force. It falls to 0 N
within ``ramp_s`` whenever a reason exists (stopping, watchdog, device
fault, sensor fault, stale or missing sensor data) and grows back over
``ramp_s`` when the reason clears (the watchdog stays latched until the
next trial start re-arms it). A sensor or device fault also aborts the
running trial, keeping its data.

An arm calibration (``record_calibration``, see :mod:`server.calibration`)
replaces the controller's command by a small multisine for its duration,
within the same envelope; ``apply_arm`` designs for the identified arm and
swaps the design in only once it is certified.

Parameter changes and re-designs: :mod:`sinusim.server.runtime_params`.
"""

from __future__ import annotations

import collections
import concurrent.futures
import logging
import math
import threading
import time
from collections.abc import Callable
from datetime import datetime, timedelta
from typing import TypeVar

import numpy as np

from sinusim.controller.assessment.protocol import TaskProtocol, expected_orbit_m
from sinusim.controller.estimation.identification import CalibrationData
from sinusim.controller.params import RigParams
from sinusim.controller.simulation.profiles import Profile
from sinusim.controller.stack import ControlStack
from sinusim.devices.base import (
    DeviceState,
    DeviceStatus,
    ForceSensor,
    HapticDevice,
)
from sinusim.devices.factory import (
    make_force_sensor,
    make_haptic_device,
    parse_force_sensor_spec,
    parse_haptic_spec,
)
from sinusim.devices.sim import SensorDrivenRig, SimRig
from sinusim.server.calibration import CalibrationFailed, CalibrationRecorder, arm_mismatch
from sinusim.server.loop import ControlLoop, LoopStats
from sinusim.server.profiles import ProfileUnavailable, load_operator_profile
from sinusim.server.runtime_params import RuntimeParams, design_for_rig
from sinusim.server.runtime_safety import RuntimeSafety, status_text
from sinusim.server.runtime_types import (
    ActiveTrial,
    ConflictError,
    RedesignStatus,
    RuntimeConfig,
    RuntimeSnapshot,
)
from sinusim.server.schemas import EventCreate, TrialDesign, TrialPublic
from sinusim.server.scoring import trial_metrics
from sinusim.server.storage import (
    NotFoundError,
    RunConflictError,
    SampleWriter,
    StorageError,
    Store,
    utc_now,
)

log = logging.getLogger(__name__)
T = TypeVar("T")


class Runtime(RuntimeParams, RuntimeSafety):
    """Owns the devices, the stack, the control loop and the trial being recorded.

    Parameters
    ----------
    config : RuntimeConfig
        Devices, rate and initial parameters.
    store : Store
        Repository for trials, events and samples.
    """

    def __init__(self, config: RuntimeConfig, store: Store) -> None:
        parse_haptic_spec(config.device)
        sensor_kind = parse_force_sensor_spec(config.force_sensor)
        if config.device != "sim" and type(sensor_kind).__name__ == "SimSpec":
            raise ValueError("--force-sensor sim needs --device sim (the simulated sensor measures the simulated hand)")
        self.config = config
        self.store = store
        self.writer = SampleWriter(store, on_fault=self._on_storage_fault, on_lost=self._on_storage_fault)
        self.device_kind = config.device.split(":", 1)[0]
        self.sensor_kind = config.force_sensor.split(":", 1)[0]
        self._params = config.params
        self._params_lock = threading.Lock()
        self._trial_lock = threading.Lock()
        self._inbox: collections.deque[Callable[[], None]] = collections.deque()
        self._redesign_pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="redesign")
        self._finalize_pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="trial-finalize")
        self._redesign_gen = 0
        self._redesign_target: RigParams | None = None
        self.redesign = RedesignStatus()
        self.rig: SimRig | None = None
        self._device: HapticDevice | None = None
        self._sensor: ForceSensor | None = None
        self._stack: ControlStack | None = None
        self._loop: ControlLoop | None = None
        self._trial: ActiveTrial | None = None
        self._calibration: CalibrationRecorder | None = None
        self._calibrating = threading.Lock()  # one calibration at a time; a second request is refused
        self._watchdog_reason = ""
        self._stopping = False
        self._allowed_n = 0.0
        self._last_cmd_n = 0.0
        self._last_t_s: float | None = None
        self._tick_t_s = 0.0
        self._safety_kind = "starting"
        self._sensor_fresh_since: float | None = None  # tick time since which the force samples are fresh
        self._solve_ms = np.zeros(2048)
        self._snapshot: RuntimeSnapshot | None = None
        self._orbit_m = expected_orbit_m(config.params.tissue)

    # -- life cycle -------------------------------------------------------------------
    def start(self) -> None:
        """Open the devices, design the stack (slow) and start the loop; raises on bad devices."""
        cfg = self.config
        design = design_for_rig(self._params, cfg.rate_hz)
        haptic = make_haptic_device(cfg.device)
        external = make_force_sensor(cfg.force_sensor, data_dir=cfg.data_dir, stale_after_s=cfg.stale_sensor_s)
        if haptic is None:
            op = self._params.operator
            step_s = 1.0 / cfg.rate_hz
            self.rig = (SensorDrivenRig(op, external, stale_after_s=cfg.stale_sensor_s, step_s=step_s)
                        if external is not None else SimRig(op, step_s=step_s))
            haptic = self.rig.haptic
        self._device = haptic
        self._sensor = external if external is not None else self.rig.sensor  # type: ignore[union-attr]
        self._sensor.open()
        self._device.open()
        start_m = self._device.read().position_m if self.rig is None else self._params.operator.start_position_m
        self._stack = ControlStack(design, start_m=start_m)
        self.writer.start()
        self._loop = ControlLoop(self._tick, rate_hz=cfg.rate_hz, miss_threshold=cfg.miss_threshold,
                                 on_watchdog=self._on_watchdog)
        self._loop.start()
        log.info("runtime started: device %s, sensor %s, %s at %g Hz", cfg.device, cfg.force_sensor,
                 self._params.controller.name, cfg.rate_hz)

    def stop(self) -> None:
        """Abort a running trial, ramp the force to zero, stop the loop and close the devices."""
        active = self._trial
        if active is not None and self._loop is not None and self._loop.running:
            try:
                self.abort_trial(active.id, detail="server stopped")
            except (ConflictError, NotFoundError, TimeoutError, StorageError) as exc:
                log.error("could not abort trial %d on stop: %s", active.id, exc)
        self._stopping = True
        deadline = time.monotonic() + self.config.ramp_s + 0.2
        while self._loop is not None and self._loop.running and time.monotonic() < deadline:
            if self._allowed_n == 0.0:
                break
            time.sleep(0.01)
        if self._loop is not None:
            self._loop.stop(2.0)
        if self._device is not None:
            self._device.command_force(0.0)
            self._device.close()
        if self._sensor is not None:
            self._sensor.close()
        self._redesign_pool.shutdown(wait=False, cancel_futures=True)
        self._finalize_pool.shutdown(wait=True)
        self.writer.stop()

    # -- read side (any thread, lock-free) --------------------------------------------
    def snapshot(self) -> RuntimeSnapshot | None:
        """The latest tick's state (``None`` before the first tick)."""
        return self._snapshot

    @property
    def params(self) -> RigParams:
        """Parameters applied now (a redesign in progress is not included)."""
        return self._params

    @property
    def rate_hz(self) -> float:
        return self.config.rate_hz

    def loop_stats(self) -> LoopStats | None:
        return self._loop.stats() if self._loop is not None else None

    def device_status(self) -> DeviceStatus:
        return self._device.state if self._device is not None else DeviceStatus(DeviceState.DISCONNECTED, "not started")

    def sensor_status(self) -> DeviceStatus:
        return self._sensor.state if self._sensor is not None else DeviceStatus(DeviceState.DISCONNECTED, "not started")

    def controller_counters(self) -> tuple[int, int, float]:
        """Solves and fallbacks of the current design, and the solve-time p99 [ms]."""
        ctl = self._stack.design.controller if self._stack is not None else None
        n = min(self._loop.stats().ticks if self._loop else 0, self._solve_ms.shape[0])
        p99 = float(np.percentile(self._solve_ms[:n], 99)) if n else 0.0
        return (ctl.solves, ctl.fallbacks, p99) if ctl is not None else (0, 0, 0.0)

    @property
    def active_trial_id(self) -> int | None:
        trial = self._trial
        return trial.id if trial is not None else None

    # -- loop thread ------------------------------------------------------------------
    def _call_in_loop(self, fn: Callable[[], T], *, timeout_s: float = 2.0) -> T:
        """Run ``fn`` in the loop thread at the next step boundary and return its result."""
        if self._loop is None or not self._loop.running:
            raise ConflictError("the control loop is not running")
        fut: concurrent.futures.Future[T] = concurrent.futures.Future()

        def run() -> None:
            try:
                fut.set_result(fn())
            except Exception as exc:  # noqa: BLE001 - re-raised in the caller's thread
                fut.set_exception(exc)

        self._inbox.append(run)
        try:
            return fut.result(timeout_s)
        except concurrent.futures.TimeoutError as exc:
            raise TimeoutError("the control loop did not take the command in time") from exc

    def _event(self, kind: str, detail: str, *, trial: ActiveTrial | None = None, t_s: float | None = None) -> None:
        """Queue an event for the running trial (no-op when none runs)."""
        trial = trial if trial is not None else self._trial
        if trial is None:
            return
        t_rel = (t_s if t_s is not None else time.perf_counter()) - trial.t0_s
        self.writer.append_event(EventCreate(trial_id=trial.id, t=max(t_rel, 0.0), kind=kind, detail=detail[:4000]))

    def _on_watchdog(self, reason: str) -> None:
        self._watchdog_reason = reason
        self._event("watchdog", reason)

    def _require_stack(self) -> ControlStack:
        """The stack, which exists from ``start()`` on (loop-thread callers only)."""
        if self._stack is None or self._device is None or self._sensor is None:
            raise RuntimeError("the runtime is not started")
        return self._stack

    def _tick(self, index: int, t_s: float) -> None:
        self._tick_t_s = t_s
        while self._inbox:
            self._inbox.popleft()()
        device, sensor, stack = self._device, self._sensor, self._require_stack()
        reading = device.read()
        sample = sensor.latest()
        dev_status, sen_status = device.state, sensor.state
        kind, reason = self._safety(dev_status, sen_status, sample)
        out = stack.step(reading.position_m, sample.force_n if kind in ("", "watchdog", "stopping") else 0.0)
        # The device clamps to its own limit too (the Falcon 8 N, the simulated rig 10 N): applied here as well,
        # the record holds the force the device outputs, not a larger one it was asked for.
        u_max = min(stack.design.params.controller.u_max_n, device.force_limit_n)
        dt = min(t_s - self._last_t_s, 0.1) if self._last_t_s is not None else 0.0
        self._last_t_s = t_s
        slope = u_max * dt / self.config.ramp_s
        if kind:
            if kind != self._safety_kind:
                # The ramp down starts from the output now. A device gone stale has faded its output to zero by
                # itself (its command watchdog, after a stalled loop): resuming at the last command would re-arm
                # it with a step of up to u_max on the hand, so its ramp starts at zero, and so does the way back.
                output_n = 0.0 if kind == "device_stale" else abs(self._last_cmd_n)
                self._allowed_n = min(self._allowed_n, output_n)
            self._allowed_n = max(self._allowed_n - slope, 0.0)
        else:
            self._allowed_n = min(self._allowed_n + slope, u_max)
        calib = self._calibration
        if calib is not None and kind:
            calib.fail(f"force held at zero: {reason}")
        target = float(out.u_n) if calib is None else calib.command(reading.position_m, sample)
        cmd = min(max(target, -self._allowed_n), self._allowed_n)
        device.command_force(cmd)
        self._last_cmd_n = cmd
        if kind != self._safety_kind:
            self._on_safety_change(kind, reason, t_s)
        trial = self._trial
        t_rel = t_s - trial.t0_s if trial is not None else None
        self._solve_ms[index % self._solve_ms.shape[0]] = out.solve_ms
        # The record holds the operator's force as measured: none (NULL) while the sensor has no fresh reading,
        # not the 0 N the stack was given then, which would read as a release.
        measured_n = sample.force_n if self._sensor_fresh(sen_status, sample) and math.isfinite(sample.force_n) else None
        task = trial.task if trial is not None else None
        step = (task.step(t_rel, float(out.position_m), measured_n if measured_n is not None else math.nan,
                          out.phase.value)
                if task is not None and t_rel is not None else None)
        fracture_m = task.fracture_m if task is not None else None
        self._snapshot = RuntimeSnapshot(
            tick=index, t_s=t_s, position_m=float(out.position_m), reference_m=float(out.reference_m),
            reference_velocity_m_s=float(out.reference_velocity_m_s), force_n=float(out.force_n), u_n=cmd,
            u_requested_n=float(out.u_requested_n), region=int(out.region), phase=out.phase.value,
            fracture=out.phase.value == "fractured", fracture_just_happened=out.fracture_just_happened,
            tissue_force_n=float(out.tissue_force_n), solve_ms=float(out.solve_ms), status=out.status,
            trial_id=trial.id if trial is not None else None, trial_t_s=t_rel, safety=reason,
            device_state=dev_status.state.value, sensor_state=sen_status.state.value, sensor_age_s=sample.age_s,
            task_phase=step.phase.value if step is not None else "", plunge_mm=step.plunge_mm if step else 0.0,
            orbit_m=fracture_m if fracture_m is not None else self._orbit_m,
            fracture_t_s=task.fracture_t_s if task is not None else None,
        )
        if trial is not None and t_rel is not None:
            self.writer.append_sample(trial.id, (
                t_rel, float(out.position_m), float(out.reference_m), measured_n, cmd,
                float(out.u_requested_n), int(out.region), out.phase.value, float(out.tissue_force_n),
                float(out.solve_ms), out.status,
            ))
            if out.fracture_just_happened:
                self._event("fracture", f"tissue fractured at {out.position_m * 1e3:.2f} mm", t_s=t_s)
            if step is not None and step.changed:
                self._event("task", step.phase.value + (f": {step.end_reason}" if step.end_reason else ""), t_s=t_s)
                if step.end_reason:  # the protocol ended the task: the trial is complete, as if stopped
                    self._end_in_loop(trial, f"task done: {step.end_reason}", t_s)
                    return
            if self.rig is not None and self._params.operator.mode == "profile" and self.rig.profile_finished:
                # A replayed profile has ended: the trial is complete, as if stopped.
                self._end_in_loop(trial, "operator profile ended", t_s)

    def _end_in_loop(self, trial: ActiveTrial, detail: str, t_s: float) -> None:
        """Loop thread: stop recording ``trial`` now and close it as completed off the loop."""
        self._trial = None
        if self.rig is not None:
            self.rig.stop_operator()
        self._finalize_pool.submit(self._finalize, trial, "completed", "stopped", detail, t_s)

    def _on_safety_change(self, kind: str, reason: str, t_s: float) -> None:
        previous = self._safety_kind
        self._safety_kind = kind
        if kind:
            log.warning("force held at zero: %s", reason)
        elif previous:
            log.info("force allowed again (was: %s)", previous)
        self._event("safety", reason or f"cleared ({previous})", t_s=t_s)
        trial = self._trial
        if trial is not None and kind in ("sensor_fault", "device_fault"):
            self._trial = None  # stop recording now; the store is updated off the loop thread
            self._finalize_pool.submit(self._finalize, trial, "aborted", "fault", reason, t_s)

    # -- trials -----------------------------------------------------------------------
    def start_trial(self, trial_id: int) -> TrialPublic:
        """Start recording ``trial_id`` (pending); ``ConflictError`` if another runs or a calibration does."""
        if self._calibrating.locked():
            raise ConflictError("an arm calibration is running; start the trial after it")
        with self._trial_lock:
            trial = self.store.get_trial(trial_id)
            running = self.store.running_trial_id()
            if running is not None or self._trial is not None:
                raise ConflictError(f"trial {running if running is not None else self.active_trial_id} is running")
            if trial.state != "pending":
                where = f" on station {trial.station}" if trial.state == "running" else ""
                raise ConflictError(f"trial {trial_id} is {trial.state}{where}; only a pending trial can start")
            refusal = self._start_refusal()
            if refusal:
                raise ConflictError(f"cannot start a trial: {refusal}")
            params = self._params
            profile = None
            if self.rig is not None and params.operator.mode == "profile":
                try:  # reading the file: here, not in the loop thread
                    profile = load_operator_profile(params.operator.profile, self.config.data_dir)
                except ProfileUnavailable as exc:
                    raise ConflictError(f"operator {exc}") from None
            try:
                self.store.claim_trial(trial_id)  # the database keeps one running trial per station
            except RunConflictError as exc:
                raise ConflictError(str(exc)) from exc
            try:
                active = self._call_in_loop(lambda: self._begin(trial_id, profile))
            except (ConflictError, TimeoutError):
                self.store.set_trial_state(trial_id, "pending")
                raise
            try:
                self.store.set_trial_state(trial_id, "running", started_at=active.started_at, params=params,
                                           rate_hz=self.config.rate_hz)
            except Exception:
                self._call_in_loop(lambda: self._end(trial_id))
                raise
            self._event("started", f"controller {params.controller.name}, {self.config.rate_hz:g} Hz, "
                                   f"arm {params.controller.arm_source}", trial=active, t_s=active.t0_s)
            mismatch = arm_mismatch(self.store, trial.subject, params)
            if mismatch:
                self._event("arm", mismatch, trial=active, t_s=active.t0_s)
            return self.store.get_trial(trial_id)

    def _start_refusal(self) -> str:
        """Why no trial may start now ('' if one may): a device or force sensor in fault records nothing useful,
        and a sensor that sends no readings (none yet, or stale) would record 0 N for a trial that looks valid."""
        sensor = self.sensor_status()  # read once: the checks below judge one state, not two
        for what, status in (("device", self.device_status()), ("force sensor", sensor)):
            if status.state in (DeviceState.FAULT, DeviceState.DISCONNECTED):
                return f"{what} {status_text(status)}; fix it and try again"
        if sensor.state in (DeviceState.CONNECTING, DeviceState.STALE):
            return (f"the force sensor sends no readings ({status_text(sensor)}); check its cable, port and baud "
                    "rate, then try again")
        return ""

    def _restart_from_rest(self) -> None:
        """Loop thread: the stack reset where the tool rests, the watchdog re-armed, the force ramped in again."""
        start_m = (self._params.operator.start_position_m if self.rig is not None
                   else self._device.read().position_m)  # type: ignore[union-attr]
        self._require_stack().reset(start_m)
        if self._watchdog_reason and self._loop is not None:
            self._watchdog_reason = ""
            self._loop.rearm_watchdog()
        self._allowed_n = 0.0

    def _begin(self, trial_id: int, profile: Profile | None) -> ActiveTrial:
        # The simulated tool goes back to rest in the same tick as the stack: reset from another thread,
        # the old stack would see the tool jump 65 mm for a few ticks, kick it, and the trial would start
        # with a +-6 N swing (measured).
        if self.rig is not None:
            self.rig.reset()  # 0.2 ms
            if profile is not None:
                self.rig.start_operator(profile)
        self._restart_from_rest()
        params = self._params
        task = TaskProtocol(params.task, surface_position_m=params.tissue.surface_position_mm / 1e3)
        # The wall time of t = 0, the tick's wake-up: the resets above can take tens of ms on a loaded host, and
        # started_at + t must be the wall time of every sample and event.
        started_at = utc_now() - timedelta(seconds=max(time.perf_counter() - self._tick_t_s, 0.0))
        self._trial = ActiveTrial(trial_id, self._tick_t_s, started_at, task,
                                  designs=[TrialDesign(0.0, params.controller.u_max_n, params.controller.name)])
        return self._trial

    def _end(self, trial_id: int) -> ActiveTrial | None:
        trial = self._trial
        if trial is None or trial.id != trial_id:
            return None
        self._trial = None
        if self.rig is not None:
            self.rig.stop_operator()
        return trial

    def stop_trial(self, trial_id: int) -> TrialPublic:
        """Stop the running trial: completed, with metrics."""
        return self._close_trial(trial_id, "completed", "stopped", "stopped by request")

    def abort_trial(self, trial_id: int, *, detail: str = "aborted by request") -> TrialPublic:
        """Abort a running or pending trial (samples kept)."""
        return self._close_trial(trial_id, "aborted", "aborted", detail)

    def _close_trial(self, trial_id: int, state: str, kind: str, detail: str) -> TrialPublic:
        with self._trial_lock:
            # The trial this rig records comes off the control loop before any database call: a database that
            # does not answer must not keep a trial (and the simulated operator) running after a stop or abort.
            active = self._call_in_loop(lambda: self._end(trial_id)) if self.active_trial_id == trial_id else None
            if active is None:
                trial = self.store.get_trial(trial_id)
                if trial.state == "pending" and state == "aborted":
                    return self.store.set_trial_state(trial_id, "aborted", ended_at=utc_now())
                if trial.state != "running":
                    raise ConflictError(f"trial {trial_id} is {trial.state}, not running")
                if trial.station != self.store.station:  # only that station records it: closing it here would not stop it
                    raise ConflictError(self.store.running_conflict(trial_id, trial.station))
                active = ActiveTrial(trial_id, time.perf_counter(), utc_now())  # detached already (a fault): settle
            self._event(kind, detail, trial=active, t_s=time.perf_counter())
            ended_at = utc_now()
            try:
                self._settle(active, state, ended_at)
            except StorageError:
                self._finalize_pool.submit(self._settle_retrying, active, state, ended_at)
                raise
            return self.store.get_trial(trial_id)

    def _finalize(self, trial: ActiveTrial, state: str, kind: str, detail: str, t_s: float) -> None:
        """A finalize thread: the closing event, then the record closed (retried while the storage fails)."""
        self._event(kind, detail, trial=trial, t_s=t_s)
        self._settle_retrying(trial, state, utc_now())

    def _settle_retrying(self, trial: ActiveTrial, state: str, ended_at: datetime) -> None:
        while True:
            try:
                with self._trial_lock:
                    self._settle(trial, state, ended_at)
                return
            except NotFoundError:  # deleted under us (by hand: the API refuses a running trial)
                log.error("trial %d was deleted while it ran; nothing to close", trial.id)
                return
            except StorageError as exc:
                if self._stopping:
                    log.error("trial %d not closed (storage: %s): the next start marks it aborted, with its "
                              "metrics", trial.id, exc.reason)
                    return
                time.sleep(1.0)  # the writer retries its batch meanwhile; the samples go first

    def _settle(self, trial: ActiveTrial, state: str, ended_at: datetime) -> None:
        """Flush the recorder, compute the metrics and close the record (never the loop thread)."""
        if not self.writer.flush():
            raise StorageError(self.writer.fault or "the sample writer did not commit in time")
        rows = self.store.samples(trial.id)
        # The parameters applied last, with the task the trial was followed by.
        params = self._params if trial.task is None else self._params.model_copy(update={"task": trial.task.params})
        metrics = trial_metrics(rows, params, rate_hz=self.config.rate_hz, designs=trial.designs)
        self.store.set_trial_state(trial.id, state, ended_at=ended_at, metrics=metrics)
        log.info("trial %d %s: %d samples", trial.id, state, len(rows))

    def _on_storage_fault(self, reason: str, trial_id: int | None = None) -> None:
        """The writer's first failure of an incident, or rows of ``trial_id`` it dropped: abort the running trial
        (if it is ``trial_id``) with a ``storage:`` event. The force does not depend on the storage."""
        trial = self._trial
        if trial is not None and trial_id in (None, trial.id):
            self._trial = None  # stop recording now; the samples already queued wait for the retry
            self._finalize_pool.submit(self._finalize, trial, "aborted", "storage", f"storage: {reason}",
                                       time.perf_counter())

    # -- arm calibration ----------------------------------------------------------------
    def record_calibration(self, *, duration_s: float, amplitude_n: float) -> CalibrationData:
        """Apply the multisine for ``duration_s`` and return the record (blocks; no trial may run)."""
        if isinstance(self.rig, SensorDrivenRig):
            raise ConflictError("the simulated device with an external force sensor cannot calibrate an arm: "
                                "the sensor does not measure the simulated handle")
        if not self._calibrating.acquire(blocking=False):
            raise ConflictError("a calibration is running; wait for its result")
        try:
            return self._record_calibration(duration_s=duration_s, amplitude_n=amplitude_n)
        finally:
            self._calibrating.release()

    @property
    def calibration_progress(self) -> float | None:
        """Fraction of a running calibration's excitation done; None when none runs."""
        rec = self._calibration
        return min(rec.k / rec.n, 1.0) if rec is not None else None

    def _record_calibration(self, *, duration_s: float, amplitude_n: float) -> CalibrationData:
        with self._trial_lock:
            if self._trial is not None or self.store.running_trial_id() is not None:
                raise ConflictError("a trial is running; stop it before calibrating")
            rec = CalibrationRecorder(rate_hz=self.config.rate_hz, duration_s=duration_s, amplitude_n=amplitude_n)
            self._call_in_loop(lambda: self._switch_calibration(rec))
            try:
                # The simulated rig runs in lockstep, so a loaded host stretches the wall time.
                finished = rec.done.wait(3.0 * duration_s + 5.0)
            finally:
                self._call_in_loop(lambda: self._switch_calibration(None))
            if not finished or rec.error:
                raise CalibrationFailed(rec.error or "the control loop did not finish the excitation in time")
            return rec.data()

    def _switch_calibration(self, rec: CalibrationRecorder | None) -> None:
        """Loop thread: start or end a calibration from rest (the simulated tool and the stack in one tick)."""
        if self.rig is not None:
            self.rig.reset()
            if rec is not None:
                self.rig.start_calibration()
        self._restart_from_rest()
        self._calibration = rec

    # -- simulated operator -----------------------------------------------------------
    @property
    def push_n(self) -> float | None:
        """The interactive push target of the simulated operator [N]; ``None`` without one."""
        if self.rig is None or isinstance(self.rig, SensorDrivenRig):
            return None
        return self.rig.push_target_n

    def set_push(self, push_n: float) -> None:
        """Interactive push of the simulated operator [N]; ``ConflictError`` without a sim device."""
        if self.rig is None or isinstance(self.rig, SensorDrivenRig):
            raise ConflictError(f"the device is {self.config.device!r} with sensor {self.config.force_sensor!r}, "
                                "not the simulated operator")
        self.rig.set_push(push_n)

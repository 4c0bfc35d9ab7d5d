"""Runtime safety (watchdog, stale and faulty sensor), parameter changes and trial recording."""

from __future__ import annotations

import re
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from sinusim.controller.models.tissue import TissueParams
from sinusim.controller.params import ControllerParams, ObserverParams, RigParams
from sinusim.devices.base import DeviceState, DeviceStatus, ForceSample
from sinusim.server.profiles import save_uploaded
from sinusim.server.runtime import Runtime
from sinusim.server.runtime_types import ConflictError, RuntimeConfig
from sinusim.server.schemas import TrialCreate, TrialDesign
from sinusim.server.storage import open_store
from tests.helpers import wait_until


class ControlledSensor:
    """Wraps the sim sensor; the test can make it stale or faulty."""

    def __init__(self, inner) -> None:  # type: ignore[no-untyped-def]
        self.inner = inner
        self.age_s: float | None = None
        self.status: DeviceStatus | None = None

    @property
    def state(self) -> DeviceStatus:
        return self.status or self.inner.state

    def open(self) -> None:
        self.inner.open()

    def close(self) -> None:
        self.inner.close()

    def latest(self) -> ForceSample:
        s = self.inner.latest()
        return s._replace(age_s=self.age_s) if self.age_s is not None else s


class ControlledDevice:
    """Wraps the sim haptic device; the test can make it report stale and sees every command."""

    def __init__(self, inner) -> None:  # type: ignore[no-untyped-def]
        self.inner = inner
        self.status: DeviceStatus | None = None
        self.commands: list[float] = []

    @property
    def state(self) -> DeviceStatus:
        return self.status or self.inner.state

    def __getattr__(self, name: str):  # type: ignore[no-untyped-def]
        return getattr(self.inner, name)

    def command_force(self, force_n: float) -> None:
        self.commands.append(force_n)
        self.inner.command_force(force_n)


@pytest.fixture
def runtime(tmp_path: Path) -> Iterator[Runtime]:
    params = RigParams(controller=ControllerParams(name="pd"))
    rt = Runtime(RuntimeConfig(params=params, data_dir=tmp_path, miss_threshold=10),
                 open_store(f"sqlite:///{tmp_path}/t.db"))
    rt.start()
    rt.rig.set_params(params.operator.model_copy(update={"mode": "interactive"}))  # type: ignore[union-attr]
    rt.set_push(2.0)
    assert wait_until(lambda: rt.snapshot() is not None and abs(rt.snapshot().u_n) > 0.05)  # type: ignore[union-attr]
    yield rt
    rt.stop()


def _motor_n(rt: Runtime) -> float:
    return rt.rig.haptic.output_force_n  # type: ignore[union-attr]


def test_watchdog_trips_on_slow_steps_and_ramps_force_to_zero(runtime: Runtime) -> None:
    stack = runtime._stack
    real_step = stack.step  # type: ignore[union-attr]

    def slow_step(position_m: float, force_n: float):  # type: ignore[no-untyped-def]
        time.sleep(0.012)
        return real_step(position_m, force_n)

    stack.step = slow_step  # type: ignore[method-assign,union-attr]
    assert wait_until(lambda: runtime.loop_stats().watchdog_tripped, 3.0)  # type: ignore[union-attr]
    tripped_at = time.monotonic()
    assert wait_until(lambda: _motor_n(runtime) == 0.0 and runtime.snapshot().u_n == 0.0, 1.0)  # type: ignore[union-attr]
    assert time.monotonic() - tripped_at < 0.6  # ramp_s = 0.3 s, plus a slow tick or two
    assert runtime.snapshot().safety.startswith("watchdog")  # type: ignore[union-attr]
    stack.step = real_step  # type: ignore[method-assign,union-attr]
    time.sleep(0.3)
    assert runtime.snapshot().u_n == 0.0  # latched until a trial start re-arms it  # type: ignore[union-attr]
    trial = runtime.store.create_trial(TrialCreate(), runtime.params)
    runtime.start_trial(trial.id)
    assert wait_until(lambda: not runtime.loop_stats().watchdog_tripped and abs(runtime.snapshot().u_n) > 0, 2.0)  # type: ignore[union-attr]
    runtime.stop_trial(trial.id)


def test_stale_sensor_zeroes_force_and_fault_aborts_the_trial(runtime: Runtime) -> None:
    sensor = ControlledSensor(runtime._sensor)
    runtime._sensor = sensor  # type: ignore[assignment]
    trial = runtime.store.create_trial(TrialCreate(subject="safety"), runtime.params)
    runtime.start_trial(trial.id)
    time.sleep(0.4)
    sensor.age_s = 0.5
    assert wait_until(lambda: _motor_n(runtime) == 0.0, 1.0)
    assert "stale" in runtime.snapshot().safety and runtime.active_trial_id == trial.id  # type: ignore[union-attr]
    sensor.age_s = None
    assert wait_until(lambda: abs(runtime.snapshot().u_n) > 0.05, 2.0)  # type: ignore[union-attr]
    sensor.status = DeviceStatus(DeviceState.FAULT, "unplugged")
    assert wait_until(lambda: runtime.store.get_trial(trial.id).state == "aborted", 2.0)
    assert wait_until(lambda: _motor_n(runtime) == 0.0, 1.0)
    record = runtime.store.get_trial(trial.id)
    kinds = [e.kind for e in record.events]
    assert record.sample_count > 50 and record.metrics is not None
    assert kinds[0] == "started" and "fault" in kinds and kinds.count("safety") >= 3
    assert any("unplugged" in e.detail for e in record.events)
    with pytest.raises(ConflictError):
        runtime.stop_trial(trial.id)


def test_live_change_and_redesign_are_events_of_the_running_trial(runtime: Runtime) -> None:
    trial = runtime.store.create_trial(TrialCreate(), runtime.params)
    runtime.start_trial(trial.id)
    assert runtime.update_group("tissue", TissueParams(surface_position_mm=-4.0)) == "now"
    assert runtime._stack.venv.tissue.params.surface_position_mm == -4.0  # type: ignore[union-attr]
    assert runtime.params.tissue.surface_position_mm == -4.0
    old_design = runtime._stack.design  # type: ignore[union-attr]
    new_ctl = runtime.params.controller.model_copy(update={"u_max_n": 5.0})
    assert runtime.update_group("controller", new_ctl) == "redesigning"
    assert wait_until(lambda: runtime.redesign.state == "done", 10.0)
    assert runtime.redesign.detail.startswith("pd designed in ")
    assert runtime._stack.design is not old_design and runtime.params.controller.u_max_n == 5.0  # type: ignore[union-attr]
    # the live change made before the redesign survives the swap
    assert runtime._stack.design.params.tissue.surface_position_mm == -4.0  # type: ignore[union-attr]
    assert runtime.update_group("observer", ObserverParams(disturbance_decay_rate=0.06)) == "redesigning"
    assert wait_until(lambda: runtime.redesign.state == "failed", 10.0)
    assert "infeasible" in runtime.redesign.error and runtime.params.observer.disturbance_decay_rate == ObserverParams().disturbance_decay_rate
    done = runtime.stop_trial(trial.id)
    details = [(e.kind, e.detail) for e in done.events]
    assert any(k == "params" and d.startswith("tissue:") for k, d in details)
    assert any(k == "params" and "redesigned" in d for k, d in details)
    assert any(k == "redesign_failed" for k, _ in details)
    assert done.state == "completed" and done.metrics is not None and done.metrics.u_max == 5.0


def test_second_trial_conflicts_and_push_needs_the_sim(runtime: Runtime) -> None:
    a = runtime.store.create_trial(TrialCreate(), runtime.params)
    b = runtime.store.create_trial(TrialCreate(), runtime.params)
    runtime.start_trial(a.id)
    with pytest.raises(ConflictError):
        runtime.start_trial(b.id)
    runtime.abort_trial(a.id)
    with pytest.raises(ConflictError):
        runtime.start_trial(a.id)
    assert runtime.abort_trial(b.id).state == "aborted"


def test_sim_sensor_needs_the_sim_device(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="needs --device sim"):
        Runtime(RuntimeConfig(params=RigParams(), data_dir=tmp_path, device="falcon"),
                open_store(f"sqlite:///{tmp_path}/x.db"))


def test_a_replayed_profile_completes_its_trial(tmp_path: Path) -> None:
    save_uploaded("short", b"t,force\n0,0\n0.5,1.0\n1.0,0.0\n", tmp_path)  # as PUT /api/profiles/short does
    op = RigParams().operator.model_copy(update={"mode": "profile", "profile": "short"})
    params = RigParams(controller=ControllerParams(name="pd"), operator=op)
    rt = Runtime(RuntimeConfig(params=params, data_dir=tmp_path), open_store(f"sqlite:///{tmp_path}/t.db"))
    rt.start()
    try:
        trial = rt.store.create_trial(TrialCreate(subject="s", condition="", notes=""), params)
        rt.start_trial(trial.id)
        assert wait_until(lambda: rt.store.get_trial(trial.id).state == "completed", timeout_s=20.0)
        done = rt.store.get_trial(trial.id)
        assert any(e.detail == "operator profile ended" for e in done.events)
        assert done.sample_count >= 150  # ~1 s at 200 Hz
    finally:
        rt.stop()


def test_a_trial_after_a_plunge_starts_from_rest_without_a_kick(tmp_path: Path) -> None:
    # The simulated tool is put back to rest in the loop tick that resets the stack. Reset from the
    # request thread, the old stack saw the tool jump from the travel stop to the rest position, and the
    # next trial began with a +-6 N swing (measured); a first trial starts within 1.5 N.
    from sinusim.server.schemas import SAMPLE_FIELDS

    params = RigParams()
    store = open_store(f"sqlite:///{tmp_path}/t.db")
    rt = Runtime(RuntimeConfig(params=params, data_dir=tmp_path), store)
    rt.start()
    try:
        rt.rig.set_params(params.operator.model_copy(update={"mode": "interactive"}))  # type: ignore[union-attr]
        rt.set_push(8.0)
        assert wait_until(lambda: (snap := rt.snapshot()) is not None and snap.position_m > 0.04, 30.0)
        rt.set_push(0.0)
        trial = store.create_trial(TrialCreate(subject="kick"), rt.params)
        rt.start_trial(trial.id)
        assert wait_until(lambda: store.get_trial(trial.id).sample_count >= 100, 30.0)
        rt.stop_trial(trial.id)
        u = [row[SAMPLE_FIELDS.index("u_n")] for row in store.samples(trial.id)[:60]]  # the first 0.3 s
        position = [row[SAMPLE_FIELDS.index("position_m")] for row in store.samples(trial.id)[:3]]
        assert position[0] == pytest.approx(params.operator.start_position_m, abs=1e-4)
        assert max(abs(v) for v in u) < 3.0, u
    finally:
        rt.stop()


def test_started_at_is_the_wall_time_of_the_first_sample_even_after_a_slow_reset(runtime: Runtime,
                                                                               monkeypatch: pytest.MonkeyPatch) -> None:
    """started_at + t is each sample's wall time: a reset that takes 150 ms does not shift the trial's clock."""
    slow = runtime._restart_from_rest

    def restart_slowly() -> None:
        time.sleep(0.15)
        slow()

    monkeypatch.setattr(runtime, "_restart_from_rest", restart_slowly)
    trial = runtime.store.create_trial(TrialCreate(), runtime.params)
    called = time.time()
    started = runtime.start_trial(trial.id)
    returned = time.time()
    assert started.started_at is not None
    t0 = started.started_at.timestamp()
    assert called - 0.01 <= t0 <= returned - 0.14  # the wake-up before the 150 ms reset, not the end of it
    time.sleep(0.3)
    done = runtime.stop_trial(trial.id)
    rows = runtime.store.samples(trial.id)
    assert done.sample_count == len(rows) > 0 and rows[0][0] == 0.0  # the first sample is the wake-up's


def test_a_group_sent_back_unchanged_is_not_redesigned(runtime: Runtime) -> None:
    """A form submitted without a change applies nothing, instead of a redesign that changes nothing."""
    assert wait_until(lambda: runtime.redesign.state in ("idle", "done", "failed"), 10.0)
    before = runtime.redesign
    assert runtime.update_group("controller", runtime.params.controller) == "now"
    assert runtime.redesign is before


def test_a_stop_takes_the_trial_off_the_loop_before_the_database_answers(runtime: Runtime,
                                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    """A hung database (PostgreSQL frozen) once kept a stopped trial running for 20 s, until its task timeout."""
    import threading

    trial = runtime.store.create_trial(TrialCreate(), runtime.params)
    runtime.start_trial(trial.id)
    answer = threading.Event()
    read = runtime.store.get_trial

    def hung(trial_id: int):  # type: ignore[no-untyped-def]
        answer.wait(10.0)
        return read(trial_id)

    monkeypatch.setattr(runtime.store, "get_trial", hung)
    stopping = threading.Thread(target=runtime.stop_trial, args=(trial.id,))
    stopping.start()
    try:
        assert wait_until(lambda: runtime.active_trial_id is None, 2.0)  # off the loop, the database still silent
        assert stopping.is_alive()
    finally:
        answer.set()
        stopping.join(10.0)
    assert read(trial.id).state == "completed"


def test_a_device_that_faded_by_itself_is_not_re_armed_at_full_force(runtime: Runtime) -> None:
    """A Falcon's command watchdog fades its output to 0 after a stalled loop: the next commands must ramp up
    from 0, not resume the 9.7 N commanded before the stall (a probe saw 0.01 -> 8 N within 3 ms)."""
    device = ControlledDevice(runtime._device)
    runtime._device = device  # type: ignore[assignment]
    runtime.set_push(8.0)
    assert wait_until(lambda: abs(runtime.snapshot().u_n) > 3.0, 3.0)  # type: ignore[union-attr]
    stale_from = len(device.commands)
    device.status = DeviceStatus(DeviceState.STALE, "no command for 60 ms: output faded")
    time.sleep(0.2)
    back_from = len(device.commands)
    device.status = None
    assert wait_until(lambda: abs(runtime.snapshot().u_n) > 3.0, 3.0)  # type: ignore[union-attr]
    assert max(abs(c) for c in device.commands[stale_from + 1:back_from]) == 0.0  # held at the faded output
    back = [abs(c) for c in device.commands[back_from:]]
    assert back[0] < 1.0  # the first command after recovery is a ramp step, not the 8 N from before the stall
    ramp_ticks = next(i for i, c in enumerate(back) if c > 3.0)
    assert ramp_ticks * 0.005 >= 0.5 * 3.0 / runtime.params.controller.u_max_n * runtime.config.ramp_s


def test_no_trial_starts_on_a_sensor_that_sends_no_readings(runtime: Runtime) -> None:
    """A silent port once gave a trial of 0 N samples with metrics, and no safety event in it."""
    sensor = ControlledSensor(runtime._sensor)
    runtime._sensor = sensor  # type: ignore[assignment]
    trial = runtime.store.create_trial(TrialCreate(), runtime.params)
    for state in (DeviceState.CONNECTING, DeviceState.STALE):
        sensor.status = DeviceStatus(state, "no good sample from /dev/pts/9 for 800 ms")
        with pytest.raises(ConflictError, match="sends no readings"):
            runtime.start_trial(trial.id)
        assert runtime.store.get_trial(trial.id).state == "pending"
    sensor.status = None
    runtime.start_trial(trial.id)
    assert runtime.active_trial_id == trial.id
    runtime.stop_trial(trial.id)


def test_a_sensor_slower_than_the_stale_limit_holds_the_force_instead_of_chattering(runtime: Runtime) -> None:
    """Fresh and stale in turn (a 9 Hz sensor against a 100 ms limit): the force stays held, one safety spell."""
    sensor = ControlledSensor(runtime._sensor)
    runtime._sensor = sensor  # type: ignore[assignment]
    sensor.age_s = 0.5
    assert wait_until(lambda: _motor_n(runtime) == 0.0, 1.0)
    held: list[float] = []
    for _ in range(12):  # 60 ms fresh, 60 ms stale: never fresh for 3 stale limits in a row
        sensor.age_s = None
        time.sleep(0.06)
        held.append(abs(runtime.snapshot().u_n))  # type: ignore[union-attr]
        sensor.age_s = 0.5
        time.sleep(0.06)
    assert max(held) == 0.0 and "sensor" in runtime.snapshot().safety  # type: ignore[union-attr]
    sensor.age_s = None
    assert wait_until(lambda: abs(runtime.snapshot().u_n) > 0.05, 2.0)  # type: ignore[union-attr]


def test_the_command_and_its_record_stay_within_the_devices_own_limit(runtime: Runtime) -> None:
    """A controller limit above the device's (10 N against the Falcon's 8 N) recorded forces never applied."""

    class Limited(ControlledDevice):
        force_limit_n = 1.5  # below the controller's 10 N

    device = Limited(runtime._device)
    runtime._device = device  # type: ignore[assignment]
    runtime.set_push(8.0)
    trial = runtime.store.create_trial(TrialCreate(subject="limit"), runtime.params)
    runtime.start_trial(trial.id)
    assert wait_until(lambda: len(device.commands) > 300, 5.0)
    runtime.stop_trial(trial.id)
    assert max(abs(c) for c in device.commands[50:]) == pytest.approx(1.5)  # it was asked for more
    recorded = [row[4] for row in runtime.store.samples(trial.id)]
    assert recorded and max(abs(u) for u in recorded) <= 1.5
    assert max(abs(u) for u in recorded) == pytest.approx(1.5)


def test_a_stale_sensor_is_recorded_as_no_reading_not_as_zero_newtons(runtime: Runtime) -> None:
    """A stale spell recorded 0 N measured, which reads as the trainee letting go."""
    from sinusim.server.export import iter_csv

    sensor = ControlledSensor(runtime._sensor)
    runtime._sensor = sensor  # type: ignore[assignment]
    runtime.set_push(3.0)
    trial = runtime.store.create_trial(TrialCreate(subject="stale"), runtime.params)
    runtime.start_trial(trial.id)
    time.sleep(0.4)
    sensor.age_s = 0.5
    assert wait_until(lambda: "stale" in runtime.snapshot().safety, 1.0)  # type: ignore[union-attr]
    time.sleep(0.2)
    sensor.age_s = None
    time.sleep(0.4)
    runtime.stop_trial(trial.id)
    rows = runtime.store.samples(trial.id)
    force = [r[3] for r in rows]
    missing = [i for i, f in enumerate(force) if f is None]
    assert len(missing) >= 20  # ~40 ticks at 200 Hz
    assert missing == list(range(missing[0], missing[-1] + 1))  # one stretch, the stale one
    assert all(f is not None and f > 1.0 for f in force[missing[-1] + 1:][-20:])  # the push, read again
    record = runtime.store.get_trial(trial.id)
    assert record.metrics is not None and record.metrics.peak_force_n is not None and record.metrics.peak_force_n > 1.0
    assert record.metrics.trainee is not None
    lines = b"".join(iter_csv(rows)).decode().splitlines()
    assert lines[2 + missing[0]].split(",")[3] == ""  # an empty cell in the export, not 0


def test_a_design_too_slow_for_the_tick_is_refused_before_it_goes_online(runtime: Runtime,
                                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    """qmm-du-ipm at 1 kHz (2-3 ms a step here) was swapped in, the watchdog tripped and the force went to 0."""
    import sinusim.server.runtime_params as rp
    from sinusim.controller.stack import design_stack

    budgets: list[float | None] = []

    def slow_design(params: RigParams, *, rate_hz: float, solve_budget_s: float | None = None) -> object:
        budgets.append(solve_budget_s)
        design = design_stack(params, rate_hz=rate_hz, solve_budget_s=solve_budget_s)
        fast_step = design.controller.step

        def step(*a, **k):  # type: ignore[no-untyped-def]
            time.sleep(0.006)  # longer than the 5 ms tick of the 200 Hz loop
            return fast_step(*a, **k)

        design.controller.step = step  # type: ignore[method-assign]
        return design

    monkeypatch.setattr(rp, "design_stack", slow_design)
    trial = runtime.store.create_trial(TrialCreate(subject="slow"), runtime.params)
    runtime.start_trial(trial.id)
    assert runtime.update_group("controller", runtime.params.controller.model_copy(update={"u_max_n": 6.0})) == "redesigning"
    assert wait_until(lambda: runtime.redesign.state == "failed", 10.0)
    error = runtime.redesign.error
    took = re.match(r"pd takes (\d+\.\d) ms a step", error)  # 6 ms of sleep, or more on a loaded host
    assert took and float(took.group(1)) >= 6.0, error
    assert "5 ms tick of the 200 Hz loop" in error and "qmm-du-rt" in error
    assert runtime.params.controller.u_max_n == ControllerParams(name="pd").u_max_n  # the old design kept
    time.sleep(0.2)
    assert not runtime.loop_stats().watchdog_tripped and abs(runtime.snapshot().u_n) > 0.05  # type: ignore[union-attr]
    done = runtime.stop_trial(trial.id)
    assert any(e.kind == "redesign_failed" and "too long" in e.detail for e in done.events)
    assert budgets == [pytest.approx(rp.RIG_SOLVE_SHARE / 200.0)]  # the rig's designs cut their solves
    monkeypatch.undo()
    # the same check at start: the rig refuses to start rather than hold the force at zero
    with pytest.raises(ValueError, match="too long for the 5 ms tick"):
        rp.check_step_time(slow_design(runtime.params, rate_hz=200.0), 200.0)  # type: ignore[arg-type]
    rp.check_step_time(design_stack(runtime.params, rate_hz=200.0), 200.0)


def test_a_design_whose_solves_do_not_finish_within_the_tick_is_refused() -> None:
    """With its solves cut at the rig's share of the tick, an MPC too slow for it would run as its fallback law."""
    import sinusim.server.runtime_params as rp
    from sinusim.controller.stack import design_stack

    params = RigParams(controller=ControllerParams(name="qmm-du-ipm"))
    cut = design_stack(params, rate_hz=200.0, solve_budget_s=1e-7)  # no solve can finish
    budget = f"{rp.RIG_SOLVE_SHARE * 5.0:.2g} ms"
    with pytest.raises(ValueError, match=rf"qmm-du-ipm does not finish its solve within {budget} .* 25 of 25 test "
                                         r"steps fell back") as refused:
        rp.check_step_time(cut, 200.0)
    assert "Choose qmm-du-rt" in str(refused.value) and "Choose qmm-du-ipm" not in str(refused.value)


def test_a_bound_changed_during_a_trial_judges_each_sample_by_the_bound_then(runtime: Runtime) -> None:
    """u_max 10 -> 1.5 N mid-trial: the forces above 1.5 N from before the change were counted as violations."""
    runtime.set_push(6.0)
    trial = runtime.store.create_trial(TrialCreate(subject="bound"), runtime.params)
    runtime.start_trial(trial.id)
    assert wait_until(lambda: abs(runtime.snapshot().u_requested_n) > 3.0, 5.0)  # type: ignore[union-attr]
    lowered = runtime.params.controller.model_copy(update={"u_max_n": 1.5})
    assert runtime.update_group("controller", lowered) == "redesigning"
    assert wait_until(lambda: runtime.redesign.state == "done", 10.0)
    time.sleep(0.3)
    done = runtime.stop_trial(trial.id)
    rows = runtime.store.samples(trial.id)
    assert max(abs(r[5]) for r in rows) > 3.0  # requests above the new bound, made under the old one
    assert done.metrics is not None and done.metrics.u_max == 1.5
    assert done.metrics.constraint_violations == 0 and done.metrics.controller == "pd"
    from sinusim.server.scoring import trial_metrics

    one_bound = trial_metrics(rows, runtime.params, rate_hz=200.0)  # what the record said before
    assert one_bound is not None and one_bound.constraint_violations > 10
    two = trial_metrics(rows, runtime.params, rate_hz=200.0, designs=[TrialDesign(0.0, 10.0, "pd"), TrialDesign(0.5, 10.0, "qmm-du-rt")])
    assert two is not None and two.controller == "pd, then qmm-du-rt"

"""FalconDevice against the fake: homing, I/O loop, spring hold, clamp/ramp, faults."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from falcon_helpers import wait_for  # type: ignore[import-not-found]

from sinusim.devices.base import DeviceState, HapticDevice
from sinusim.devices.falcon import FalconDevice, open_falcon
from sinusim.devices.falcon import kinematics as kin
from sinusim.devices.falcon.errors import (
    FalconError,
    FalconFirmwareMissingError,
    FalconHomingError,
    FalconNotHomedError,
)
from sinusim.devices.falcon.fake import FakeFalcon
from sinusim.devices.falcon.firmware import FIRMWARE_ENV_VAR

Make = Callable[..., tuple[FalconDevice, FakeFalcon]]


def test_open_falcon_returns_unopened_haptic_device() -> None:
    dev = open_falcon(0)
    assert isinstance(dev, HapticDevice)
    assert dev.state.state is DeviceState.DISCONNECTED


def test_open_uploads_firmware_then_waits_for_homing(make_device: Make, firmware_file: Path, firmware_image: bytes) -> None:
    dev, fake = make_device(expected_image=firmware_image, device=dict(firmware_path=firmware_file, wait_for_homing=False))
    dev.open()
    assert fake.upload_attempts == 1 and fake.firmware_running
    assert dev.state.state is DeviceState.CONNECTING and "move the grip through its full range" in dev.state.reason
    with pytest.raises(FalconNotHomedError, match="not homed yet.*move the grip through its full range"):
        dev.command_force(1.0)
    time.sleep(0.1)
    assert not dev.homed and np.all(dev.output_force_n == 0) and fake.last_motor_units == (0, 0, 0)
    fake.do_homing_motion()
    assert wait_for(lambda: dev.state.state is DeviceState.OK)
    dev.command_force(1.0)  # accepted now


def test_open_without_firmware_file_names_the_env_var(make_device: Make, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(FIRMWARE_ENV_VAR, raising=False)
    dev, _ = make_device()
    with pytest.raises(FalconFirmwareMissingError, match="SINUSIM_FALCON_FIRMWARE"):
        dev.open()
    assert dev.state.state is DeviceState.FAULT and "SINUSIM_FALCON_FIRMWARE" in dev.state.reason


def test_homing_timeout_error_names_the_fix(make_device: Make) -> None:
    dev, fake = make_device(firmware_loaded=True, device=dict(homing_timeout_s=0.3))
    t0 = time.monotonic()
    with pytest.raises(FalconHomingError, match=r"homing did not finish within 0.3 s: move the grip through its full range"):
        dev.open()
    assert time.monotonic() - t0 < 3.0
    assert dev.state.state is DeviceState.FAULT and "move the grip" in dev.state.reason
    assert fake.last_motor_units == (0, 0, 0)


def test_io_loop_paces_itself_at_1khz_at_most(make_device: Make) -> None:
    dev, fake = make_device(firmware_loaded=True, homed=True)
    dev.open()
    before, t0 = dev.stats.loops, time.monotonic()
    time.sleep(1.5)
    stats = dev.stats
    rate_hz = (stats.loops - before) / (time.monotonic() - t0)
    # The loop never bursts above its rate. The lower bound is only liveness: the rate itself
    # (913-950 Hz against this fake on an idle VM, 177-500 Hz on a contended one, see
    # docs/FALCON.md) is the machine's, not something a unit test on a shared box can hold.
    assert 50 <= rate_hz <= 1100, (rate_hz, stats)
    assert stats.errors == 0 and stats.malformed == 0
    assert fake.packets_answered >= stats.loops


def test_io_loop_leaves_the_gil_to_other_threads(make_device: Make) -> None:
    # The control loop and the server share the GIL with this thread. On a slow host a cycle
    # overruns its 1 ms; without a sleep the thread kept the GIL and a 5 ms sleep elsewhere
    # took 35-325 ms (measured), longer than the command watchdog's timeout.
    dev, _ = make_device(firmware_loaded=True, homed=True, device=dict(command_timeout_s=10.0))
    dev.open()
    slept = []
    for _ in range(40):
        t0 = time.monotonic()
        time.sleep(0.005)
        slept.append(time.monotonic() - t0)
    assert float(np.median(slept)) < 0.03, slept


def test_position_and_velocity_follow_the_grip(make_device: Make) -> None:
    dev, fake = make_device(firmware_loaded=True, homed=True, device=dict(axes=3))
    dev.open()
    fake.move_grip(kin.WORKSPACE_CENTRE_M + [0.02, -0.01, 0.015])
    assert wait_for(lambda: np.allclose(dev.read_3d().position_m, [0.02, -0.01, 0.015], atol=2e-4))
    assert dev.read().position_m == pytest.approx(0.02, abs=2e-4)
    fake.set_hand_force([1.0, 0.0, 0.0])  # free axis: the grip accelerates along x
    assert wait_for(lambda: dev.read().velocity_m_s > 0.01, timeout_s=2.0)


def test_one_axis_mode_holds_y_and_z_with_a_spring(make_device: Make) -> None:
    dev, fake = make_device(firmware_loaded=True, homed=True, start_position_m=kin.WORKSPACE_CENTRE_M + [0, 0.02, -0.02],
                            device=dict(ramp_s=0.05))
    dev.open()
    # Pulled back to the centre on y and z ...
    assert wait_for(lambda: np.all(np.abs(fake.position_m[1:] - kin.WORKSPACE_CENTRE_M[1:]) < 1e-3), timeout_s=5.0)
    # ... and held against a 2 N push: about 2 N / 800 N/m = 2.5 mm.
    fake.set_hand_force([0.0, 2.0, -2.0])
    n0 = fake.packets_answered  # 1 s of the fake's time (1 ms per packet), however slow the host runs it
    assert wait_for(lambda: fake.packets_answered - n0 >= 1000, timeout_s=10.0)
    offset = fake.position_m - kin.WORKSPACE_CENTRE_M
    assert 1.5e-3 < offset[1] < 3.5e-3 and -3.5e-3 < offset[2] < -1.5e-3
    # x stays free: a push on x moves it to the stop.
    fake.set_hand_force([2.0, 0.0, 0.0])
    assert wait_for(lambda: fake.position_m[0] > 0.04, timeout_s=3.0)


def test_force_is_clamped_to_8n_and_ramped(make_device: Make) -> None:
    dev, fake = make_device(firmware_loaded=True, homed=True, device=dict(ramp_s=0.4, command_timeout_s=10.0))
    dev.open()
    dev.command_force(20.0)
    seen: list[tuple[float, float]] = []
    t0 = time.monotonic()
    while time.monotonic() - t0 < 0.8:
        seen.append((time.monotonic() - t0, float(np.linalg.norm(fake.last_motor_force_n))))
        time.sleep(0.005)
    peak = max(f for _, f in seen)
    assert peak <= 8.0 * 1.01  # motor-unit quantisation
    assert peak > 7.5
    early = [f for t, f in seen if t < 0.1]
    assert early and max(early) < 6.0  # still ramping
    assert dev.output_force_n[0] == pytest.approx(8.0, abs=0.05)
    dev.command_force(-3.0)
    assert wait_for(lambda: dev.output_force_n[0] == pytest.approx(-3.0, abs=0.05))
    dev.command_force(float("nan"))
    assert wait_for(lambda: abs(dev.output_force_n[0]) < 0.05)


def test_command_watchdog_fades_a_force_the_loop_stopped_renewing(make_device: Make) -> None:
    # A control loop that hangs leaves its last command behind: the I/O thread must not hold it on the hand.
    dev, fake = make_device(firmware_loaded=True, homed=True, device=dict(ramp_s=0.0, command_timeout_s=0.1))
    dev.open()
    time.sleep(0.3)  # no command yet: nothing to fade, the device stays ok
    assert dev.state.state is DeviceState.OK
    t_end = time.monotonic() + 0.3
    checked = 0
    while time.monotonic() < t_end:  # a loop renewing its command every 5 ms keeps the force on
        dev.command_force(4.0)
        t_last = time.monotonic()
        time.sleep(0.005)
        state = dev.state.state
        # Judged only when this thread really renewed within half the timeout: a host stall of
        # over 100 ms between two commands is a stalled loop, and STALE is then the right answer.
        if time.monotonic() - t_last < 0.05:
            checked += 1
            assert state is DeviceState.OK
    assert checked >= 10
    dev.command_force(4.0)
    t_last = time.monotonic()
    assert wait_for(lambda: dev.output_force_n[0] == pytest.approx(4.0, abs=0.05))
    assert wait_for(lambda: dev.state.state is DeviceState.STALE, timeout_s=2.0)
    assert time.monotonic() - t_last >= 0.1
    assert "no force command for 100 ms" in dev.state.reason and "faded out" in dev.state.reason
    assert wait_for(lambda: abs(fake.last_motor_force_n[0]) < 0.05, timeout_s=2.0)
    assert time.monotonic() - t_last < 0.1 + 0.05 + 0.5  # timeout + fade, with slack for a loaded machine
    assert abs(dev.output_force_n[0]) < 0.05 and dev.state.state is DeviceState.STALE  # stays off
    dev.command_force(2.0)  # the loop is back: ok again, the new command applies
    assert dev.state.state is DeviceState.OK
    assert wait_for(lambda: dev.output_force_n[0] == pytest.approx(2.0, abs=0.05))


def test_three_axis_mode(make_device: Make) -> None:
    dev, fake = make_device(firmware_loaded=True, homed=True, device=dict(axes=3, ramp_s=0.0, command_timeout_s=10.0))
    dev.open()
    dev.command_force_3d([0.0, 3.0, 4.0])
    assert wait_for(lambda: np.allclose(fake.last_motor_force_n, [0, 3, 4], atol=0.05))
    dev.command_force_3d([0.0, 30.0, 40.0])
    assert wait_for(lambda: np.allclose(fake.last_motor_force_n, [0, 4.8, 6.4], atol=0.08))
    dev.command_force_3d([float("nan"), 3.0, 4.0])  # one component undefined: no force at all, not (0, 3, 4)
    assert wait_for(lambda: np.allclose(fake.last_motor_force_n, [0, 0, 0], atol=0.05))
    one_axis, _ = make_device(firmware_loaded=True, homed=True)
    with pytest.raises(FalconError, match="needs a FalconDevice made with axes=3"):
        one_axis.command_force_3d([1, 2, 3])


def test_disconnect_faults_with_reason(make_device: Make) -> None:
    dev, fake = make_device(firmware_loaded=True, homed=True)
    dev.open()
    dev.command_force(2.0)
    fake.disconnect()
    assert wait_for(lambda: dev.state.state is DeviceState.FAULT)
    assert "USB disconnected" in dev.state.reason and "FAKE0001" in dev.state.reason
    assert np.all(dev.output_force_n == 0)
    dev.command_force(2.0)  # ignored after a fault, no exception
    dev.close()
    assert dev.state.state is DeviceState.FAULT


def test_close_zeros_motors_and_joins_thread(make_device: Make) -> None:
    dev, fake = make_device(firmware_loaded=True, homed=True, device=dict(ramp_s=0.0, command_timeout_s=10.0))
    dev.open()
    dev.command_force(5.0)
    assert wait_for(lambda: abs(fake.last_motor_force_n[0]) > 4.5)
    dev.close()
    assert fake.last_motor_units == (0, 0, 0) and fake.closed
    assert dev.state.state is DeviceState.DISCONNECTED
    assert not any(t.name.startswith("falcon-io") and t.is_alive() for t in __import__("threading").enumerate())


def test_constructor_validates_options() -> None:
    with pytest.raises(ValueError, match="axes must be 1 or 3"):
        FalconDevice(0, axes=2)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="axis must be"):
        FalconDevice(0, axis="w")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="loop_hz"):
        FalconDevice(0, loop_hz=0)
    with pytest.raises(ValueError, match="command_timeout_s"):
        FalconDevice(0, command_timeout_s=float("nan"))

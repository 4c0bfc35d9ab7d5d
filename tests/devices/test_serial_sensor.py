"""SerialForceSensor against the pty emulator and raw ptys, with the real pyserial."""

from __future__ import annotations

import time

import pytest

from sinusim.controller.paper import SERIAL_BAUD
from sinusim.devices.base import DeviceState, DeviceStatus, ForceSensor
from sinusim.devices.calibration import LOAD_CELL_CAPACITY_N
from sinusim.devices.emulator import BITS_PER_BYTE_8N1
from sinusim.devices.serial_sensor import SerialForceSensor, encode_framed, frame_checksum

CONTROL_RATE_HZ = 200.0


@pytest.fixture(autouse=True)
def _helpers(dev):
    """Bind the conftest helpers as module globals for brevity."""
    global wait_until, wait_state, TEST_CALIBRATION, QUANTUM_N
    wait_until, wait_state, TEST_CALIBRATION = dev.wait_until, dev.wait_state, dev.cal
    QUANTUM_N = abs(dev.cal.newtons_per_count)


def _wait_port_open(sensor: SerialForceSensor) -> None:
    """Wait until the reader has opened (and flushed) the port."""
    if not wait_until(lambda: sensor.state.reason.startswith("waiting for data")):
        pytest.fail(f"port never opened: {sensor.state}")


def _wait_stat(sensor: SerialForceSensor, name: str, value: int) -> None:
    if not wait_until(lambda: getattr(sensor.stats, name) >= value):
        pytest.fail(f"stats.{name} = {getattr(sensor.stats, name)}, expected {value}: {sensor.stats}")


def test_implements_protocol_and_reports_no_sample_before_data(raw_pty, make_sensor):
    sensor = make_sensor(raw_pty.path, stale_after_s=10.0)
    assert isinstance(sensor, ForceSensor)
    _wait_port_open(sensor)
    sample = sensor.latest()
    assert sample.seq == 0 and sample.force_n == 0.0 and sample.age_s == float("inf")
    assert sensor.state.state is DeviceState.CONNECTING


@pytest.mark.parametrize("force_n", [3.0, -1.25, 40.0])
def test_values_arrive_calibrated(make_emulator, make_sensor, force_n):
    emulator = make_emulator(force_n)
    sensor = make_sensor(emulator.path)
    wait_state(sensor, DeviceState.OK)
    wait_until(lambda: sensor.latest().seq >= 3)
    sample = sensor.latest()
    assert abs(sample.force_n - force_n) <= QUANTUM_N / 2 + 1e-12
    assert 0.0 <= sample.age_s < 0.5
    assert sensor.latest_raw().counts == emulator.counts_for(force_n)
    emulator.set_force(force_n + 1.0)
    assert wait_until(lambda: abs(sensor.latest().force_n - (force_n + 1.0)) <= QUANTUM_N)


@pytest.mark.parametrize("protocol", ["ascii", "framed"])
def test_sample_rate_is_what_9600_baud_allows(make_emulator, make_sensor, protocol):
    force_n = 10.0  # 3012 counts: "3012\r\n" is 6 bytes
    emulator = make_emulator(force_n, protocol=protocol)
    sensor = make_sensor(emulator.path, protocol=protocol)
    wait_state(sensor, DeviceState.OK)
    start, e_start = sensor.latest(), emulator.stats
    time.sleep(1.0)
    end, e_end = sensor.latest(), emulator.stats
    rate_hz = (end.seq - start.seq) / (end.t_measured - start.t_measured)
    line_bytes = (e_end.bytes_written - e_start.bytes_written) / (e_end.lines - e_start.lines)
    if protocol == "ascii":
        assert line_bytes == len(emulator.line_for(force_n)) == 6
    else:  # "seq,3012,CS\r\n": 11 to 13 bytes as seq grows
        assert 11 <= line_bytes <= 13
    allowed_hz = SERIAL_BAUD / BITS_PER_BYTE_8N1 / line_bytes
    assert rate_hz == pytest.approx(allowed_hz, rel=0.15)
    assert rate_hz < CONTROL_RATE_HZ
    assert sensor.stats.garbage == sensor.stats.seq_gaps == sensor.stats.checksum_errors == 0


def test_garbage_bytes_are_dropped_and_counted(make_emulator, make_sensor):
    emulator = make_emulator(3.0)
    sensor = make_sensor(emulator.path)
    wait_state(sensor, DeviceState.OK)
    emulator.inject_raw(b"12a4\r\n")
    emulator.inject_garbage(10)  # runs into the next sample line, spoiling it
    _wait_stat(sensor, "garbage", 2)
    good = sensor.stats.good
    assert wait_until(lambda: sensor.stats.good > good + 5)
    assert sensor.stats.garbage == 2 and sensor.stats.overlong == 0
    assert sensor.state.state is DeviceState.OK
    assert abs(sensor.latest().force_n - 3.0) <= QUANTUM_N


def test_overlong_line_is_dropped_and_counted_once(make_emulator, make_sensor):
    emulator = make_emulator(3.0)
    sensor = make_sensor(emulator.path, max_line_bytes=64)
    wait_state(sensor, DeviceState.OK)
    emulator.inject_raw(b"1" * 200 + b"\r\n")
    _wait_stat(sensor, "overlong", 1)
    good = sensor.stats.good
    assert wait_until(lambda: sensor.stats.good > good + 5)
    assert sensor.stats.overlong == 1 and sensor.stats.garbage == 0
    assert abs(sensor.latest().force_n - 3.0) <= QUANTUM_N


def test_nan_inf_and_out_of_range_are_dropped(make_emulator, make_sensor):
    emulator = make_emulator(3.0)
    sensor = make_sensor(emulator.path)
    wait_state(sensor, DeviceState.OK)
    too_big = emulator.counts_for(2.0 * LOAD_CELL_CAPACITY_N)
    emulator.inject_raw(b"nan\r\n-inf\r\n1e999\r\n%d\r\n" % too_big)
    _wait_stat(sensor, "out_of_range", 4)
    good = sensor.stats.good
    assert wait_until(lambda: sensor.stats.good > good + 5)
    assert sensor.stats.out_of_range == 4 and sensor.stats.garbage == 0
    assert abs(sensor.latest().force_n - 3.0) <= QUANTUM_N


def test_terminators_and_partial_lines(raw_pty, make_sensor):
    sensor = make_sensor(raw_pty.path, stale_after_s=10.0)
    _wait_port_open(sensor)
    raw_pty.write(b"100\r200\n3")
    _wait_stat(sensor, "good", 2)
    assert sensor.latest_raw().counts == 200
    time.sleep(0.05)  # the "3" waits for its terminator
    raw_pty.write(b"00\r\n\r\n")
    _wait_stat(sensor, "good", 3)
    assert sensor.latest_raw().counts == 300
    assert sensor.latest().force_n == pytest.approx(TEST_CALIBRATION.force_n(300))
    assert sensor.stats.good == 3 and sensor.stats.garbage == 0
    assert sensor.state.state is DeviceState.OK


def test_a_fragment_before_a_silence_is_not_glued_to_the_next_line(raw_pty, make_sensor):
    """'6', a pause longer than the stale limit, then '668': two pieces, not 6668 counts read as fresh."""
    sensor = make_sensor(raw_pty.path, stale_after_s=0.05)
    _wait_port_open(sensor)
    raw_pty.write(b"100\n6")
    _wait_stat(sensor, "good", 1)
    time.sleep(0.2)
    raw_pty.write(b"668\n250\n")
    _wait_stat(sensor, "good", 2)
    assert sensor.stats.stale_fragments == 1 and sensor.latest_raw().counts == 250
    assert sensor.stats.good == 2  # 100 and 250: "6" + "668" is neither 6668 nor 668


def test_overlong_line_split_across_reads(raw_pty, make_sensor):
    sensor = make_sensor(raw_pty.path, stale_after_s=10.0, max_line_bytes=16)
    _wait_port_open(sensor)
    for _ in range(5):
        raw_pty.write(b"9" * 10)
        time.sleep(0.01)
    raw_pty.write(b"\n42\n")
    _wait_stat(sensor, "good", 1)
    assert sensor.stats.overlong == 1 and sensor.latest_raw().counts == 42


def test_pause_makes_stale_then_ok(make_emulator, make_sensor):
    emulator = make_emulator(3.0)
    sensor = make_sensor(emulator.path, stale_after_s=0.05)
    wait_state(sensor, DeviceState.OK)
    emulator.pause(0.4)
    wait_state(sensor, DeviceState.STALE, timeout_s=0.4)
    assert "no good sample" in sensor.state.reason
    assert sensor.latest().age_s > 0.05
    wait_state(sensor, DeviceState.OK)
    assert sensor.latest().age_s < 0.05


def test_disconnect_faults_then_reconnects(make_emulator, make_sensor):
    faults: list[DeviceStatus] = []
    emulator = make_emulator(3.0)
    sensor = make_sensor(emulator.path, on_fault=faults.append)
    wait_state(sensor, DeviceState.OK)
    emulator.disconnect()
    wait_state(sensor, DeviceState.FAULT)
    assert sensor.state.reason and sensor.stats.last_error
    time.sleep(0.3)  # several failed reopen attempts
    assert sensor.state.state is DeviceState.FAULT
    assert len(faults) == 1 and faults[0].state is DeviceState.FAULT
    emulator.reconnect()
    wait_state(sensor, DeviceState.OK)
    assert sensor.stats.reconnects == 1
    assert abs(sensor.latest().force_n - 3.0) <= QUANTUM_N
    emulator.disconnect()  # a second outage is reported again
    wait_state(sensor, DeviceState.FAULT)
    assert len(faults) == 2


def test_absent_port_faults_and_hook_errors_stay_in_thread(tmp_path, make_sensor):
    def broken_hook(status: DeviceStatus) -> None:
        raise RuntimeError("hook bug")

    sensor = make_sensor(str(tmp_path / "nothing"), on_fault=broken_hook)
    wait_state(sensor, DeviceState.FAULT)
    assert "cannot open" in sensor.state.reason
    assert wait_until(lambda: "hook bug" in sensor.stats.last_error)
    t0 = time.monotonic()
    sensor.close()
    assert time.monotonic() - t0 < 0.5
    assert sensor.state.state is DeviceState.DISCONNECTED


def test_close_joins_promptly_while_streaming(make_emulator, make_sensor):
    emulator = make_emulator(3.0)
    sensor = make_sensor(emulator.path)
    wait_state(sensor, DeviceState.OK)
    t0 = time.monotonic()
    sensor.close()
    assert time.monotonic() - t0 < 0.5
    assert sensor.state.state is DeviceState.DISCONNECTED


def test_framed_checksum_error_and_seq_gap(make_emulator, make_sensor):
    emulator = make_emulator(3.0, protocol="framed")
    sensor = make_sensor(emulator.path, protocol="framed")
    wait_state(sensor, DeviceState.OK)
    emulator.corrupt_next_checksum()
    _wait_stat(sensor, "checksum_errors", 1)
    _wait_stat(sensor, "seq_gaps", 1)  # the lost frame leaves a gap
    emulator.skip_seq(3)
    _wait_stat(sensor, "seq_gaps", 2)
    good = sensor.stats.good
    assert wait_until(lambda: sensor.stats.good > good + 5)
    stats = sensor.stats
    assert (stats.checksum_errors, stats.seq_gaps, stats.garbage) == (1, 2, 0)
    assert abs(sensor.latest().force_n - 3.0) <= QUANTUM_N


def test_framed_parsing_is_exact(raw_pty, make_sensor):
    sensor = make_sensor(raw_pty.path, protocol="framed", stale_after_s=10.0)
    _wait_port_open(sensor)
    assert encode_framed(17, 1001) == b"17,1001,56\r\n"  # the documented example
    raw_pty.write(
        encode_framed(254, 600)
        + encode_framed(255, 601)
        + encode_framed(0, 602)  # wrap is not a gap
        + b"1,603\r\n"  # no checksum: garbage
        + b"300,604,%02X\r\n" % frame_checksum(b"300,604")  # seq beyond 255: garbage
        + encode_framed(1, 605, corrupt=True)
        + encode_framed(2, 606)
    )
    _wait_stat(sensor, "good", 4)
    stats = sensor.stats
    assert (stats.good, stats.garbage, stats.checksum_errors, stats.seq_gaps) == (4, 2, 1, 1)
    assert sensor.latest_raw().counts == 606


def test_constructor_rejects_bad_options():
    with pytest.raises(ValueError, match="protocol"):
        SerialForceSensor("/dev/null", protocol="binary")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="stale_after_s"):
        SerialForceSensor("/dev/null", stale_after_s=0.0)
    with pytest.raises(ValueError, match="backoff_max_s"):
        SerialForceSensor("/dev/null", backoff_initial_s=1.0, backoff_max_s=0.5)


def test_a_lone_spike_is_dropped_and_a_real_step_is_published_one_sample_late(raw_pty, make_sensor):
    """A 5 N reading among steady 2 N ones once drove the motor from -2 to +10 N in one tick."""
    counts = TEST_CALIBRATION.counts
    sensor = make_sensor(raw_pty.path, stale_after_s=10.0)
    _wait_port_open(sensor)
    raw_pty.write(b"%d\n%d\n" % (counts(2.1), counts(2.0)))
    _wait_stat(sensor, "good", 2)
    raw_pty.write(b"%d\n" % counts(5.0))  # the spike: held, never published
    time.sleep(0.1)
    assert sensor.latest().force_n == pytest.approx(2.0) and sensor.stats.good == 2
    raw_pty.write(b"%d\n" % counts(2.0))  # back: the held reading was a spike
    _wait_stat(sensor, "spikes", 1)
    assert sensor.latest().force_n == pytest.approx(2.0) and sensor.stats.good == 3
    raw_pty.write(b"%d\n" % counts(6.0))  # a real step: held until the next reading confirms it
    time.sleep(0.1)
    assert sensor.latest().force_n == pytest.approx(2.0)
    raw_pty.write(b"%d\n" % counts(6.2))
    _wait_stat(sensor, "good", 4)
    assert sensor.latest().force_n == pytest.approx(6.2) and sensor.stats.spikes == 1
    with pytest.raises(ValueError, match="max_jump_n"):
        SerialForceSensor("/dev/null", max_jump_n=0.0)

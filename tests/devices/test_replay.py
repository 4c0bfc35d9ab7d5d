"""ReplayForceSensor: CSV validation and playback on an injected clock."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from sinusim.controller.simulation.profiles import read_force_csv
from sinusim.devices.base import DeviceState, ForceSensor
from sinusim.devices.replay import ReplayForceSensor


class FakeClock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def _csv(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "trace.csv"
    path.write_text(text)
    return path


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("", "empty file"),
        ("t,force\n", "no data rows"),
        ("time,f\n0,1\n", "line 1: header must name"),
        ("t,force\n0,1\n0.1,2\n0.1,3\n", "line 4: time 0.1 s is not after"),
        ("t,force\n0,1\n0.2,2\n0.1,3\n", "line 4"),
        ("t,force\n0,1\n0.1,nan\n", "line 3: non-finite"),
        ("t,force\n0,1\n0.1,abc\n", "line 3: expected numbers"),
        ("t,force\n0,1\n0.1\n", "line 3: expected numbers"),
        ("t,force\n0,1\n0.1,1e308\n", "line 3: a force of 1e\\+308 N is beyond"),  # it once drove the plant to 1e303 m
        ("t,force\n0,1\n0.1,1_0\n", "line 3: expected numbers"),
    ],
)
def test_validation_names_the_row(tmp_path, text, match):
    with pytest.raises(ValueError, match=match):
        ReplayForceSensor(_csv(tmp_path, text))


def test_missing_file(tmp_path):
    with pytest.raises(ValueError, match="cannot read the file"):
        read_force_csv(tmp_path / "absent.csv")


def test_extra_columns_and_blank_lines_are_accepted(tmp_path):
    times, forces = read_force_csv(_csv(tmp_path, "force, t ,note\n1.5,0,a\n\n2.5,0.5,b\n"))
    assert times.tolist() == [0.0, 0.5] and forces.tolist() == [1.5, 2.5]


@pytest.mark.parametrize(
    "text",
    [
        "\ufefft,force\n0,1.5\n0.5,2.5\n",  # a spreadsheet's UTF-8 byte-order mark
        "# units: s, N\n# another comment\nt,force\n0,1.5\n0.5,2.5\n",  # a trial export's units line
        "Time_s,Force_N,phase\n0,1.5,loading\n0.5,2.5,loading\n",
        "t;force\n0;1,5\n0,5;2,5\n",  # a decimal-comma locale
        "\ufeffsep=;\nt;force;note\n0;1,5;a, b\n0,5;2,5;c\n",  # Excel's separator line, decimal commas
        '"sep=,"\nt,force\n0,1.5\n0.5,2.5\n',  # the line quoted
        "sep=\t\nt\tforce\n0\t1.5\n0.5\t2.5\n",  # tab-separated
        "t,force_n\n0,1.5\n0.25,\n0.5,2.5\n",  # a trial export's tick without a fresh sensor reading
    ],
)
def test_spreadsheet_and_export_spellings_are_read(tmp_path, text):
    times, forces = read_force_csv(_csv(tmp_path, text))
    assert times.tolist() == [0.0, 0.5] and forces.tolist() == [1.5, 2.5]


def test_line_numbers_count_the_comment_lines(tmp_path):
    with pytest.raises(ValueError, match="line 4: expected numbers"):
        read_force_csv(_csv(tmp_path, "# units: s, N\nt,force\n0,1\n0.1,x\n"))
    with pytest.raises(ValueError, match="line 2: header must name a time column"):
        read_force_csv(_csv(tmp_path, "# units\ntime_ms,force\n0,1\n"))


def test_a_file_that_is_not_utf8_is_a_clear_error(tmp_path):
    path = tmp_path / "latin1.csv"
    path.write_bytes("t,force\n0,1\n# \xb5N\n".encode("latin-1"))
    with pytest.raises(ValueError, match="not UTF-8 text"):
        read_force_csv(path)


def test_hold_playback_and_end(tmp_path):
    clock = FakeClock()
    sensor = ReplayForceSensor(_csv(tmp_path, "t,force\n1.0,0.5\n1.1,2.0\n1.3,-1.0\n"), clock=clock)
    assert isinstance(sensor, ForceSensor)
    assert sensor.state.state is DeviceState.DISCONNECTED
    assert sensor.latest().seq == 0
    sensor.open()
    assert sensor.state.state is DeviceState.OK
    assert sensor.latest() == (100.0, 0.5, 0.0, 1)
    clock.now = 100.15  # between rows 2 and 3: row 2 held
    sample = sensor.latest()
    assert (sample.force_n, sample.seq) == (2.0, 2)
    assert sample.t_measured == pytest.approx(100.1) and sample.age_s == pytest.approx(0.05)
    assert not sensor.finished
    clock.now = 105.0  # past the end: last value held, still ok, age grows
    sample = sensor.latest()
    assert (sample.force_n, sample.seq) == (-1.0, 3)
    assert sample.age_s == pytest.approx(105.0 - 100.3)
    assert sensor.finished and sensor.state.state is DeviceState.OK
    assert sensor.duration_s == pytest.approx(0.3)
    sensor.close()
    assert sensor.state.state is DeviceState.DISCONNECTED


def test_interpolated_playback(tmp_path):
    clock = FakeClock()
    sensor = ReplayForceSensor(
        _csv(tmp_path, "t,force\n0,0\n0.2,2.0\n"), interpolate=True, clock=clock
    )
    sensor.open()
    clock.now += 0.05
    sample = sensor.latest()
    assert sample.force_n == pytest.approx(0.5) and sample.age_s == 0.0 and sample.seq == 1
    clock.now += 1.0
    assert sensor.latest().force_n == 2.0


def test_real_clock_playback(tmp_path):
    sensor = ReplayForceSensor(_csv(tmp_path, "t,force\n0,1\n0.05,2\n"))
    sensor.open()
    assert sensor.latest().force_n == 1.0
    while not sensor.finished:
        pass  # <= 50 ms of busy wait on the real monotonic clock
    assert sensor.latest().force_n == 2.0 and math.isfinite(sensor.latest().age_s)

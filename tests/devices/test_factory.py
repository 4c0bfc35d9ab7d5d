"""Spec parsing and device construction."""

from __future__ import annotations

import sys
import types
from pathlib import Path

import pytest

from sinusim.controller.paper import SERIAL_BAUD
from sinusim.devices.calibration import Calibration, save_calibration
from sinusim.devices.factory import (
    FalconSpec,
    ReplaySpec,
    SerialSpec,
    SimSpec,
    make_force_sensor,
    make_haptic_device,
    parse_force_sensor_spec,
    parse_haptic_spec,
    parse_serial_spec,
)
from sinusim.devices.replay import ReplayForceSensor
from sinusim.devices.serial_sensor import SerialForceSensor


@pytest.mark.parametrize(
    ("spec", "expected"),
    [
        ("sim", SimSpec()),
        ("serial:/dev/ttyACM0", SerialSpec("/dev/ttyACM0", SERIAL_BAUD, "ascii")),
        ("serial:/dev/ttyACM0@115200", SerialSpec("/dev/ttyACM0", 115200, "ascii")),
        ("serial:COM3@9600,framed", SerialSpec("COM3", 9600, "framed")),
        ("serial:/dev/pts/4,ascii", SerialSpec("/dev/pts/4", SERIAL_BAUD, "ascii")),
        ("replay:runs/trial 1.csv", ReplaySpec(Path("runs/trial 1.csv"))),
    ],
)
def test_parse_force_sensor_spec(spec, expected):
    assert parse_force_sensor_spec(spec) == expected


@pytest.mark.parametrize(
    ("spec", "match"),
    [
        (
            "usb:0",
            r"unknown force sensor 'usb:0'; accepted: sim, serial:PORT\[@BAUD\]\[,framed\], replay:FILE.csv",
        ),
        ("", "unknown force sensor"),
        ("serial:", "missing port"),
        ("serial:@9600", "missing port"),
        ("serial:/dev/tty0@fast", "bad baud rate 'fast'"),
        ("serial:/dev/tty0@0", "bad baud rate"),
        ("serial:/dev/tty0,binary", "unknown serial option 'binary'"),
        ("replay:", "expected replay:FILE.csv"),
    ],
)
def test_bad_force_sensor_specs(spec, match):
    with pytest.raises(ValueError, match=match) as info:
        parse_force_sensor_spec(spec)
    assert "\n" not in str(info.value)


def test_parse_serial_spec_requires_prefix():
    with pytest.raises(ValueError, match="not a serial spec"):
        parse_serial_spec("/dev/ttyACM0")


def test_make_force_sensor(tmp_path):
    assert make_force_sensor("sim", data_dir=tmp_path) is None
    sensor = make_force_sensor("serial:/dev/ttyACM7@19200,framed", data_dir=tmp_path)
    assert isinstance(sensor, SerialForceSensor)
    assert (sensor.port, sensor.baud, sensor.protocol) == ("/dev/ttyACM7", 19200, "framed")
    assert sensor.calibration == Calibration.default()
    stored = Calibration(100.0, 0.01)
    save_calibration(stored, tmp_path, "/dev/ttyACM7")
    sensor = make_force_sensor("serial:/dev/ttyACM7", data_dir=tmp_path, stale_after_s=0.2)
    assert isinstance(sensor, SerialForceSensor)
    assert sensor.calibration == stored and sensor.stale_after_s == 0.2
    csv_path = tmp_path / "trace.csv"
    csv_path.write_text("t,force\n0,1.5\n")
    assert isinstance(make_force_sensor(f"replay:{csv_path}", data_dir=tmp_path), ReplayForceSensor)
    with pytest.raises(ValueError, match="no data rows"):
        (tmp_path / "empty.csv").write_text("t,force\n")
        make_force_sensor(f"replay:{tmp_path / 'empty.csv'}", data_dir=tmp_path)
    with pytest.raises(ValueError, match="accepted"):
        make_force_sensor("falcon", data_dir=tmp_path)


def test_parse_haptic_spec():
    assert parse_haptic_spec("sim") == SimSpec()
    assert parse_haptic_spec("falcon") == FalconSpec(0)
    assert parse_haptic_spec("falcon:2") == FalconSpec(2)
    with pytest.raises(ValueError, match="bad falcon index"):
        parse_haptic_spec("falcon:-1")
    with pytest.raises(ValueError, match=r"accepted: sim, falcon\[:INDEX\]"):
        parse_haptic_spec("phantom")


def test_make_haptic_device_imports_falcon_lazily(monkeypatch):
    assert make_haptic_device("sim") is None
    opened: list[tuple[int, dict]] = []
    fake = types.ModuleType("sinusim.devices.falcon")
    fake.open_falcon = lambda index, **kw: opened.append((index, kw)) or f"falcon{index}"  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "sinusim.devices.falcon", fake)
    assert make_haptic_device("falcon:1") == "falcon1"
    assert make_haptic_device("falcon", limit_n=5.0) == "falcon0"
    assert opened == [(1, {}), (0, {"limit_n": 5.0})]

"""Calibration maths and storage, and ``sinusim calibrate`` against the emulator."""

from __future__ import annotations

import io
import json
import sys
import time

import pytest

from sinusim.cli.main import main
from sinusim.devices.calibration import (
    LOAD_CELL_CAPACITY_N,
    SKETCH_FULL_SCALE_COUNTS,
    STANDARD_GRAVITY_N_PER_KG,
    Calibration,
    calibration_path,
    load_calibration,
    load_or_default,
    port_slug,
    save_calibration,
    scale_from_known_mass,
    tare,
)


def test_tare_and_scale_round_trip():
    truth = Calibration(812.0, 0.0025)
    empty = [truth.counts(0.0) + d for d in (-1.0, 0.0, 1.0, 0.5, -0.5)]
    mass_kg = 0.5
    loaded = [truth.counts(mass_kg * STANDARD_GRAVITY_N_PER_KG) + d for d in (-2.0, 0.0, 2.0)]
    offset = tare(empty)
    assert offset == pytest.approx(812.0)
    found = scale_from_known_mass(loaded, mass_kg, offset)
    assert found.newtons_per_count == pytest.approx(0.0025, rel=1e-12)
    assert found.force_n(truth.counts(7.5)) == pytest.approx(7.5)
    assert found.counts(found.force_n(1234.0)) == pytest.approx(1234.0)


def test_reversed_wiring_gives_negative_scale():
    found = scale_from_known_mass([400.0], 1.0, 1000.0)
    assert found.newtons_per_count < 0
    assert found.force_n(400.0) == pytest.approx(STANDARD_GRAVITY_N_PER_KG)


@pytest.mark.parametrize(
    ("samples", "mass_kg", "match"),
    [
        ([], 0.5, "no loaded samples"),
        ([1.0, float("nan")], 0.5, "non-finite"),
        ([100.0], 0.0, "mass_kg"),
        ([100.0], 6.0, "mass_kg"),
        ([100.3], 0.5, "did not change"),
        ([102.0], 0.5, "x the sketch's nominal"),  # 2 counts for 4.9 N: 800x the nominal scale
        ([100.0 + 20000.0], 0.1, "x the sketch's nominal"),  # 0.98 N over 20000 counts: 0.016x
        ([600.0, 100.0, 1100.0], 0.5, "too noisy"),  # a span of 500 counts with a std of 408
    ],
)
def test_scale_rejects_bad_input(samples, mass_kg, match):
    with pytest.raises(ValueError, match=match):
        scale_from_known_mass(samples, mass_kg, 100.0)


def test_a_tare_taken_while_the_cell_moved_is_refused():
    still = [100.0, 101.0, 99.0, 100.0]
    touched = [100.0, 160.0, 40.0, 100.0]  # std 42 counts, for a span of 400
    loaded = [500.0, 501.0, 499.0]
    assert scale_from_known_mass(loaded, 0.5, tare(still), tare_samples=still).offset_counts == pytest.approx(100.0)
    with pytest.raises(ValueError, match="with no load varied by 42.4 counts"):
        scale_from_known_mass(loaded, 0.5, tare(touched), tare_samples=touched)


def test_tare_rejects_empty_and_calibration_validates():
    with pytest.raises(ValueError, match="no tare samples"):
        tare([])
    with pytest.raises(ValueError, match="non-zero"):
        Calibration(0.0, 0.0)
    with pytest.raises(ValueError, match="finite"):
        Calibration(float("inf"), 1.0)


def test_default_spans_the_rated_capacity():
    default = Calibration.default()
    assert default.source == "default"
    assert default.force_n(0) == 0.0
    assert default.force_n(SKETCH_FULL_SCALE_COUNTS) == pytest.approx(LOAD_CELL_CAPACITY_N)
    assert LOAD_CELL_CAPACITY_N == pytest.approx(49.033, abs=1e-3)


def test_storage_round_trip_and_default(tmp_path):
    assert load_calibration(tmp_path, "/dev/ttyACM0") is None
    assert load_or_default(tmp_path, "/dev/ttyACM0") == Calibration.default()
    cal = Calibration(512.25, 0.004)
    path = save_calibration(cal, tmp_path, "/dev/ttyACM0")
    assert path == tmp_path / "calibration" / "dev-ttyACM0.json"
    assert json.loads(path.read_text())["offset_counts"] == 512.25
    assert load_calibration(tmp_path, "/dev/ttyACM0") == cal
    assert load_or_default(tmp_path, "/dev/ttyACM0") == cal
    path.write_text("{not json")
    with pytest.raises(ValueError, match="dev-ttyACM0.json"):
        load_calibration(tmp_path, "/dev/ttyACM0")


def test_port_slug():
    assert port_slug("/dev/serial/by-id/usb-Arduino_Uno-if00") == "dev-serial-by-id-usb-Arduino_Uno-if00"
    assert port_slug("COM3") == "COM3"
    with pytest.raises(ValueError):
        port_slug("///")


class _Operator(io.StringIO):
    """Stdin that loads the emulated cell when the second prompt is answered."""

    def __init__(self, on_line: dict[int, object]) -> None:
        super().__init__()
        self.calls = 0
        self.on_line = on_line

    def readline(self, *args: object) -> str:
        self.calls += 1
        action = self.on_line.get(self.calls)
        if callable(action):
            action()
        return "\n" if self.calls <= len(self.on_line) else ""


def test_calibrate_cli_against_emulator(make_emulator, dev, tmp_path, monkeypatch, capsys):
    emulator = make_emulator(0.0)
    mass_kg = 0.5
    operator = _Operator({1: None, 2: lambda: emulator.set_force(mass_kg * STANDARD_GRAVITY_N_PER_KG)})
    monkeypatch.setattr(sys, "stdin", operator)
    code = main([
        "calibrate", "--force-sensor", f"serial:{emulator.path}", "--data-dir", str(tmp_path),
        "--mass-kg", str(mass_kg), "--samples", "20", "--settle-s", "0.1", "--yes",
    ])
    out = capsys.readouterr().out
    assert code == 0, out
    assert operator.calls == 2
    stored = load_calibration(tmp_path, emulator.path)
    assert stored is not None
    assert stored.offset_counts == pytest.approx(dev.cal.offset_counts, abs=0.5)
    # One count of quantisation over a ~1226-count span.
    assert stored.newtons_per_count == pytest.approx(dev.cal.newtons_per_count, rel=1e-3)
    assert f"saved {calibration_path(tmp_path, emulator.path)}" in out


def test_calibrate_cli_asks_before_saving(make_emulator, tmp_path, monkeypatch, capsys):
    emulator = make_emulator(0.0)
    monkeypatch.setattr(sys, "stdin", _Operator({1: None, 2: lambda: emulator.set_force(4.9), 3: None}))
    code = main([
        "calibrate", "--force-sensor", f"serial:{emulator.path}", "--data-dir", str(tmp_path),
        "--samples", "5", "--settle-s", "0.1",
    ])
    assert code == 1 and "not saved" in capsys.readouterr().out  # "\n" is not "y"
    assert load_calibration(tmp_path, emulator.path) is None


@pytest.mark.parametrize(
    ("argv", "match"),
    [
        (["--force-sensor", "sim"], "needs serial:PORT"),
        (["--force-sensor", "bogus"], "unknown force sensor"),
        (
            ["--force-sensor", "serial:/nonexistent/tty", "--timeout-s", "0.3"],
            "no data from /nonexistent/tty: cannot open",
        ),
        (["--force-sensor", "serial:/dev/null", "--mass-kg", "9"], "--mass-kg"),
    ],
)
def test_calibrate_cli_errors_are_one_line(argv, match, tmp_path, capsys):
    assert main(["calibrate", "--data-dir", str(tmp_path), *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and match in err, err


def test_calibrate_cli_without_data(make_emulator, tmp_path, monkeypatch, capsys):
    emulator = make_emulator(0.0)
    monkeypatch.setattr(sys, "stdin", _Operator({1: emulator.disconnect}))
    code = main([
        "calibrate", "--force-sensor", f"serial:{emulator.path}", "--data-dir", str(tmp_path),
        "--samples", "5", "--settle-s", "0", "--timeout-s", "0.3",
    ])
    assert code == 2
    err = capsys.readouterr().err
    assert "no data from" in err and "samples" in err


def test_calibrate_names_why_the_port_failed_even_when_the_open_is_slow(tmp_path, capsys, monkeypatch):
    """On a loaded machine the 0.3 s timeout once ran out before the first open: the error said only 'opening'."""
    import serial

    real = serial.serial_for_url

    def slow_open(url, *a, **k):  # type: ignore[no-untyped-def]
        time.sleep(0.6)  # longer than the timeout below
        return real(url, *a, **k)

    monkeypatch.setattr(serial, "serial_for_url", slow_open)
    assert main(["calibrate", "--data-dir", str(tmp_path), "--force-sensor", "serial:/nonexistent/tty",
                 "--timeout-s", "0.3"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "no data from /nonexistent/tty: cannot open" in err, err

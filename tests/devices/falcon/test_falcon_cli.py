"""``sinusim devices`` with no Falcon attached."""

from __future__ import annotations

import json

import pytest

from sinusim.cli.commands import devices as devices_cmd
from sinusim.devices.falcon.errors import FalconUsbBackendError
from sinusim.devices.falcon.transport import NO_BACKEND_MESSAGE
from sinusim.cli import main as cli


def test_devices_without_hardware(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setattr(devices_cmd, "list_falcons", lambda: [])
    assert cli.main(["devices"]) == 0
    out = capsys.readouterr().out
    assert "none found" in out and "Serial ports:" in out


def test_devices_json_without_usb_backend(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    def no_backend() -> list:
        raise FalconUsbBackendError(NO_BACKEND_MESSAGE)

    monkeypatch.setattr(devices_cmd, "list_falcons", no_backend)
    assert cli.main(["devices", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["falcons"] == [] and "libusb" in data["usb_error"] and isinstance(data["serial_ports"], list)


def test_devices_on_this_machine_exits_0(capsys: pytest.CaptureFixture[str]) -> None:
    # Real pyusb + pyserial: whatever is (not) plugged in here, the command must succeed.
    assert cli.main(["devices", "--json"]) == 0
    assert "falcons" in json.loads(capsys.readouterr().out)

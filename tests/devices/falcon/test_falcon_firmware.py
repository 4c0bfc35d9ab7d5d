"""Firmware file lookup and the boot-loader upload handshake against the fake."""

from __future__ import annotations

from pathlib import Path

import pytest

from sinusim.devices.falcon.errors import FalconFirmwareMissingError, FalconFirmwareUploadError
from sinusim.devices.falcon.fake import FakeFalcon
from sinusim.devices.falcon.firmware import (
    FIRMWARE_ENV_VAR,
    ensure_firmware,
    firmware_running,
    resolve_firmware_path,
    upload_firmware,
)
from sinusim.devices.falcon.transport import FtdiLink


def _link(fake: FakeFalcon) -> FtdiLink:
    link = FtdiLink(fake)
    link.open_setup()
    return link


def test_upload_success_then_firmware_runs(firmware_image: bytes) -> None:
    fake = FakeFalcon(expected_image=firmware_image)
    link = _link(fake)
    assert not firmware_running(link)
    assert upload_firmware(link, firmware_image) == 1
    assert fake.uploaded_image == firmware_image
    assert firmware_running(link)


def test_upload_retries_after_bad_echo(firmware_image: bytes) -> None:
    fake = FakeFalcon(expected_image=firmware_image, corrupt_uploads=2)
    assert upload_firmware(_link(fake), firmware_image, retries=5) == 3
    assert fake.upload_attempts == 3 and fake.firmware_running


def test_bad_checksum_fails_after_all_retries(firmware_image: bytes) -> None:
    fake = FakeFalcon(corrupt_uploads=10)
    with pytest.raises(FalconFirmwareUploadError, match=r"failed after 3 tries \(last: echo mismatch at byte 0"):
        upload_firmware(_link(fake), firmware_image, retries=3)


def test_loader_handshake_is_retried_and_can_fail(firmware_image: bytes) -> None:
    fake = FakeFalcon(handshake_failures=5)
    assert upload_firmware(_link(fake), firmware_image) == 1  # probes repeat inside one attempt
    silent = FakeFalcon(handshake_failures=10_000)
    with pytest.raises(FalconFirmwareUploadError, match="boot loader did not answer the handshake"):
        upload_firmware(_link(silent), firmware_image, retries=2)


def test_ensure_firmware_skips_upload_when_running(tmp_path: Path) -> None:
    fake = FakeFalcon(firmware_loaded=True)
    assert ensure_firmware(_link(fake), firmware_path=tmp_path / "absent.bin") is False
    assert fake.upload_attempts == 0


def test_ensure_firmware_uploads_from_env(firmware_image: bytes, monkeypatch: pytest.MonkeyPatch, firmware_file: Path) -> None:
    monkeypatch.setenv(FIRMWARE_ENV_VAR, str(firmware_file))
    fake = FakeFalcon(expected_image=firmware_image)
    assert ensure_firmware(_link(fake), firmware_path=None) is True


def test_wrong_image_is_reported(firmware_file: Path) -> None:
    fake = FakeFalcon(expected_image=b"something else")
    with pytest.raises(FalconFirmwareUploadError, match="not Novint Falcon firmware"):
        ensure_firmware(_link(fake), firmware_path=firmware_file)


def test_missing_firmware_messages(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.delenv(FIRMWARE_ENV_VAR, raising=False)
    with pytest.raises(FalconFirmwareMissingError, match="set SINUSIM_FALCON_FIRMWARE to the path of test_firmware.bin / nvent_firmware.bin"):
        resolve_firmware_path(None)
    with pytest.raises(FalconFirmwareMissingError, match=r"absent\.bin.*from --falcon-firmware\) does not exist"):
        resolve_firmware_path(tmp_path / "absent.bin")
    monkeypatch.setenv(FIRMWARE_ENV_VAR, str(tmp_path / "nope.bin"))
    with pytest.raises(FalconFirmwareMissingError, match=r"from SINUSIM_FALCON_FIRMWARE\) does not exist"):
        resolve_firmware_path(None)
    empty = tmp_path / "empty.bin"
    empty.write_bytes(b"")
    with pytest.raises(FalconFirmwareMissingError, match="is empty"):
        resolve_firmware_path(empty)
    with pytest.raises(FalconFirmwareMissingError, match="SINUSIM_FALCON_FIRMWARE"):
        ensure_firmware(_link(FakeFalcon()), firmware_path=tmp_path / "absent.bin")

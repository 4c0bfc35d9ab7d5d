"""Fixtures for the Falcon tests: a firmware image, the fake, and opened devices."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from sinusim.devices.falcon.device import FalconDevice
from sinusim.devices.falcon.fake import FakeFalcon

FIRMWARE_IMAGE = bytes((7 * i + 3) % 256 for i in range(1000))  # not a multiple of 62 on purpose


@pytest.fixture
def firmware_image() -> bytes:
    return FIRMWARE_IMAGE


@pytest.fixture
def firmware_file(tmp_path: Path, firmware_image: bytes) -> Path:
    path = tmp_path / "test_firmware.bin"
    path.write_bytes(firmware_image)
    return path


@pytest.fixture
def make_device() -> Iterator[Callable[..., tuple[FalconDevice, FakeFalcon]]]:
    """Factory: ``make_device(fake_kwargs..., device=dict(...))`` -> unopened (device, fake); closed at teardown."""
    made: list[FalconDevice] = []

    def make(*, device: dict | None = None, **fake_kwargs: object) -> tuple[FalconDevice, FakeFalcon]:
        fake = FakeFalcon(**fake_kwargs)  # type: ignore[arg-type]
        dev = FalconDevice(0, transport_opener=lambda _index: fake, **(device or {}))
        made.append(dev)
        return dev, fake

    yield make
    for dev in made:
        dev.close()

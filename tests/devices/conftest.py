"""Shared fixtures: the pty load-cell emulator, real pyserial readers, a raw pty."""

from __future__ import annotations

import os
import threading
import tty
import types
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from sinusim.devices.base import DeviceState
from sinusim.devices.calibration import Calibration
from sinusim.devices.emulator import FakeArduino
from sinusim.devices.serial_sensor import SerialForceSensor
from tests import helpers

#: Emulator calibration used by the tests (not the default, so a mix-up shows).
TEST_CALIBRATION = Calibration(512.0, 0.004)
#: Generous bound for anything that should happen "soon" on a loaded 2-core box [s].
SOON_S = 3.0


def wait_until(predicate: Callable[[], bool], timeout_s: float = SOON_S) -> bool:
    """``tests.helpers.wait_until`` polling every 2 ms, with this suite's bound."""
    return helpers.wait_until(predicate, timeout_s, every_s=0.002)


def wait_state(sensor: Any, state: DeviceState, timeout_s: float = SOON_S) -> None:
    """Wait for ``sensor.state.state == state``, failing the test otherwise."""
    if not wait_until(lambda: sensor.state.state is state, timeout_s):
        pytest.fail(f"state stayed {sensor.state} instead of {state.value} for {timeout_s} s")


@pytest.fixture(autouse=True)
def no_thread_exceptions() -> Iterator[None]:
    """Fail a test if any thread (reader, emulator) died with an exception."""
    seen: list[threading.ExceptHookArgs] = []
    previous = threading.excepthook
    threading.excepthook = seen.append
    yield
    threading.excepthook = previous
    assert not seen, f"exception escaped a thread: {seen[0].exc_value!r}"


@pytest.fixture
def make_emulator(tmp_path: Path) -> Iterator[Callable[..., FakeArduino]]:
    """Start ``FakeArduino``s reachable through a symlink in ``tmp_path``."""
    started: list[FakeArduino] = []

    def make(force: Any = 0.0, **kw: Any) -> FakeArduino:
        kw.setdefault("calibration", TEST_CALIBRATION)
        kw.setdefault("link_path", tmp_path / f"arduino{len(started)}")
        emulator = FakeArduino(force, **kw).start()
        started.append(emulator)
        return emulator

    yield make
    for emulator in started:
        emulator.stop()


@pytest.fixture
def make_sensor() -> Iterator[Callable[..., SerialForceSensor]]:
    """Open ``SerialForceSensor``s (short backoff) and close them afterwards."""
    opened: list[SerialForceSensor] = []

    def make(port: str, **kw: Any) -> SerialForceSensor:
        kw.setdefault("calibration", TEST_CALIBRATION)
        kw.setdefault("backoff_initial_s", 0.02)
        kw.setdefault("backoff_max_s", 0.1)
        sensor = SerialForceSensor(port, **kw)
        sensor.open()
        opened.append(sensor)
        return sensor

    yield make
    for sensor in opened:
        sensor.close()


@pytest.fixture
def dev() -> types.SimpleNamespace:
    """Shared helpers (test modules cannot import conftest without a package)."""
    return types.SimpleNamespace(
        cal=TEST_CALIBRATION, soon_s=SOON_S, wait_until=wait_until, wait_state=wait_state
    )


class RawPty:
    """A pty whose master the test writes byte-exact data into."""

    def __init__(self) -> None:
        self.master_fd, self.slave_fd = os.openpty()
        tty.setraw(self.slave_fd)
        self.path = os.ttyname(self.slave_fd)

    def write(self, data: bytes) -> None:
        os.write(self.master_fd, data)

    def close(self) -> None:
        os.close(self.master_fd)
        os.close(self.slave_fd)


@pytest.fixture
def raw_pty() -> Iterator[RawPty]:
    pty = RawPty()
    yield pty
    pty.close()

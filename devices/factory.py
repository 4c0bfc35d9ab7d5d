"""Device spec strings (``--force-sensor``, ``--haptic``) to device objects.

Force sensor specs:

``sim``
    The simulated rig's own sensor: :func:`make_force_sensor` returns ``None``
    and the caller uses the sensor of the simulated rig.
``serial:PORT[@BAUD][,framed]``
    :class:`~devices.serial_sensor.SerialForceSensor` on ``PORT`` (default
    baud ``SERIAL_BAUD``, default protocol ``ascii``), with the calibration
    stored for that port in ``<data_dir>/calibration/`` or the default.
``replay:FILE.csv``
    :class:`~devices.replay.ReplayForceSensor` playing ``FILE.csv``.

Haptic device specs: ``sim`` (returns ``None``, the simulated rig's device)
and ``falcon[:INDEX]`` (``sinusim.devices.falcon.open_falcon(INDEX)``, default 0).

To add a device: implement the Protocol of :mod:`devices.base`, add a spec
dataclass with a ``parse_*`` function here, and a branch in the ``make_*``
function.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sinusim.controller.paper import SERIAL_BAUD
from sinusim.devices.base import DeviceStatus, ForceSensor, HapticDevice
from sinusim.devices.calibration import load_or_default
from sinusim.devices.replay import ReplayForceSensor
from sinusim.devices.serial_sensor import PROTOCOLS, SerialForceSensor, WireProtocol

FORCE_SENSOR_FORMS = "sim, serial:PORT[@BAUD][,framed], replay:FILE.csv"
HAPTIC_DEVICE_FORMS = "sim, falcon[:INDEX]"


@dataclass(frozen=True)
class SimSpec:
    """``sim``: use the simulated rig's device."""


@dataclass(frozen=True)
class SerialSpec:
    """``serial:PORT[@BAUD][,PROTOCOL]``."""

    port: str
    baud: int = SERIAL_BAUD
    protocol: WireProtocol = "ascii"


@dataclass(frozen=True)
class ReplaySpec:
    """``replay:FILE.csv``."""

    path: Path


@dataclass(frozen=True)
class FalconSpec:
    """``falcon[:INDEX]``."""

    index: int = 0


def parse_serial_spec(spec: str) -> SerialSpec:
    """Parse ``serial:PORT[@BAUD][,framed|,ascii]``; ``ValueError`` with a one-line message."""
    if not spec.startswith("serial:"):
        raise ValueError(f"not a serial spec: {spec!r} (expected serial:PORT[@BAUD][,framed])")
    body = spec[len("serial:") :]
    protocol: WireProtocol = "ascii"
    head, sep, option = body.rpartition(",")
    if sep:
        if option not in PROTOCOLS:
            raise ValueError(
                f"unknown serial option {option!r} in {spec!r} (accepted: {', '.join(PROTOCOLS)})"
            )
        body, protocol = head, option  # type: ignore[assignment]
    baud = SERIAL_BAUD
    port, sep, baud_text = body.rpartition("@")
    if sep:
        if not baud_text.isdigit() or int(baud_text) <= 0:
            raise ValueError(f"bad baud rate {baud_text!r} in {spec!r} (expected a positive integer)")
        baud = int(baud_text)
    else:
        port = body
    if not port:
        raise ValueError(f"missing port in {spec!r} (expected serial:PORT[@BAUD][,framed])")
    return SerialSpec(port, baud, protocol)


def parse_replay_spec(spec: str) -> ReplaySpec:
    """Parse ``replay:FILE.csv`` (the file is validated when the sensor is made)."""
    if not spec.startswith("replay:") or not spec[len("replay:") :]:
        raise ValueError(f"not a replay spec: {spec!r} (expected replay:FILE.csv)")
    return ReplaySpec(Path(spec[len("replay:") :]))


def parse_force_sensor_spec(spec: str) -> SimSpec | SerialSpec | ReplaySpec:
    """Parse any ``--force-sensor`` spec; ``ValueError`` lists the accepted forms."""
    if spec == "sim":
        return SimSpec()
    if spec.startswith("serial:"):
        return parse_serial_spec(spec)
    if spec.startswith("replay:"):
        return parse_replay_spec(spec)
    raise ValueError(f"unknown force sensor {spec!r}; accepted: {FORCE_SENSOR_FORMS}")


def parse_haptic_spec(spec: str) -> SimSpec | FalconSpec:
    """Parse a ``--haptic`` spec; ``ValueError`` lists the accepted forms."""
    if spec == "sim":
        return SimSpec()
    if spec == "falcon":
        return FalconSpec()
    if spec.startswith("falcon:"):
        index_text = spec[len("falcon:") :]
        if not index_text.isdigit():
            raise ValueError(f"bad falcon index {index_text!r} in {spec!r} (expected an integer >= 0)")
        return FalconSpec(int(index_text))
    raise ValueError(f"unknown haptic device {spec!r}; accepted: {HAPTIC_DEVICE_FORMS}")


def make_force_sensor(
    spec: str,
    *,
    data_dir: Path,
    stale_after_s: float = 0.050,
    on_fault: Callable[[DeviceStatus], None] | None = None,
    backoff_initial_s: float = 0.1,
    backoff_max_s: float = 2.0,
) -> ForceSensor | None:
    """Build the force sensor for ``spec`` (not opened yet).

    Parameters
    ----------
    spec : str
        See the module docstring.
    data_dir : Path
        Data directory holding ``calibration/<port-slug>.json``.
    stale_after_s, on_fault, backoff_initial_s, backoff_max_s
        Passed to :class:`~devices.serial_sensor.SerialForceSensor` [s].

    Returns
    -------
    ForceSensor or None
        ``None`` for ``sim``: the caller uses the simulated rig's sensor.

    Raises
    ------
    ValueError
        Unknown or malformed spec, bad stored calibration, invalid replay file.
    """
    parsed = parse_force_sensor_spec(spec)
    if isinstance(parsed, SimSpec):
        return None
    if isinstance(parsed, ReplaySpec):
        return ReplayForceSensor(parsed.path)
    return SerialForceSensor(
        parsed.port,
        baud=parsed.baud,
        protocol=parsed.protocol,
        calibration=load_or_default(data_dir, parsed.port),
        stale_after_s=stale_after_s,
        on_fault=on_fault,
        backoff_initial_s=backoff_initial_s,
        backoff_max_s=backoff_max_s,
    )


def make_haptic_device(spec: str, **kw: Any) -> HapticDevice | None:
    """Build the haptic device for ``spec``; ``None`` for ``sim`` (the rig's own).

    ``falcon[:INDEX]`` imports :mod:`devices.falcon` only here, so nothing else
    needs it installed, and returns ``sinusim.devices.falcon.open_falcon(INDEX, **kw)``.
    """
    parsed = parse_haptic_spec(spec)
    if isinstance(parsed, SimSpec):
        return None
    falcon = importlib.import_module("sinusim.devices.falcon")
    device: HapticDevice = falcon.open_falcon(parsed.index, **kw)
    return device

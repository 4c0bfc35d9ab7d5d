"""Finding, checking and uploading the Falcon firmware (user supplied, not shipped).

The Falcon forgets its firmware at power-off; the host uploads it through the
DSP boot loader. This follows libnifalcon ``src/core/FalconFirmware.cpp``:
``loadFirmware`` (62-byte chunks, each echoed back by the loader and compared
byte for byte - libnifalcon calls this the checksum), repeated up to
``retries`` times, and ``isFirmwareLoaded`` (the firmware is running when an
I/O packet gets a status packet back).
"""

from __future__ import annotations

import errno
import os
from pathlib import Path

import usb.core

from sinusim.devices.falcon.errors import FalconFirmwareMissingError, FalconFirmwareUploadError
from sinusim.devices.falcon.protocol import PacketAssembler, encode_command
from sinusim.devices.falcon.transport import FtdiLink

FIRMWARE_ENV_VAR = "SINUSIM_FALCON_FIRMWARE"
UPLOAD_CHUNK_BYTES = 62  # FalconFirmware.cpp: 64-byte USB packets minus the FTDI header
MISSING_MESSAGE = (
    "the Falcon needs its firmware uploaded: set SINUSIM_FALCON_FIRMWARE to the path of "
    "test_firmware.bin / nvent_firmware.bin from the Novint SDK or libnifalcon "
    "(or pass --falcon-firmware PATH); SinuSim does not ship Novint firmware"
)


def resolve_firmware_path(path: str | os.PathLike[str] | None) -> Path:
    """The firmware file to use: ``path`` if given, else ``$SINUSIM_FALCON_FIRMWARE``.

    Raises
    ------
    FalconFirmwareMissingError
        If neither is set, or the file does not exist, is unreadable or empty.
    """
    source = "--falcon-firmware"
    if path is None:
        env = os.environ.get(FIRMWARE_ENV_VAR, "").strip()
        if not env:
            raise FalconFirmwareMissingError(MISSING_MESSAGE)
        path, source = env, FIRMWARE_ENV_VAR
    p = Path(path).expanduser()
    if not p.is_file():
        raise FalconFirmwareMissingError(f"Falcon firmware file {str(p)!r} (from {source}) does not exist; {MISSING_MESSAGE}")
    try:
        size = p.stat().st_size
        with p.open("rb"):
            pass
    except OSError as exc:
        raise FalconFirmwareMissingError(f"cannot read Falcon firmware file {str(p)!r} (from {source}): {exc}") from exc
    if size == 0:
        raise FalconFirmwareMissingError(f"Falcon firmware file {str(p)!r} (from {source}) is empty; {MISSING_MESSAGE}")
    return p


def firmware_running(link: FtdiLink, *, rounds: int = 10, reads_per_round: int = 5) -> bool:
    """True if the Falcon answers an I/O packet, i.e. firmware is running.

    Like ``FalconFirmware::isFirmwareLoaded``: send a zero-force packet and
    poll for a status packet, re-sending a few times ("sometimes we need to
    kick out another write").
    """
    assembler = PacketAssembler()
    probe = encode_command((0, 0, 0), homing_mode=True)
    for _ in range(rounds):
        link.write(probe)
        for _ in range(reads_per_round):
            if assembler.feed(link.read(timeout_ms=10)):
                return True
    return False


def _upload_once(link: FtdiLink, image: bytes, *, skip_echo_check: bool) -> None:
    link.set_firmware_mode()
    for offset in range(0, len(image), UPLOAD_CHUNK_BYTES):
        chunk = image[offset : offset + UPLOAD_CHUNK_BYTES]
        link.write(chunk)
        echo = link.read_exact(len(chunk), timeout_s=1.0)
        if len(echo) < len(chunk):
            raise FalconFirmwareUploadError(f"the boot loader echoed {len(echo)} of {len(chunk)} bytes at offset {offset}")
        if not skip_echo_check and echo != chunk:
            bad = next(i for i, (x, y) in enumerate(zip(echo, chunk)) if x != y)
            raise FalconFirmwareUploadError(
                f"echo mismatch at byte {offset + bad}: sent {chunk[bad]:#04x}, got back {echo[bad]:#04x}"
            )
    link.set_normal_mode()


def upload_firmware(link: FtdiLink, image: bytes, *, retries: int = 10, skip_echo_check: bool = False) -> int:
    """Upload ``image`` with up to ``retries`` attempts; return the attempts used.

    Raises
    ------
    FalconFirmwareUploadError
        If every attempt failed; the message gives the last failure.
    usb.core.USBError
        ENODEV (unplugged) is not retried.
    """
    if retries < 1:
        raise ValueError(f"retries must be >= 1, got {retries}")
    if not image:
        raise FalconFirmwareUploadError("the firmware image is empty")
    last = ""
    for attempt in range(1, retries + 1):
        try:
            _upload_once(link, image, skip_echo_check=skip_echo_check)
            return attempt
        except FalconFirmwareUploadError as exc:
            last = str(exc)
        except usb.core.USBError as exc:
            if exc.errno == errno.ENODEV:
                raise
            last = f"USB error: {exc}"
    raise FalconFirmwareUploadError(
        f"firmware upload to the Falcon failed after {retries} tries (last: {last}); power-cycle the Falcon "
        "(unplug its power and USB), check the file is the Novint test_firmware.bin / nvent_firmware.bin, and retry"
    )


def ensure_firmware(link: FtdiLink, *, firmware_path: str | os.PathLike[str] | None, retries: int = 10) -> bool:
    """Upload firmware unless it already runs; return True if an upload happened.

    Raises
    ------
    FalconFirmwareMissingError
        Firmware is needed and no file is configured.
    FalconFirmwareUploadError
        The upload failed, or the Falcon stays silent after it.
    """
    if firmware_running(link):
        return False
    path = resolve_firmware_path(firmware_path)
    upload_firmware(link, path.read_bytes(), retries=retries)
    if not firmware_running(link):
        raise FalconFirmwareUploadError(
            f"uploaded {str(path)!r} but the Falcon does not answer I/O packets: the file is probably not "
            "Novint Falcon firmware (use test_firmware.bin or nvent_firmware.bin)"
        )
    return True

"""USB transport to the Falcon's FTDI FT232 (VID 0x0403, PID 0xCB48) via pyusb.

Two layers:

* ``FtdiTransport`` - the raw USB calls (vendor control-out, bulk write to
  endpoint 0x02, bulk read from endpoint 0x81). ``PyUsbFtdiTransport``
  implements it with pyusb; ``sinusim.devices.falcon.fake.FakeFalcon`` replaces it.
* ``FtdiLink`` - the FTDI set-up and framing on top of it, as libnifalcon's
  ``src/comm/FalconCommLibUSB.cpp`` does it: purge, latency timer, baud
  divisor, the DTR/RTS sequence and handshake for the firmware loader, and
  stripping of the 2-byte modem-status header from every 64-byte USB packet
  the FTDI returns.

Errors of the raw layer are ``usb.core.USBError`` (errno 19 ENODEV after an
unplug), also from the fake, so the device code handles one exception type.
"""

from __future__ import annotations

import errno
import time
from dataclasses import dataclass
from typing import Any, Protocol

import usb.core
import usb.util

from sinusim.devices.falcon.errors import (
    UDEV_HINT,
    FalconFirmwareUploadError,
    FalconNotFoundError,
    FalconPermissionError,
    FalconUsbBackendError,
)

FALCON_VENDOR_ID = 0x0403
FALCON_PRODUCT_ID = 0xCB48
EP_OUT = 0x02
EP_IN = 0x81
USB_PACKET_SIZE = 64
MODEM_STATUS_SIZE = 2

# FTDI vendor requests (libftdi names, as copied into FalconCommLibUSB.cpp).
SIO_RESET = 0x00
SIO_MODEM_CTRL = 0x01
SIO_SET_FLOW_CTRL = 0x02
SIO_SET_BAUD_RATE = 0x03
SIO_SET_DATA = 0x04
SIO_SET_LATENCY_TIMER = 0x09
SIO_RESET_SIO = 0
SIO_RESET_PURGE_RX = 1
SIO_RESET_PURGE_TX = 2
SIO_SET_DTR_HIGH = 0x0101
SIO_SET_DTR_LOW = 0x0100
SIO_SET_RTS_LOW = 0x0200
SIO_DISABLE_FLOW_CTRL = 0x0000

#: Baud divisors libnifalcon uses: 9600 baud for the loader handshake,
#: ~140 kbaud for the upload, 0x0002 (1.5 Mbaud) for normal I/O.
BAUD_DIVISOR_9600 = 0x4138
BAUD_DIVISOR_LOADER = 0x0015
BAUD_DIVISOR_NORMAL = 0x0002
LINE_8N1 = 8  # 8 data bits, no parity, 1 stop bit
LATENCY_LOADER_MS = 16  # "otherwise firmware checks tend to always fail"
LATENCY_NORMAL_MS = 1

LOADER_PROBE = bytes([0x0A, 0x43, 0x0D])
#: Loader replies: macOS returns a leading 0x00, Linux does not.
LOADER_REPLIES = (bytes([0x00, 0x0A, 0x44, 0x2C, 0x0D]), bytes([0x0A, 0x44, 0x2C, 0x0D]))
LOADER_START = bytes([0x41])

NOT_FOUND_MESSAGE = (
    "no Novint Falcon found on USB (VID 0403:CB48): plug it in, check the udev rule in README "
    "(docs/FALCON.md) and that `lsusb -d 0403:cb48` lists it"
)
NO_BACKEND_MESSAGE = (
    "pyusb found no libusb backend, so USB devices cannot be listed: install libusb-1.0 "
    "(Debian/Ubuntu: sudo apt install libusb-1.0-0; macOS: brew install libusb)"
)


class FtdiTransport(Protocol):
    """Raw USB access to one FTDI chip; every call may raise ``usb.core.USBError``."""

    @property
    def serial(self) -> str: ...

    def control_out(self, request: int, value: int, *, index: int = 0, timeout_ms: int = 1000) -> None:
        """Vendor control-out transfer (bmRequestType 0x40, no data)."""
        ...

    def bulk_write(self, data: bytes, *, timeout_ms: int = 1000) -> int:
        """Write to endpoint 0x02; return the bytes written."""
        ...

    def bulk_read(self, size: int, *, timeout_ms: int = 1000) -> bytes:
        """Read up to ``size`` raw bytes from endpoint 0x81, modem-status headers included."""
        ...

    def close(self) -> None:
        """Release the interface and the device handle."""
        ...


@dataclass(frozen=True)
class FalconInfo:
    """A Falcon seen on the bus.

    ``state`` is ``"ok"`` (openable), ``"no-permission"`` or ``"error"``;
    ``detail`` says why when not ok.
    """

    index: int
    serial: str
    bus: int
    address: int
    state: str
    detail: str = ""


def _find_all() -> list[Any]:
    try:
        return list(usb.core.find(find_all=True, idVendor=FALCON_VENDOR_ID, idProduct=FALCON_PRODUCT_ID))
    except usb.core.NoBackendError as exc:
        raise FalconUsbBackendError(NO_BACKEND_MESSAGE) from exc


def list_falcons() -> list[FalconInfo]:
    """List the Falcons on USB with their serial numbers and whether they can be opened.

    Returns
    -------
    list of FalconInfo
        In libnifalcon's index order (bus enumeration order); empty if none.

    Raises
    ------
    FalconUsbBackendError
        If pyusb has no libusb backend.
    """
    infos = []
    for index, dev in enumerate(_find_all()):
        serial, state, detail = "", "ok", ""
        try:
            serial = usb.util.get_string(dev, dev.iSerialNumber) or ""
        except usb.core.USBError as exc:
            if exc.errno == errno.EACCES:
                state, detail = "no-permission", UDEV_HINT
            else:
                state, detail = "error", str(exc)
        except ValueError as exc:  # pyusb: no langid, typically also a permission problem
            state, detail = "no-permission", f"{exc}; {UDEV_HINT}"
        infos.append(FalconInfo(index, serial, int(dev.bus or 0), int(dev.address or 0), state, detail))
    return infos


class PyUsbFtdiTransport:
    """``FtdiTransport`` on a pyusb device; opened by ``open_usb_transport``."""

    def __init__(self, device: Any, serial: str) -> None:
        self._dev = device
        self._serial = serial

    @property
    def serial(self) -> str:
        return self._serial

    def control_out(self, request: int, value: int, *, index: int = 0, timeout_ms: int = 1000) -> None:
        self._dev.ctrl_transfer(0x40, request, value, index, None, timeout_ms)

    def bulk_write(self, data: bytes, *, timeout_ms: int = 1000) -> int:
        return int(self._dev.write(EP_OUT, data, timeout_ms))

    def bulk_read(self, size: int, *, timeout_ms: int = 1000) -> bytes:
        return bytes(self._dev.read(EP_IN, size, timeout_ms))

    def close(self) -> None:
        try:
            usb.util.release_interface(self._dev, 0)
        finally:
            usb.util.dispose_resources(self._dev)


def open_usb_transport(index: int) -> PyUsbFtdiTransport:
    """Open Falcon number ``index`` on the bus and claim its interface.

    Raises
    ------
    FalconNotFoundError
        No Falcon, or fewer than ``index + 1``.
    FalconPermissionError
        The device node is not accessible (udev rule missing).
    FalconUsbBackendError
        No libusb backend.
    """
    if index < 0:
        raise FalconNotFoundError(f"Falcon index must be >= 0, got {index}")
    devices = _find_all()
    if not devices:
        raise FalconNotFoundError(NOT_FOUND_MESSAGE)
    if index >= len(devices):
        raise FalconNotFoundError(f"Falcon index {index} requested but only {len(devices)} found (indices 0..{len(devices) - 1})")
    dev = devices[index]
    try:
        # On Linux ftdi_sio may have bound the chip as a serial port; take it back.
        if dev.is_kernel_driver_active(0):
            dev.detach_kernel_driver(0)
        usb.util.claim_interface(dev, 0)
        serial = usb.util.get_string(dev, dev.iSerialNumber) or ""
    except usb.core.USBError as exc:
        if exc.errno == errno.EACCES:
            raise FalconPermissionError(f"permission denied opening the Falcon at index {index}: {UDEV_HINT}") from exc
        if exc.errno == errno.EBUSY:
            raise FalconPermissionError(f"the Falcon at index {index} is in use by another program (close it and retry)") from exc
        raise
    except NotImplementedError:
        # Backends without kernel-driver support (macOS/Windows) simply claim.
        usb.util.claim_interface(dev, 0)
        serial = ""
    return PyUsbFtdiTransport(dev, serial)


def strip_modem_status(raw: bytes) -> bytes:
    """Drop the 2-byte FTDI modem-status header that starts every 64-byte USB packet."""
    return b"".join(raw[i + MODEM_STATUS_SIZE : i + USB_PACKET_SIZE] for i in range(0, len(raw), USB_PACKET_SIZE))


class FtdiLink:
    """FTDI configuration and payload I/O on top of an ``FtdiTransport``.

    Parameters
    ----------
    transport : FtdiTransport
        The raw USB layer (pyusb or fake); owned by the link once given.
    """

    def __init__(self, transport: FtdiTransport) -> None:
        self.transport = transport

    @property
    def serial(self) -> str:
        return self.transport.serial

    def _ctrl(self, request: int, value: int) -> None:
        self.transport.control_out(request, value, index=0, timeout_ms=1000)

    def purge(self) -> None:
        """Flush the chip's receive and transmit buffers."""
        self._ctrl(SIO_RESET, SIO_RESET_PURGE_RX)
        self._ctrl(SIO_RESET, SIO_RESET_PURGE_TX)

    def open_setup(self) -> None:
        """Initial set-up after claiming: reset the SIO, purge, normal mode (FalconCommLibUSB::open)."""
        self._ctrl(SIO_RESET, SIO_RESET_SIO)
        self.purge()
        self.set_normal_mode()

    def set_normal_mode(self) -> None:
        """1 ms latency timer and the I/O baud rate, then purge (FalconCommLibUSB::setNormalMode)."""
        self._ctrl(SIO_SET_LATENCY_TIMER, LATENCY_NORMAL_MS)
        self._ctrl(SIO_SET_BAUD_RATE, BAUD_DIVISOR_NORMAL)
        self.purge()

    def set_firmware_mode(self, *, probe_tries: int = 100) -> None:
        """Reset the Falcon's DSP into its boot loader and check its handshake.

        Sequence of FalconCommLibUSB::setFirmwareMode: purge; 16 ms latency;
        9600 baud 8N1, no flow control; RTS low, DTR low then high (resets the
        DSP into the loader); probe ``0a 43 0d`` until the loader answers
        ``0a 44 2c 0d``; DTR low, loader baud; send ``'A'`` and expect it back.

        Raises
        ------
        FalconFirmwareUploadError
            If the loader never answers the probe or does not echo ``'A'``.
        """
        self.purge()
        self._ctrl(SIO_SET_LATENCY_TIMER, LATENCY_LOADER_MS)
        self._ctrl(SIO_SET_BAUD_RATE, BAUD_DIVISOR_9600)
        self._ctrl(SIO_SET_DATA, LINE_8N1)
        self._ctrl(SIO_SET_FLOW_CTRL, SIO_DISABLE_FLOW_CTRL)
        self._ctrl(SIO_MODEM_CTRL, SIO_SET_RTS_LOW)
        self._ctrl(SIO_MODEM_CTRL, SIO_SET_DTR_LOW)
        self._ctrl(SIO_MODEM_CTRL, SIO_SET_DTR_HIGH)
        for _ in range(probe_tries):
            self.write(LOADER_PROBE)
            reply = self.read(max_bytes=510, timeout_ms=1000)
            if reply in LOADER_REPLIES:
                break
        else:
            raise FalconFirmwareUploadError(
                f"the Falcon boot loader did not answer the handshake after {probe_tries} probes "
                "(unplug the Falcon's power and USB, plug both back in, and retry)"
            )
        self._ctrl(SIO_MODEM_CTRL, SIO_SET_DTR_LOW)
        self._ctrl(SIO_SET_BAUD_RATE, BAUD_DIVISOR_LOADER)
        self.write(LOADER_START)
        echo = self.read(max_bytes=1, timeout_ms=1000)
        if echo != LOADER_START:
            raise FalconFirmwareUploadError(f"the Falcon boot loader answered {echo!r} instead of b'A' after the handshake")

    def write(self, data: bytes, *, timeout_ms: int = 1000) -> None:
        """Write all of ``data`` (several bulk transfers if the chip takes less)."""
        view = memoryview(data)
        while view:
            n = self.transport.bulk_write(bytes(view), timeout_ms=timeout_ms)
            if n <= 0:
                raise usb.core.USBError(f"bulk write accepted {n} bytes", errno=errno.EIO)
            view = view[n:]

    def read(self, *, max_bytes: int = USB_PACKET_SIZE - MODEM_STATUS_SIZE, timeout_ms: int = 100) -> bytes:
        """One bulk read; return the payload with the modem-status headers stripped (may be empty)."""
        packets = -(-max_bytes // (USB_PACKET_SIZE - MODEM_STATUS_SIZE))
        raw = self.transport.bulk_read(max_bytes + MODEM_STATUS_SIZE * packets, timeout_ms=timeout_ms)
        return strip_modem_status(raw)

    def read_exact(self, size: int, *, timeout_s: float = 1.0) -> bytes:
        """Read until ``size`` payload bytes arrived or ``timeout_s`` [s] passed (may return fewer)."""
        out = bytearray()
        deadline = time.monotonic() + timeout_s
        while len(out) < size and time.monotonic() < deadline:
            out += self.read(max_bytes=size - len(out), timeout_ms=max(1, int(timeout_s * 1000)))
        return bytes(out)

    def close(self) -> None:
        self.transport.close()

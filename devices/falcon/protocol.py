"""The 16-byte I/O packets of the Novint Falcon firmware.

Encoding follows libnifalcon ``src/firmware/FalconFirmwareNovintSDK.cpp``
(``formatInput`` / ``formatOutput``) and the layout documented in
``include/falcon/firmware/FalconFirmwareNovintSDK.h``:

* every packet is ``'<'`` + 14 payload bytes + ``'>'``; each payload byte is a
  value offset by ``0x41`` (``'A'``);
* bytes 1-12 hold three signed 16-bit numbers, four nibbles each, least
  significant nibble first (motor commands host -> Falcon, encoder readings
  Falcon -> host);
* byte 13 out: LED bits (green 0x02, blue 0x04, red 0x08, ``FalconFirmware.h``)
  OR homing-mode 0x01 (as ``formatInput`` sets it); byte 13 in: buttons in the
  low nibble, per-encoder homed flags in bits 4-6;
* byte 14 is unused ("unknown") and sent as ``'A'``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from sinusim.devices.falcon.errors import FalconProtocolError

PACKET_SIZE = 16
START_BYTE = 0x3C  # '<'
END_BYTE = 0x3E  # '>'
_OFFSET = 0x41  # 'A'

LED_GREEN = 0x02
LED_BLUE = 0x04
LED_RED = 0x08
_HOMING_MODE_BIT = 0x01

#: Homed flags of encoders 1..3 (``FalconFirmware::ENCODER_n_HOMED``).
ALL_ENCODERS_HOMED = 0x07

_INT16_MIN, _INT16_MAX = -32768, 32767


@dataclass(frozen=True)
class FalconStatus:
    """One decoded status packet (Falcon -> host).

    Attributes
    ----------
    encoder_ticks : tuple of int
        Encoder readings of legs 1..3 [ticks], signed 16-bit.
    homing_flags : int
        Bit ``i`` set when encoder ``i + 1`` has been homed (0..7).
    buttons : int
        Grip buttons bit field (0..15).
    """

    encoder_ticks: tuple[int, int, int]
    homing_flags: int
    buttons: int

    @property
    def homed(self) -> bool:
        """True when all three encoders report homed."""
        return (self.homing_flags & ALL_ENCODERS_HOMED) == ALL_ENCODERS_HOMED


def _encode_int16(value: int) -> list[int]:
    raw = value & 0xFFFF
    return [((raw >> shift) & 0xF) + _OFFSET for shift in (0, 4, 8, 12)]


def _decode_int16(nibbles: bytes) -> int:
    raw = 0
    for i, byte in enumerate(nibbles):
        raw |= ((byte - _OFFSET) & 0xF) << (4 * i)
    return raw - 0x10000 if raw & 0x8000 else raw


def encode_command(motor_units: Sequence[int], *, leds: int = 0, homing_mode: bool = True) -> bytes:
    """Build one command packet (host -> Falcon).

    Parameters
    ----------
    motor_units : sequence of 3 int
        Motor commands for legs 1..3 [firmware units], each in [-32768, 32767].
    leds : int
        OR of ``LED_GREEN``, ``LED_BLUE``, ``LED_RED``.
    homing_mode : bool
        Keep the firmware's homing mode on (needed for the homed flags).

    Returns
    -------
    bytes
        The 16-byte packet.

    Raises
    ------
    FalconProtocolError
        If there are not three commands, one is outside int16, or ``leds``
        has bits other than the three LEDs.
    """
    if len(motor_units) != 3:
        raise FalconProtocolError(f"need 3 motor commands, got {len(motor_units)}")
    out = [START_BYTE]
    for i, value in enumerate(motor_units):
        v = int(value)
        if v != value or not _INT16_MIN <= v <= _INT16_MAX:
            raise FalconProtocolError(f"motor command {i} = {value!r} is not an int16")
        out += _encode_int16(v)
    if leds & ~(LED_GREEN | LED_BLUE | LED_RED):
        raise FalconProtocolError(f"leds = {leds:#x} has bits other than green/blue/red (0x0e)")
    out.append((leds | (_HOMING_MODE_BIT if homing_mode else 0)) + _OFFSET)
    out.append(_OFFSET)
    out.append(END_BYTE)
    return bytes(out)


def decode_command(packet: bytes) -> tuple[tuple[int, int, int], int, bool]:
    """Parse a command packet (used by the fake Falcon).

    Returns
    -------
    motor_units, leds, homing_mode
        The three motor commands [firmware units], LED bits, homing flag.

    Raises
    ------
    FalconProtocolError
        If the packet is malformed.
    """
    _check_frame(packet, "command")
    motors = tuple(_decode_int16(packet[1 + 4 * i : 5 + 4 * i]) for i in range(3))
    flags = packet[13] - _OFFSET
    return motors, flags & (LED_GREEN | LED_BLUE | LED_RED), bool(flags & _HOMING_MODE_BIT)  # type: ignore[return-value]


def encode_status(encoder_ticks: Sequence[int], *, homing_flags: int = 0, buttons: int = 0) -> bytes:
    """Build a status packet (Falcon -> host), as the firmware would; used by the fake.

    Raises
    ------
    FalconProtocolError
        If a value is out of range.
    """
    if len(encoder_ticks) != 3:
        raise FalconProtocolError(f"need 3 encoder values, got {len(encoder_ticks)}")
    if not 0 <= homing_flags <= 7 or not 0 <= buttons <= 15:
        raise FalconProtocolError(f"homing_flags {homing_flags} must be 0..7 and buttons {buttons} 0..15")
    out = [START_BYTE]
    for i, value in enumerate(encoder_ticks):
        v = int(value)
        if not _INT16_MIN <= v <= _INT16_MAX:
            raise FalconProtocolError(f"encoder {i} = {value!r} is not an int16")
        out += _encode_int16(v)
    out += [((homing_flags << 4) | buttons) + _OFFSET, _OFFSET, END_BYTE]
    return bytes(out)


def _check_frame(packet: bytes, what: str) -> None:
    if len(packet) != PACKET_SIZE:
        raise FalconProtocolError(f"{what} packet must be {PACKET_SIZE} bytes, got {len(packet)}: {bytes(packet)!r}")
    if packet[0] != START_BYTE or packet[-1] != END_BYTE:
        raise FalconProtocolError(f"{what} packet must start with '<' and end with '>': {bytes(packet)!r}")
    bad = [i for i in range(1, 13) if not _OFFSET <= packet[i] <= _OFFSET + 0xF]
    if bad:
        raise FalconProtocolError(f"{what} packet has non-nibble bytes at {bad}: {bytes(packet)!r}")
    if not _OFFSET <= packet[13] <= _OFFSET + 0x7F:
        raise FalconProtocolError(f"{what} packet flag byte 13 = {packet[13]:#x} is out of range")


def decode_status(packet: bytes) -> FalconStatus:
    """Parse one status packet (Falcon -> host).

    Parameters
    ----------
    packet : bytes
        Exactly 16 bytes.

    Returns
    -------
    FalconStatus

    Raises
    ------
    FalconProtocolError
        On a wrong length, missing ``<``/``>`` or bytes outside the encoding.
    """
    _check_frame(packet, "status")
    ticks = tuple(_decode_int16(packet[1 + 4 * i : 5 + 4 * i]) for i in range(3))
    flags = packet[13] - _OFFSET
    return FalconStatus(encoder_ticks=ticks, homing_flags=(flags >> 4) & 7, buttons=flags & 0xF)  # type: ignore[arg-type]


class PacketAssembler:
    """Reassemble status packets from an arbitrarily chunked byte stream.

    Like ``formatOutput``: skip to a ``'<'``, take 16 bytes, accept them if
    the 16th is ``'>'`` and they decode, otherwise count a malformed packet
    and resynchronise.
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self.malformed = 0

    def feed(self, data: bytes) -> list[FalconStatus]:
        """Add received bytes; return the complete packets they finished, oldest first."""
        self._buf += data
        packets: list[FalconStatus] = []
        while True:
            start = self._buf.find(START_BYTE)
            if start < 0:
                self._buf.clear()
                return packets
            del self._buf[:start]
            if len(self._buf) < PACKET_SIZE:
                return packets
            candidate = bytes(self._buf[:PACKET_SIZE])
            try:
                packets.append(decode_status(candidate))
            except FalconProtocolError:
                self.malformed += 1
                del self._buf[:1]
                continue
            del self._buf[:PACKET_SIZE]

    def clear(self) -> None:
        """Drop buffered partial data (after a purge)."""
        self._buf.clear()

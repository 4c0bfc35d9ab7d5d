"""Novint firmware packets: encode/decode round trips and malformed input."""

from __future__ import annotations

import pytest

from sinusim.devices.falcon.errors import FalconProtocolError
from sinusim.devices.falcon.protocol import (
    LED_GREEN,
    LED_RED,
    PacketAssembler,
    decode_command,
    decode_status,
    encode_command,
    encode_status,
)


@pytest.mark.parametrize("motors", [(0, 0, 0), (1, -1, 1447), (32767, -32768, -4096)])
@pytest.mark.parametrize("leds", [0, LED_GREEN, LED_RED | LED_GREEN])
def test_command_round_trip(motors: tuple[int, int, int], leds: int) -> None:
    packet = encode_command(motors, leds=leds, homing_mode=True)
    assert len(packet) == 16 and packet[:1] == b"<" and packet[-1:] == b">"
    assert decode_command(packet) == (motors, leds, True)


def test_null_command_is_the_documented_string() -> None:
    # FalconFirmwareNovintSDK.h: a null packet looks like <AAAAAAAAAAAAAA>.
    assert encode_command((0, 0, 0), homing_mode=False) == b"<AAAAAAAAAAAAAA>"
    assert encode_command((0, 0, 0), homing_mode=True)[13] == 0x42  # homing bit 0x01 + 'A'


@pytest.mark.parametrize("ticks", [(0, 0, 0), (-1447, 1447, -1), (32767, -32768, 12)])
def test_status_round_trip(ticks: tuple[int, int, int]) -> None:
    status = decode_status(encode_status(ticks, homing_flags=5, buttons=9))
    assert status.encoder_ticks == ticks and status.homing_flags == 5 and status.buttons == 9
    assert not status.homed
    assert decode_status(encode_status(ticks, homing_flags=7)).homed


def test_documented_encoder_example() -> None:
    # FalconFirmwareNovintSDK.h example: bytes 4A 46 4B 50 -> nibbles 9,5,A,F -> 0xFA59 -> -1447.
    packet = b"<JFKP" + b"A" * 8 + b"AA>"
    assert decode_status(packet).encoder_ticks[0] == -1447


@pytest.mark.parametrize(
    "packet, match",
    [
        (b"<AAAAAAAAAAAAA>", "16 bytes"),
        (b"AAAAAAAAAAAAAAA>", "start with '<'"),
        (b"<AAAAAAAAAAAAAAA", "end with '>'"),
        (b"<AAAZAAAAAAAAAA>", "non-nibble"),
        (b"<AAAAAAAAAAAA\x20A>", "flag byte 13"),
    ],
)
def test_bad_status_packets(packet: bytes, match: str) -> None:
    with pytest.raises(FalconProtocolError, match=match):
        decode_status(packet)


def test_bad_commands() -> None:
    with pytest.raises(FalconProtocolError, match="need 3"):
        encode_command((1, 2))
    with pytest.raises(FalconProtocolError, match="motor command 1 = 40000"):
        encode_command((0, 40000, 0))
    with pytest.raises(FalconProtocolError, match="motor command 0 = 1.5"):
        encode_command((1.5, 0, 0))  # type: ignore[arg-type]
    with pytest.raises(FalconProtocolError, match="leds"):
        encode_command((0, 0, 0), leds=0x10)


def test_assembler_handles_chunks_garbage_and_resync() -> None:
    good = [encode_status((i, -i, 2 * i)) for i in range(3)]
    stream = b"xx" + good[0] + b"<AAAZ" + good[1] + good[2]
    asm = PacketAssembler()
    out = []
    for i in range(0, len(stream), 5):
        out += asm.feed(stream[i : i + 5])
    assert [s.encoder_ticks[0] for s in out] == [0, 1, 2]
    assert asm.malformed >= 1

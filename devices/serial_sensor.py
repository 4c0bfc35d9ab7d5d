"""Load cell read through an Arduino on a serial port (pyserial), never blocking.

Wire protocols (one line per sample, ASCII, terminated by CR, LF or CRLF):

``ascii`` (default)
    One decimal number, the raw ADC reading in counts: ``1001\\r\\n``.
``framed``
    ``seq,counts,CS``: ``seq`` is a decimal sample counter 0..255 that wraps,
    ``counts`` the reading, ``CS`` the checksum as two hex digits, defined as
    the sum of the bytes of ``"seq,counts"`` (everything before the second
    comma) modulo 256: ``17,1001,56\\r\\n``. A missing sequence number counts one
    ``seq_gaps`` event (a frame lost to a checksum error therefore also shows
    up as a gap at the next good frame); the first frame after a (re)connect
    never counts as a gap.

At 9600 baud 8N1 a byte takes 10 bits, so at most ~960 bytes/s arrive: a
7-byte ``ascii`` line gives ~137 samples/s, a 14-byte ``framed`` line ~69, both
below the 200 Hz control rate. The reader holds the last good sample and
reports its age; the control loop reads it with :meth:`SerialForceSensor.latest`,
which takes no lock (it copies one tuple the reader replaces atomically).

Dropped lines, each counted in :class:`SerialSensorStats`: unparsable or
non-ASCII (``garbage``), longer than ``max_line_bytes`` (``overlong``), NaN, inf
or beyond ``max_abs_force_n`` (``out_of_range``), framed checksum mismatch
(``checksum_errors``).

A reading more than ``max_jump_n`` away from the last published one is held
back until the next reading: if that one is within ``max_jump_n`` of it, the
force really moved and the newer reading is published (one sample late); if it
is back near the old value, the held one was a spike and is dropped
(``spikes``). One spurious 5 N reading among steady 2 N ones once drove the
motor from -2 to +10 N in a tick: the virtual tool followed the spike and the
controller followed the tool. The fastest release the population models moves
about 1 N per sample at 137 samples/s and 2 N at the framed 69, inside the gate;
a faster real move is published one sample late, not lost.
"""

from __future__ import annotations

import math
import re
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal, NamedTuple

import serial

from sinusim.controller.paper import SERIAL_BAUD
from sinusim.devices.base import DeviceState, DeviceStatus, ForceSample
from sinusim.devices.calibration import LOAD_CELL_CAPACITY_N, Calibration

WireProtocol = Literal["ascii", "framed"]
PROTOCOLS: tuple[WireProtocol, ...] = ("ascii", "framed")

#: Longest accepted line, terminator excluded [bytes].
DEFAULT_MAX_LINE_BYTES: int = 64
#: Readings beyond this magnitude are dropped: rated capacity with 50 % margin [N].
DEFAULT_MAX_ABS_FORCE_N: float = 1.5 * LOAD_CELL_CAPACITY_N
#: A reading this far from the last published one waits for the next to confirm it [N] (module docstring).
DEFAULT_MAX_JUMP_N: float = 2.5
#: Framed sequence numbers wrap at this value.
SEQ_MODULUS: int = 256

_NUMBER = re.compile(rb"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?")
_NON_FINITE = re.compile(rb"[+-]?(?:nan|inf|infinity)", re.IGNORECASE)
_SEQ = re.compile(rb"\d{1,3}")
_HEX2 = re.compile(rb"[0-9A-Fa-f]{2}")


def frame_checksum(payload: bytes) -> int:
    """Framed-protocol checksum: sum of the bytes of ``b"seq,counts"`` mod 256."""
    return sum(payload) % 256


def encode_ascii(counts: int) -> bytes:
    """One ``ascii`` line for a reading [counts], CRLF-terminated like ``Serial.println``."""
    return b"%d\r\n" % counts


def encode_framed(seq: int, counts: int, *, corrupt: bool = False) -> bytes:
    """One ``framed`` line; ``corrupt`` flips the checksum (for fault injection)."""
    payload = b"%d,%d" % (seq % SEQ_MODULUS, counts)
    checksum = frame_checksum(payload) ^ (0xFF if corrupt else 0)
    return payload + b",%02X\r\n" % checksum


@dataclass(frozen=True)
class SerialSensorStats:
    """Counters since :meth:`SerialForceSensor.open` (see module docstring)."""

    good: int = 0
    garbage: int = 0
    overlong: int = 0
    out_of_range: int = 0
    checksum_errors: int = 0
    seq_gaps: int = 0
    reconnects: int = 0
    stale_fragments: int = 0  # a line cut by a silence longer than stale_after_s, dropped with what follows
    spikes: int = 0  # a lone reading max_jump_n away from both its neighbours, dropped
    last_error: str = ""


class RawSample(NamedTuple):
    """Latest good reading before calibration: arrival time [s], ``counts``, ``seq``."""

    t_measured: float
    counts: float
    seq: int


class _Link(NamedTuple):
    state: DeviceState
    reason: str
    t_open: float  # monotonic time the port was opened [s]; nan when not open


class _Reject(Exception):
    """A dropped line; ``args[0]`` names the counter."""


def _parse_number(text: bytes) -> float:
    if _NON_FINITE.fullmatch(text):
        raise _Reject("out_of_range")
    if not _NUMBER.fullmatch(text):
        raise _Reject("garbage")
    value = float(text)
    if not math.isfinite(value):  # e.g. 1e999
        raise _Reject("out_of_range")
    return value


class SerialForceSensor:
    """:class:`~devices.base.ForceSensor` for a load cell behind an Arduino.

    Parameters
    ----------
    port : str
        Device path or pyserial URL (a symlink is followed at every reconnect).
    baud : int
        Baud rate [bit/s].
    protocol : {"ascii", "framed"}
        Wire protocol (module docstring).
    calibration : Calibration or None
        Counts to newtons; ``None`` uses :meth:`Calibration.default`.
    stale_after_s : float
        A sample older than this makes the state ``stale`` [s].
    max_abs_force_n : float or None
        Larger calibrated magnitudes are dropped as out of range [N]; ``None``
        disables the check (the ``calibrate`` command reads raw counts).
    max_jump_n : float or None
        A reading this far from the last published one waits for the next to
        confirm it, else it is dropped as a spike [N]; ``None`` disables the gate.
    max_line_bytes : int
        Longest accepted line [bytes].
    backoff_initial_s, backoff_max_s : float
        Reconnect delay after a failure [s], doubled up to the maximum and
        reset by the next good sample.
    read_timeout_s : float
        Longest single blocking read in the reader thread [s].
    on_fault : callable or None
        Called from the reader thread with the new status each time the sensor
        enters ``fault`` (once per outage). Exceptions it raises are recorded
        in ``stats.last_error``, never propagated.
    """

    def __init__(
        self,
        port: str,
        *,
        baud: int = SERIAL_BAUD,
        protocol: WireProtocol = "ascii",
        calibration: Calibration | None = None,
        stale_after_s: float = 0.050,
        max_abs_force_n: float | None = DEFAULT_MAX_ABS_FORCE_N,
        max_jump_n: float | None = DEFAULT_MAX_JUMP_N,
        max_line_bytes: int = DEFAULT_MAX_LINE_BYTES,
        backoff_initial_s: float = 0.1,
        backoff_max_s: float = 2.0,
        read_timeout_s: float = 0.02,
        on_fault: Callable[[DeviceStatus], None] | None = None,
    ) -> None:
        if protocol not in PROTOCOLS:
            raise ValueError(f"protocol must be one of {PROTOCOLS}, got {protocol!r}")
        if not (isinstance(baud, int) and baud > 0):
            raise ValueError(f"baud must be a positive integer, got {baud!r}")
        for name, value in (
            ("stale_after_s", stale_after_s),
            ("backoff_initial_s", backoff_initial_s),
            ("backoff_max_s", backoff_max_s),
            ("read_timeout_s", read_timeout_s),
        ):
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive duration in s, got {value!r}")
        if backoff_max_s < backoff_initial_s:
            raise ValueError("backoff_max_s must be >= backoff_initial_s")
        if max_line_bytes < 1:
            raise ValueError(f"max_line_bytes must be >= 1, got {max_line_bytes!r}")
        if max_abs_force_n is not None and not max_abs_force_n > 0:
            raise ValueError(f"max_abs_force_n must be > 0 N or None, got {max_abs_force_n!r}")
        if max_jump_n is not None and not (math.isfinite(max_jump_n) and max_jump_n > 0):
            raise ValueError(f"max_jump_n must be a finite force > 0 N or None, got {max_jump_n!r}")
        self.port = port
        self.baud = baud
        self.protocol: WireProtocol = protocol
        self.calibration = calibration if calibration is not None else Calibration.default()
        self.stale_after_s = float(stale_after_s)
        self.max_abs_force_n = max_abs_force_n
        self.max_jump_n = max_jump_n
        self.max_line_bytes = max_line_bytes
        self.backoff_initial_s = float(backoff_initial_s)
        self.backoff_max_s = float(backoff_max_s)
        self.read_timeout_s = float(read_timeout_s)
        self.on_fault = on_fault

        # Both replaced whole by the reader thread; readers copy the reference.
        self._latest: tuple[float, float, float, int] = (math.nan, 0.0, math.nan, 0)
        self._link = _Link(DeviceState.DISCONNECTED, "not opened", math.nan)
        self._counters: dict[str, int] = {}
        self._last_error = ""
        self._stats_lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._serial: serial.SerialBase | None = None
        self._fault_reported = False
        self._last_seq: int | None = None
        self._held: tuple[float, float, float] | None = None  # a jump waiting for the next reading: (t, N, counts)

    # --- ForceSensor -----------------------------------------------------------

    @property
    def state(self) -> DeviceStatus:
        """Link state, with ``stale`` when the port is open but samples stopped."""
        link = self._link
        if link.state not in (DeviceState.OK, DeviceState.CONNECTING) or math.isnan(link.t_open):
            return DeviceStatus(link.state, link.reason)
        t_last = self._latest[0]
        t_ref = t_last if link.state is DeviceState.OK else link.t_open
        age_s = time.monotonic() - t_ref
        if age_s > self.stale_after_s:
            return DeviceStatus(
                DeviceState.STALE,
                f"no good sample from {self.port} for {age_s * 1e3:.0f} ms "
                f"(limit {self.stale_after_s * 1e3:.0f} ms)",
            )
        return DeviceStatus(link.state, link.reason)

    def open(self) -> None:
        """Start the reader thread; it opens the port and retries on its own.

        Never raises for an absent port: the state reports ``fault`` instead.
        """
        if self._thread is not None:
            return
        self._stop.clear()
        self._counters = {}
        self._last_error = ""
        self._link = _Link(DeviceState.CONNECTING, f"opening {self.port}", math.nan)
        self._thread = threading.Thread(
            target=self._run, name=f"serial-force-sensor:{self.port}", daemon=True
        )
        self._thread.start()

    def close(self) -> None:
        """Stop the reader and close the port; returns within ~``read_timeout_s``."""
        thread = self._thread
        if thread is None:
            return
        self._stop.set()
        port = self._serial
        if port is not None:
            try:
                port.cancel_read()
            except (OSError, AttributeError, serial.SerialException):
                pass  # already closing; the read timeout bounds the wait anyway
        thread.join(timeout=max(1.0, 10 * self.read_timeout_s))
        self._thread = None
        self._link = _Link(DeviceState.DISCONNECTED, "closed", math.nan)

    def latest(self) -> ForceSample:
        """Latest good sample (lock-free). Before the first: ``seq`` 0, 0 N, infinite age."""
        t_measured, force_n, _counts, seq = self._latest
        if seq == 0:
            return ForceSample(math.nan, 0.0, math.inf, 0)
        return ForceSample(t_measured, force_n, time.monotonic() - t_measured, seq)

    # --- extras ----------------------------------------------------------------

    def latest_raw(self) -> RawSample:
        """Latest good reading in counts, before calibration (for ``calibrate``)."""
        t_measured, _force_n, counts, seq = self._latest
        return RawSample(t_measured, counts, seq)

    @property
    def stats(self) -> SerialSensorStats:
        with self._stats_lock:
            return SerialSensorStats(**self._counters, last_error=self._last_error)

    def __enter__(self) -> SerialForceSensor:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- reader thread ---------------------------------------------------------

    def _count(self, name: str) -> None:
        with self._stats_lock:
            self._counters[name] = self._counters.get(name, 0) + 1

    def _fault(self, reason: str) -> None:
        status = DeviceStatus(DeviceState.FAULT, reason)
        self._link = _Link(DeviceState.FAULT, reason, math.nan)
        with self._stats_lock:
            self._last_error = reason
        if self._fault_reported or self.on_fault is None:
            return
        self._fault_reported = True
        try:
            self.on_fault(status)
        except Exception as exc:  # a hook bug must not kill the reader
            with self._stats_lock:
                self._last_error = f"on_fault hook raised {exc!r}"

    def _run(self) -> None:
        backoff_s = self.backoff_initial_s
        opened_before = False
        while not self._stop.is_set():
            self._link = _Link(DeviceState.CONNECTING, f"opening {self.port}", math.nan)
            try:
                port = serial.serial_for_url(
                    self.port, baudrate=self.baud, timeout=self.read_timeout_s
                )
            except (serial.SerialException, OSError, ValueError) as exc:
                self._fault(f"cannot open {self.port}: {exc}")
            else:
                if opened_before:
                    self._count("reconnects")
                opened_before = True
                self._serial = port
                self._last_seq = None
                self._held = None
                self._link = _Link(
                    DeviceState.CONNECTING, f"waiting for data on {self.port}", time.monotonic()
                )
                try:
                    if self._read_until_error(port):
                        backoff_s = self.backoff_initial_s
                except (serial.SerialException, OSError) as exc:
                    self._fault(f"lost {self.port}: {exc}")
                except Exception as exc:  # never let the thread die silently
                    self._fault(f"reader error on {self.port}: {exc!r}")
                finally:
                    self._serial = None
                    try:
                        port.close()
                    except (serial.SerialException, OSError):
                        pass  # the device is already gone
            if self._stop.wait(backoff_s):
                break
            backoff_s = min(2.0 * backoff_s, self.backoff_max_s)

    def _read_until_error(self, port: serial.SerialBase) -> bool:
        """Read and parse until stopped (returns) or the port fails (raises).

        Returns whether any good sample arrived (resets the backoff).
        """
        buffer = bytearray()
        discarding = False  # inside an overlong line, until the next terminator
        good_before = self._counters.get("good", 0)
        t_last = time.monotonic()
        while not self._stop.is_set():
            chunk = port.read(max(1, min(port.in_waiting, 4096)))
            if not chunk:
                continue
            t_now = time.monotonic()
            if buffer and t_now - t_last > self.stale_after_s:
                # A line's start, then silence: its end may follow, or a new line ("6" + "668" was read as 6668
                # counts, 20 N, fresh). Neither can be told apart, so both are dropped, up to the next terminator.
                self._count("stale_fragments")
                buffer.clear()
                discarding = True
            t_last = t_now
            buffer += chunk
            while True:
                cut = min((i for i in (buffer.find(b"\n"), buffer.find(b"\r")) if i >= 0), default=-1)
                if cut < 0:
                    break
                line = bytes(buffer[:cut])
                del buffer[: cut + 1]
                if discarding:
                    discarding = False
                elif len(line) > self.max_line_bytes:
                    self._count("overlong")
                elif line:  # empty = the LF of a CRLF pair
                    self._handle_line(line, t_now)
            if len(buffer) > self.max_line_bytes:
                if not discarding:
                    self._count("overlong")
                discarding = True
                buffer.clear()
        return self._counters.get("good", 0) > good_before

    def _handle_line(self, line: bytes, t_now: float) -> None:
        try:
            counts, seq = self._decode(line)
            force_n = self.calibration.force_n(counts)
            if self.max_abs_force_n is not None and not abs(force_n) <= self.max_abs_force_n:
                raise _Reject("out_of_range")
        except _Reject as rejected:
            self._count(rejected.args[0])
            return
        if seq is not None:
            if self._last_seq is not None and seq != (self._last_seq + 1) % SEQ_MODULUS:
                self._count("seq_gaps")
            self._last_seq = seq
        if not self._passes_jump_gate(t_now, force_n, counts):
            return
        self._latest = (t_now, force_n, counts, self._latest[3] + 1)
        self._count("good")
        if self._link.state is not DeviceState.OK:
            self._link = _Link(DeviceState.OK, "", self._link.t_open)
            self._fault_reported = False

    def _passes_jump_gate(self, t_now: float, force_n: float, counts: float) -> bool:
        """Whether this reading is published now (module docstring); a held jump is confirmed or dropped here."""
        held, self._held = self._held, None
        if self.max_jump_n is None or self._latest[3] == 0:
            return True
        if held is not None and abs(force_n - held[1]) <= self.max_jump_n:
            return True  # the force moved: this reading, which confirms it, goes out
        if held is not None and abs(force_n - self._latest[1]) <= self.max_jump_n:
            self._count("spikes")  # back where it was: the held reading was a spike
            return True
        if abs(force_n - self._latest[1]) > self.max_jump_n:
            self._held = (t_now, force_n, counts)
            return False
        return True

    def _decode(self, line: bytes) -> tuple[float, int | None]:
        text = line.strip(b" \t")
        if self.protocol == "ascii":
            return _parse_number(text), None
        parts = text.split(b",")
        if len(parts) != 3 or not _SEQ.fullmatch(parts[0]) or not _HEX2.fullmatch(parts[2]):
            raise _Reject("garbage")
        payload = parts[0] + b"," + parts[1]
        if frame_checksum(payload) != int(parts[2], 16):
            raise _Reject("checksum_errors")
        seq = int(parts[0])
        if seq >= SEQ_MODULUS:
            raise _Reject("garbage")
        return _parse_number(parts[1]), seq

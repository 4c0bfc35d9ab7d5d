"""``FakeArduino``: a load-cell Arduino emulated on a pseudo-terminal.

It writes the wire protocol of :mod:`devices.serial_sensor` into the master
side of an ``os.openpty()`` pair at the real serial pace (8N1: 10 bits per
byte, so ~960 bytes/s at 9600 baud; each write is followed by a wait of
``len(bytes) * 10 / baud`` seconds), from a force function of time through a
known :class:`~devices.calibration.Calibration` (``counts = offset + force /
scale``, rounded). Open :attr:`FakeArduino.path` with pyserial.

Faults: :meth:`inject_garbage`, :meth:`inject_raw` (any bytes, e.g. an overlong
line, ``nan`` or an out-of-range value), :meth:`pause`, :meth:`corrupt_next_checksum`
and :meth:`skip_seq` (framed), :meth:`disconnect` / :meth:`reconnect`. A new pty
gets a new ``/dev/pts/N``; pass ``link_path`` and the emulator keeps a symlink
there pointing at the current pty, so a reader given the link finds the new
one after a reconnect.

Run ``python -m sinusim.devices.emulator --force 3.0`` to serve a constant force; it
prints the path for ``sinusim serve --force-sensor serial:PATH``.
"""

from __future__ import annotations

import argparse
import collections
import os
import random
import signal
import sys
import threading
import time
import tty
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from sinusim.controller.paper import SERIAL_BAUD
from sinusim.devices.calibration import Calibration
from sinusim.devices.serial_sensor import PROTOCOLS, SEQ_MODULUS, WireProtocol, encode_ascii, encode_framed

#: Bits on the wire per byte with 8N1 framing (start + 8 data + stop).
BITS_PER_BYTE_8N1: int = 10
#: Lateness made up after a late wake-up [s]; beyond it the backlog is dropped
#: (as if the Arduino had been slow), so no burst ever exceeds this much data.
MAX_CATCH_UP_S: float = 0.05

ForceFunction = Callable[[float], float]


@dataclass(frozen=True)
class EmulatorStats:
    """What the emulator wrote: sample ``lines``, total ``bytes_written`` and
    ``bytes_dropped`` (pty buffer full because nobody read, like a UART overrun)."""

    lines: int
    bytes_written: int
    bytes_dropped: int


def _constant(force_n: float) -> ForceFunction:
    return lambda _t: force_n


class FakeArduino:
    """Emulated load-cell Arduino on a pty.

    Parameters
    ----------
    force : callable or float
        Force [N] as a function of time since :meth:`start` [s], or a constant.
    calibration : Calibration or None
        Used to turn force into counts; ``None`` is :meth:`Calibration.default`.
    protocol : {"ascii", "framed"}
        Wire protocol.
    baud : int
        Emulated baud rate [bit/s]; sets the pace.
    link_path : Path or None
        If given, a symlink kept pointing at the current pty slave.
    """

    def __init__(
        self,
        force: ForceFunction | float = 0.0,
        *,
        calibration: Calibration | None = None,
        protocol: WireProtocol = "ascii",
        baud: int = SERIAL_BAUD,
        link_path: Path | None = None,
    ) -> None:
        if protocol not in PROTOCOLS:
            raise ValueError(f"protocol must be one of {PROTOCOLS}, got {protocol!r}")
        if baud <= 0:
            raise ValueError(f"baud must be > 0, got {baud!r}")
        self.calibration = calibration if calibration is not None else Calibration.default()
        self.protocol: WireProtocol = protocol
        self.baud = baud
        self.link_path = Path(link_path) if link_path is not None else None
        self._force: ForceFunction = force if callable(force) else _constant(float(force))
        self._lock = threading.Lock()  # guards the fds against disconnect mid-write
        self._master_fd: int | None = None
        self._slave_fd: int | None = None
        self._slave_path = ""
        self._injected: collections.deque[bytes] = collections.deque()
        self._paused_until = 0.0
        self._corrupt_next = False
        self._seq = 0
        self._lines = 0
        self._bytes_written = 0
        self._bytes_dropped = 0
        self._t0 = 0.0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # --- life cycle ------------------------------------------------------------

    @property
    def path(self) -> str:
        """Port to give pyserial: the symlink if any, else the slave path."""
        return str(self.link_path) if self.link_path is not None else self._slave_path

    @property
    def slave_path(self) -> str:
        """The current ``/dev/pts/N`` (empty while disconnected)."""
        return self._slave_path

    @property
    def connected(self) -> bool:
        return self._master_fd is not None

    def start(self) -> FakeArduino:
        """Create the pty and start writing; returns ``self``."""
        if self._thread is not None:
            return self
        self._open_pty()
        self._t0 = time.monotonic()
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="fake-arduino", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop writing and close the pty (and remove the symlink)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        self._close_pty()
        if self.link_path is not None and self.link_path.is_symlink():
            self.link_path.unlink()

    def __enter__(self) -> FakeArduino:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # --- signal and faults -----------------------------------------------------

    def set_force(self, force: ForceFunction | float) -> None:
        """Replace the force [N] (function of time since start, or constant)."""
        self._force = force if callable(force) else _constant(float(force))

    def counts_for(self, force_n: float) -> int:
        """The reading [counts] sent for ``force_n`` [N]."""
        return round(self.calibration.counts(force_n))

    def line_for(self, force_n: float, *, seq: int = 0) -> bytes:
        """The exact line sent for ``force_n`` [N] (with ``seq`` if framed)."""
        counts = self.counts_for(force_n)
        return encode_ascii(counts) if self.protocol == "ascii" else encode_framed(seq, counts)

    def inject_raw(self, data: bytes) -> None:
        """Send ``data`` verbatim between two sample lines, at the serial pace."""
        self._injected.append(bytes(data))

    def inject_garbage(self, nbytes: int, *, seed: int = 0) -> None:
        """Send ``nbytes`` random non-ASCII bytes without a terminator.

        They run into the next sample line, which the reader then drops as
        ``garbage`` (or ``overlong`` if the total passes the line cap).
        """
        rng = random.Random(seed)
        self.inject_raw(bytes(rng.randrange(0x80, 0x100) for _ in range(nbytes)))

    def pause(self, seconds: float) -> None:
        """Send nothing for ``seconds`` [s] (returns at once)."""
        self._paused_until = time.monotonic() + seconds

    def corrupt_next_checksum(self) -> None:
        """Framed: send the next frame with a wrong checksum."""
        self._corrupt_next = True

    def skip_seq(self, count: int = 1) -> None:
        """Framed: jump the sequence number by ``count`` (as if frames were lost)."""
        self._seq = (self._seq + count) % SEQ_MODULUS

    def disconnect(self) -> None:
        """Close the pty (the reader sees an I/O error); writing stops."""
        self._close_pty()

    def reconnect(self) -> None:
        """Create a new pty (new ``/dev/pts/N``; the symlink follows) and resume."""
        if not self.connected:
            self._open_pty()

    @property
    def stats(self) -> EmulatorStats:
        return EmulatorStats(self._lines, self._bytes_written, self._bytes_dropped)

    # --- internals -------------------------------------------------------------

    def _open_pty(self) -> None:
        master_fd, slave_fd = os.openpty()
        tty.setraw(slave_fd)  # no echo, no CR->LF translation before pyserial opens it
        os.set_blocking(master_fd, False)
        slave_path = os.ttyname(slave_fd)
        if self.link_path is not None:
            tmp = self.link_path.with_name(self.link_path.name + ".tmp")
            tmp.unlink(missing_ok=True)
            tmp.symlink_to(slave_path)
            tmp.replace(self.link_path)  # atomic repoint
        with self._lock:
            self._master_fd, self._slave_fd, self._slave_path = master_fd, slave_fd, slave_path

    def _close_pty(self) -> None:
        with self._lock:
            fds = (self._master_fd, self._slave_fd)
            self._master_fd = self._slave_fd = None
            self._slave_path = ""
        for fd in fds:
            if fd is not None:
                os.close(fd)

    def _next_chunk(self) -> tuple[bytes, bool]:
        """Next bytes to send and whether they are a sample line."""
        if self._injected:
            return self._injected.popleft(), False
        counts = self.counts_for(self._force(time.monotonic() - self._t0))
        if self.protocol == "ascii":
            return encode_ascii(counts), True
        line = encode_framed(self._seq, counts, corrupt=self._corrupt_next)
        self._corrupt_next = False
        self._seq = (self._seq + 1) % SEQ_MODULUS
        return line, True

    def _write(self, data: bytes) -> None:
        with self._lock:
            if self._master_fd is None:
                return
            try:
                sent = os.write(self._master_fd, data)
            except BlockingIOError:
                sent = 0
        self._bytes_written += sent
        self._bytes_dropped += len(data) - sent

    def _run(self) -> None:
        byte_time_s = BITS_PER_BYTE_8N1 / self.baud
        t_next = time.monotonic()  # when the wire is free for the next byte [s]
        while not self._stop.is_set():
            now = time.monotonic()
            if not self.connected or now < self._paused_until:
                self._stop.wait(0.002)
                t_next = time.monotonic()
                continue
            # Send everything due by now in one write: a late wake-up (GIL, busy
            # CPU) then costs latency, not throughput.
            t_next = max(t_next, now - MAX_CATCH_UP_S)
            batch = bytearray()
            lines = 0
            while t_next <= now:
                data, is_sample = self._next_chunk()
                batch += data
                lines += is_sample
                t_next += len(data) * byte_time_s
            self._write(bytes(batch))
            self._lines += lines
            delay_s = t_next - time.monotonic()
            if delay_s > 0:
                self._stop.wait(delay_s)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m sinusim.devices.emulator",
        description="Emulate the load-cell Arduino on a pseudo-terminal.",
    )
    parser.add_argument("--force", type=float, default=0.0, help="constant force [N]")
    parser.add_argument("--protocol", choices=PROTOCOLS, default="ascii")
    parser.add_argument("--baud", type=int, default=SERIAL_BAUD)
    parser.add_argument("--link", type=Path, default=None, help="also keep a symlink here")
    args = parser.parse_args(argv)
    emulator = FakeArduino(
        args.force, protocol=args.protocol, baud=args.baud, link_path=args.link
    ).start()
    framed = ",framed" if args.protocol == "framed" else ""
    print(emulator.path, flush=True)
    print(
        f"serving {args.force} N ({args.protocol}, {args.baud} baud); try "
        f"`sinusim serve --force-sensor serial:{emulator.path}@{args.baud}{framed}`; Ctrl-C stops",
        file=sys.stderr,
        flush=True,
    )
    # SIGTERM exits through ``finally`` too, so the symlink is removed.
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
    try:
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        return 0
    finally:
        emulator.stop()


if __name__ == "__main__":
    sys.exit(main())

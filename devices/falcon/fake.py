"""A protocol-level fake Falcon: an ``FtdiTransport`` that behaves like the chip + firmware.

It understands the FTDI vendor requests ``FtdiLink`` sends, emulates the DSP
boot loader (probe/answer handshake, ``'A'`` echo, byte echo during upload)
and, once firmware "runs", answers each 16-byte command packet with a status
packet computed from a small physics model:

* per-axis mass-damper ``m a = F_motor + F_hand - b v`` in Cartesian space,
  one step of ``packet_dt_s`` per command packet (deterministic, not wall
  time), position kept inside the kinematic workspace box;
* ``F_motor = J^-T tau``, ``tau`` from the commanded motor units through the
  same kinematics as the driver;
* encoders = rounded IK of the position;
* homed flags once, with homing mode on, the grip has been out to
  ``centre - homing_travel_m`` and in to ``centre + homing_travel_m`` along z
  (or at once with ``homed=True``).

``disconnect()`` makes every later call raise ``usb.core.USBError`` with
errno 19 (ENODEV), as pyusb does after an unplug.
"""

from __future__ import annotations

import errno
import threading

import numpy as np
import usb.core
from numpy.typing import ArrayLike, NDArray

from sinusim.devices.falcon import kinematics as kin
from sinusim.devices.falcon import transport as ft
from sinusim.devices.falcon.errors import FalconProtocolError
from sinusim.devices.falcon.protocol import PACKET_SIZE, START_BYTE, decode_command, encode_status

_MODEM_STATUS = bytes([0x31, 0x60])  # typical FT232 modem/line status bytes


class FakeFalcon:
    """Fake Falcon behind the ``FtdiTransport`` interface.

    Parameters
    ----------
    firmware_loaded : bool
        Start with firmware running (as after an earlier session).
    homed : bool
        Report homed at once instead of after the homing motion.
    expected_image : bytes, optional
        If given, firmware "runs" after an upload only if this exact image
        was received.
    handshake_failures : int
        Number of boot-loader probes to leave unanswered.
    corrupt_uploads : int
        Number of upload attempts whose echo gets one byte flipped.
    mass_kg, damping_n_s_m : float
        Per-axis effective mass [kg] and viscous damping [N s/m].
    packet_dt_s : float
        Physics time advanced per command packet [s].
    homing_travel_m : float
        How far out and in from the centre z the grip must go to home [m].
    start_position_m : array_like, optional
        Initial grip position [m] in the device frame; the centre by default.
    serial : str
        Serial number to report.
    """

    def __init__(
        self,
        *,
        firmware_loaded: bool = False,
        homed: bool = False,
        expected_image: bytes | None = None,
        handshake_failures: int = 0,
        corrupt_uploads: int = 0,
        mass_kg: float = 0.15,
        damping_n_s_m: float = 2.0,
        packet_dt_s: float = 1e-3,
        homing_travel_m: float = 0.035,
        start_position_m: ArrayLike | None = None,
        serial: str = "FAKE0001",
    ) -> None:
        self._lock = threading.Lock()
        self._serial = serial
        self.firmware_running = firmware_loaded
        self.homed = homed
        self.expected_image = expected_image
        self.handshake_failures = handshake_failures
        self.corrupt_uploads = corrupt_uploads
        self.mass_kg = mass_kg
        self.damping_n_s_m = damping_n_s_m
        self.packet_dt_s = packet_dt_s
        self.homing_travel_m = homing_travel_m
        self.position_m: NDArray[np.float64] = np.array(
            kin.WORKSPACE_CENTRE_M if start_position_m is None else start_position_m, dtype=float
        )
        self.velocity_m_s = np.zeros(3)
        self.hand_force_n = np.zeros(3)
        self.last_motor_units: tuple[int, int, int] = (0, 0, 0)
        self.last_motor_force_n = np.zeros(3)
        self.last_leds = 0
        self.packets_answered = 0
        self.upload_attempts = 0
        self.uploaded_image = b""
        self.closed = False
        self._disconnected = False
        self._z_seen = [float(self.position_m[2])] * 2
        self._out = bytearray()
        self._in = bytearray()
        self._baud = ft.BAUD_DIVISOR_NORMAL
        self._dtr_high = False
        self._loader = "off"  # off -> probing -> started -> (upload bytes)
        self._corrupt_this_upload = False

    # --- test controls --------------------------------------------------------
    def disconnect(self) -> None:
        """Simulate pulling the USB cable."""
        with self._lock:
            self._disconnected = True

    def set_hand_force(self, force_n: ArrayLike) -> None:
        """External (operator) force on the grip [N], device frame."""
        with self._lock:
            self.hand_force_n = np.asarray(force_n, dtype=float).copy()

    def move_grip(self, position_m: ArrayLike) -> None:
        """Put the grip at ``position_m`` [m] (device frame) at rest."""
        with self._lock:
            self.position_m = self._clamp(np.asarray(position_m, dtype=float).copy())
            self.velocity_m_s = np.zeros(3)
            self._track_homing_travel()

    def do_homing_motion(self) -> None:
        """Move the grip all the way out, then all the way in, then back to the centre."""
        centre = kin.WORKSPACE_CENTRE_M
        for dz in (-self.homing_travel_m, self.homing_travel_m, 0.0):
            self.move_grip(centre + np.array([0.0, 0.0, dz]))

    # --- FtdiTransport ----------------------------------------------------------
    @property
    def serial(self) -> str:
        return self._serial

    def _check(self) -> None:
        if self._disconnected:
            raise usb.core.USBError("No such device (it may have been disconnected)", errno=errno.ENODEV)
        if self.closed:
            raise usb.core.USBError("fake Falcon transport is closed", errno=errno.EBADF)

    def control_out(self, request: int, value: int, *, index: int = 0, timeout_ms: int = 1000) -> None:
        with self._lock:
            self._check()
            if request == ft.SIO_RESET and value in (ft.SIO_RESET_PURGE_RX, ft.SIO_RESET_PURGE_TX, ft.SIO_RESET_SIO):
                self._out.clear()
                self._in.clear()
            elif request == ft.SIO_SET_BAUD_RATE:
                self._baud = value
                if value == ft.BAUD_DIVISOR_NORMAL and self._loader == "started" and self.uploaded_image:
                    self._boot_uploaded_image()
            elif request == ft.SIO_MODEM_CTRL:
                if value == ft.SIO_SET_DTR_HIGH:
                    if not self._dtr_high and self._baud == ft.BAUD_DIVISOR_9600:
                        # DTR low->high at 9600 baud resets the DSP into its loader.
                        self.firmware_running = False
                        self._loader = "probing"
                    self._dtr_high = True
                elif value == ft.SIO_SET_DTR_LOW:
                    self._dtr_high = False

    def bulk_write(self, data: bytes, *, timeout_ms: int = 1000) -> int:
        with self._lock:
            self._check()
            if self.firmware_running:
                self._in += data
                self._answer_packets()
            elif self._loader == "probing":
                if bytes(data) == ft.LOADER_PROBE:
                    if self.handshake_failures > 0:
                        self.handshake_failures -= 1
                    else:
                        self._out += ft.LOADER_REPLIES[1]
                elif bytes(data) == ft.LOADER_START and self._baud == ft.BAUD_DIVISOR_LOADER and not self._dtr_high:
                    self._out += ft.LOADER_START
                    self._loader = "started"
                    self.uploaded_image = b""
                    self.upload_attempts += 1
                    self._corrupt_this_upload = self.corrupt_uploads > 0
                    self.corrupt_uploads = max(0, self.corrupt_uploads - 1)
            elif self._loader == "started":
                echo = bytearray(data)
                if self._corrupt_this_upload and len(self.uploaded_image) == 0:
                    echo[0] ^= 0xFF
                self.uploaded_image += bytes(data)
                self._out += echo
            return len(data)

    def bulk_read(self, size: int, *, timeout_ms: int = 1000) -> bytes:
        with self._lock:
            self._check()
            out = bytearray()
            while size > len(out) + 2:
                take = min(size - len(out) - 2, ft.USB_PACKET_SIZE - 2)
                out += _MODEM_STATUS + self._out[:take]
                del self._out[:take]
                if not self._out:
                    break
            return bytes(out)

    def close(self) -> None:
        with self._lock:
            self.closed = True

    # --- internals --------------------------------------------------------------
    def _boot_uploaded_image(self) -> None:
        ok = self.expected_image is None or self.uploaded_image == self.expected_image
        self.firmware_running = ok
        self._loader = "off"

    def _answer_packets(self) -> None:
        while True:
            start = self._in.find(START_BYTE)
            if start < 0:
                self._in.clear()
                return
            del self._in[:start]
            if len(self._in) < PACKET_SIZE:
                return
            packet = bytes(self._in[:PACKET_SIZE])
            del self._in[:PACKET_SIZE]
            try:
                motors, leds, homing_mode = decode_command(packet)
            except FalconProtocolError:
                continue  # the firmware ignores garbage
            self._step(motors)
            self.last_leds = leds
            ticks = np.rint(kin.angles_to_ticks(kin.inverse_kinematics(self.position_m))).astype(int)
            flags = 0
            if homing_mode:
                self._track_homing_travel()
                flags = 0x7 if self.homed else 0
            self._out += encode_status(tuple(int(t) for t in ticks), homing_flags=flags)
            self.packets_answered += 1

    def _step(self, motors: tuple[int, int, int]) -> None:
        self.last_motor_units = motors
        torque = kin.motor_units_to_torque(motors)
        self.last_motor_force_n = kin.torque_to_force(self.position_m, torque)
        total = self.last_motor_force_n + self.hand_force_n - self.damping_n_s_m * self.velocity_m_s
        self.velocity_m_s = self.velocity_m_s + total / self.mass_kg * self.packet_dt_s
        new = self.position_m + self.velocity_m_s * self.packet_dt_s
        clamped = self._clamp(new)
        if np.isnan(kin.inverse_kinematics(clamped)).any():
            # A box corner the legs cannot reach: the linkage stops the grip.
            self.velocity_m_s = np.zeros(3)
            return
        self.velocity_m_s = np.where(clamped != new, 0.0, self.velocity_m_s)  # hit the mechanical stop
        self.position_m = clamped

    @staticmethod
    def _clamp(p: NDArray[np.float64]) -> NDArray[np.float64]:
        lo = kin.WORKSPACE_CENTRE_M - kin.WORKSPACE_HALF_RANGE_M
        hi = kin.WORKSPACE_CENTRE_M + kin.WORKSPACE_HALF_RANGE_M
        return np.clip(p, lo, hi)

    def _track_homing_travel(self) -> None:
        z = float(self.position_m[2])
        self._z_seen = [min(self._z_seen[0], z), max(self._z_seen[1], z)]
        centre_z = float(kin.WORKSPACE_CENTRE_M[2])
        if self._z_seen[0] <= centre_z - self.homing_travel_m + 1e-9 and self._z_seen[1] >= centre_z + self.homing_travel_m - 1e-9:
            self.homed = True

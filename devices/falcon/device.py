"""``FalconDevice``: the Novint Falcon as a SinuSim ``HapticDevice``.

Life cycle: ``open()`` claims the USB device, uploads firmware if none runs,
starts a 1 kHz I/O thread in homing mode and (by default) waits until the
firmware reports all three encoders homed. Until then forces are refused.
After homing the ``ForceLimiter`` is engaged, so output ramps in over
``ramp_s`` and never exceeds ``force_limit_n``.

Command watchdog: the I/O thread keeps sending the last requested force, so
a control loop that hangs or dies would leave it on the hand. When no new
command has arrived for ``command_timeout_s``, the I/O thread fades the
commanded force to zero over ``COMMAND_FADE_S`` and the state becomes
``stale`` (the runtime treats that as a reason to hold zero force and ramps
back in once the device is ``ok`` again); the next command makes it ``ok``.
The off-axis hold spring of 1-axis mode stays on: it is computed here.

Axis convention (see docs/FALCON.md): positions are in metres in libnifalcon's
device frame shifted to the workspace centre (x to the user's right, y up,
z away from the user). The paper's single axis is ``axis`` ("x" by default,
left-right); in 1-axis mode the two other axes are held at the centre by a
virtual spring-damper.
"""

from __future__ import annotations

import errno
import logging
import math
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np
import usb.core
from numpy.typing import ArrayLike, NDArray

from sinusim.devices.base import DeviceReading, DeviceState, DeviceStatus, ForceLimiter
from sinusim.devices.falcon import kinematics as kin
from sinusim.devices.falcon.errors import FalconError, FalconHomingError, FalconNotHomedError
from sinusim.devices.falcon.firmware import ensure_firmware
from sinusim.devices.falcon.protocol import LED_BLUE, LED_GREEN, LED_RED, FalconStatus, PacketAssembler, encode_command
from sinusim.devices.falcon.transport import FtdiLink, FtdiTransport, open_usb_transport

log = logging.getLogger(__name__)

HOMING_MESSAGE = (
    "move the grip through its full range: pull it all the way out towards you, then push it straight "
    "all the way in (libnifalcon's homing motion) until the LED turns green"
)
_AXES = {"x": 0, "y": 1, "z": 2}
_MAX_CONSECUTIVE_ERRORS = 100
_SILENCE_FAULT_S = 0.5
#: Sleep after a cycle that overran its period. A cycle is ~1-2 ms of Python (FK, Jacobian) on a
#: slow host; without any sleep the thread re-took the GIL between numpy calls before a waiting
#: thread could (the control loop, the server) and starved them: a 5 ms sleep took 35-325 ms.
_OVERRUN_YIELD_S = 0.0002
#: Fade-out of the commanded force once the command watchdog fires [s].
COMMAND_FADE_S = 0.05


@dataclass(frozen=True)
class FalconStats:
    """I/O loop counters (a snapshot).

    Attributes
    ----------
    loops : int
        Status packets received (completed I/O cycles).
    missed : int
        Cycles whose status packet did not arrive in time.
    errors : int
        USB or kinematics errors seen.
    malformed : int
        Malformed status packets dropped.
    loop_rate_hz : float
        ``loops`` per second since the thread started [Hz].
    uptime_s : float
        Time since the I/O thread started [s].
    last_error : str
        Text of the last error ("" if none).
    """

    loops: int
    missed: int
    errors: int
    malformed: int
    loop_rate_hz: float
    uptime_s: float
    last_error: str


@dataclass(frozen=True)
class FalconReading3D:
    """A 3-axis sample: time [s], position [m] and velocity [m/s] from the workspace centre, buttons."""

    t: float
    position_m: NDArray[np.float64]
    velocity_m_s: NDArray[np.float64]
    buttons: int


class FalconDevice:
    """Novint Falcon over USB, implementing ``sinusim.devices.base.HapticDevice``.

    Parameters
    ----------
    index : int
        Which Falcon on the bus (0 = first, libnifalcon order).
    axes : {1, 3}
        1: the paper's single axis, the others held by a spring-damper;
        3: all three axes free (``command_force_3d``).
    axis : {"x", "y", "z"}
        Device axis that carries the 1-axis position and force.
    firmware_path : str or PathLike, optional
        Firmware file; ``$SINUSIM_FALCON_FIRMWARE`` if None. Only read if the
        Falcon has no firmware running.
    force_limit_n : float
        Largest force magnitude ever output [N].
    ramp_s : float
        Force ramp-in after homing [s].
    homing_timeout_s : float
        Time allowed for the homing motion before a fault [s].
    wait_for_homing : bool
        ``open()`` blocks until homed (or raises ``FalconHomingError``).
    loop_hz : float
        I/O loop rate [Hz].
    hold_stiffness_n_m, hold_damping_n_s_m : float
        Spring [N/m] and damper [N s/m] holding the off axes in 1-axis mode.
    velocity_cutoff_hz : float
        Cut-off of the first-order low-pass on the differentiated position [Hz].
    command_timeout_s : float
        Age of the last force command after which it is faded out (see the
        module docstring) [s]; 0.1 s is 20 periods of the 200 Hz loop.
    firmware_retries : int
        Upload attempts before giving up.
    transport_opener : callable
        ``index -> FtdiTransport``; pyusb by default, a ``FakeFalcon`` in tests.
    """

    def __init__(
        self,
        index: int = 0,
        *,
        axes: Literal[1, 3] = 1,
        axis: Literal["x", "y", "z"] = "x",
        firmware_path: str | os.PathLike[str] | None = None,
        force_limit_n: float = 8.0,
        ramp_s: float = 0.5,
        homing_timeout_s: float = 60.0,
        wait_for_homing: bool = True,
        loop_hz: float = 1000.0,
        hold_stiffness_n_m: float = 800.0,
        hold_damping_n_s_m: float = 4.0,
        velocity_cutoff_hz: float = 40.0,
        command_timeout_s: float = 0.1,
        firmware_retries: int = 10,
        transport_opener: Callable[[int], FtdiTransport] = open_usb_transport,
    ) -> None:
        if axes not in (1, 3):
            raise ValueError(f"axes must be 1 or 3, got {axes!r}")
        if axis not in _AXES:
            raise ValueError(f"axis must be 'x', 'y' or 'z', got {axis!r}")
        for name, value in (("loop_hz", loop_hz), ("homing_timeout_s", homing_timeout_s), ("velocity_cutoff_hz", velocity_cutoff_hz),
                            ("command_timeout_s", command_timeout_s)):
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive finite number, got {value!r}")
        self.index = index
        self.axes = axes
        self.axis = axis
        self._axis_i = _AXES[axis]
        self._firmware_path = firmware_path
        self._limiter = ForceLimiter(force_limit_n, ramp_s=ramp_s)
        self._homing_timeout_s = homing_timeout_s
        self._wait_for_homing = wait_for_homing
        self._period_s = 1.0 / loop_hz
        self._k_hold = hold_stiffness_n_m
        self._b_hold = hold_damping_n_s_m
        self._vel_cutoff_hz = velocity_cutoff_hz
        self._command_timeout_s = float(command_timeout_s)
        self._firmware_retries = firmware_retries
        self._opener = transport_opener

        self._lock = threading.Lock()
        self._status = DeviceStatus(DeviceState.DISCONNECTED)
        self._link: FtdiLink | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._settled = threading.Event()  # homed or faulted
        self._reset_run_state()

    def _reset_run_state(self) -> None:
        self._homed = False
        self._limiter.disengage()
        self._requested_n = np.zeros(3)
        self._t_command: float | None = None  # armed by the first command: nothing is held before it
        self._command_stale = False
        self._output_n = np.zeros(3)
        self._pos_m = kin.WORKSPACE_CENTRE_M.copy()
        self._vel_m_s = np.zeros(3)
        self._t_sample = time.monotonic()
        self._buttons = 0
        self._loops = self._missed = self._errors = 0
        self._last_error = ""
        self._fault_kind: type[FalconError] = FalconHomingError
        self._t_start = time.monotonic()
        self._assembler = PacketAssembler()

    # --- HapticDevice -------------------------------------------------------------
    @property
    def state(self) -> DeviceStatus:
        with self._lock:
            return self._status

    def open(self) -> None:
        """Connect, load firmware if needed, start the I/O thread and home.

        Raises
        ------
        FalconError
            Not found, no permission, firmware missing/upload failed, or (with
            ``wait_for_homing``) homing timed out. The state is ``fault`` with
            the same reason.
        """
        if self._thread is not None and self._thread.is_alive():
            return
        self._reset_run_state()
        self._stop.clear()
        self._settled.clear()
        self._set_status(DeviceState.CONNECTING, "opening USB")
        try:
            self._link = FtdiLink(self._opener(self.index))
            self._link.open_setup()
            if ensure_firmware(self._link, firmware_path=self._firmware_path, retries=self._firmware_retries):
                log.info("Falcon %d: firmware uploaded", self.index)
        except (FalconError, usb.core.USBError) as exc:
            self._set_status(DeviceState.FAULT, str(exc))
            self._close_link()
            raise
        self._set_status(DeviceState.CONNECTING, f"homing: {HOMING_MESSAGE}")
        log.warning("Falcon %d: %s", self.index, HOMING_MESSAGE)
        self._t_start = time.monotonic()
        self._thread = threading.Thread(target=self._run, name=f"falcon-io-{self.index}", daemon=True)
        self._thread.start()
        if self._wait_for_homing:
            self._settled.wait(self._homing_timeout_s + 2.0)
            status, kind = self.state, self._fault_kind
            if status.state is not DeviceState.OK:
                self.close()
                self._set_status(DeviceState.FAULT, status.reason)
                raise kind(status.reason)

    def close(self) -> None:
        """Zero the motors, stop and join the I/O thread, release USB."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        self._close_link()
        with self._lock:
            self._limiter.disengage()
            if self._status.state is not DeviceState.FAULT:
                self._status = DeviceStatus(DeviceState.DISCONNECTED, "closed")

    def read(self) -> DeviceReading:
        """Latest sample along ``axis``: time [s], position [m] from the centre, velocity [m/s]."""
        with self._lock:
            i = self._axis_i
            return DeviceReading(self._t_sample, float(self._pos_m[i] - kin.WORKSPACE_CENTRE_M[i]), float(self._vel_m_s[i]))

    def command_force(self, newtons: float) -> None:
        """Request ``newtons`` [N] along ``axis`` (clamped and ramped in the I/O loop).

        Raises
        ------
        FalconNotHomedError
            Before homing has finished. After a fault the request is ignored
            (the motors are off).
        """
        force = np.zeros(3)
        force[self._axis_i] = newtons if math.isfinite(newtons) else 0.0
        self._request(force)

    # --- 3-axis extras ------------------------------------------------------------
    def read_3d(self) -> FalconReading3D:
        """Latest 3-axis sample (positions from the workspace centre)."""
        with self._lock:
            return FalconReading3D(self._t_sample, self._pos_m - kin.WORKSPACE_CENTRE_M, self._vel_m_s.copy(), self._buttons)

    def command_force_3d(self, force_n: ArrayLike) -> None:
        """Request a Cartesian force [N] (device frame); needs ``axes=3``.

        Raises
        ------
        FalconError
            In 1-axis mode.
        FalconNotHomedError
            Before homing has finished.
        """
        if self.axes != 3:
            raise FalconError("command_force_3d needs a FalconDevice made with axes=3 (this one has axes=1)")
        force = np.asarray(force_n, dtype=float)
        if force.shape != (3,):
            raise ValueError(f"force_n must have 3 components, got shape {force.shape}")
        # A vector with a non-finite component has no direction: none of it is applied (as ForceLimiter does).
        self._request(force if np.all(np.isfinite(force)) else np.zeros(3))

    @property
    def homed(self) -> bool:
        with self._lock:
            return self._homed

    @property
    def force_limit_n(self) -> float:
        """The limiter's bound on the force of each cycle [N]."""
        return self._limiter.limit_n

    @property
    def output_force_n(self) -> NDArray[np.float64]:
        """Force sent in the last cycle, after spring, clamp and ramp [N]."""
        with self._lock:
            return self._output_n.copy()

    @property
    def stats(self) -> FalconStats:
        with self._lock:
            up = time.monotonic() - self._t_start
            return FalconStats(self._loops, self._missed, self._errors, self._assembler.malformed,
                               self._loops / up if up > 0 else 0.0, up, self._last_error)

    # --- internals ------------------------------------------------------------------
    def _request(self, force: NDArray[np.float64]) -> None:
        with self._lock:
            if self._status.state is DeviceState.FAULT:
                return
            if not self._homed:
                raise FalconNotHomedError(f"the Falcon is not homed yet, so forces are refused: {HOMING_MESSAGE}")
            self._requested_n = force
            self._t_command = time.monotonic()
            if self._command_stale:
                self._command_stale = False
                self._status = DeviceStatus(DeviceState.OK)

    def _set_status(self, state: DeviceState, reason: str = "") -> None:
        with self._lock:
            self._status = DeviceStatus(state, reason)

    def _fault(self, reason: str, *, kind: type[FalconError] = FalconError) -> None:
        log.error("Falcon %d fault: %s", self.index, reason)
        with self._lock:
            self._fault_kind = kind
            self._status = DeviceStatus(DeviceState.FAULT, reason)
            self._limiter.disengage()
            self._output_n = np.zeros(3)
        self._settled.set()

    def _close_link(self) -> None:
        if self._link is not None:
            try:
                self._link.close()
            except usb.core.USBError:
                pass  # already gone
            self._link = None

    def _force_for(self, t: float) -> NDArray[np.float64]:
        """Total force for this cycle [N] (called with the lock held)."""
        if not self._homed:
            return np.zeros(3)
        force = self._requested_n * self._command_fade(t)
        if self.axes == 1:
            off = [k for k in range(3) if k != self._axis_i]
            force[off] = -self._k_hold * (self._pos_m[off] - kin.WORKSPACE_CENTRE_M[off]) - self._b_hold * self._vel_m_s[off]
        magnitude = float(np.linalg.norm(force))
        allowed = self._limiter.apply(magnitude, t)
        return force * (allowed / magnitude) if magnitude > 0 else force

    def _command_fade(self, t: float) -> float:
        """1 while the last command is fresh, fading to 0 past the timeout (called with the lock held)."""
        if self._t_command is None:
            return 1.0
        age = t - self._t_command
        if age <= self._command_timeout_s:
            return 1.0
        if not self._command_stale and self._status.state is DeviceState.OK:
            self._command_stale = True
            self._status = DeviceStatus(
                DeviceState.STALE,
                f"no force command for {self._command_timeout_s * 1e3:.0f} ms (the control loop stalled or stopped): "
                "commanded force faded out")
            log.warning("Falcon %d: %s", self.index, self._status.reason)
        return max(0.0, 1.0 - (age - self._command_timeout_s) / COMMAND_FADE_S)

    def _exchange(self, link: FtdiLink, units: NDArray[np.int64], leds: int) -> bool:
        """Send one command packet and take its status packet; True if one arrived."""
        link.write(encode_command(tuple(int(u) for u in units), leds=leds, homing_mode=True))
        deadline = time.monotonic() + 0.8 * self._period_s
        while True:
            packets = self._assembler.feed(link.read(timeout_ms=2))
            if packets:
                self._take(packets[-1])
                return True
            if time.monotonic() >= deadline:
                return False

    def _take(self, status: FalconStatus) -> None:
        now = time.monotonic()
        theta = kin.ticks_to_angles(status.encoder_ticks)
        with self._lock:
            guess = self._pos_m
        try:
            pos = kin.forward_kinematics(theta, guess_m=guess)
        except ValueError as exc:
            with self._lock:
                self._errors += 1
                self._last_error = str(exc)
            return
        with self._lock:
            dt = now - self._t_sample
            if dt > 0 and self._loops > 0:
                alpha = 1.0 - math.exp(-2.0 * math.pi * self._vel_cutoff_hz * dt)
                self._vel_m_s = self._vel_m_s + alpha * ((pos - self._pos_m) / dt - self._vel_m_s)
            self._pos_m, self._t_sample, self._buttons = pos, now, status.buttons
            self._loops += 1
            if status.homed and not self._homed:
                self._homed = True
                self._limiter.engage(now)
                self._status = DeviceStatus(DeviceState.OK)
                self._settled.set()

    def _run(self) -> None:
        link = self._link
        if link is None:
            raise FalconError("the I/O thread started without an open USB link (open() must set it first)")
        next_t = time.monotonic()
        last_rx = next_t
        consecutive_errors = 0
        while not self._stop.is_set():
            now = time.monotonic()
            with self._lock:
                force = self._force_for(now)
                self._output_n = force
                pos, homed = self._pos_m.copy(), self._homed
            try:
                units = kin.force_to_motor_units(pos, force) if homed else np.zeros(3, dtype=np.int64)
                got = self._exchange(link, units, LED_GREEN if homed else LED_RED)
                consecutive_errors = 0
            except usb.core.USBError as exc:
                if exc.errno == errno.ENODEV:
                    self._fault(f"USB disconnected: the Falcon (serial {link.serial or '?'}) was unplugged ({exc}); plug it back in and reopen")
                    return
                consecutive_errors += 1
                with self._lock:
                    self._errors += 1
                    self._last_error = str(exc)
                if consecutive_errors >= _MAX_CONSECUTIVE_ERRORS:
                    self._fault(f"{consecutive_errors} USB errors in a row (last: {exc}); check the cable and reopen")
                    return
                got = False
            if got:
                last_rx = time.monotonic()
            else:
                with self._lock:
                    self._missed += 1
                if time.monotonic() - last_rx > _SILENCE_FAULT_S:
                    self._fault(f"the Falcon stopped answering for {_SILENCE_FAULT_S} s (power lost or firmware crashed); power-cycle it and reopen")
                    return
            if not homed and time.monotonic() - self._t_start > self._homing_timeout_s:
                self._zero_motors(link)
                self._fault(f"homing did not finish within {self._homing_timeout_s:g} s: {HOMING_MESSAGE}", kind=FalconHomingError)
                return
            next_t += self._period_s
            delay = next_t - time.monotonic()
            time.sleep(max(delay, _OVERRUN_YIELD_S))
            if delay < -self._period_s:
                next_t = time.monotonic()  # fell behind: do not burst to catch up
        self._zero_motors(link)

    def _zero_motors(self, link: FtdiLink) -> None:
        try:
            link.write(encode_command((0, 0, 0), leds=LED_BLUE, homing_mode=True))
        except usb.core.USBError:
            pass  # unplugged: the motors are unpowered anyway
        with self._lock:
            self._output_n = np.zeros(3)


def open_falcon(index: int, *, firmware_path: str | os.PathLike[str] | None = None) -> FalconDevice:
    """The Falcon for the device spec ``falcon[:INDEX]``, not yet opened (the server calls ``open()``).

    Parameters
    ----------
    index : int
        Falcon number on the bus (0 = first).
    firmware_path : str or PathLike, optional
        Firmware file; ``$SINUSIM_FALCON_FIRMWARE`` if None.
    """
    return FalconDevice(index, firmware_path=firmware_path)

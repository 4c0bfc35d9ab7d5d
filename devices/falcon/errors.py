"""Exceptions of the Falcon driver; each message names the fix."""

from __future__ import annotations

UDEV_HINT = (
    "add the udev rule from docs/FALCON.md (/etc/udev/rules.d/99-novint-falcon.rules: "
    'SUBSYSTEM=="usb", ATTRS{idVendor}=="0403", ATTRS{idProduct}=="cb48", MODE="0666"), '
    "then `sudo udevadm control --reload-rules && sudo udevadm trigger` and re-plug the Falcon"
)


class FalconError(RuntimeError):
    """Base class of every Falcon driver error."""


class FalconNotFoundError(FalconError):
    """No Falcon (or not the requested index) on the USB bus."""


class FalconPermissionError(FalconError):
    """The Falcon is present but this user may not open it."""


class FalconUsbBackendError(FalconError):
    """pyusb has no libusb backend to talk to USB."""


class FalconFirmwareMissingError(FalconError):
    """The Falcon needs firmware and no usable firmware file was given."""


class FalconFirmwareUploadError(FalconError):
    """The firmware upload failed (handshake, echo check or no answer after upload)."""


class FalconHomingError(FalconError):
    """Homing did not finish within the timeout."""


class FalconNotHomedError(FalconError):
    """A force was commanded before homing finished."""


class FalconDisconnectedError(FalconError):
    """The Falcon vanished from USB (or stopped answering)."""


class FalconProtocolError(ValueError):
    """A malformed firmware packet or an unencodable value."""

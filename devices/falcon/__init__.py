"""Novint Falcon driver: pyusb FTDI transport, Novint firmware protocol, Stamper kinematics.

``open_falcon(index)`` gives the ``HapticDevice`` for the spec ``falcon[:INDEX]``
(unopened); ``list_falcons()`` lists the Falcons on USB. See docs/FALCON.md.
"""

from sinusim.devices.falcon.device import FalconDevice, FalconReading3D, FalconStats, open_falcon
from sinusim.devices.falcon.transport import FalconInfo, list_falcons

__all__ = ["FalconDevice", "FalconInfo", "FalconReading3D", "FalconStats", "list_falcons", "open_falcon"]

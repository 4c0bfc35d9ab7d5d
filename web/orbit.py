"""Scene nodes of the task (issue #17): the no-go zone behind the orbital floor (the orbit) and the replay label.

The orbit begins where the floor breaks: at the fracture point once the floor
has broken, and where it would break at the nominal rate before that
(``orbit_m`` of the snapshot). The zone turns red while the tool is in it,
and its label gives the plunge depth past the fracture point (``plunge_mm``).
A snapshot of a replayed trial (``replay`` set) is labelled as such.
"""

from __future__ import annotations

import math
from typing import Any

import viser

#: Scene units per metre (1 unit = 1 cm), as in ``scene.py``.
UNITS_PER_M = 100.0
#: The zone's half-width and depth [scene units].
ZONE_HALF = 1.8
ZONE_DEPTH = 4.0
SAFE_COLOR = (90, 120, 200)
ENTERED_COLOR = (215, 40, 40)
#: A plunge below this does not count as being in the orbit [mm] (sensor noise at the fracture point).
ENTERED_MM = 0.05


def _get(snap: Any, name: str, default: Any) -> Any:
    value = snap.get(name, default) if isinstance(snap, dict) else getattr(snap, name, default)
    return default if value is None else value


class OrbitZone:
    """The orbit behind the floor, coloured when the tool enters it, with the plunge depth."""

    def __init__(self, server: viser.ViserServer, *, plate_half: float) -> None:
        scene = server.scene
        self.box = scene.add_box("/orbit/zone", SAFE_COLOR, (2 * ZONE_HALF, 2 * ZONE_HALF, ZONE_DEPTH),
                                 opacity=0.18, cast_shadow=False, receive_shadow=False, position=(0.0, 0.0, -3.0))
        self.label = scene.add_label("/orbit/label", "orbit (no-go)", position=(ZONE_HALF, -ZONE_HALF, -2.0))
        self.replay = scene.add_label("/orbit/replay", "", position=(-plate_half, -plate_half, 2.0), visible=False)
        self.entered = False

    def update(self, snap: Any, surface_m: float) -> None:
        """Place the zone at the snapshot's orbit boundary, colour it, label the plunge and the replay."""
        orbit_m = float(_get(snap, "orbit_m", math.nan))
        if math.isfinite(orbit_m):
            top = -(orbit_m - surface_m) * UNITS_PER_M
            self.box.position = (0.0, 0.0, top - ZONE_DEPTH / 2)
            self.label.position = (ZONE_HALF, -ZONE_HALF, top - 0.2)
        self.box.visible = math.isfinite(orbit_m)
        self.label.visible = math.isfinite(orbit_m)
        plunge = float(_get(snap, "plunge_mm", 0.0))
        entered = plunge > ENTERED_MM
        if entered != self.entered:
            self.box.color = ENTERED_COLOR if entered else SAFE_COLOR
            self.box.opacity = 0.45 if entered else 0.18
            self.entered = entered
        self.label.text = f"IN THE ORBIT: {plunge:.1f} mm past the floor" if entered else "orbit (no-go)"
        replay = str(_get(snap, "replay", ""))
        self.replay.visible = bool(replay)
        if replay:
            t = float(_get(snap, "trial_t_s", 0.0))
            self.replay.text = f"{replay} · t = {t:.2f} s"

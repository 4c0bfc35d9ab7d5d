"""The viser 3D scene: the endoscopic tool pushing into the orbital floor.

``start_scene(snapshot_fn, port=...)`` starts a :class:`viser.ViserServer` and
a daemon thread that polls ``snapshot_fn()`` at :data:`SCENE_RATE_HZ` (it is
never called from the control thread) and updates the scene nodes in place by
assigning handle properties; nodes are created once. viser keeps the scene
state on the server, so a client that joins late sees the current frame.

The dashboard embeds the scene and draws the plots itself, so viser's own
control panel holds only a one-line status and starts minimized; the camera
frames the tool, its force arrow at the largest force and the labels
(:data:`CAMERA_POSITION`, :data:`CAMERA_LOOK_AT`, :data:`CAMERA_FOV_DEG`).

Scene units are centimetres (:data:`SCENE_UNITS_PER_M`); the tool axis is the
scene's z axis, pointing down into the tissue plate at ``z = 0``.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
import viser

from sinusim.controller.models.tissue import TissueParams

#: Scene update rate [Hz].
SCENE_RATE_HZ: float = 30.0
#: Update rate of the status line in viser's (minimized) panel [Hz].
STATUS_RATE_HZ: float = 5.0
#: Scene units per metre (1 unit = 1 cm).
SCENE_UNITS_PER_M: float = 100.0
#: Force arrow length per newton [scene units / N].
ARROW_UNITS_PER_N: float = 0.3
#: The largest force the arrow must show inside the frame [N] (the push slider's end).
ARROW_MAX_N: float = 8.0
#: Plate half-width [scene units] and vertices per side of its mesh.
PLATE_HALF: float = 3.0
PLATE_N: int = 31
#: Width of the indentation dimple [scene units].
DIMPLE_SIGMA: float = 0.6
#: Radius of the hole cut at fracture [scene units].
HOLE_RADIUS: float = 0.35
#: Re-send the plate mesh only when the indentation changed by more than this [scene units].
MESH_EPS: float = 0.005
#: Tool dimensions [scene units].
SHAFT_LENGTH: float = 3.0
SHAFT_RADIUS: float = 0.12
TIP_LENGTH: float = 0.4
TIP_RADIUS: float = 0.06
#: The initial camera [scene units] and its vertical field of view [deg]: tool, arrow and labels in frame.
CAMERA_POSITION: tuple[float, float, float] = (7.5, -9.0, 6.0)
CAMERA_LOOK_AT: tuple[float, float, float] = (0.0, 0.0, 1.8)
CAMERA_FOV_DEG: float = 55.0
#: Where the labels sit: beside the plate, on the camera's side, whatever the tool does [scene units].
FORCE_LABEL_POSITION: tuple[float, float, float] = (PLATE_HALF, -PLATE_HALF, 0.9)
PHASE_LABEL_POSITION: tuple[float, float, float] = (-PLATE_HALF, -PLATE_HALF, 0.6)

PHASE_LABELS: dict[str, str] = {"no_contact": "no contact", "loading": "loading", "fractured": "FRACTURED"}
PHASE_COLORS: dict[str, tuple[int, int, int]] = {
    "no_contact": (150, 160, 170),
    "loading": (230, 160, 40),
    "fractured": (215, 50, 50),
}
TISSUE_COLOR: tuple[int, int, int] = (205, 120, 110)
TISSUE_FRACTURED_COLOR: tuple[int, int, int] = (170, 80, 75)

Snapshot = Any
SnapshotFn = Callable[[], Snapshot | None]


def field(snapshot: Snapshot, name: str, default: Any = None) -> Any:
    """One field of a snapshot that is either a mapping or an object with attributes."""
    if isinstance(snapshot, Mapping):
        value = snapshot.get(name, default)
    else:
        value = getattr(snapshot, name, default)
    return default if value is None else value


def _number(snapshot: Snapshot, name: str) -> float:
    """A finite float field of a snapshot, 0.0 when it is missing or not finite."""
    value = float(field(snapshot, name, 0.0))
    return value if math.isfinite(value) else 0.0


@dataclass(frozen=True)
class SceneHandle:
    """A running scene: its URL, its nodes, and ``stop()`` to end the thread and the server."""

    url: str
    server: viser.ViserServer
    nodes: SceneNodes
    _stop_event: threading.Event
    _thread: threading.Thread

    def stop(self) -> None:
        """Stop the update thread, then the viser server."""
        self._stop_event.set()
        self._thread.join(timeout=2.0)
        self.server.stop()


def plate_grid(n: int = PLATE_N, half: float = PLATE_HALF) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.uint32]]:
    """Flat ``n`` x ``n`` vertex grid on ``[-half, half]^2`` at z = 0 and its triangles."""
    xs = np.linspace(-half, half, n, dtype=np.float32)
    gx, gy = np.meshgrid(xs, xs, indexing="ij")
    vertices = np.stack([gx.ravel(), gy.ravel(), np.zeros(n * n, np.float32)], axis=1)
    idx = np.arange(n * n, dtype=np.uint32).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return vertices, faces


def dimple(vertices: npt.NDArray[np.float32], depth: float, sigma: float = DIMPLE_SIGMA) -> npt.NDArray[np.float32]:
    """The plate pushed down by ``depth`` at its centre with a Gaussian profile."""
    out = vertices.copy()
    r2 = vertices[:, 0] ** 2 + vertices[:, 1] ** 2
    out[:, 2] = -depth * np.exp(-r2 / (2.0 * sigma**2))
    return out


def faces_with_hole(vertices: npt.NDArray[np.float32], faces: npt.NDArray[np.uint32], radius: float) -> npt.NDArray[np.uint32]:
    """The faces whose centroid lies outside ``radius`` from the plate centre."""
    centroids = vertices[faces].mean(axis=1)
    keep = np.hypot(centroids[:, 0], centroids[:, 1]) > radius
    return faces[keep]


def crack_segments(radius: float = HOLE_RADIUS, rays: int = 7, seed: int = 8) -> npt.NDArray[np.float32]:
    """Jagged line segments radiating from the hole: the visible crack, shape (N, 2, 3)."""
    rng = np.random.default_rng(seed)
    segments: list[tuple[tuple[float, float, float], tuple[float, float, float]]] = []
    for k in range(rays):
        angle = 2.0 * math.pi * k / rays + rng.uniform(-0.3, 0.3)
        r0, start = radius, (radius * math.cos(angle), radius * math.sin(angle), 0.01)
        for _ in range(3):
            angle += rng.uniform(-0.35, 0.35)
            r0 += rng.uniform(0.25, 0.45)
            end = (r0 * math.cos(angle), r0 * math.sin(angle), 0.01)
            segments.append((start, end))
            start = end
    return np.asarray(segments, dtype=np.float32)


class SceneNodes:
    """The scene's nodes and GUI plots, created once and then updated in place."""

    def __init__(self, server: viser.ViserServer) -> None:
        self.server = server
        scene, gui = server.scene, server.gui
        gui.configure_theme(control_width="small", show_share_button=False, brand_color=(47, 111, 214))
        server.gui.main_panel.minimize()  # the dashboard shows the plots; the scene gets the whole frame
        server.initial_camera.position = CAMERA_POSITION
        server.initial_camera.look_at = CAMERA_LOOK_AT
        server.initial_camera.fov = math.radians(CAMERA_FOV_DEG)
        self.flat, self.faces = plate_grid()
        self.holed_faces = faces_with_hole(self.flat, self.faces, HOLE_RADIUS)
        self.plate = scene.add_mesh_simple(
            "/tissue/plate", self.flat, self.faces, color=TISSUE_COLOR, side="double", flat_shading=False
        )
        self.crack = scene.add_line_segments(
            "/tissue/crack", crack_segments(), (70, 20, 20), thickness=3.0, thickness_units="screen", visible=False
        )
        self.shaft = scene.add_cylinder("/tool/shaft", radius=SHAFT_RADIUS, height=SHAFT_LENGTH, color=(185, 190, 200))
        self.tip = scene.add_cylinder("/tool/tip", radius=TIP_RADIUS, height=TIP_LENGTH, color=(90, 95, 110))
        self.arrow = scene.add_arrows(
            "/tool/force", np.zeros((1, 2, 3), np.float32), (40, 110, 230), shaft_radius=0.05, head_radius=0.12, head_length=0.25
        )
        self.phase_label = scene.add_label("/labels/phase", "no contact", position=PHASE_LABEL_POSITION)
        self.force_label = scene.add_label("/labels/force", "F = 0.00 N", position=FORCE_LABEL_POSITION)
        self.status = gui.add_markdown("**Waiting for the control loop…**")
        self.surface_m = TissueParams().surface_position_mm / 1000.0
        self.last_phase = "no_contact"
        self.shown_depth = 0.0
        self.fractured_shown = False

    def update(self, snap: Snapshot) -> None:
        """Move the tool, indent or break the plate, scale the arrow and relabel."""
        position = _number(snap, "position_m")
        force = _number(snap, "force_n")
        phase = str(field(snap, "phase", "no_contact"))
        fractured = bool(field(snap, "fracture", False)) or phase == "fractured"
        if phase == "loading" and self.last_phase == "no_contact":
            self.surface_m = position  # refine the surface estimate at first contact
        self.last_phase = phase
        depth = (position - self.surface_m) * SCENE_UNITS_PER_M  # > 0: tip below the surface
        tip_z = -depth
        self.tip.position = (0.0, 0.0, tip_z + TIP_LENGTH / 2)
        self.shaft.position = (0.0, 0.0, tip_z + TIP_LENGTH + SHAFT_LENGTH / 2)
        self._update_plate(max(depth, 0.0), fractured)
        top = tip_z + TIP_LENGTH + SHAFT_LENGTH + 0.1
        length = ARROW_UNITS_PER_N * min(abs(force), ARROW_MAX_N)
        self.arrow.points = np.array([[[0.0, 0.0, top + length], [0.0, 0.0, top]]], np.float32)
        self.arrow.visible = abs(force) > 0.02
        self.force_label.text = f"F = {force:.2f} N"
        self.phase_label.text = f"{PHASE_LABELS.get(phase, phase)}  ·  depth {max(depth, 0.0) * 10:.1f} mm"
        self.tip.color = PHASE_COLORS.get(phase, PHASE_COLORS["no_contact"])

    def _update_plate(self, depth: float, fractured: bool) -> None:
        """Indent the plate (only when the depth changed noticeably); cut the hole at fracture."""
        if fractured != self.fractured_shown:
            self.plate.faces = self.holed_faces if fractured else self.faces
            self.plate.color = TISSUE_FRACTURED_COLOR if fractured else TISSUE_COLOR
            self.crack.visible = fractured
            self.fractured_shown = fractured
        # After the fracture the floor springs back around the hole; it does not follow the plunge.
        target = min(depth, self.shown_depth) if fractured else depth
        if abs(target - self.shown_depth) > MESH_EPS:
            self.plate.vertices = dimple(self.flat, target)
            self.shown_depth = target

    def update_status(self, snap: Snapshot) -> None:
        """The one-line status in viser's panel (for someone who opens the scene on its own)."""
        trial = field(snap, "trial_id", None)
        self.status.content = (
            f"**{PHASE_LABELS.get(str(field(snap, 'phase', 'no_contact')), '?')}** · region {int(_number(snap, 'region'))}"
            f" · tissue force {_number(snap, 'tissue_force_n'):.2f} N · trial {trial if trial is not None else '—'}"
        )


def _run(scene: SceneNodes, snapshot_fn: SnapshotFn, stop: threading.Event) -> None:
    """The update loop: poll the snapshot, update the scene, and the status line at a lower rate."""
    period = 1.0 / SCENE_RATE_HZ
    status_every = max(1, round(SCENE_RATE_HZ / STATUS_RATE_HZ))
    tick = 0
    next_time = time.monotonic()
    while not stop.is_set():
        snap = snapshot_fn()
        if snap is not None:
            with scene.server.atomic():
                scene.update(snap)
            if tick % status_every == 0:
                scene.update_status(snap)
        tick += 1
        next_time += period
        stop.wait(max(0.0, next_time - time.monotonic()))
        next_time = max(next_time, time.monotonic() - period)


def start_scene(snapshot_fn: SnapshotFn, *, port: int, host: str = "127.0.0.1") -> SceneHandle:
    """Start the viser server on ``host:port`` and the daemon thread that animates it."""
    server = viser.ViserServer(host=host, port=port, label="SinuSim", verbose=False)
    nodes = SceneNodes(server)
    stop = threading.Event()
    thread = threading.Thread(target=_run, args=(nodes, snapshot_fn, stop), name="sinusim-scene", daemon=True)
    thread.start()
    return SceneHandle(url=f"http://{host}:{server.get_port()}", server=server, nodes=nodes, _stop_event=stop, _thread=thread)

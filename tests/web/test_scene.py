"""The viser scene follows the snapshots in place (no browser needed)."""

from __future__ import annotations

import threading
import time
import types
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pytest

from sinusim.web import scene as scene_module
from sinusim.web.scene import ARROW_UNITS_PER_N, SCENE_UNITS_PER_M, SceneHandle, field, start_scene
from tests import helpers
from tests.helpers import free_port

#: Generous bound for the 30 Hz thread to pick a change up on a loaded box [s].
SOON_S = 3.0


def wait_until(predicate: Callable[[], bool], timeout_s: float = SOON_S) -> bool:
    """``tests.helpers.wait_until`` with this suite's bound."""
    return helpers.wait_until(predicate, timeout_s)


class Feed:
    """A settable snapshot, served as a dict or as an attribute object."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.state: dict[str, Any] | None = None
        self.as_object = False
        self.calls = 0

    def set(self, **values: Any) -> None:
        with self.lock:
            self.state = {**(self.state or {}), **values}

    def __call__(self) -> Any:
        with self.lock:
            self.calls += 1
            if self.state is None:
                return None
            return types.SimpleNamespace(**self.state) if self.as_object else dict(self.state)


REST = {
    "t": 0.0, "position_m": -0.015, "reference_m": -0.015, "force_n": 0.0, "u_n": 0.0, "region": 0,
    "phase": "no_contact", "fracture": False, "tissue_force_n": 0.0, "trial_id": 1,
}


@pytest.fixture()
def scene() -> Iterator[tuple[SceneHandle, Feed, list[str]]]:
    """A started scene fed by a ``Feed``; every later ``add_*`` call is recorded."""
    feed = Feed()
    handle = start_scene(feed, port=free_port())
    added: list[str] = []
    for api in (handle.server.scene, handle.server.gui):
        for name in dir(api):
            if name.startswith("add_"):
                original = getattr(api, name)
                setattr(api, name, lambda *a, _n=name, _f=original, **k: (added.append(_n), _f(*a, **k))[1])
    yield handle, feed, added
    handle.stop()


def test_field_reads_mappings_and_attributes() -> None:
    assert field({"force_n": 2.0}, "force_n") == 2.0
    assert field(types.SimpleNamespace(force_n=3.0), "force_n") == 3.0
    assert field({"force_n": None}, "force_n", 0.0) == 0.0


def test_nodes_follow_the_snapshot_in_place(scene: tuple[SceneHandle, Feed, list[str]]) -> None:
    handle, feed, added = scene
    nodes = handle.nodes
    assert handle.url.startswith("http://127.0.0.1:")
    assert wait_until(lambda: feed.calls > 3), "the scene thread does not poll"
    flat_faces = len(nodes.plate.faces)

    feed.set(**{**REST, "force_n": 0.01})  # not the initial label text, so the wait means an update
    assert wait_until(lambda: nodes.force_label.text == "F = 0.01 N")
    rest_tip = float(nodes.tip.position[2])

    feed.as_object = True
    feed.set(t=0.5, position_m=-0.005, phase="loading", force_n=0.1, region=1)  # contact: the surface
    assert wait_until(lambda: nodes.force_label.text == "F = 0.10 N")
    feed.set(t=1.0, position_m=-0.002, force_n=2.5)
    assert wait_until(lambda: nodes.force_label.text == "F = 2.50 N")
    assert float(nodes.tip.position[2]) == pytest.approx(rest_tip - 0.013 * SCENE_UNITS_PER_M, abs=1e-3)
    assert "loading" in nodes.phase_label.text
    assert float(nodes.plate.vertices[:, 2].min()) < -0.05, "the plate is not indented"
    arrow = np.asarray(nodes.arrow.points)
    assert float(arrow[0, 0, 2] - arrow[0, 1, 2]) == pytest.approx(2.5 * ARROW_UNITS_PER_N, rel=1e-3)

    feed.set(t=2.0, position_m=0.012, phase="fractured", fracture=True, force_n=6.0, region=2)
    assert wait_until(lambda: bool(nodes.crack.visible))
    assert len(nodes.plate.faces) < flat_faces, "no hole after the fracture"
    assert "FRACTURED" in nodes.phase_label.text
    assert wait_until(lambda: "tissue force" in nodes.status.content), "the status line is not written"
    assert added == [], f"nodes re-added per frame: {sorted(set(added))}"


def test_stop_ends_the_thread_and_the_server() -> None:
    feed = Feed()
    handle = start_scene(feed, port=free_port())
    handle.stop()
    calls = feed.calls
    time.sleep(0.2)
    assert feed.calls == calls
    assert not any(t.name == "sinusim-scene" and t.is_alive() for t in threading.enumerate())


def _in_frame(point: tuple[float, float, float], *, aspect: float) -> tuple[float, float]:
    """Normalised device coordinates of ``point`` seen from the initial camera (|x|, |y| <= 1 is in frame)."""
    eye, target = np.asarray(scene_module.CAMERA_POSITION), np.asarray(scene_module.CAMERA_LOOK_AT)
    forward = (target - eye) / np.linalg.norm(target - eye)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    rel = np.asarray(point) - eye
    depth = float(rel @ forward)
    assert depth > 0, f"{point} is behind the camera"
    half_h = np.tan(np.radians(scene_module.CAMERA_FOV_DEG) / 2) * depth
    return float(rel @ right) / (half_h * aspect), float(rel @ up) / half_h


@pytest.mark.parametrize("aspect", [1.0, 16 / 9])
def test_labels_tool_and_arrow_stay_in_the_initial_frame(aspect: float) -> None:
    """From the tool at rest (tip 1 cm above the plate) to the tip 5 cm below it, at the largest force."""
    s = scene_module
    top_at_rest = 1.0 + s.TIP_LENGTH + s.SHAFT_LENGTH + 0.1
    points = [s.FORCE_LABEL_POSITION, s.PHASE_LABEL_POSITION, (0.0, 0.0, top_at_rest + ARROW_UNITS_PER_N * s.ARROW_MAX_N),
              (0.0, 0.0, -4.0), (s.PLATE_HALF, -s.PLATE_HALF, 0.0), (-s.PLATE_HALF, s.PLATE_HALF, 0.0)]
    for point in points:
        x, y = _in_frame(point, aspect=aspect)
        assert abs(x) <= 0.92 and abs(y) <= 0.92, (point, x, y)

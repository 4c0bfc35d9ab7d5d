"""``--device sim --force-sensor serial:PTY``: the emulated load cell drives the simulated plant."""

from __future__ import annotations

from pathlib import Path

from fastapi.testclient import TestClient

from sinusim.devices.emulator import FakeArduino
from sinusim.server.app import create_app
from tests.helpers import wait_until
from tests.server.conftest import make_settings


def test_emulated_sensor_force_shows_in_health_and_telemetry(tmp_path: Path) -> None:
    arduino = FakeArduino(3.0).start()
    try:
        settings = make_settings(tmp_path, force_sensor=f"serial:{arduino.path}")
        with TestClient(create_app(settings)) as c:
            assert wait_until(lambda: c.get("/api/health").json()["sensor"]["state"] == "ok", 10.0)
            health = c.get("/api/health").json()
            assert health["sensor"]["kind"] == "serial" and health["sensor"]["age_ms"] < 100
            with c.websocket_connect("/ws/telemetry") as ws:
                ws.receive_json()
                for _ in range(200):  # the first frames may predate the first good line
                    if abs(ws.receive_json()["force_n"] - 3.0) < 0.05:
                        break
                frames = [ws.receive_json() for _ in range(20)]
            # A host stall can age a sample past the 100 ms limit: such a frame must say so and
            # carry no force; every other frame shows the emulated 3 N.
            seen = [(f["force_n"], f["safety"]) for f in frames]
            fresh = [f for f in frames if not f["safety"]]
            assert all(abs(f["force_n"] - 3.0) < 0.05 for f in fresh), seen
            assert all("stale" in f["safety"] and f["force_n"] == 0.0 for f in frames if f["safety"]), seen
            assert len(fresh) >= 15, seen
            rt = c.app.state.runtime  # type: ignore[attr-defined]
            assert abs(rt.rig.operator_force_n(0.0) - 3.0) < 0.05  # the plant feels the measured force
            assert c.post("/api/sim/push", json={"push_n": 1}).status_code == 409
    finally:
        arduino.stop()

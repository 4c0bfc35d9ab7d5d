"""The state the page mirrors (GET /api/state, WS /ws/state) and the parameter schema's labels for people."""

from __future__ import annotations

from typing import Any

import pytest
from fastapi.testclient import TestClient

from sinusim.controller import paper
from sinusim.controller.params import GROUPS
from tests.helpers import wait_until
from tests.server.conftest import AUTH


def state(client: TestClient) -> dict[str, Any]:
    return client.get("/api/state").json()


def test_push_trial_and_phase_are_the_servers(fresh_client: TestClient) -> None:
    c = fresh_client
    first = state(c)
    assert first["type"] == "state" and first["push_n"] == 0.0 and first["trial"] is None
    assert first["phase"] == "no_contact" and first["calibration"] == {"running": False, "progress": 0.0}
    assert c.post("/api/sim/push", json={"push_n": 3.0}).status_code == 200
    assert state(c)["push_n"] == 3.0 and c.get("/api/sim/push").json() == {"push_n": 3.0}
    trial = c.post("/api/trials", json={"subject": "ann", "condition": "c1"}).json()
    assert state(c)["trial"] == {"id": trial["id"], "state": "pending", "subject": "ann", "condition": "c1",
                                 "sample_count": 0}
    c.post(f"/api/trials/{trial['id']}/start")
    assert state(c)["trial"]["state"] == "running"
    newer = c.post("/api/trials", json={"subject": "bob"}).json()
    assert state(c)["trial"]["id"] == trial["id"], "the running trial wins over a newer pending one"
    c.post(f"/api/trials/{trial['id']}/stop")
    after = state(c)
    assert after["trial"]["id"] == newer["id"] and after["trial"]["state"] == "pending"
    assert after["push_n"] == 0.0, "a trial's end releases the push"
    assert state(c)["boot_id"] == first["boot_id"]


def test_preset_params_version_and_redesign_outcome(fresh_client: TestClient) -> None:
    c = fresh_client
    assert state(c)["preset"] is None and state(c)["redesign"]["state"] == "idle"
    version = state(c)["params_version"]
    assert c.put("/api/presets/soft", headers=AUTH).status_code == 200
    assert state(c)["preset"] == {"name": "soft", "modified": False}
    tissue = c.get("/api/params").json()["tissue"]
    c.put("/api/params/tissue", json={**tissue, "surface_position_mm": -4.0}, headers=AUTH)
    changed = state(c)
    assert changed["preset"] == {"name": "soft", "modified": True} and changed["params_version"] != version
    c.post("/api/presets/soft/load", headers=AUTH)
    assert state(c)["preset"] == {"name": "soft", "modified": False} and state(c)["params_version"] == version
    controller = c.get("/api/params").json()["controller"]
    c.put("/api/params/controller", json={**controller, "u_max_n": 6.0}, headers=AUTH)
    assert wait_until(lambda: state(c)["redesign"]["state"] == "done", 20.0)
    redesign = state(c)["redesign"]
    assert redesign["progress"] == 1.0 and "designed in" in redesign["detail"] and redesign["error"] == ""
    assert c.get("/api/health").json()["redesign"] == redesign
    c.delete("/api/presets/soft", headers=AUTH)
    assert state(c)["preset"] is None


def test_state_socket_sends_the_state_then_each_change(fresh_client: TestClient) -> None:
    c = fresh_client
    with c.websocket_connect("/ws/state") as ws:
        hello = ws.receive_json()
        assert hello["type"] == "state" and hello["push_n"] == 0.0
        c.post("/api/sim/push", json={"push_n": 2.5})
        message = ws.receive_json()
        while message["push_n"] != 2.5:  # a phase or safety change may come first
            message = ws.receive_json()
        assert message["boot_id"] == hello["boot_id"]


def test_every_parameter_has_a_label_for_people(client: TestClient) -> None:
    schema = client.get("/api/params/schema").json()
    for group, model in GROUPS.items():
        node = schema["$defs"][model.__name__]
        for name, field in node["properties"].items():
            auto_title = name.replace("_", " ").title()
            assert field.get("title") and field["title"] != auto_title, f"{group}.{name} has no human label"
            assert field.get("description"), f"{group}.{name} has no explanation"
            assert field.get("x-level") in ("basic", "expert") and isinstance(field.get("x-order"), int), name
    tissue = schema["$defs"]["TissueParams"]["properties"]
    for name in ("static_force_coeffs_gf", "fracture_force_coeffs_gf", "cutting_slope_coeffs_gf_per_mm"):
        assert tissue[name]["x-display-factor"] == paper.GRAM_FORCE_N and tissue[name]["x-display-unit"].startswith("N")
        assert tissue[name]["x-source"] == "Table 1" and len(tissue[name]["x-terms"]) == len(tissue[name]["default"])
    assert schema["$defs"]["ControllerParams"]["properties"]["arm_source"]["x-read-only"] is True


def _trial_in_state(c: TestClient, subject: str) -> tuple[dict[str, Any], Any]:
    """A new trial, read once into the state (the value a failing or hung database must leave shown), and the store."""
    trial = c.post("/api/trials", json={"subject": subject}).json()
    assert c.get("/api/state").json()["trial"]["id"] == trial["id"]
    return trial, c.app.state.store  # type: ignore[attr-defined]


def test_the_state_keeps_flowing_while_the_database_fails(fresh_client: TestClient,
                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    """A 503 from /api/state made the page say the rig server was unreachable during a database outage."""
    from sinusim.server.storage import StorageError

    c = fresh_client
    trial, store = _trial_in_state(c, "outage")

    def down(*_a, **_k):  # type: ignore[no-untyped-def]
        raise StorageError("connection refused")

    monkeypatch.setattr(store, "list_trials", down)
    monkeypatch.setattr(store, "get_trial", down)
    r = c.get("/api/state")
    assert r.status_code == 200 and r.json()["trial"]["id"] == trial["id"]  # the last one read


def test_the_state_answers_while_the_database_hangs(fresh_client: TestClient,
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    """A lab database that stops answering (no error, no reply) once hung /api/state and the state socket."""
    import threading
    import time

    from sinusim.server.routes.state import STATE_READ_WAIT_S

    c = fresh_client
    trial, store = _trial_in_state(c, "hang")
    release = threading.Event()
    calls: list[float] = []
    real = store.list_trials

    def hung(*a, **k):  # type: ignore[no-untyped-def]
        calls.append(time.monotonic())
        release.wait(30)
        return real(*a, **k)

    monkeypatch.setattr(store, "list_trials", hung)
    try:
        for _ in range(3):
            t0 = time.monotonic()
            r = c.get("/api/state")
            waited = time.monotonic() - t0
            assert r.status_code == 200 and r.json()["trial"]["id"] == trial["id"]  # the last one read
            assert waited < STATE_READ_WAIT_S + 2.0
        assert len(calls) == 1  # the hung read is not started again by every caller
        with c.websocket_connect("/ws/state") as ws:
            assert ws.receive_json()["trial"]["id"] == trial["id"]
    finally:
        release.set()
    monkeypatch.setattr(store, "list_trials", real)
    newer = c.post("/api/trials", json={"subject": "after"}).json()
    assert wait_until(lambda: c.get("/api/state").json()["trial"]["id"] == newer["id"], timeout_s=5)


def test_the_active_preset_follows_another_stations_replace_and_delete(store_url: str, tmp_path) -> None:  # type: ignore[no-untyped-def]
    """In a lab the presets are shared: another station's change of the active preset once went unseen here."""
    from sqlalchemy import update

    from sinusim.server.app import create_app
    from sinusim.server.storage import open_store
    from sinusim.server.storage.tables import presets
    from tests.server.conftest import make_settings

    other = open_store(store_url, station="rig-b")
    with TestClient(create_app(make_settings(tmp_path, store=store_url, station="rig-a"))) as c:
        assert c.put("/api/presets/shared", headers=AUTH).status_code == 200
        assert state(c)["preset"] == {"name": "shared", "modified": False}
        mine = other.get_preset("shared")
        other.put_preset("shared", mine.model_copy(update={"tissue": mine.tissue.model_copy(
            update={"surface_position_mm": mine.tissue.surface_position_mm - 2.0})}))
        assert state(c)["preset"] == {"name": "shared", "modified": True}  # this station's params are not it now
        other.delete_preset("shared")
        assert state(c)["preset"] is None
        other.put_preset("shared", mine)  # saved again later: not active here until loaded
        assert state(c)["preset"] is None
        assert c.post("/api/presets/shared/load", headers=AUTH).status_code == 200
        with other.engine.begin() as conn:  # a record this version cannot read (a newer station's, say)
            conn.execute(update(presets).where(presets.c.name == "shared").values(params={"tissue": "?"}))
        r = c.get("/api/state")
        assert r.status_code == 200 and r.json()["preset"] is None
    other.close()

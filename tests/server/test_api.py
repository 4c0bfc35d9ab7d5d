"""REST routes: health, auth, params (bad inputs), presets, trials, samples, sim push, export."""

from __future__ import annotations

import csv
import io
import json
import time
import zipfile
from urllib.parse import quote

import pytest
from fastapi.testclient import TestClient
from mcap.reader import make_reader

from sinusim.controller.params import ObserverParams
from tests.helpers import wait_until
from tests.server.conftest import AUTH

BAD = {"Authorization": "Bearer wrong"}


def test_health_shape(client: TestClient) -> None:
    h = client.get("/api/health").json()
    assert set(h) >= {"status", "loop", "device", "sensor", "controller", "redesign", "trial", "viser_url"}
    assert h["loop"]["rate_hz"] == 200 and set(h["loop"]["watchdog"]) == {"tripped", "reason"}
    assert h["device"]["kind"] == "sim" and h["sensor"]["kind"] == "sim"
    assert h["controller"]["name"] == "pd" and h["redesign"]["state"] in ("idle", "running", "done", "failed")
    assert h["viser_url"] is None


def test_auth_check(client: TestClient) -> None:
    assert client.get("/api/auth/check", headers=AUTH).json() == {"instructor": True}
    assert client.get("/api/auth/check").status_code == 401
    assert client.get("/api/auth/check", headers=BAD).status_code == 401
    assert client.get("/api/auth/check", headers={"Authorization": "Basic abc"}).status_code == 401


def test_params_read_schema_defaults(client: TestClient) -> None:
    params = client.get("/api/params").json()
    assert set(params) == {"tissue", "controller", "observer", "operator", "virtual_tool", "task"}
    schema = client.get("/api/params/schema").json()
    assert {"TissueParams", "ObserverParams"} <= set(schema["$defs"])
    assert client.get("/api/params/defaults").json()["controller"]["name"] == "qmm-du-rt"


@pytest.mark.parametrize(
    ("body", "field"),
    [
        ('{"mass_kg": NaN, "damping_n_s_per_m": 60, "substep_s": 0.00025, "travel_limit_m": 0.05}', "mass_kg"),
        ('{"mass_kg": Infinity, "damping_n_s_per_m": 60, "substep_s": 0.00025, "travel_limit_m": 0.05}', "mass_kg"),
        ('{"mass_kg": 100, "damping_n_s_per_m": 60, "substep_s": 0.00025, "travel_limit_m": 0.05}', "mass_kg"),
        ('{"mass_kg": "heavy", "damping_n_s_per_m": 60, "substep_s": 0.00025, "travel_limit_m": 0.05}', "mass_kg"),
        ('{"mass_kg": 0.5, "damping_n_s_per_m": 60, "substep_s": 0.00025, "travel_limit_m": 0.05, "color": 1}',
         "color"),
    ],
)
def test_bad_param_bodies_are_422_naming_the_field_and_change_nothing(client: TestClient, body: str, field: str) -> None:
    before = client.get("/api/params").json()
    r = client.put("/api/params/virtual_tool", content=body,
                   headers={**AUTH, "Content-Type": "application/json"})
    assert r.status_code == 422, r.text
    assert any(field in d["loc"] for d in r.json()["detail"])
    assert client.get("/api/params").json() == before


def test_param_put_auth_and_unknown_group(client: TestClient) -> None:
    tool = client.get("/api/params").json()["virtual_tool"]
    assert client.put("/api/params/virtual_tool", json=tool).status_code == 401
    assert client.put("/api/params/virtual_tool", json=tool, headers=BAD).status_code == 403
    assert client.put("/api/params/nonsense", json=tool, headers=AUTH).status_code == 404


def test_live_param_change_applies_now_and_is_an_event(client: TestClient) -> None:
    trial = client.post("/api/trials", json={"subject": "p"}).json()
    client.post(f"/api/trials/{trial['id']}/start").raise_for_status()
    tool = {**client.get("/api/params").json()["virtual_tool"], "damping_n_s_per_m": 80.0}
    r = client.put("/api/params/virtual_tool", json=tool, headers=AUTH)
    assert r.status_code == 200 and r.json() == {"group": "virtual_tool", "applied": "now", "params": tool}
    assert client.get("/api/params").json()["virtual_tool"]["damping_n_s_per_m"] == 80.0
    done = client.post(f"/api/trials/{trial['id']}/stop").json()
    assert any(e["kind"] == "params" and e["detail"].startswith("virtual_tool:") for e in done["events"])


def test_failed_redesign_keeps_the_old_design_and_reports(fresh_client: TestClient) -> None:
    c = fresh_client
    r = c.put("/api/params/observer", json={"decay_rate": 0.9, "disturbance_decay_rate": 0.06, "disturbance_limit_n": 15.0}, headers=AUTH)
    assert r.status_code == 200 and r.json()["applied"] == "redesigning"
    assert wait_until(lambda: c.get("/api/health").json()["redesign"]["state"] == "failed", 10.0)
    health = c.get("/api/health").json()
    assert "infeasible" in health["redesign"]["error"] and health["status"] == "degraded"
    assert c.get("/api/params").json()["observer"]["disturbance_decay_rate"] == ObserverParams().disturbance_decay_rate
    assert c.get("/api/health").json()["controller"]["last_status"] == "optimal"  # still stepping


def test_presets_crud(client: TestClient) -> None:
    assert client.put("/api/presets/base").status_code == 401
    saved = client.put("/api/presets/base", headers=AUTH)
    assert saved.status_code == 200 and saved.json()["name"] == "base"
    assert "base" in [p["name"] for p in client.get("/api/presets").json()]
    assert client.get("/api/presets/base").json() == client.get("/api/params").json()
    loaded = client.post("/api/presets/base/load", headers=AUTH).json()
    assert loaded["applied"] == "now"
    assert client.get("/api/presets/missing").status_code == 404
    assert client.post("/api/presets/missing/load", headers=AUTH).status_code == 404
    assert client.put("/api/presets/bad%2Fname", headers=AUTH).status_code in (404, 422)
    assert client.delete("/api/presets/base", headers=BAD).status_code == 403
    assert client.delete("/api/presets/base", headers=AUTH).status_code == 204
    assert client.delete("/api/presets/base", headers=AUTH).status_code == 404


@pytest.mark.parametrize("name", [".", "..", "...", " x", "p1 ", "x.", "-x"])
def test_a_preset_name_a_browser_cannot_reach_is_refused(client: TestClient, name: str) -> None:
    r = client.put(f"/api/presets/{quote(name, safe='')}", headers=AUTH)
    assert r.status_code in (404, 405, 422), (name, r.status_code)  # 405: the client made it /api/presets/
    assert name not in [p["name"] for p in client.get("/api/presets").json()]


def test_a_preset_whose_profile_was_deleted_is_not_loaded(fresh_client: TestClient) -> None:
    c = fresh_client
    assert c.put("/api/presets/v1.2 final", headers=AUTH).status_code == 200  # dots and spaces inside are fine
    assert c.put("/api/profiles/pp1", content=b"t,force\n0,0\n0.5,1\n1,0\n", headers=AUTH).status_code in (200, 201)
    op = c.get("/api/params").json()["operator"]
    assert c.put("/api/params/operator", json=op | {"mode": "profile", "profile": "pp1"}, headers=AUTH).status_code == 200
    assert c.put("/api/presets/replays-pp1", headers=AUTH).status_code == 200
    assert c.put("/api/params/operator", json=op, headers=AUTH).status_code == 200
    assert c.delete("/api/profiles/pp1", headers=AUTH).status_code == 204
    before = c.get("/api/params").json()
    r = c.post("/api/presets/replays-pp1/load", headers=AUTH)
    assert r.status_code == 409 and "pp1" in r.json()["detail"], r.text
    assert c.get("/api/params").json() == before


def test_trial_lifecycle_conflicts_and_404s(client: TestClient) -> None:
    assert client.post("/api/trials", json={"subject": "x", "extra": 1}).status_code == 422
    assert client.post("/api/trials", json={"subject": 5}).status_code == 422
    a = client.post("/api/trials", json={"subject": "life", "condition": "c1", "notes": "n"})
    assert a.status_code == 201 and a.json()["state"] == "pending"
    b = client.post("/api/trials", json={"subject": "life"}).json()
    a_id = a.json()["id"]
    assert client.post(f"/api/trials/{a_id}/start").json()["state"] == "running"
    assert client.post(f"/api/trials/{b['id']}/start").status_code == 409
    assert client.post(f"/api/trials/{a_id}/start").status_code == 409
    assert client.get("/api/health").json()["trial"] == {"id": a_id, "state": "running"}
    assert client.delete(f"/api/trials/{a_id}", headers=AUTH).status_code == 409
    time.sleep(0.5)
    done = client.post(f"/api/trials/{a_id}/stop").json()
    assert done["state"] == "completed" and done["sample_count"] > 40
    m = done["metrics"]
    assert m["controller"] == "pd" and m["rate_hz"] == 200 and m["constraint_violations"] >= 0
    assert client.post(f"/api/trials/{a_id}/stop").status_code == 409
    assert client.post(f"/api/trials/{b['id']}/abort").json()["state"] == "aborted"
    for path in ("", "/start", "/stop", "/abort", "/samples", "/export"):
        method = client.post if path in ("/start", "/stop", "/abort") else client.get
        assert method(f"/api/trials/999999{path}").status_code == 404, path
    assert client.get("/api/trials/notanint").status_code == 422
    page = client.get("/api/trials", params={"subject": "life", "limit": 1}).json()
    assert page["total"] == 2 and len(page["items"]) == 1
    assert client.get("/api/trials", params={"state": "completed", "subject": "life"}).json()["total"] == 1
    assert client.get("/api/trials", params={"state": "bogus"}).status_code == 422
    assert client.get("/api/trials", params={"limit": 0}).status_code == 422
    assert client.get("/api/trials", params={"since": "2999-01-01T00:00:00"}).json()["total"] == 0
    samples = client.get(f"/api/trials/{a_id}/samples", params={"every": 10}).json()
    assert samples["fields"][0] == "t" and len(samples["rows"]) == pytest.approx(done["sample_count"] / 10, abs=1)
    assert client.get(f"/api/trials/{a_id}/samples", params={"every": 0}).status_code == 422
    assert client.delete(f"/api/trials/{a_id}").status_code == 401
    assert client.delete(f"/api/trials/{a_id}", headers=AUTH).status_code == 204
    assert client.get(f"/api/trials/{a_id}").status_code == 404


def test_sim_push_validation(client: TestClient) -> None:
    assert client.post("/api/sim/push", json={"push_n": 2.5}).json() == {"push_n": 2.5}
    for bad in ('{"push_n": 9}', '{"push_n": -1}', '{"push_n": NaN}', '{"push_n": "x"}', '{"push_n": 1, "y": 2}', "{}"):
        r = client.post("/api/sim/push", content=bad, headers={"Content-Type": "application/json"})
        assert r.status_code == 422, bad
    client.post("/api/sim/push", json={"push_n": 0})


def test_export_formats_parse_back(client: TestClient) -> None:
    trial = client.post("/api/trials", json={"subject": "export"}).json()
    client.post(f"/api/trials/{trial['id']}/start").raise_for_status()
    time.sleep(0.4)
    done = client.post(f"/api/trials/{trial['id']}/stop").json()
    n = done["sample_count"]
    r = client.get(f"/api/trials/{trial['id']}/export", params={"format": "csv"})
    assert r.headers["content-disposition"].startswith("attachment;") and r.headers["content-type"].startswith("text/csv")
    lines = r.text.splitlines()
    assert lines[0].startswith("# units: s, m, m, N")
    rows = list(csv.DictReader(io.StringIO("\n".join(lines[1:]))))
    assert len(rows) == n and float(rows[-1]["t"]) > float(rows[0]["t"]) and rows[0]["phase"]
    doc = client.get(f"/api/trials/{trial['id']}/export", params={"format": "json"}).json()
    assert doc["trial"]["id"] == trial["id"] and doc["trial"]["metrics"] == done["metrics"]
    assert doc["trial"]["params"]["controller"]["name"] == "pd" and doc["trial"]["events"]
    # The samples, as the samples route gives them (#18).
    assert doc["samples"] == client.get(f"/api/trials/{trial['id']}/samples").json()
    mcap_bytes = client.get(f"/api/trials/{trial['id']}/export", params={"format": "mcap"}).content
    reader = make_reader(io.BytesIO(mcap_bytes))
    topics: dict[str, list] = {}
    for schema, channel, message in reader.iter_messages():
        assert schema.encoding == "jsonschema" and channel.message_encoding == "json"
        topics.setdefault(channel.topic, []).append((message.log_time, json.loads(message.data)))
    assert len(topics["/sinusim/samples"]) == n and topics["/sinusim/events"]
    times = [t for t, _ in topics["/sinusim/samples"]]
    assert times == sorted(times) and times[0] > 1.6e18  # wall-clock ns
    z = zipfile.ZipFile(io.BytesIO(client.get(f"/api/trials/{trial['id']}/export", params={"format": "zip"}).content))
    assert sorted(z.namelist()) == sorted(f"sinusim_trial_{trial['id']}.{e}" for e in ("csv", "json", "mcap"))
    assert json.loads(z.read(f"sinusim_trial_{trial['id']}.json")) == doc
    assert z.read(f"sinusim_trial_{trial['id']}.csv").decode() == r.text
    assert client.get(f"/api/trials/{trial['id']}/export", params={"format": "xls"}).status_code == 422


def test_openapi_lists_every_route(client: TestClient) -> None:
    paths = client.get("/openapi.json").json()["paths"]
    for p in ("/api/health", "/api/params/tissue", "/api/presets/{name}", "/api/trials/{trial_id}/export",
              "/api/sim/push", "/api/auth/check"):
        assert p in paths

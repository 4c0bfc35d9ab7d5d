"""Regression tests of issue #16 (data integrity and hardening), one block per numbered item."""

from __future__ import annotations

import asyncio
import json
import os
import stat
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from fastapi.testclient import TestClient
from starlette.websockets import WebSocketDisconnect

from sinusim.controller.estimation.identification import simulate_calibration
from sinusim.controller.models.plant import ArmParams
from sinusim.server.app import create_app
from sinusim.server.auth import TOKEN_ENV, TOKEN_FILE, TokenError, load_or_create_token
from sinusim.server.guard import GuardMiddleware
from tests.server.conftest import AUTH, make_settings

JSON = {"Content-Type": "application/json"}
TRAINEE = ArmParams().scaled((1.3, 0.7, 1.3, 1.3, 0.7))


def _put(c: TestClient, group: str, body: object) -> object:
    return c.put(f"/api/params/{group}", content=json.dumps(body), headers=AUTH | JSON)


# -- 1: a calibration of a 200-character subject leaves every record readable -------------------
def test_a_calibrated_long_subject_name_keeps_trials_and_presets_readable(fresh_client: TestClient,
                                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    c = fresh_client
    runtime = c.app.state.runtime  # type: ignore[attr-defined]
    # The recording itself takes 20 s on the rig: hand the workflow what the held handle records.
    monkeypatch.setattr(runtime, "record_calibration",
                        lambda **_: simulate_calibration(TRAINEE, duration_s=20.0, seed=1))
    name = "n" * 200
    sid = c.post("/api/subjects", json={"name": name}, headers=AUTH).json()["id"]
    r = c.post(f"/api/subjects/{sid}/calibrate", json={"duration_s": 20}, headers=AUTH)
    assert r.status_code == 200 and r.json()["calibration"]["applied"], r.text
    controller = c.get("/api/params").json()["controller"]
    assert controller["arm_source"].startswith("subject nnn") and len(controller["arm_source"]) <= 200
    assert "calibrated" in controller["arm_source"]
    # Trials: create, list, read, start, stop, export.
    created = c.post("/api/trials", json={"subject": name})
    assert created.status_code == 201, created.text
    tid = created.json()["id"]
    assert c.get("/api/trials").status_code == 200
    assert c.get(f"/api/trials/{tid}").json()["params"]["controller"]["arm_source"] == controller["arm_source"]
    assert c.post(f"/api/trials/{tid}/start").status_code == 200
    assert c.post(f"/api/trials/{tid}/stop").status_code == 200
    for fmt in ("csv", "json", "mcap", "zip"):
        assert c.get(f"/api/trials/{tid}/export?format={fmt}").status_code == 200, fmt
    # Presets: save, read, load.
    assert c.put("/api/presets/long", headers=AUTH).status_code == 200
    assert c.get("/api/presets/long").json()["controller"]["arm_source"] == controller["arm_source"]
    assert c.post("/api/presets/long/load", headers=AUTH).status_code == 200
    # The controller group as GET returns it can be PUT back; arm_source cannot be written.
    assert _put(c, "controller", controller).status_code == 200
    forged = _put(c, "controller", controller | {"arm_source": "subject someone else, calibrated yesterday"})
    assert forged.status_code == 422 and forged.json()["detail"][0]["loc"] == ["body", "arm_source"]
    without = {k: v for k, v in controller.items() if k != "arm_source"}
    assert _put(c, "controller", without).status_code == 200
    assert c.get("/api/params").json()["controller"]["arm_source"] == controller["arm_source"]


def test_an_arm_set_by_hand_is_named_so(client: TestClient) -> None:
    controller = client.get("/api/params").json()["controller"]
    arm = controller["arm"] | {"mass_kg": controller["arm"]["mass_kg"] * 1.1}
    r = _put(client, "controller", controller | {"arm": arm})
    assert r.status_code == 200 and r.json()["params"]["arm_source"].startswith("manual, set ")
    defaults = client.get("/api/params/defaults").json()["controller"] | {"name": "pd"}
    r = _put(client, "controller", defaults)
    assert r.status_code == 200 and r.json()["params"]["arm_source"] == "table-3"


# -- 4: bodies are bounded and errors do not echo the input in full ------------------------------
def test_a_large_body_is_413_without_a_token_and_without_reading_it(client: TestClient) -> None:
    big = b'{"subject": "' + b"x" * (20 * 1024 * 1024) + b'"}'
    r = client.post("/api/trials", content=big, headers=JSON)
    assert r.status_code == 413 and len(r.content) < 500
    r = client.post("/api/sim/push", content=b'{"push_n": ' + b"1" * (1024 * 1024) + b"}", headers=JSON)
    assert r.status_code == 413


def test_a_streamed_body_is_cut_at_the_limit(client: TestClient) -> None:
    def chunks() -> Iterator[bytes]:
        yield b'{"notes": "'
        for _ in range(200):
            yield b"y" * 4096

    r = client.post("/api/trials", content=chunks(), headers=JSON)  # chunked: no Content-Length
    assert r.status_code == 413


def test_a_422_echoes_a_truncated_input(client: TestClient) -> None:
    r = client.post("/api/trials", json={"notes": "z" * 50000})
    assert r.status_code == 422 and len(r.content) < 2000
    assert r.json()["detail"][0]["loc"] == ["body", "notes"]


# -- 5: profiles are shipped names or instructor uploads; errors never show file contents --------
def test_a_profile_cannot_be_a_path_and_errors_do_not_show_contents(fresh_client: TestClient,
                                                                    tmp_path: Path) -> None:
    c = fresh_client
    secret = tmp_path / "secret.csv"
    secret.write_text("root:x:0:0:root:/root:/bin/bash\n")
    op = c.get("/api/params").json()["operator"]
    for path in ("/etc/passwd", str(secret), "../instructor_token"):
        r = _put(c, "operator", op | {"mode": "profile", "profile": path})
        assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "profile"]
    # A bad upload names the line and the problem, not the content.
    r = c.put("/api/profiles/mine", content=secret.read_bytes(), headers=AUTH | {"Content-Type": "text/csv"})
    assert r.status_code == 422 and "root" not in r.text and "header" in r.text
    assert c.put("/api/profiles/mine", content=b"t,force\n0,0\n1,2\n").status_code == 401
    assert c.put("/api/profiles/..", content=b"t,force\n0,0\n1,2\n", headers=AUTH).status_code in (404, 422)
    assert c.put("/api/profiles/medium", content=b"t,force\n0,0\n1,2\n", headers=AUTH).status_code == 409
    r = c.put("/api/profiles/mine", content=b"t,force\n0,0\n0.5,1\n1,0\n", headers=AUTH)
    assert r.status_code == 200 and r.json() == {"name": "mine", "source": "uploaded", "samples": 3,
                                                 "duration_s": 1.0}
    assert stat.S_IMODE((c.app.state.settings.data_dir / "profiles" / "mine.csv").stat().st_mode) == 0o600  # type: ignore[attr-defined]
    assert [p["name"] for p in c.get("/api/profiles").json()] == ["slow", "medium", "fast", "mine"]
    assert _put(c, "operator", op | {"mode": "profile", "profile": "mine"}).status_code == 200
    assert c.delete("/api/profiles/mine", headers=AUTH).status_code == 409  # in use
    tid = c.post("/api/trials", json={}).json()["id"]
    assert c.post(f"/api/trials/{tid}/start").status_code == 200
    c.post(f"/api/trials/{tid}/abort")


def test_a_stored_path_profile_is_refused_at_start_without_its_contents(fresh_client: TestClient,
                                                                        tmp_path: Path) -> None:
    c = fresh_client
    secret = tmp_path / "token-like.csv"
    secret.write_text("s3cr3t-token-value\n")
    runtime = c.app.state.runtime  # type: ignore[attr-defined]
    op = runtime.params.operator.model_copy(update={"mode": "profile", "profile": str(secret)})
    runtime.update_group("operator", op)  # as an old preset could have it
    tid = c.post("/api/trials", json={}).json()["id"]
    r = c.post(f"/api/trials/{tid}/start")
    assert r.status_code == 409 and "s3cr3t" not in r.text and "no profile" in r.text


# -- 6: a lone surrogate is a 422 on every route ------------------------------------------------
@pytest.mark.parametrize(("path", "body"), [
    ("/api/trials", r'{"subject": "\ud800"}'),
    ("/api/trials", r'{"\ud800": 1}'),
    ("/api/sim/push", r'{"push_n": 1, "x\udfff": 1}'),
])
def test_a_lone_surrogate_is_422(client: TestClient, path: str, body: str) -> None:
    r = client.post(path, content=body.encode(), headers=JSON)
    assert r.status_code == 422, r.text
    assert r.json()["detail"][0]["type"] == "json_invalid"


def test_a_surrogate_pair_is_a_character(client: TestClient) -> None:
    r = client.post("/api/trials", content=rb'{"subject": "\ud83d\ude00"}', headers=JSON)
    assert r.status_code == 201 and r.json()["subject"] == "\U0001f600"


# -- 8: PUT replaces the whole group; a partial body is 422 --------------------------------------
def test_a_partial_put_is_422_and_changes_nothing(client: TestClient) -> None:
    before = client.get("/api/params").json()
    r = _put(client, "virtual_tool", {"mass_kg": 0.6})
    assert r.status_code == 422
    missing = {tuple(d["loc"]) for d in r.json()["detail"] if d["type"] == "missing"}
    assert ("body", "damping_n_s_per_m") in missing and ("body", "substep_s") in missing
    op = before["operator"] | {"arm": {"mass_kg": 2.0}}
    r = _put(client, "operator", op)
    assert r.status_code == 422 and ["body", "arm", "k1_n_per_m"] in [d["loc"] for d in r.json()["detail"]]
    assert client.get("/api/params").json() == before
    for group, value in before.items():  # the whole group as GET returns it
        assert _put(client, group, value).status_code == 200, group


# -- 9: strings and booleans are not numbers ------------------------------------------------------
@pytest.mark.parametrize(("path", "body", "field"), [
    ("/api/sim/push", {"push_n": "0.5"}, "push_n"),
    ("/api/sim/push", {"push_n": True}, "push_n"),
    ("/api/trials", {"subject": 5}, "subject"),
])
def test_strict_numbers_and_strings_in_bodies(client: TestClient, path: str, body: object, field: str) -> None:
    r = client.post(path, content=json.dumps(body), headers=AUTH | JSON)
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", field]


@pytest.mark.parametrize(("group", "path", "value"), [
    ("virtual_tool", ("mass_kg",), "0.5"),
    ("virtual_tool", ("mass_kg",), True),
    ("operator", ("arm", "mass_kg"), "2"),
    ("controller", ("solver_max_iter",), 50.5),
    ("tissue", ("static_force_coeffs_gf", 0), "0.008"),
])
def test_strict_numbers_in_parameter_groups(client: TestClient, group: str, path: tuple[object, ...],
                                            value: object) -> None:
    before = client.get("/api/params").json()
    body = json.loads(json.dumps(before[group]))
    target = body
    for key in path[:-1]:
        target = target[key]
    target[path[-1]] = value  # type: ignore[index]
    r = _put(client, group, body)
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", *path]
    assert client.get("/api/params").json() == before


def test_strict_calibration_body(client: TestClient) -> None:
    sid = client.post("/api/subjects", json={"name": "strict"}, headers=AUTH).json()["id"]
    for body in ({"duration_s": "30"}, {"apply": "true"}, {"amplitude_n": False}):
        r = client.post(f"/api/subjects/{sid}/calibrate", content=json.dumps(body), headers=AUTH | JSON)
        assert r.status_code == 422, body


# -- 10: no trial starts while the force sensor is in fault ---------------------------------------
def test_a_trial_does_not_start_with_the_sensor_in_fault(tmp_path: Path) -> None:
    with TestClient(create_app(make_settings(tmp_path, force_sensor="serial:/dev/nonexistent-sinusim"))) as c:
        assert c.get("/api/health").json()["sensor"]["state"] == "fault"
        tid = c.post("/api/trials", json={}).json()["id"]
        r = c.post(f"/api/trials/{tid}/start")
        assert r.status_code == 409 and "force sensor fault" in r.json()["detail"]
        trial = c.get(f"/api/trials/{tid}").json()
        assert trial["state"] == "pending" and trial["sample_count"] == 0


# -- 12: Host, Origin, token and WebSocket close codes --------------------------------------------
def test_a_foreign_host_is_refused(client: TestClient) -> None:
    assert client.get("/api/health", headers={"Host": "attacker.example:8000"}).status_code == 400
    assert client.get("/api/health", headers={"Host": "127.0.0.1:8000"}).status_code == 200
    assert client.get("/api/health", headers={"Host": "localhost"}).status_code == 200
    assert client.get("/api/health", headers={"Host": "[::1]:8000"}).status_code == 200
    with pytest.raises(WebSocketDisconnect):
        with client.websocket_connect("/ws/telemetry", headers={"Host": "attacker.example"}) as ws:
            ws.receive_text()


def test_a_cross_site_post_without_a_body_is_refused(client: TestClient) -> None:
    tid = client.post("/api/trials", json={}).json()["id"]
    r = client.post(f"/api/trials/{tid}/abort", headers={"Origin": "http://attacker.example"})
    assert r.status_code == 403
    assert client.post(f"/api/trials/{tid}/abort", headers={"Origin": "null"}).status_code == 403
    assert client.get(f"/api/trials/{tid}").json()["state"] == "pending"
    r = client.post(f"/api/trials/{tid}/abort", headers={"Origin": "http://testserver"})
    assert r.status_code == 200 and r.json()["state"] == "aborted"


def test_a_foreign_origin_cannot_open_telemetry(client: TestClient) -> None:
    with pytest.raises(WebSocketDisconnect):
        with client.websocket_connect("/ws/telemetry", headers={"Origin": "http://attacker.example"}) as ws:
            ws.receive_text()
    with client.websocket_connect("/ws/telemetry", headers={"Origin": "http://testserver"}) as ws:
        assert ws.receive_json()["type"] == "hello"


def test_a_bad_telemetry_format_closes_with_1008(client: TestClient) -> None:
    with client.websocket_connect("/ws/telemetry?format=xml") as ws:
        with pytest.raises(WebSocketDisconnect) as info:
            ws.receive_text()
    assert info.value.code == 1008


def test_telemetry_clients_are_bounded_with_1013(tmp_path: Path) -> None:
    with TestClient(create_app(make_settings(tmp_path, max_telemetry_clients=2))) as c:
        with c.websocket_connect("/ws/telemetry") as a, c.websocket_connect("/ws/telemetry") as b:
            assert a.receive_json()["type"] == b.receive_json()["type"] == "hello"
            with c.websocket_connect("/ws/telemetry") as third:
                with pytest.raises(WebSocketDisconnect) as info:
                    third.receive_text()
            assert info.value.code == 1013 and "try again" in info.value.reason
        with c.websocket_connect("/ws/telemetry") as again:  # a freed place is served again
            assert again.receive_json()["type"] == "hello"


@pytest.mark.parametrize("token", ["", "   ", "two words"])
def test_an_unusable_token_is_refused_at_start(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, token: str) -> None:
    monkeypatch.setenv(TOKEN_ENV, token)
    with pytest.raises(TokenError, match=TOKEN_ENV):
        load_or_create_token(tmp_path)
    monkeypatch.delenv(TOKEN_ENV)
    with pytest.raises(TokenError, match="settings"):
        load_or_create_token(tmp_path, explicit=token)


def test_a_token_file_others_can_read_is_refused(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(TOKEN_ENV, raising=False)
    token, _ = load_or_create_token(tmp_path)
    os.chmod(tmp_path / TOKEN_FILE, 0o644)
    with pytest.raises(TokenError, match="chmod 600"):
        load_or_create_token(tmp_path)
    os.chmod(tmp_path / TOKEN_FILE, 0o600)
    assert load_or_create_token(tmp_path) == (token, False)



def _guard(app: object) -> GuardMiddleware:
    layer = app.middleware_stack  # type: ignore[attr-defined]
    while not isinstance(layer, GuardMiddleware):
        layer = layer.app
    return layer


def test_reads_wait_their_turn_but_an_abort_and_the_health_probe_do_not(tmp_path: Path) -> None:
    app = create_app(make_settings(tmp_path, max_active_requests=1))

    async def scenario() -> tuple[int, bool, int, int]:
        async with app.router.lifespan_context(app):
            async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://testserver") as ac:
                tid = (await ac.post("/api/trials", json={})).json()["id"]
                await ac.get("/api/params")  # the guard makes its read semaphore
                active = _guard(app)._active
                assert active is not None
                await active.acquire()  # a slow read (an export download) holds the only place
                read = asyncio.create_task(ac.get("/api/trials"))
                await asyncio.sleep(0.2)
                health = await asyncio.wait_for(ac.get("/api/health"), 10.0)  # a monitor's probe
                abort = await asyncio.wait_for(ac.post(f"/api/trials/{tid}/abort"), 10.0)
                waited = not read.done()
                active.release()
                return abort.status_code, waited, (await read).status_code, health.status_code

    abort_status, read_waited, read_status, health_status = asyncio.run(scenario())
    assert abort_status == 200 and read_waited and read_status == 200 and health_status == 200


def test_trial_exports_take_turns(tmp_path: Path) -> None:
    """At most max_active_exports downloads encode at once; the others wait without holding a read slot."""
    app = create_app(make_settings(tmp_path))

    async def scenario() -> tuple[bool, int, int]:
        async with app.router.lifespan_context(app):
            async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://testserver") as ac:
                tid = (await ac.post("/api/trials", json={})).json()["id"]
                await ac.get("/api/params")
                exports = _guard(app)._exports
                assert exports is not None
                for _ in range(_guard(app).policy.max_active_exports):
                    await exports.acquire()  # every export turn taken
                download = asyncio.create_task(ac.get(f"/api/trials/{tid}/export?format=csv"))
                await asyncio.sleep(0.2)
                other = await asyncio.wait_for(ac.get("/api/trials"), 10.0)
                waited = not download.done()
                exports.release()
                return waited, (await download).status_code, other.status_code

    waited, download_status, other_status = asyncio.run(scenario())
    assert waited and download_status == 200 and other_status == 200


# -- a write without credentials is refused before its body is looked at -------------------------
def test_an_unauthenticated_write_is_401_whatever_its_body_and_shows_no_schema(client: TestClient) -> None:
    """Every strict-JSON route that needs the instructor answers 401 without a token and 403 with a wrong one, for
    a malformed body too: the 422's field list (the write surface's schema) is only for a caller who is known."""
    import importlib
    import pkgutil

    import sinusim.server.routes as package
    from sinusim.server.routes.strict import StrictJsonRoute, _body_model, _needs_instructor

    modules = [importlib.import_module(f"{package.__name__}.{m.name}") for m in pkgutil.iter_modules(package.__path__)]
    routes = [r for m in modules if hasattr(m, "router") for r in m.router.routes
              if isinstance(r, StrictJsonRoute) and _body_model(r) is not None and _needs_instructor(r.dependant)]
    assert len(routes) >= 8  # every parameter group, presets, profiles, subjects, ...
    for route in routes:
        path = route.path
        for name in route.param_convertors:
            path = path.replace("{" + name + "}", "1")
        for method in route.methods:
            for headers, code in (({}, 401), ({"Authorization": "Bearer wrong-token"}, 403)):
                r = client.request(method, path, content=b'{"zzz": 1}', headers=JSON | headers)
                assert r.status_code == code, (method, path, r.status_code, r.text[:200])
                assert "zzz" not in r.text and "Field required" not in r.text, (method, path)
        known = client.request(next(iter(route.methods)), path, content=b'{"zzz": 1}', headers=JSON | AUTH)
        assert known.status_code == 422, (path, known.status_code)


def test_every_route_with_a_body_is_strict_json(client: TestClient) -> None:
    """The assessment and replay routers once missed the strict route class: ``true`` became 1 expert trial."""
    import importlib
    import pkgutil

    from fastapi.routing import APIRoute

    import sinusim.server.routes as package
    from sinusim.server.routes.strict import StrictJsonRoute, _body_model

    modules = [importlib.import_module(f"{package.__name__}.{m.name}") for m in pkgutil.iter_modules(package.__path__)]
    with_body = [r for m in modules if hasattr(m, "router") for r in m.router.routes
                 if isinstance(r, APIRoute) and _body_model(r) is not None]
    assert len(with_body) >= 10
    assert [r.path for r in with_body if not isinstance(r, StrictJsonRoute)] == []
    rules = client.get("/api/assessment/rules").json()
    for bad in ({"min_expert_trials": True}, {"mad_factor": "3.5"}):
        r = client.put("/api/assessment/rules", content=json.dumps({**rules, **bad}), headers=AUTH | JSON)
        assert r.status_code == 422, (bad, r.text)
    assert client.put("/api/assessment/rules", content=b"{bad", headers=JSON).status_code == 401
    assert client.get("/api/assessment/rules").json() == rules
    r = client.put("/api/replay", content=json.dumps({"trial_id": "1", "speed": 1.0, "playing": True}), headers=JSON)
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "trial_id"]
    assert client.get("/api/assessment/subjects/9223372036854775808/curve").status_code == 422  # past 2^63 - 1


def test_a_profile_too_short_to_play_is_refused(client: TestClient) -> None:
    r = client.put("/api/profiles/blip", content=b"t,force\n0,0\n1e-300,5\n", headers=AUTH)
    assert r.status_code == 422 and "0.01-3600 s" in r.json()["detail"], r.text
    assert "blip" not in [p["name"] for p in client.get("/api/profiles").json()]

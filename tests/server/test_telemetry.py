"""WS /ws/telemetry: hello, ordered frames, msgpack, NaN as null, slow clients isolated."""

from __future__ import annotations

import asyncio
import base64
import json
import math
import os
import socket
import time
from dataclasses import replace

import msgpack
import pytest
from fastapi.testclient import TestClient
from starlette.websockets import WebSocketDisconnect
from websockets.sync.client import connect

from sinusim.server.routes.telemetry import ClientQueue, TelemetryHub, frame_of
from sinusim.server.runtime_types import RuntimeSnapshot

SNAP = RuntimeSnapshot(
    tick=1, t_s=10.0, position_m=0.001, reference_m=0.002, reference_velocity_m_s=0.0, force_n=math.nan,
    u_n=math.inf, u_requested_n=0.0, region=1, phase="loading", fracture=False, fracture_just_happened=False,
    tissue_force_n=0.1, solve_ms=0.01, status="optimal", trial_id=None, trial_t_s=None, safety="",
    device_state="ok", sensor_state="ok", sensor_age_s=0.001,
)


def test_hello_then_frames_in_order(client: TestClient) -> None:
    with client.websocket_connect("/ws/telemetry") as ws:
        hello = ws.receive_json()
        assert hello["type"] == "hello" and hello["schema_version"] == 1 and hello["rate_hz"] == 200
        assert 50 <= hello["frame_rate_hz"] <= 100 and "force_n" in hello["fields"]
        frames = [ws.receive_json() for _ in range(20)]
    seqs = [f["seq"] for f in frames]
    assert all(b > a for a, b in zip(seqs, seqs[1:]))
    assert all(f["type"] == "frame" and f["phase"] in ("no_contact", "loading", "fractured") for f in frames)
    assert all(b["t"] > a["t"] for a, b in zip(frames, frames[1:]))


def test_msgpack_frames_and_bad_format(client: TestClient) -> None:
    with client.websocket_connect("/ws/telemetry?format=msgpack") as ws:
        assert msgpack.unpackb(ws.receive_bytes())["type"] == "hello"
        frame = msgpack.unpackb(ws.receive_bytes())
        assert frame["type"] == "frame" and isinstance(frame["position_m"], float)
    with pytest.raises(WebSocketDisconnect), client.websocket_connect("/ws/telemetry?format=xml") as ws:
        ws.receive_json()


def test_non_finite_numbers_become_null() -> None:
    frame = frame_of(SNAP, seq=3, t0_s=9.0)
    assert frame["force_n"] is None and frame["u_n"] is None and frame["t"] == 1.0
    json.dumps(frame, allow_nan=False)


def test_client_queue_drops_the_oldest() -> None:
    async def run() -> list:
        q = ClientQueue("json", size=4)
        for i in range(10):
            q.put(str(i))
        return [q.dropped, await q.get()]

    dropped, frames = asyncio.run(run())
    assert dropped == 6 and frames == ["6", "7", "8", "9"]


def test_a_blocked_client_does_not_stall_another() -> None:
    async def run() -> tuple[int, int, list[int]]:
        tick = [0]

        def snapshot() -> RuntimeSnapshot:
            tick[0] += 1
            return replace(SNAP, tick=tick[0], force_n=1.0, u_n=0.0)

        hub = TelemetryHub(snapshot, rate_hz=200, frame_rate_hz=100, queue_size=8)
        stuck, fast = hub.add("json"), hub.add("msgpack")
        received: list[int] = []

        async def fast_reader() -> None:
            while True:
                for data in await fast.get():
                    received.append(msgpack.unpackb(data)["seq"])

        hub.start()
        reader = asyncio.create_task(fast_reader())
        await asyncio.sleep(0.5)  # the stuck client never reads
        reader.cancel()
        await hub.stop()
        return len(stuck), stuck.dropped, received

    stuck_len, stuck_dropped, received = asyncio.run(run())
    assert stuck_len == 8 and stuck_dropped > 10
    assert len(received) > 25 and received == sorted(received)


def _raw_ws_that_never_reads(host: str, port: int) -> socket.socket:
    sock = socket.socket()
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    sock.connect((host, port))
    key = base64.b64encode(os.urandom(16)).decode()
    sock.sendall((f"GET /ws/telemetry HTTP/1.1\r\nHost: {host}:{port}\r\nUpgrade: websocket\r\n"
                  f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n").encode())
    return sock


def test_live_server_fast_client_keeps_its_rate_beside_stalled_ones(live_server: str) -> None:
    host, port = live_server.removeprefix("http://").split(":")
    stalled = [_raw_ws_that_never_reads(host, int(port)) for _ in range(3)]
    try:
        with connect(f"ws://{host}:{port}/ws/telemetry") as ws:
            assert json.loads(ws.recv(timeout=5))["type"] == "hello"
            t0 = time.monotonic()
            seqs = []
            while time.monotonic() - t0 < 1.5:
                seqs.append(json.loads(ws.recv(timeout=2))["seq"])
        rate_hz = len(seqs) / (time.monotonic() - t0)
        assert rate_hz > 35 and seqs == sorted(seqs)
    finally:
        for s in stalled:
            s.close()

"""``WS /ws/telemetry``: decimated frames of the runtime's latest snapshot.

One :class:`TelemetryHub` task (on the event loop) samples the snapshot at
``frame_rate_hz``, encodes each new frame once per format and puts it in
every client's :class:`ClientQueue` (bounded; the oldest frame is dropped
when full). Each connection sends from its own queue, so a slow client only
loses its own frames: the control thread never pushes to clients and
never waits for them.

Per frame and client the event loop does one queue append and one send:
no task, future or encoding per client. At most ``max_clients`` are served;
one more is accepted and closed at once with code 1013 (try again later),
and a bad ``format`` with 1008 (policy violation).
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import json
import math
import time
from collections.abc import Callable
from typing import Any, Literal

import msgpack
from fastapi import APIRouter, WebSocket, WebSocketDisconnect

from sinusim.server.runtime_types import RuntimeSnapshot
from sinusim.server.schemas import FRAME_FIELDS, TelemetryHello

router = APIRouter(tags=["telemetry"])

Format = Literal["json", "msgpack"]


def _finite(value: Any) -> Any:
    return None if isinstance(value, float) and not math.isfinite(value) else value


def frame_of(snap: RuntimeSnapshot, *, seq: int, t0_s: float) -> dict[str, Any]:
    """The wire frame of one snapshot (docs/API.md); non-finite numbers become ``None``."""
    frame = {
        "type": "frame", "seq": seq, "t": snap.t_s - t0_s, "force_n": snap.force_n,
        "reference_m": snap.reference_m, "position_m": snap.position_m, "u_n": snap.u_n,
        "region": snap.region, "phase": snap.phase, "fracture": snap.fracture, "solve_ms": snap.solve_ms,
        "trial_id": snap.trial_id, "trial_t": snap.trial_t_s, "tissue_force_n": snap.tissue_force_n,
        "safety": snap.safety,
    }
    return {k: _finite(v) for k, v in frame.items()}


class ClientQueue:
    """Bounded per-client frame queue that drops the oldest frame when full."""

    def __init__(self, fmt: Format, *, size: int = 64) -> None:
        self.format = fmt
        self._frames: collections.deque[str | bytes] = collections.deque(maxlen=size)
        self._ready = asyncio.Event()
        self.dropped = 0

    def put(self, frame: str | bytes) -> None:
        if len(self._frames) == self._frames.maxlen:
            self.dropped += 1
        self._frames.append(frame)
        self._ready.set()

    def __len__(self) -> int:
        return len(self._frames)

    async def get(self) -> list[str | bytes]:
        """Every queued frame, oldest first (waits for at least one)."""
        await self._ready.wait()
        self._ready.clear()
        frames = list(self._frames)
        self._frames.clear()
        return frames


class TelemetryHub:
    """Samples ``snapshot_fn`` at ``frame_rate_hz`` and fans frames out to the client queues.

    Parameters
    ----------
    snapshot_fn : callable
        Returns the latest :class:`RuntimeSnapshot` or ``None``.
    frame_rate_hz : float
        Frame rate [Hz], 50-100 per docs/API.md (a new frame only when the snapshot changed).
    queue_size : int
        Frames each client may lag behind before the oldest is dropped.
    max_clients : int
        Clients served at once; ``add`` refuses more.
    """

    def __init__(self, snapshot_fn: Callable[[], RuntimeSnapshot | None], *, rate_hz: float,
                 frame_rate_hz: float = 60.0, queue_size: int = 64, max_clients: int = 250) -> None:
        self.snapshot_fn = snapshot_fn
        self.rate_hz = rate_hz
        self.frame_rate_hz = frame_rate_hz
        self.queue_size = queue_size
        self.max_clients = max_clients
        self.clients: set[ClientQueue] = set()
        self.seq = 0
        self._t0_s = time.perf_counter()
        self._task: asyncio.Task[None] | None = None

    def hello(self) -> dict[str, Any]:
        return TelemetryHello(rate_hz=self.rate_hz, frame_rate_hz=self.frame_rate_hz,
                              fields=list(FRAME_FIELDS)).model_dump()

    def add(self, fmt: Format) -> ClientQueue | None:
        """A queue for a new client, ``None`` when ``max_clients`` are served."""
        if len(self.clients) >= self.max_clients:
            return None
        queue = ClientQueue(fmt, size=self.queue_size)
        self.clients.add(queue)
        return queue

    def remove(self, queue: ClientQueue) -> None:
        self.clients.discard(queue)

    def publish(self, snap: RuntimeSnapshot) -> None:
        """Encode one frame per format in use and queue it for every client."""
        self.seq += 1
        frame = frame_of(snap, seq=self.seq, t0_s=self._t0_s)
        encoded: dict[str, str | bytes] = {}
        for client in list(self.clients):
            data = encoded.get(client.format)
            if data is None:
                data = (json.dumps(frame, allow_nan=False, separators=(",", ":")) if client.format == "json"
                        else msgpack.packb(frame))
                encoded[client.format] = data
            client.put(data)

    async def run(self) -> None:
        period_s = 1.0 / self.frame_rate_hz
        last_tick = -1
        next_t = time.perf_counter()
        while True:
            next_t += period_s
            await asyncio.sleep(max(next_t - time.perf_counter(), 0.0))
            if next_t < time.perf_counter() - period_s:
                next_t = time.perf_counter()  # the event loop stalled: do not burst to catch up
            snap = self.snapshot_fn()
            if snap is None or snap.tick == last_tick or not self.clients:
                continue
            last_tick = snap.tick
            self.publish(snap)

    def start(self) -> None:
        if self._task is None:
            self._task = asyncio.get_running_loop().create_task(self.run(), name="telemetry-hub")

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
            self._task = None


async def _drain_incoming(ws: WebSocket) -> None:
    """Read (and ignore) client messages so that a disconnect is noticed at once."""
    while True:
        message = await ws.receive()
        if message["type"] == "websocket.disconnect":
            return


async def _send_frames(ws: WebSocket, queue: ClientQueue) -> None:
    send = ws.send_bytes if queue.format == "msgpack" else ws.send_text
    while True:
        for data in await queue.get():
            await send(data)  # type: ignore[operator]


@router.websocket("/ws/telemetry")
async def telemetry(ws: WebSocket, format: str = "json") -> None:  # noqa: A002 - API name
    """Hello, then frames at the hub's rate; ``?format=msgpack`` for binary frames."""
    await ws.accept()  # closing before the accept would be an HTTP 403, not the documented close codes
    if format not in ("json", "msgpack"):
        await ws.close(code=1008, reason="format must be json or msgpack")
        return
    hub: TelemetryHub = ws.app.state.telemetry
    queue = hub.add(format)  # type: ignore[arg-type]
    if queue is None:
        await ws.close(code=1013, reason=f"{hub.max_clients} telemetry clients are connected; try again later")
        return
    sender: asyncio.Task[None] | None = None
    try:
        hello = hub.hello()
        if queue.format == "msgpack":
            await ws.send_bytes(msgpack.packb(hello))
        else:
            await ws.send_text(json.dumps(hello))
        sender = asyncio.create_task(_send_frames(ws, queue))
        reader = asyncio.create_task(_drain_incoming(ws))
        await asyncio.wait({sender, reader}, return_when=asyncio.FIRST_COMPLETED)
        for task in (sender, reader):
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError, WebSocketDisconnect, RuntimeError, OSError):
                await task
    except (WebSocketDisconnect, RuntimeError, OSError):
        pass  # the client went away mid-send
    finally:
        hub.remove(queue)
        if sender is not None and not sender.done():
            sender.cancel()

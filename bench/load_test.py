"""Bounded load test: loop timing of ``sinusim serve`` with and without WebSocket clients.

Starts ``sinusim serve --controller pd`` on a free loopback port with a
temporary data dir, records ``/api/health`` loop figures over ``--seconds``
with no client, then over ``--seconds`` with ``--clients`` telemetry clients
reading as fast as they can, and prints one JSON object::

    python -m sinusim.bench.load_test [--clients 20] [--seconds 20] [--rate 200]

Deadline misses are the increase over each phase; the p99 figures cover the
loop's last 2048 ticks (the stats window) at the end of the phase.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from typing import Any

import httpx
from websockets.asyncio.client import connect


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _loop(url: str) -> dict[str, Any]:
    return httpx.get(f"{url}/api/health", timeout=5.0).json()["loop"]


def _phase(url: str, seconds: float, clients: int) -> dict[str, Any]:
    before = _loop(url)
    received = asyncio.run(_clients(url, seconds, clients)) if clients else []
    if not clients:
        time.sleep(seconds)
    after = _loop(url)
    return {
        "clients": clients,
        "seconds": seconds,
        "loop_period_error_p99_ms": round(after["period_p99_ms"], 3),
        "loop_compute_p99_ms": round(after["compute_p99_ms"], 3),
        "deadline_misses": after["deadline_misses"] - before["deadline_misses"],
        "watchdog_tripped": after["watchdog"]["tripped"],
        "load_average_1min": round(os.getloadavg()[0], 2),
        "frames_per_client_hz_min": round(min(received) / seconds, 1) if received else None,
        "frames_per_client_hz_mean": round(sum(received) / len(received) / seconds, 1) if received else None,
    }


async def _clients(url: str, seconds: float, n: int) -> list[int]:
    ws_url = url.replace("http://", "ws://") + "/ws/telemetry"

    async def one() -> int:
        count = 0
        async with connect(ws_url) as ws:
            await ws.recv()  # hello
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                await ws.recv()
                count += 1
        return count

    return list(await asyncio.gather(*(one() for _ in range(n))))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clients", type=int, default=20)
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--rate", type=int, choices=(200, 1000), default=200)
    args = parser.parse_args()
    port = _free_port()
    url = f"http://127.0.0.1:{port}"
    with tempfile.TemporaryDirectory() as data_dir:
        proc = subprocess.Popen(
            [sys.executable, "-m", "sinusim.cli", "serve", "--port", str(port), "--viser-port", "0",
             "--controller", "pd", "--rate", str(args.rate), "--data-dir", data_dir],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )
        try:
            deadline = time.monotonic() + 60
            while True:
                try:
                    _loop(url)
                    break
                except httpx.HTTPError:
                    if time.monotonic() > deadline or proc.poll() is not None:
                        raise SystemExit("server did not start") from None
                    time.sleep(0.2)
            time.sleep(2.0)  # warm-up
            report = {
                "rate_hz": args.rate,
                "controller": "pd",
                "without_clients": _phase(url, args.seconds, 0),
                "with_clients": _phase(url, args.seconds, args.clients),
            }
        finally:
            proc.terminate()
            proc.wait(15)
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()

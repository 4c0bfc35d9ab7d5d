"""The control loop under web load: ``sinusim serve`` with telemetry clients, concurrent REST requests and exports.

``sinusim bench --load [--clients 200] [--requests 500] [--seconds 20]`` (or
``python -m sinusim.bench.load_test``) starts ``sinusim serve`` on a free
loopback port with a temporary data dir holding one long recorded trial
(``--trial-s`` of samples at the loop rate), then measures four phases of
``--seconds`` each, in one run so that the ratios compare like with like:

idle
    No client: the baseline of the loop's deadline misses.
probe
    One telemetry client: the baseline gap between two frames.
export
    One telemetry client while the long trial is exported (CSV, JSON,
    MCAP, zip in turn, back to back): the largest frame gap above the
    probe phase's is the export's telemetry stall.
load
    ``--clients`` telemetry clients, each reading every frame, and
    ``--requests`` REST requests kept in flight at once (health, params,
    the trial list, decimated samples, in turn).

The load generator is this process (niceness +10, so the server keeps its
share of the two cores): raw-socket WebSocket and HTTP/1.1 clients on
asyncio that count frames and time responses without decoding them.
``--profile`` also records the server with ``py-spy record --gil`` during the
load phase (py-spy must be installed; a tool, not a dependency) and reports
where the GIL time goes. The result is one JSON object; ``targets`` says
whether each of issue #16's three targets was met.
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import collections
import contextlib
import json
import os
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

#: REST paths requested in turn during the load phase ({trial} is the long trial's id).
REST_PATHS: tuple[str, ...] = ("/api/health", "/api/params", "/api/trials?limit=20",
                               "/api/trials/{trial}/samples?every=200")
EXPORT_FORMATS: tuple[str, ...] = ("csv", "json", "mcap", "zip")
TOKEN = "load-test-instructor-token"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _seed_trial(data_dir: Path, *, seconds: float, rate_hz: float) -> int:
    """One completed trial of ``seconds`` of samples, written through the store before the server starts."""
    from sinusim.controller.params import RigParams
    from sinusim.server.schemas import TrialCreate
    from sinusim.server.storage import open_store

    store = open_store(f"sqlite:///{(data_dir / 'sinusim.db').resolve()}")
    try:
        trial = store.create_trial(TrialCreate(subject="load", condition="long", notes=""), RigParams())
        n = int(seconds * rate_hz)
        for first in range(0, n, 20000):
            store.add_samples(trial.id, first, [
                (k / rate_hz, -0.015 + 1e-6 * k, -0.015 + 1e-6 * k, 0.5, 0.1, 0.1, 0, "loading", 0.4, 0.05, "ok")
                for k in range(first, min(first + 20000, n))])
        start = datetime.now(UTC) - timedelta(seconds=seconds)
        store.set_trial_state(trial.id, "completed", started_at=start, ended_at=datetime.now(UTC))
        return trial.id
    finally:
        store.close()


# -- raw clients ------------------------------------------------------------------------------
@dataclass
class Telemetry:
    """What one telemetry client saw during the measured window."""

    frames: int = 0
    max_gap_s: float = 0.0
    close_code: int | None = None
    error: str = ""


@dataclass
class Window:
    """The measured window: clients count only between ``start`` and ``end``."""

    start: float = float("inf")
    end: float = float("inf")
    stop: asyncio.Event = field(default_factory=asyncio.Event)

    def inside(self, t: float) -> bool:
        return self.start <= t < self.end


async def _ws_client(port: int, window: Window, out: Telemetry) -> None:
    """A WebSocket client that counts frames (and answers pings) without decoding them."""
    try:
        reader, writer = await asyncio.open_connection("127.0.0.1", port)
    except OSError as exc:
        out.error = f"connect: {exc}"
        return
    key = base64.b64encode(os.urandom(16)).decode()
    writer.write((f"GET /ws/telemetry HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\n"
                  f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n").encode())
    try:
        head = await reader.readuntil(b"\r\n\r\n")
        if b" 101 " not in head.split(b"\r\n", 1)[0]:
            out.error = head.split(b"\r\n", 1)[0].decode(errors="replace")
            return
        buf = bytearray()
        last = None
        hello = True
        while not window.stop.is_set():
            data = await reader.read(65536)
            if not data:
                out.error = out.error or "connection closed"
                return
            now = time.perf_counter()
            buf += data
            while len(buf) >= 2:
                size, offset = buf[1] & 0x7F, 2
                if size == 126:
                    if len(buf) < 4:
                        break
                    size, offset = int.from_bytes(buf[2:4], "big"), 4
                elif size == 127:
                    if len(buf) < 10:
                        break
                    size, offset = int.from_bytes(buf[2:10], "big"), 10
                if len(buf) < offset + size:
                    break
                opcode, payload = buf[0] & 0x0F, bytes(buf[offset:offset + size])
                del buf[:offset + size]
                if opcode == 0x8:
                    out.close_code = int.from_bytes(payload[:2], "big") if len(payload) >= 2 else 1005
                    return
                if opcode == 0x9:  # ping: a masked pong with the same payload (all-zero mask)
                    writer.write(bytes([0x8A, 0x80 | len(payload)]) + b"\0\0\0\0" + payload)
                elif opcode in (0x1, 0x2):
                    if hello:
                        hello = False
                    elif window.inside(now):
                        out.frames += 1
                        if last is not None and window.inside(last):
                            out.max_gap_s = max(out.max_gap_s, now - last)
                    last = now
    except (OSError, asyncio.IncompleteReadError) as exc:
        out.error = f"{type(exc).__name__}: {exc}"
    finally:
        writer.close()


async def _http_get(reader: asyncio.StreamReader, writer: asyncio.StreamWriter, port: int, path: str) -> int:
    """One keep-alive GET; the status. Reads a Content-Length or a chunked body."""
    writer.write(f"GET {path} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\n\r\n".encode())
    head = await reader.readuntil(b"\r\n\r\n")
    status = int(head[9:12])
    headers = head.lower()
    if b"transfer-encoding: chunked" in headers:
        while True:
            size = int((await reader.readuntil(b"\r\n")).strip().split(b";")[0], 16)
            await reader.readexactly(size + 2)
            if size == 0:
                break
    else:
        marker = headers.find(b"content-length:")
        length = int(headers[marker + 15:headers.find(b"\r\n", marker)]) if marker >= 0 else 0
        await reader.readexactly(length)
    return status


async def _rest_client(port: int, window: Window, paths: list[str], offset: int,
                       latencies: list[float], errors: collections.Counter[str]) -> None:
    try:
        reader, writer = await asyncio.open_connection("127.0.0.1", port, limit=1 << 20)
    except OSError as exc:
        errors[f"connect: {exc}"] += 1
        return
    i = offset
    try:
        while not window.stop.is_set():
            t0 = time.perf_counter()
            status = await _http_get(reader, writer, port, paths[i % len(paths)])
            i += 1
            if window.inside(t0):
                latencies.append(time.perf_counter() - t0)
                if status != 200:
                    errors[str(status)] += 1
    except (OSError, asyncio.IncompleteReadError, ValueError) as exc:
        errors[type(exc).__name__] += 1
    finally:
        writer.close()


async def _exporter(port: int, window: Window, trial_id: int, durations: dict[str, list[float]],
                    errors: collections.Counter[str]) -> None:
    reader, writer = await asyncio.open_connection("127.0.0.1", port, limit=1 << 20)
    i = 0
    try:
        while not window.stop.is_set():
            fmt = EXPORT_FORMATS[i % len(EXPORT_FORMATS)]
            i += 1
            t0 = time.perf_counter()
            status = await _http_get(reader, writer, port, f"/api/trials/{trial_id}/export?format={fmt}")
            durations.setdefault(fmt, []).append(time.perf_counter() - t0)
            if status != 200:
                errors[f"export {status}"] += 1
    finally:
        writer.close()


# -- phases -----------------------------------------------------------------------------------
class Server:
    """``sinusim serve`` in a subprocess, with its /api/health loop figures."""

    def __init__(self, *, rate: int, controller: str, data_dir: Path) -> None:
        self.port = _free_port()
        env = {**os.environ, "SINUSIM_INSTRUCTOR_TOKEN": TOKEN}
        self.log = (data_dir / "serve.log").open("w")
        cmd = [sys.executable, "-m", "sinusim.cli", "serve", "--port", str(self.port), "--viser-port", "0",
               "--controller", controller, "--rate", str(rate), "--data-dir", str(data_dir)]
        self.proc = subprocess.Popen(cmd, stdout=self.log, stderr=subprocess.STDOUT, env=env)

    def health(self) -> dict[str, Any]:
        with socket.create_connection(("127.0.0.1", self.port), timeout=120) as s:
            s.sendall(f"GET /api/health HTTP/1.1\r\nHost: 127.0.0.1:{self.port}\r\nConnection: close\r\n\r\n".encode())
            data = b""
            while chunk := s.recv(65536):
                data += chunk
        return json.loads(data.split(b"\r\n\r\n", 1)[1])

    def wait_ready(self, timeout_s: float = 90.0) -> None:
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                self.health()
                return
            except (OSError, ValueError, IndexError):
                if time.monotonic() > deadline or self.proc.poll() is not None:
                    raise SystemExit("sinusim serve did not start") from None
                time.sleep(0.3)

    def cpu_s(self) -> float:
        """CPU time the server process has used [s] (Linux /proc; 0 elsewhere)."""
        try:
            fields = Path(f"/proc/{self.proc.pid}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            return 0.0
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")

    def stop(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(20)
        except subprocess.TimeoutExpired:
            self.proc.kill()
        self.log.close()


def _loop_delta(before: dict[str, Any], after: dict[str, Any], seconds: float) -> dict[str, Any]:
    return {
        "seconds": seconds,
        "deadline_misses": after["loop"]["deadline_misses"] - before["loop"]["deadline_misses"],
        "period_error_p99_ms": round(after["loop"]["period_p99_ms"], 3),
        "compute_p99_ms": round(after["loop"]["compute_p99_ms"], 3),
        "watchdog_tripped": after["loop"]["watchdog"]["tripped"],
        "load_average_1min": round(os.getloadavg()[0], 2),
    }


async def _phase(server: Server, seconds: float, *, clients: int = 0, requests: int = 0, export_trial: int | None = None,
                 rest_paths: list[str] | None = None, during: Callable[[], Any] | None = None) -> dict[str, Any]:
    window = Window()
    telemetry = [Telemetry() for _ in range(clients)]
    latencies: list[float] = []
    errors: collections.Counter[str] = collections.Counter()
    exports: dict[str, list[float]] = {}
    tasks = [asyncio.create_task(_ws_client(server.port, window, t)) for t in telemetry]
    tasks += [asyncio.create_task(_rest_client(server.port, window, rest_paths or [], i, latencies, errors))
              for i in range(requests)]
    if export_trial is not None:
        tasks.append(asyncio.create_task(_exporter(server.port, window, export_trial, exports, errors)))
    await asyncio.sleep(2.0 if clients or requests else 0.5)  # connect and settle
    before = await asyncio.to_thread(server.health)
    cpu0 = server.cpu_s()
    window.start = time.perf_counter()
    window.end = window.start + seconds
    side = asyncio.create_task(asyncio.to_thread(during)) if during is not None else None
    await asyncio.sleep(seconds)
    after = await asyncio.to_thread(server.health)
    cpu = server.cpu_s() - cpu0
    window.stop.set()
    if tasks:
        _, pending = await asyncio.wait(tasks, timeout=30.0)
        for task in pending:
            task.cancel()
    extra = await side if side is not None else None
    out = _loop_delta(before, after, seconds) | {"clients": clients, "requests_in_flight": requests,
                                                 "server_cpu_cores": round(cpu / seconds, 2)}
    if clients:
        rates = sorted(t.frames / seconds for t in telemetry)
        out |= {
            "frames_per_client_hz_min": round(rates[0], 1),
            "frames_per_client_hz_median": round(statistics.median(rates), 1),
            "frame_gap_max_ms": round(max(t.max_gap_s for t in telemetry) * 1e3, 1),
            "telemetry_errors": sorted({t.error for t in telemetry if t.error}),
            "telemetry_close_codes": sorted({t.close_code for t in telemetry if t.close_code}),
        }
    if requests:
        lat = sorted(latencies)
        out |= {"rest_responses": len(lat), "rest_per_s": round(len(lat) / seconds, 1),
                "rest_latency_median_ms": round(statistics.median(lat) * 1e3, 1) if lat else None,
                "rest_latency_p99_ms": round(lat[int(0.99 * (len(lat) - 1))] * 1e3, 1) if lat else None}
    if export_trial is not None:
        out["export_s"] = {fmt: round(statistics.median(v), 2) for fmt, v in exports.items()}
    out["errors"] = dict(errors)
    if extra is not None:
        out["profile"] = extra
    return out


def _profile(pid: int, seconds: float, out_dir: Path) -> dict[str, Any]:
    """``py-spy record --gil`` of the server for ``seconds``: the functions holding the GIL most (own time)."""
    spy = shutil.which("py-spy") or str(Path(sys.executable).with_name("py-spy"))
    if not Path(spy).exists():
        return {"error": "py-spy is not installed (pip install py-spy)"}
    raw = out_dir / "pyspy.txt"
    r = subprocess.run([spy, "record", "--gil", "--threads", "-r", "200", "-d", str(int(seconds)), "-p", str(pid),
                        "-f", "raw", "-o", str(raw), "--nonblocking"], capture_output=True, text=True)
    if r.returncode != 0 or not raw.exists():
        return {"error": (r.stderr or r.stdout).strip().splitlines()[-1:]}
    own: collections.Counter[str] = collections.Counter()
    threads: collections.Counter[str] = collections.Counter()
    total = 0
    for line in raw.read_text().splitlines():
        stack, _, count = line.rpartition(" ")
        frames = stack.split(";")
        n = int(count)
        total += n
        threads[frames[0] if frames else "?"] += n
        leaf = frames[-1]
        own[leaf.split(" (")[0] + " (" + leaf.split("/")[-1] if "/" in leaf else leaf] += n
    return {"samples_holding_gil": total,
            "by_thread_percent": {k: round(100 * v / total, 1) for k, v in threads.most_common(8)},
            "top_own_percent": {k: round(100 * v / total, 1) for k, v in own.most_common(15)}}


def targets(report: dict[str, Any]) -> dict[str, Any]:
    """Issue #16's targets: misses under load <= 2x idle, every client >= 50 frames/s, export stall <= 50 ms."""
    idle, load = report["idle"]["deadline_misses"], report["load"]["deadline_misses"]
    stall_ms = report["export"]["frame_gap_max_ms"] - report["probe"]["frame_gap_max_ms"]
    return {
        "miss_ratio": round(load / max(idle, 1), 2),
        "miss_ratio_met": load <= 2 * max(idle, 1),
        "frames_per_client_hz_min": report["load"]["frames_per_client_hz_min"],
        "frames_met": report["load"]["frames_per_client_hz_min"] >= 50.0,
        "export_stall_ms": round(stall_ms, 1),
        "export_stall_met": stall_ms <= 50.0,
    }


def run_load(*, clients: int = 200, requests: int = 500, seconds: float = 20.0, rate: int = 200,
             controller: str = "qmm-du-rt", trial_s: float = 600.0, profile: bool = False, niceness: int = 10,
             progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """All four phases against one server; the report (see the module).

    ``niceness`` is added to this process's (the load generator's) after the server starts; it cannot be
    undone, so a caller that goes on running other work (the test suite) passes 0.
    """
    say = progress or (lambda _msg: None)
    with tempfile.TemporaryDirectory() as tmp:
        data_dir = Path(tmp)
        say(f"seeding a {trial_s:g} s trial")
        trial_id = _seed_trial(data_dir, seconds=trial_s, rate_hz=rate)
        server = Server(rate=rate, controller=controller, data_dir=data_dir)
        if niceness:
            with contextlib.suppress(PermissionError, OSError):
                os.nice(niceness)  # the generator yields the CPU to the server
        try:
            server.wait_ready()
            time.sleep(2.0)
            paths = [p.format(trial=trial_id) for p in REST_PATHS]

            async def phases() -> dict[str, Any]:
                out: dict[str, Any] = {}
                say("idle")
                out["idle"] = await _phase(server, seconds)
                say("probe")
                out["probe"] = await _phase(server, seconds, clients=1)
                say("export")
                out["export"] = await _phase(server, seconds, clients=1, export_trial=trial_id)
                say(f"load: {clients} telemetry clients, {requests} REST requests in flight")
                spy = (lambda: _profile(server.proc.pid, seconds - 1, data_dir)) if profile else None
                out["load"] = await _phase(server, seconds, clients=clients, requests=requests, rest_paths=paths,
                                           during=spy)
                return out

            report = asyncio.run(phases())
        finally:
            server.stop()
    report = {"rate_hz": rate, "controller": controller, "trial_samples": int(trial_s * rate),
              "rest_paths": list(REST_PATHS), **report}
    report["targets"] = targets(report)
    return report


def format_load(report: dict[str, Any]) -> str:
    """A few lines per phase and the targets."""
    lines = [f"load test at {report['rate_hz']} Hz, controller {report['controller']}, "
             f"{report['trial_samples']} samples exported"]
    for phase in ("idle", "probe", "export", "load"):
        row = report[phase]
        text = (f"  {phase:7s} misses {row['deadline_misses']:5d}  period p99 {row['period_error_p99_ms']:7.2f} ms"
                f"  server CPU {row['server_cpu_cores']:.2f} cores  load avg {row['load_average_1min']:.1f}")
        if "frames_per_client_hz_min" in row:
            text += (f"  frames/client min {row['frames_per_client_hz_min']:5.1f} Hz  "
                     f"max gap {row['frame_gap_max_ms']:6.1f} ms")
        if row.get("rest_responses"):
            text += (f"  REST {row['rest_per_s']:.0f}/s median {row['rest_latency_median_ms']:.0f} ms "
                     f"p99 {row['rest_latency_p99_ms']:.0f} ms")
        lines.append(text + (f"  errors {row['errors']}" if row["errors"] else ""))
    t = report["targets"]
    lines.append(f"  targets: misses x{t['miss_ratio']} of idle ({'met' if t['miss_ratio_met'] else 'NOT met'}), "
                 f"frames/client min {t['frames_per_client_hz_min']} Hz ({'met' if t['frames_met'] else 'NOT met'}), "
                 f"export stall {t['export_stall_ms']} ms ({'met' if t['export_stall_met'] else 'NOT met'})")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clients", type=int, default=200)
    parser.add_argument("--requests", type=int, default=500)
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--rate", type=int, choices=(200, 1000), default=200)
    parser.add_argument("--controller", default="qmm-du-rt")
    parser.add_argument("--trial-s", type=float, default=600.0, help="length of the exported trial [s]")
    parser.add_argument("--profile", action="store_true", help="py-spy --gil profile of the load phase")
    args = parser.parse_args(argv)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    report = run_load(clients=args.clients, requests=args.requests, seconds=args.seconds, rate=args.rate,
                      controller=args.controller, trial_s=args.trial_s, profile=args.profile,
                      progress=lambda m: print(f"load: {m}", file=sys.stderr, flush=True))
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()

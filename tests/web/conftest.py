"""Fixtures for the browser tests: the real ``sinusim serve``, Chromium, a PNG decoder."""

from __future__ import annotations

import json
import os
import re
import shutil
import struct
import subprocess
import sys
import time
import urllib.error
import urllib.request
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from tests.helpers import free_port

REPO = Path(__file__).resolve().parents[2]
SCREENSHOTS = REPO / "artifacts" / "screenshots"
#: The screenshots the docs show are refreshed only on request (``SINUSIM_DOCS_SCREENSHOTS=1``), so that an
#: ordinary test run leaves the tracked files alone; otherwise they go with the other artifacts.
DOCS_IMG = REPO / "docs" / "img" if os.environ.get("SINUSIM_DOCS_SCREENSHOTS") == "1" else SCREENSHOTS / "docs"
TOKEN = "browser-test-token"
CHROMIUM_ARGS = [
    "--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
    "--disable-sync", "--no-first-run", "--disable-quic",
]
#: How long the server may take to answer /api/health on a loaded 2-core box [s].
SERVER_START_S = 60.0


@dataclass(frozen=True)
class Server:
    """A running ``sinusim serve``: its base URL and the instructor token."""

    base: str
    token: str

    def request(self, method: str, path: str, body: Any = None, *, auth: bool = False) -> Any:
        """One JSON API call; returns the parsed answer (None for 204)."""
        headers = {"Content-Type": "application/json"}
        if auth:
            headers["Authorization"] = f"Bearer {self.token}"
        data = None if body is None else json.dumps(body).encode()
        req = urllib.request.Request(self.base + path, data=data, method=method, headers=headers)
        with urllib.request.urlopen(req, timeout=10) as resp:
            raw = resp.read()
        return json.loads(raw) if raw else None

    def status_of(self, method: str, path: str) -> int:
        """The HTTP status of a call (errors included)."""
        try:
            with urllib.request.urlopen(urllib.request.Request(self.base + path, method=method), timeout=10) as resp:
                return int(resp.status)
        except urllib.error.HTTPError as exc:
            return int(exc.code)


class Console:
    """Console errors and uncaught exceptions of one page; ``expected`` matches the errors a test provokes."""

    def __init__(self, page: Any, expected: re.Pattern[str]) -> None:
        self.errors: list[str] = []
        self.expected = expected
        page.on("console", lambda msg: self.errors.append(msg.text) if msg.type == "error" else None)
        page.on("pageerror", lambda exc: self.errors.append(f"pageerror: {exc}"))

    def unexpected(self) -> list[str]:
        """The errors the test did not provoke."""
        return [e for e in self.errors if not self.expected.search(e)]


class ServeProcess:
    """``sinusim serve`` as a subprocess on fixed ports and a data dir, so that it can be killed and started again."""

    def __init__(self, data_dir: Path, *, controller: str | None = None, extra_args: tuple[str, ...] = ()) -> None:
        self.data_dir = data_dir
        self.port, self.viser_port = free_port(), free_port()
        self.controller = controller
        self.extra_args = extra_args
        self.log = data_dir / "serve.log"
        self.proc: subprocess.Popen[bytes] | None = None
        self.server = Server(f"http://127.0.0.1:{self.port}", TOKEN)

    def start(self) -> Server:
        env = {**os.environ, "SINUSIM_INSTRUCTOR_TOKEN": TOKEN}
        cmd = [
            sys.executable, "-m", "sinusim.cli", "serve", "--port", str(self.port), "--viser-port", str(self.viser_port),
            *(("--controller", self.controller) if self.controller else ()), "--data-dir", str(self.data_dir),
            *self.extra_args,
        ]
        with self.log.open("ab") as out:
            self.proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=out, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + SERVER_START_S
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                pytest.fail(f"sinusim serve exited with {self.proc.returncode}:\n{self.log.read_text()[-3000:]}")
            try:
                self.server.request("GET", "/api/health")
                return self.server
            except OSError:
                time.sleep(0.3)
        pytest.fail(f"sinusim serve did not answer within {SERVER_START_S} s:\n{self.log.read_text()[-3000:]}")

    def kill(self) -> None:
        """SIGKILL, as a crash or a pulled plug would end it."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()

    def stop(self) -> None:
        if self.proc is None or self.proc.poll() is not None:
            return
        self.proc.terminate()
        try:
            self.proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


@pytest.fixture(scope="module")
def serve(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServeProcess]:
    """The real server on free ports with a temporary data dir, the sim device and the default controller.

    The shipped default (qmm-du-rt), not a baseline: the screenshots the docs show are of what users get.
    """
    process = ServeProcess(tmp_path_factory.mktemp("data"))
    process.start()
    try:
        yield process
    finally:
        process.stop()


@pytest.fixture(scope="module")
def server(serve: ServeProcess) -> Server:
    """The running server of ``serve``."""
    return serve.server


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    """Debian's Chromium driven by Playwright (skips when it is not installed)."""
    executable = shutil.which("chromium")
    if executable is None:
        pytest.skip("chromium is not on PATH (apt-get install chromium)")
    sync_api = pytest.importorskip("playwright.sync_api")
    with sync_api.sync_playwright() as pw:
        chromium = pw.chromium.launch(executable_path=executable, args=CHROMIUM_ARGS)
        yield chromium
        chromium.close()


@pytest.fixture(scope="module")
def rig(server: Server) -> Server:
    """The running server with the simulated operator in interactive mode and no push."""
    set_operator(server, mode="interactive", push_n=0.0)
    return server


@pytest.fixture(scope="session")
def screenshots() -> Path:
    """``artifacts/screenshots/`` (gitignored)."""
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    return SCREENSHOTS


def decode_png(data: bytes) -> tuple[int, int, int, bytes]:
    """(width, height, channels, raw pixel bytes) of an 8-bit RGB/RGBA, non-interlaced PNG."""
    assert data[:8] == b"\x89PNG\r\n\x1a\n", "not a PNG"
    pos, idat, header = 8, bytearray(), b""
    while pos < len(data):
        (length,) = struct.unpack(">I", data[pos : pos + 4])
        kind, body = data[pos + 4 : pos + 8], data[pos + 8 : pos + 8 + length]
        if kind == b"IHDR":
            header = body
        elif kind == b"IDAT":
            idat += body
        pos += 12 + length
    width, height, depth, color_type, _, _, interlace = struct.unpack(">IIBBBBB", header)
    assert depth == 8 and color_type in (2, 6) and interlace == 0, "unsupported PNG format"
    channels = 3 if color_type == 2 else 4
    raw, stride = zlib.decompress(bytes(idat)), width * channels
    out, prev = bytearray(), bytearray(stride)
    for y in range(height):
        filt, line = raw[y * (stride + 1)], bytearray(raw[y * (stride + 1) + 1 : (y + 1) * (stride + 1)])
        for i in range(stride):
            a = line[i - channels] if i >= channels else 0
            b, c = prev[i], prev[i - channels] if i >= channels else 0
            if filt == 1:
                line[i] = (line[i] + a) & 0xFF
            elif filt == 2:
                line[i] = (line[i] + b) & 0xFF
            elif filt == 3:
                line[i] = (line[i] + (a + b) // 2) & 0xFF
            elif filt == 4:
                p = a + b - c
                pa, pb, pc = abs(p - a), abs(p - b), abs(p - c)
                line[i] = (line[i] + (a if pa <= pb and pa <= pc else b if pb <= pc else c)) & 0xFF
        out += line
        prev = line
    return width, height, channels, bytes(out)


def pixels(data: bytes) -> list[tuple[int, int, int]]:
    """The RGB pixels of a PNG, row by row."""
    width, height, channels, raw = decode_png(data)
    return [tuple(raw[i : i + 3]) for i in range(0, width * height * channels, channels)]  # type: ignore[misc]


#: How long one screenshot of the embedded 3-D scene may wait for the page [ms]: the scene's software WebGL can
#: stall the renderer for many seconds on a loaded 2-core box, and a poll of the scene then simply tries again.
SCENE_SHOT_TIMEOUT_MS = 10_000


def scene_pixels(page: Any) -> list[tuple[int, int, int]] | None:
    """The RGB pixels of the embedded 3-D scene, or None when the renderer was too busy to take them."""
    from playwright.sync_api import TimeoutError as PlaywrightTimeoutError

    try:
        return pixels(page.locator("#scene-frame").screenshot(timeout=SCENE_SHOT_TIMEOUT_MS))
    except PlaywrightTimeoutError:
        return None


def set_operator(server: Server, **changes: Any) -> None:
    """Change fields of the simulated operator (``PUT /api/params/operator``, the rest as they are)."""
    operator = server.request("GET", "/api/params")["operator"]
    server.request("PUT", "/api/params/operator", {**operator, **changes}, auth=True)

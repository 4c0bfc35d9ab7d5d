"""Start-up errors of ``sinusim serve`` (#16 item 11): one line saying what to do, a non-zero exit."""

from __future__ import annotations

import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from tests.helpers import free_port

SERVE = [sys.executable, "-m", "sinusim.cli", "serve", "--controller", "pd"]


def _serve(*args: str, timeout_s: float = 60.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*SERVE, *args], capture_output=True, text=True, timeout=timeout_s,
                          env={"PATH": "/usr/bin:/bin", "SINUSIM_INSTRUCTOR_TOKEN": "startup-test-token-123"})


def _errors(text: str) -> list[str]:
    return [line for line in text.splitlines() if "ERROR" in line or "error:" in line]


@pytest.mark.parametrize("under", ["", "sub"])
def test_an_unusable_data_dir_is_one_line(tmp_path: Path, under: str) -> None:
    (tmp_path / "data").write_text("a file, not a directory")
    target = tmp_path / "data" / under if under else tmp_path / "data"
    r = _serve("--port", str(free_port()), "--viser-port", "0", "--data-dir", str(target))
    assert r.returncode != 0 and "Traceback" not in r.stderr + r.stdout
    errors = _errors(r.stderr)
    assert len(errors) == 1 and "--data-dir" in errors[0] and "choose another" in errors[0], r.stderr


@pytest.mark.parametrize("flag", ["--port", "--viser-port"])
def test_an_out_of_range_port_is_one_line(tmp_path: Path, flag: str) -> None:
    r = _serve(flag, "70000", "--data-dir", str(tmp_path))
    assert r.returncode == 2 and "Traceback" not in r.stderr
    errors = _errors(r.stderr)
    assert len(errors) == 1 and "70000" in errors[0] and "0-65535" in errors[0], r.stderr


def test_an_unreadable_token_file_is_one_line(tmp_path: Path) -> None:
    (tmp_path / "instructor_token").write_text("a-token-others-can-read-000\n")
    (tmp_path / "instructor_token").chmod(0o644)
    r = subprocess.run([*SERVE, "--port", str(free_port()), "--viser-port", "0", "--data-dir", str(tmp_path)],
                       capture_output=True, text=True, timeout=60, env={"PATH": "/usr/bin:/bin"})
    assert r.returncode == 2 and "Traceback" not in r.stderr
    errors = _errors(r.stderr)
    assert len(errors) == 1 and "chmod 600" in errors[0] and "a-token-others" not in r.stderr


@pytest.mark.slow
def test_a_busy_scene_port_logs_and_serves_the_real_url(tmp_path: Path) -> None:
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        scene_port, port = busy.getsockname()[1], free_port()
        log = tmp_path / "serve.log"
        with log.open("w") as out:
            proc = subprocess.Popen([*SERVE, "--port", str(port), "--viser-port", str(scene_port),
                                     "--data-dir", str(tmp_path / "d")], stdout=out, stderr=subprocess.STDOUT,
                                    env={"PATH": "/usr/bin:/bin", "SINUSIM_INSTRUCTOR_TOKEN": "startup-test-token"})
        try:
            url = None
            deadline = time.monotonic() + 60
            while url is None and time.monotonic() < deadline and proc.poll() is None:
                try:
                    url = httpx.get(f"http://127.0.0.1:{port}/api/health", timeout=2).json()["viser_url"]
                except httpx.HTTPError:
                    time.sleep(0.3)
            assert url is not None, log.read_text()
            assert not url.endswith(f":{scene_port}")
            text = log.read_text()
            assert f"3-D scene {url}" in text and f"port {scene_port} is busy" in text
            assert f":{scene_port}/" not in text.replace(f"port {scene_port} is busy", "")
        finally:
            proc.terminate()
            proc.wait(20)


@pytest.mark.slow
def test_a_second_serve_of_the_same_station_exits_and_leaves_the_first_alone(tmp_path: Path) -> None:
    """QA H1: the same command typed again (same data dir, same port) must not abort the first server's trial."""
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    log = tmp_path / "first.log"
    with log.open("w") as out:
        first = subprocess.Popen([*SERVE, "--port", str(port), "--viser-port", "0", "--data-dir", str(tmp_path / "d"),
                                  "--station", "rig-1"], stdout=out, stderr=subprocess.STDOUT,
                                 env={"PATH": "/usr/bin:/bin", "SINUSIM_INSTRUCTOR_TOKEN": "startup-test-token-123"})
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and first.poll() is None:
            try:
                if httpx.get(f"{url}/api/health", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                time.sleep(0.3)
        trial = httpx.post(f"{url}/api/trials", json={"subject": "dup"}).json()["id"]
        assert httpx.post(f"{url}/api/trials/{trial}/start").status_code == 200, log.read_text()
        second = _serve("--port", str(port), "--viser-port", "0", "--data-dir", str(tmp_path / "d"),
                        "--station", "rig-1")
        assert second.returncode == 2 and "Traceback" not in second.stderr + second.stdout
        errors = _errors(second.stderr)
        assert len(errors) == 1, second.stderr
        assert f"by process {first.pid}" in errors[0] and str(tmp_path / "d") in errors[0] and "'rig-1'" in errors[0]
        assert "recover" not in second.stderr and "aborted" not in second.stderr
        record = httpx.get(f"{url}/api/trials/{trial}").json()
        assert record["state"] == "running" and record["events"][-1]["kind"] == "started"
        stations = httpx.get(f"{url}/api/stations").json()["items"]
        assert [(s["name"], s["online"], s["url"]) for s in stations] == [("rig-1", True, f"{url}/")]
        stopped = httpx.post(f"{url}/api/trials/{trial}/stop")
        assert stopped.status_code == 200 and stopped.json()["state"] == "completed"
    finally:
        first.terminate()
        first.wait(20)

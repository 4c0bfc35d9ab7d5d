"""``sinusim serve`` as a subprocess: early spec errors, and a kill -9 mid-trial loses < 100 ms."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from datetime import datetime
from pathlib import Path

import httpx
import pytest

from sinusim.cli.main import main
from tests.helpers import free_port, wait_until


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--device", "phantom"], "unknown haptic device"),
        (["--force-sensor", "serial:"], "missing port"),
        (["--device", "falcon", "--force-sensor", "sim"], "needs --device sim"),
    ],
)
def test_bad_specs_exit_2_with_one_line(args: list[str], message: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["serve", *args]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1


def _serve(data_dir: Path, port: int, *extra: str) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        [sys.executable, "-m", "sinusim.cli", "serve", "--port", str(port), "--viser-port", "0",
         "--controller", "pd", "--data-dir", str(data_dir), *extra],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env={**os.environ, "SINUSIM_INSTRUCTOR_TOKEN": "t"},
    )


def _up(url: str) -> bool:
    try:
        return httpx.get(f"{url}/api/health", timeout=1.0).status_code == 200
    except httpx.HTTPError:
        return False


@pytest.mark.slow
def test_kill_9_mid_trial_keeps_samples_and_restart_aborts_it(tmp_path: Path, store_url: str) -> None:
    """On both engines (the default SQLite file, and PostgreSQL with --store)."""
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    store = ("--store", store_url) if store_url.startswith("postgresql") else ()
    proc = _serve(tmp_path, port, *store)
    try:
        assert wait_until(lambda: _up(url), 90.0, 0.1), proc.stderr.read().decode() if proc.poll() else "no start"
        trial = httpx.post(f"{url}/api/trials", json={"subject": "kill"}).json()
        httpx.post(f"{url}/api/trials/{trial['id']}/start").raise_for_status()
        time.sleep(3.0)
        killed_at = time.time()
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    proc = _serve(tmp_path, port, *store)
    try:
        assert wait_until(lambda: _up(url), 90.0, 0.1)
        record = httpx.get(f"{url}/api/trials/{trial['id']}").json()
        assert record["state"] == "aborted"
        assert record["events"][-1]["detail"] == "server restarted while running"
        assert record["metrics"] is not None and record["metrics"]["rate_hz"] == 200.0  # from its samples
        rows = httpx.get(f"{url}/api/trials/{trial['id']}/samples").json()["rows"]
        assert len(rows) == record["sample_count"] > 300
        last_sample_wall = datetime.fromisoformat(record["started_at"]).timestamp() + rows[-1][0]
        lost_s = killed_at - last_sample_wall
        assert -0.05 < lost_s < 0.1, f"lost {lost_s * 1e3:.0f} ms of samples"
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()


def test_missing_falcon_exits_2_naming_the_fix(tmp_path: Path) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "sinusim.cli", "serve", "--device", "falcon", "--force-sensor", "replay:controller/simulation/data/fast.csv",
         "--port", str(free_port()), "--viser-port", "0", "--data-dir", str(tmp_path)],
        capture_output=True, text=True, timeout=120, cwd=Path(__file__).resolve().parents[2],
    )
    assert proc.returncode == 2
    errors = [line for line in proc.stderr.splitlines() if "ERROR" in line]
    assert len(errors) == 1 and "no Novint Falcon found" in errors[0] and "udev" in errors[0]
    assert "Traceback" not in proc.stderr


def test_a_controller_too_slow_for_the_rate_exits_2_naming_the_fix(tmp_path: Path) -> None:
    """The cvxpy reference takes tens of ms a step: at 1 kHz the rig would only ever hold the force at zero."""
    proc = subprocess.run(
        [sys.executable, "-m", "sinusim.cli", "serve", "--rate", "1000", "--controller", "qmm-du",
         "--port", str(free_port()), "--viser-port", "0", "--data-dir", str(tmp_path)],
        capture_output=True, text=True, timeout=120, env={**os.environ, "SINUSIM_INSTRUCTOR_TOKEN": "t"},
    )
    assert proc.returncode == 2
    errors = [line for line in proc.stderr.splitlines() if "ERROR" in line]
    assert len(errors) == 1 and "qmm-du takes" in errors[0] and "1 ms tick of the 1000 Hz loop" in errors[0]
    assert "--rate 200" in errors[0] and "Traceback" not in proc.stderr

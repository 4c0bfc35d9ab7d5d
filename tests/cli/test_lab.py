"""Two ``sinusim serve`` stations on one PostgreSQL: one instructor view, no sample lost or crossed, a kill -9."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
from sqlalchemy import select

from sinusim.server.storage import open_store
from sinusim.server.storage.tables import events
from tests.helpers import free_port, wait_until


def _station(name: str, store: str, data_dir: Path, port: int) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        [sys.executable, "-m", "sinusim.cli", "serve", "--port", str(port), "--viser-port", "0", "--controller", "pd",
         "--data-dir", str(data_dir), "--store", store, "--station", name],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env={**os.environ, "SINUSIM_INSTRUCTOR_TOKEN": "t"})


def _up(url: str) -> bool:
    try:
        return httpx.get(f"{url}/api/health", timeout=2.0).status_code == 200
    except httpx.HTTPError:
        return False


def _stop(proc: subprocess.Popen[bytes]) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()


def _check_stream(rows: list[list[float]], *, duration_s: float | None) -> None:
    """One trial's samples in step order: time strictly increasing (two interleaved streams are not), no hole
    longer than a stalled host explains, and (stopped cleanly) nothing missing at the end."""
    times = [r[0] for r in rows]
    gaps = [b - a for a, b in zip(times, times[1:])]
    assert min(gaps) > 0, "two streams interleaved, or a sample repeated"
    assert max(gaps) < 1.0, f"a hole of {max(gaps) * 1e3:.0f} ms in the samples"
    if duration_s is not None:
        assert duration_s - times[-1] < 0.3, f"the last {(duration_s - times[-1]) * 1e3:.0f} ms are missing"


@pytest.mark.slow
def test_two_stations_on_one_postgresql(tmp_path: Path, pg_cluster) -> None:  # type: ignore[no-untyped-def]
    store = pg_cluster.create_database()
    ports = {"rig-1": free_port(), "rig-2": free_port()}
    urls = {name: f"http://127.0.0.1:{port}" for name, port in ports.items()}
    procs = {name: _station(name, store, tmp_path / name, port) for name, port in ports.items()}
    try:
        for name, url in urls.items():
            assert wait_until(lambda: _up(url), 120.0, 0.2), f"{name} did not start"
        trials = {}
        for name, url in urls.items():
            trial = httpx.post(f"{url}/api/trials", json={"subject": f"trainee of {name}"}).json()
            assert httpx.post(f"{url}/api/trials/{trial['id']}/start").status_code == 200
            trials[name] = trial["id"]
        view = httpx.get(f"{urls['rig-1']}/api/stations").json()["items"]
        assert [(s["name"], s["online"], s["trial"]["state"], s["trial"]["subject"]) for s in view] == [
            ("rig-1", True, "running", "trainee of rig-1"), ("rig-2", True, "running", "trainee of rig-2")]
        assert {t["id"] for t in httpx.get(f"{urls['rig-2']}/api/trials").json()["items"]} == set(trials.values())
        time.sleep(3.0)
        procs["rig-2"].send_signal(signal.SIGKILL)
        procs["rig-2"].wait(10)
        count_1 = httpx.get(f"{urls['rig-1']}/api/trials/{trials['rig-1']}").json()["sample_count"]
        assert wait_until(lambda: httpx.get(f"{urls['rig-1']}/api/trials/{trials['rig-1']}").json()["sample_count"]
                          > count_1 + 100, 10.0), "rig-1 stopped recording when rig-2 died"
        assert wait_until(lambda: not next(s for s in httpx.get(f"{urls['rig-1']}/api/stations").json()["items"]
                                           if s["name"] == "rig-2")["online"], 20.0, 0.5)
        procs["rig-2"] = _station("rig-2", store, tmp_path / "rig-2", ports["rig-2"])
        assert wait_until(lambda: _up(urls["rig-2"]), 120.0, 0.2)
        killed = httpx.get(f"{urls['rig-2']}/api/trials/{trials['rig-2']}").json()
        assert killed["state"] == "aborted" and killed["events"][-1]["detail"] == "server restarted while running"
        assert killed["sample_count"] > 300 and killed["metrics"] is not None
        live = httpx.get(f"{urls['rig-1']}/api/trials/{trials['rig-1']}").json()
        assert live["state"] == "running"  # the other station's restart left it alone
        stopped = httpx.post(f"{urls['rig-1']}/api/trials/{trials['rig-1']}/stop").json()
        assert stopped["state"] == "completed"
        for name, trial_id in trials.items():
            record = httpx.get(f"{urls['rig-1']}/api/trials/{trial_id}").json()
            rows = httpx.get(f"{urls['rig-1']}/api/trials/{trial_id}/samples").json()["rows"]
            assert len(rows) == record["sample_count"] and record["station"] == name
            _check_stream(rows, duration_s=record["duration_s"] if name == "rig-1" else None)
    finally:
        for proc in procs.values():
            _stop(proc)
    check = open_store(store, station="check")
    with check.engine.connect() as conn:
        for name, trial_id in trials.items():
            stations = set(conn.execute(select(events.c.station).where(events.c.trial_id == trial_id)).scalars())
            assert stations == {name}, "an event recorded by the wrong station"

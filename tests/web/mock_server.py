"""A throwaway stand-in for ``sinusim serve`` to develop the dashboard against.

Implements the routes of ``docs/API.md`` minimally, with a toy 100 Hz
"rig" (the tool moves with the push, the tissue fractures at 3 N). Not used
by the tests, which run the real server. Run:
``.venv/bin/python tests/web/mock_server.py --port 8765 [--viser-port 8766]``.
"""

from __future__ import annotations

import argparse
import asyncio
import io
import json
import threading
import time
import zipfile
from datetime import datetime, timezone
from typing import Any

import uvicorn
from fastapi import Body, Depends, FastAPI, Header, HTTPException, WebSocket
from fastapi.responses import FileResponse, Response
from fastapi.staticfiles import StaticFiles
from pydantic import ValidationError

from controller.params import GROUPS, RigParams

TOKEN = "mock-token"
STATIC = __file__.rsplit("/tests/", 1)[0] + "/web/static"
FIELDS = ["t", "position_m", "reference_m", "force_n", "u_n", "region", "phase", "tissue_force_n"]


class Rig:
    """The toy rig: a 100 Hz thread integrating position from the push."""

    def __init__(self) -> None:
        self.params = RigParams()
        self.lock = threading.Lock()
        self.t0 = time.monotonic()
        self.position = -0.015
        self.force = 0.0
        self.fractured = False
        self.samples: list[list[Any]] = []
        self.trial_id: int | None = None
        self.frame: dict[str, Any] = {}
        threading.Thread(target=self.run, daemon=True).start()

    def run(self) -> None:
        """Step the toy dynamics forever."""
        seq = 0
        while True:
            time.sleep(0.01)
            with self.lock:
                op = self.params.operator
                target = op.push_n if op.mode == "interactive" else min(4.0, 0.5 * (time.monotonic() - self.t0))
                self.force += max(-0.04, min(0.04, target - self.force))
                depth = self.position + 0.005
                stiff = 0.0 if depth < 0 or self.fractured else 300.0 * depth
                self.position += 0.01 * 0.02 * max(0.0, self.force - stiff) - (0.0002 if self.force < 0.05 else 0)
                self.position = max(-0.015, min(0.05, self.position))
                if stiff > 3.0:
                    self.fractured = True
                phase = "fractured" if self.fractured else ("loading" if depth > 0 else "no_contact")
                seq += 1
                t = time.monotonic() - self.t0
                self.frame = {
                    "type": "frame", "seq": seq, "t": t, "force_n": self.force, "reference_m": self.position + 0.0003,
                    "position_m": self.position, "u_n": 0.2, "region": 2 if self.fractured else int(depth > 0),
                    "phase": phase, "fracture": self.fractured, "solve_ms": 0.1, "trial_id": self.trial_id,
                    "tissue_force_n": stiff,
                }
                if self.trial_id is not None:
                    self.samples.append([self.frame[k] for k in FIELDS])

    def reset(self, trial_id: int | None) -> None:
        """Start a new run for ``trial_id``."""
        with self.lock:
            self.t0, self.position, self.force, self.fractured = time.monotonic(), -0.015, 0.0, False
            self.samples, self.trial_id = [], trial_id


rig = Rig()
trials: dict[int, dict[str, Any]] = {}
presets: dict[str, dict[str, Any]] = {}
app = FastAPI()
app.mount("/static", StaticFiles(directory=STATIC), name="static")


def instructor(authorization: str = Header("")) -> None:
    """Require the mock instructor token."""
    if authorization != f"Bearer {TOKEN}":
        raise HTTPException(401, "instructor token required")


def now() -> str:
    """The current UTC time, ISO 8601."""
    return datetime.now(timezone.utc).isoformat()


@app.get("/")
def index() -> FileResponse:
    """The dashboard."""
    return FileResponse(STATIC + "/index.html")


@app.get("/api/auth/check", dependencies=[Depends(instructor)])
def auth_check() -> dict[str, bool]:
    """200 with the token."""
    return {"instructor": True}


@app.get("/api/health")
def health() -> dict[str, Any]:
    """Fixed health with the current trial."""
    running = next((t for t in trials.values() if t["state"] in ("pending", "running")), None)
    return {
        "status": "ok",
        "loop": {"rate_hz": 100.0, "period_p99_ms": 0.4, "compute_p99_ms": 0.2, "deadline_misses": 0,
                 "consecutive_misses": 0, "watchdog": {"tripped": False, "reason": ""}},
        "device": {"kind": "sim", "state": "ok", "reason": ""},
        "sensor": {"kind": "sim", "state": "ok", "reason": "", "age_ms": 3.0},
        "controller": {"name": "pd", "model": "derived", "solves": 10, "fallbacks": 0, "solve_ms_p99": 0.1, "last_status": "ok"},
        "redesign": {"state": "idle", "progress": 0, "error": ""},
        "trial": {"id": running["id"], "state": running["state"]} if running else None,
        "safety": "",
        "viser_url": app.state.viser_url,
    }


@app.get("/api/params")
def params() -> dict[str, Any]:
    """Current params."""
    return rig.params.model_dump()


@app.get("/api/params/schema")
def schema() -> dict[str, Any]:
    """Schema of RigParams."""
    return RigParams.model_json_schema()


@app.get("/api/params/defaults")
def defaults() -> dict[str, Any]:
    """Paper defaults."""
    return RigParams().model_dump()


@app.put("/api/params/{group}", dependencies=[Depends(instructor)])
def put_group(group: str, body: dict[str, Any] = Body(...)) -> dict[str, Any]:
    """Validate and apply one group."""
    if group not in GROUPS:
        raise HTTPException(404, "no such group")
    try:
        model = GROUPS[group].model_validate(body)
    except ValidationError as exc:
        raise HTTPException(422, [{"loc": ["body", *e["loc"]], "msg": e["msg"], "type": e["type"]} for e in exc.errors()])
    with rig.lock:
        rig.params = rig.params.model_copy(update={group: model})
    return {"group": group, "applied": "now", "params": model.model_dump()}


@app.get("/api/presets")
def list_presets() -> list[dict[str, Any]]:
    """Preset names."""
    return [{"name": n, "created_at": p["created_at"]} for n, p in presets.items()]


@app.put("/api/presets/{name}", dependencies=[Depends(instructor)])
def save_preset(name: str) -> dict[str, Any]:
    """Save the current params."""
    presets[name] = {"created_at": now(), "params": rig.params.model_dump()}
    return {"name": name, "created_at": presets[name]["created_at"]}


@app.get("/api/presets/{name}")
def get_preset(name: str) -> dict[str, Any]:
    """One preset's params."""
    return presets[name]["params"]


@app.post("/api/presets/{name}/load", dependencies=[Depends(instructor)])
def load_preset(name: str) -> dict[str, Any]:
    """Apply a preset."""
    rig.params = RigParams.model_validate(presets[name]["params"])
    return rig.params.model_dump()


@app.delete("/api/presets/{name}", dependencies=[Depends(instructor)], status_code=204)
def delete_preset(name: str) -> None:
    """Delete a preset."""
    presets.pop(name, None)


@app.post("/api/trials", status_code=201)
def create_trial(body: dict[str, Any] = Body(...)) -> dict[str, Any]:
    """A pending trial."""
    tid = max(trials, default=0) + 1
    trials[tid] = {"id": tid, "state": "pending", "created_at": now(), "started_at": None, "ended_at": None,
                   "params": rig.params.model_dump(), "events": [], "metrics": None, "sample_count": 0,
                   "subject": body.get("subject", ""), "condition": body.get("condition", ""), "notes": body.get("notes", "")}
    return trials[tid]


@app.post("/api/trials/{tid}/start")
def start_trial(tid: int) -> dict[str, Any]:
    """Start the rig for ``tid``."""
    if any(t["state"] == "running" for t in trials.values()):
        raise HTTPException(409, "another trial runs")
    rig.reset(tid)
    trials[tid].update(state="running", started_at=now())
    return trials[tid]


@app.post("/api/trials/{tid}/{action}")
def end_trial(tid: int, action: str) -> dict[str, Any]:
    """Stop or abort with toy metrics."""
    rows = list(rig.samples)
    rig.reset(None)
    frac = next((r for r in rows if r[6] == "fractured"), None)
    trials[tid].update(
        state="completed" if action == "stop" else "aborted", ended_at=now(), samples=rows, sample_count=len(rows),
        metrics={"rmsd_percent": 2.5, "peak_force_n": max((r[3] for r in rows), default=0), "fracture_detected": bool(frac),
                 "fracture_time_s": frac[0] if frac else None, "fracture_force_n": frac[3] if frac else None,
                 "plunge_depth_mm": 4.2 if frac else None, "max_abs_u": 0.2, "u_max": 10, "constraint_violations": 0,
                 "solve_ms_median": 0.1, "solve_ms_p99": 0.2, "fallbacks": 0, "controller": "pd", "model": "derived",
                 "rate_hz": 100.0},
    )
    return public(trials[tid])


def public(trial: dict[str, Any]) -> dict[str, Any]:
    """A trial without its samples."""
    return {k: v for k, v in trial.items() if k != "samples"}


@app.get("/api/trials")
def list_trials(subject: str = "", state: str = "", offset: int = 0, limit: int = 50) -> dict[str, Any]:
    """Filtered trials, newest first."""
    items = [public(t) for t in reversed(trials.values())
             if (not subject or t["subject"] == subject) and (not state or t["state"] == state)]
    return {"items": items[offset:offset + limit], "total": len(items)}


@app.get("/api/trials/{tid}")
def get_trial(tid: int) -> dict[str, Any]:
    """One trial."""
    if tid not in trials:
        raise HTTPException(404, "no such trial")
    return public(trials[tid])


@app.get("/api/trials/{tid}/samples")
def samples(tid: int, every: int = 1) -> dict[str, Any]:
    """Decimated samples."""
    return {"fields": FIELDS, "units": ["s", "m", "m", "N", "N", "-", "-", "N"], "rows": trials[tid].get("samples", [])[::every]}


@app.delete("/api/trials/{tid}", dependencies=[Depends(instructor)], status_code=204)
def delete_trial(tid: int) -> None:
    """Delete one trial."""
    trials.pop(tid, None)


@app.get("/api/trials/{tid}/export")
def export(tid: int, format: str = "csv") -> Response:
    """CSV, JSON or a zip of both (mcap: the JSON, as a placeholder)."""
    rows = trials[tid].get("samples", [])
    csv = ",".join(FIELDS) + "\n" + "".join(",".join(map(str, r)) + "\n" for r in rows)
    js = json.dumps(public(trials[tid]))
    if format == "zip":
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w") as z:
            z.writestr(f"trial-{tid}.csv", csv)
            z.writestr(f"trial-{tid}.json", js)
        body, media = buf.getvalue(), "application/zip"
    else:
        body, media = (csv, "text/csv") if format == "csv" else (js, "application/octet-stream")
    return Response(body, media_type=media, headers={"Content-Disposition": f'attachment; filename="trial-{tid}.{format}"'})


@app.post("/api/sim/push")
def push(body: dict[str, Any] = Body(...)) -> dict[str, float]:
    """Set the interactive push."""
    value = float(body["push_n"])
    if not 0 <= value <= 8:
        raise HTTPException(422, [{"loc": ["body", "push_n"], "msg": "out of range", "type": "value_error"}])
    with rig.lock:
        rig.params = rig.params.model_copy(update={"operator": rig.params.operator.model_copy(update={"push_n": value})})
    return {"push_n": value}


@app.websocket("/ws/telemetry")
async def telemetry(ws: WebSocket) -> None:
    """Hello, then frames at 50 Hz."""
    await ws.accept()
    await ws.send_json({"type": "hello", "schema_version": 1, "rate_hz": 100, "frame_rate_hz": 50, "fields": FIELDS})
    while True:
        await ws.send_json(rig.frame)
        await asyncio.sleep(0.02)


def main() -> None:
    """Serve the mock (and the real viser scene when ``--viser-port`` is given)."""
    parser = argparse.ArgumentParser()
    parser.add_argument("--port", type=int, default=8765)
    parser.add_argument("--viser-port", type=int, default=0)
    args = parser.parse_args()
    app.state.viser_url = None
    if args.viser_port:
        from web.scene import start_scene

        app.state.viser_url = start_scene(lambda: rig.frame or None, port=args.viser_port).url
    uvicorn.run(app, host="127.0.0.1", port=args.port, log_level="warning")


if __name__ == "__main__":
    main()

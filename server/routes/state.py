"""The state every page mirrors: ``GET /api/state`` and ``WS /ws/state``.

The page never keeps a state of its own for what the server decides: the
push, the current trial, the tissue phase, an arm calibration, the active
preset, a redesign and a version of the applied parameters. It reads this
document on load and on every reconnection, and the socket sends it again
whenever it changes (checked every :data:`STATE_PERIOD_S`), so every tab
and every reload shows the same thing. ``boot_id`` changes with each server
start, which tells a page that reconnected after a restart.
"""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
import threading
import time
import uuid
from concurrent.futures import Future, wait
from dataclasses import dataclass
from typing import Any

from fastapi import APIRouter, Request, WebSocket, WebSocketDisconnect

from sinusim.controller.params import RigParams
from sinusim.server.deps import RuntimeDep, StoreDep
from sinusim.server.routes.health import redesign_health
from sinusim.server.routes.presets import active_preset_name, forget_preset
from sinusim.server.runtime import Runtime
from sinusim.server.schemas import CalibrationHealth, PresetState, StatePublic, TrialSummary
from sinusim.server.storage import NotFoundError, RecordError, StorageError, Store

router = APIRouter(tags=["state"])

#: How often a state socket checks for a change [s].
STATE_PERIOD_S = 0.25
#: How long the state document waits for the database's answer before it shows the trial last read [s].
STATE_READ_WAIT_S = 0.5


def _boot_id(app_state: Any) -> str:
    boot = getattr(app_state, "boot_id", None)
    if boot is None:
        boot = app_state.boot_id = uuid.uuid4().hex
    return str(boot)


def _current_trial(runtime: Runtime, store: Store) -> TrialSummary | None:
    """The running trial, else this station's newest one."""
    trial = None
    if (trial_id := runtime.active_trial_id) is not None:
        with contextlib.suppress(NotFoundError):
            trial = store.get_trial(trial_id)
    if trial is None:
        items = store.list_trials(station=store.station, limit=1).items
        trial = items[0] if items else None
    if trial is None:
        return None
    return TrialSummary(id=trial.id, state=trial.state, subject=trial.subject, condition=trial.condition,
                        sample_count=trial.sample_count)


@dataclass(frozen=True)
class _Stored:
    """What the state document reads from the database: the current trial, and the active preset as stored."""

    trial: TrialSummary | None = None
    preset: tuple[str, RigParams] | None = None


def _read_stored(app_state: Any, runtime: Runtime, store: Store) -> _Stored:
    """The current trial, and the active preset as the store has it now: another station may have replaced
    it (then ``modified`` compares with its new parameters) or deleted it (then it is forgotten)."""
    preset = None
    if (name := active_preset_name(app_state)) is not None:
        try:
            preset = (name, store.get_preset(name))
        except NotFoundError:
            forget_preset(app_state, name)
        except RecordError:  # stored by a newer SinuSim, say: nothing to compare with, so not shown as active
            pass
    return _Stored(_current_trial(runtime, store), preset)


def _stored(app_state: Any, runtime: Runtime, store: Store) -> _Stored:
    """:func:`_read_stored`, or what it last read while the database fails or has not answered in
    STATE_READ_WAIT_S.

    Each read runs in a daemon thread of its own, and while one is unanswered no other starts: a database that
    hangs (a lab server that stopped answering; TCP does not notice for minutes) holds that one thread, not
    every caller of the state. A read still in flight may predate what the caller has just written, so the
    caller waits for it and then reads again.
    """
    deadline = time.monotonic() + STATE_READ_WAIT_S
    last: _Stored = getattr(app_state, "state_stored", None) or _Stored()
    earlier: Future[_Stored] | None = getattr(app_state, "state_read", None)
    if earlier is not None and not wait([earlier], timeout=STATE_READ_WAIT_S).done:
        return last
    read: Future[_Stored] = Future()
    app_state.state_read = read

    def run() -> None:
        try:
            read.set_result(_read_stored(app_state, runtime, store))
        except BaseException as exc:  # noqa: BLE001 - handed to the caller, which decides
            read.set_exception(exc)

    threading.Thread(target=run, name="state-read", daemon=True).start()
    try:
        stored = app_state.state_stored = read.result(timeout=max(deadline - time.monotonic(), 0.0))
    except (StorageError, TimeoutError):
        return last
    return stored


def current_state(app_state: Any, runtime: Runtime, store: Store) -> StatePublic:
    """The state document now.

    While the database fails, the trial and the preset are the last ones read: the page keeps its controls and
    says what is wrong from ``/api/health`` (a 503 here once made it say the rig server was unreachable).
    """
    snap = runtime.snapshot()
    params = runtime.params
    progress = runtime.calibration_progress
    stored = _stored(app_state, runtime, store)
    return StatePublic(
        boot_id=_boot_id(app_state),
        push_n=runtime.push_n,
        operator_mode=params.operator.mode,
        trial=stored.trial,
        phase=snap.phase if snap is not None else "no_contact",
        fracture=snap.fracture if snap is not None else False,
        calibration=CalibrationHealth(running=progress is not None, progress=progress or 0.0),
        preset=(PresetState(name=stored.preset[0], modified=params != stored.preset[1])
                if stored.preset is not None and stored.preset[0] == active_preset_name(app_state) else None),
        redesign=redesign_health(runtime),
        params_version=hashlib.sha1(params.model_dump_json().encode()).hexdigest()[:16],
        safety=snap.safety if snap is not None else "starting",
    )


@router.get("/api/state", response_model=StatePublic)
def get_state(request: Request, runtime: RuntimeDep, store: StoreDep) -> StatePublic:
    """What every control of the page shows (see the module docstring)."""
    return current_state(request.app.state, runtime, store)


async def _sender(ws: WebSocket) -> None:
    app_state = ws.app.state
    last = ""
    while True:
        state = await asyncio.to_thread(current_state, app_state, app_state.runtime, app_state.store)
        text = state.model_dump_json()
        if text != last:
            await ws.send_text(text)
            last = text
        await asyncio.sleep(STATE_PERIOD_S)


async def _until_disconnect(ws: WebSocket) -> None:
    while (await ws.receive())["type"] != "websocket.disconnect":
        pass


@router.websocket("/ws/state")
async def state_socket(ws: WebSocket) -> None:
    """The state document at once, then again whenever it changes."""
    await ws.accept()
    tasks = {asyncio.create_task(_until_disconnect(ws)), asyncio.create_task(_sender(ws))}
    try:
        await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
    finally:
        for task in tasks:
            task.cancel()
        for task in tasks:
            with contextlib.suppress(asyncio.CancelledError, WebSocketDisconnect, RuntimeError, OSError):
                await task

"""The FastAPI application: settings, lifespan (store, runtime, telemetry, 3-D scene) and routers.

``create_app(settings)`` builds the app; its lifespan locks the station
in the data dir, opens the store, claims the station (refused while its
server is alive) and only then recovers the trials it left ``running``
(:mod:`sinusim.server.startup`), loads or generates the instructor token,
starts the runtime and the telemetry hub. The presentation layer sits
above this one, so it is handed in, never imported: ``static_dir``
(the dashboard, served when it holds ``index.html``) and ``start_scene``
(called as ``start_scene(runtime.snapshot, port=...)``). ``sinusim.web.app``
passes both.
"""

from __future__ import annotations

import asyncio
import logging
import math
import os
import socket
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any, Literal, Protocol

import anyio.to_thread
from fastapi import FastAPI, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel, ConfigDict, Field

from sinusim.controller.params import ControllerName, ControllerParams, RigParams
from sinusim.server.auth import TokenError, load_or_create_token
from sinusim.server.assessment import Assessor
from sinusim.server.guard import GuardMiddleware, policy_of
from sinusim.server.replay import Replay, scene_source
from sinusim.server.routes import (
    assessment, auth, health, params, presets, profiles, replay, sim, state, stations, subjects, telemetry, trials,
)
from sinusim.server.routes.telemetry import TelemetryHub
from sinusim.server.runtime import Runtime
from sinusim.server.runtime_types import RuntimeConfig
from sinusim.server.startup import StationLock, StationLockedError, recover_trials
from sinusim.server.storage import (
    RecordError,
    StationHeartbeat,
    StationInUseError,
    StorageError,
    Store,
    default_station_name,
    open_store,
)

log = logging.getLogger(__name__)

#: Worker threads for blocking routes (database, exports): few, so that they and the control loop do not queue
#: for the GIL behind dozens of request threads; the rest of a burst waits on the event loop, costing nothing.
WORKER_THREADS = 8

#: Longest a start waits for the assessment's warm-up before it accepts requests [s].
WARM_UP_WAIT_S = 5.0

#: Longest string (and most items of a list or object) a 422 echoes of the input it refused.
ECHO_MAX = 100


class StartupError(RuntimeError):
    """The server cannot start; the message is one line saying what is wrong and what to do."""


class SceneHandle(Protocol):
    """A running 3-D scene, as ``start_scene`` returns it."""

    url: str

    def stop(self) -> None: ...


#: ``start_scene(snapshot_fn, *, port)``: starts the scene thread, reading ``snapshot_fn()`` at its own rate.
SceneStarter = Callable[..., SceneHandle]


class Settings(BaseModel):
    """Server settings (``sinusim serve`` options)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    host: str = "127.0.0.1"
    port: int = Field(8000, ge=0, le=65535)
    viser_port: int | None = Field(8080, ge=0, le=65535, description="Port of the 3-D scene; None = no scene.")
    device: str = "sim"
    force_sensor: str = "sim"
    rate: Literal[200, 1000] = 200
    controller: ControllerName | None = Field(None, description="Controller at start; None = the params default.")
    data_dir: Path = Path("data")
    store: str | None = Field(None, description=(
        "Store URL: sqlite:///PATH or postgresql://USER:PASSWORD@HOST:PORT/DB; default sqlite:///<data_dir>/sinusim.db."))
    station: str | None = Field(None, min_length=1, max_length=100,
                                description="This station's name in the store; default the host name.")
    public_url: str | None = Field(None, max_length=500, description=(
        "The dashboard URL other stations link to; default http://HOST:PORT/ (the host name if bound to all)."))
    instructor_token: str | None = Field(None, description="Token; default env SINUSIM_INSTRUCTOR_TOKEN or the file.")
    stale_sensor_s: float = Field(0.1, gt=0, le=5, description="Largest force-sample age that allows force [s].")
    frame_rate_hz: float = Field(60.0, ge=50, le=100, description="Telemetry frame rate [Hz].")
    max_telemetry_clients: int = Field(250, ge=1, le=10000, description="Telemetry clients served at once; "
                                       "more are closed with code 1013 (try again later).")
    max_body_bytes: int = Field(64 * 1024, ge=1024, le=16 * 1024 * 1024, description="Largest request body [bytes].")
    upload_body_bytes: int = Field(4 * 1024 * 1024, ge=1024, le=256 * 1024 * 1024,
                                   description="Largest uploaded profile (PUT /api/profiles/{name}) [bytes].")
    max_active_requests: int = Field(16, ge=1, le=1024, description="HTTP requests worked on at once; more wait "
                                     "their turn.")
    allowed_hosts: tuple[str, ...] = Field((), description="Host names served besides localhost and IP literals "
                                                           "(DNS-rebinding protection).")
    allowed_origins: tuple[str, ...] = Field((), description="Origins (scheme://host:port) allowed to change state "
                                                             "besides the server's own.")
    exit_on_startup_error: bool = Field(
        False, description="Exit the process with code 2 and a one-line error when the rig cannot start (the CLI)."
    )

    def initial_params(self) -> RigParams:
        params = RigParams()
        if self.controller is not None:
            controller = ControllerParams.model_validate({**params.controller.model_dump(), "name": self.controller})
            params = params.model_copy(update={"controller": controller})
        return params

    def store_url(self) -> str:
        return self.store or f"sqlite:///{(self.data_dir / 'sinusim.db').resolve()}"

    def station_name(self) -> str:
        return self.station or default_station_name()

    def dashboard_url(self) -> str:
        if self.public_url:
            return self.public_url
        host = socket.getfqdn() if self.host in ("0.0.0.0", "::", "") else self.host
        return f"http://{f'[{host}]' if ':' in host else host}:{self.port}/"


def _echo(value: Any, depth: int = 0) -> Any:
    """``value`` as a 422 may echo it: NaN/inf as strings (JSON has none), long strings and containers cut."""
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    if isinstance(value, bytes):
        value = value.decode("utf-8", "replace")
    if isinstance(value, str):
        value = value.encode("utf-8", "replace").decode("utf-8")  # no lone surrogate can reach the encoder
        return value if len(value) <= ECHO_MAX else f"{value[:ECHO_MAX]}... ({len(value)} characters)"
    if isinstance(value, dict | list | tuple):
        if depth >= 3:
            return "..."
        items = list(value.items()) if isinstance(value, dict) else list(value)
        kept = items[:20]
        if isinstance(value, dict):
            out: Any = {str(_echo(k, depth + 1)): _echo(v, depth + 1) for k, v in kept}
            if len(items) > len(kept):
                out["..."] = f"{len(items) - len(kept)} more"
            return out
        out = [_echo(v, depth + 1) for v in kept]
        return out + [f"... {len(items) - len(kept)} more"] if len(items) > len(kept) else out
    return value


async def _storage_error(request: Request, exc: Exception) -> JSONResponse:
    """503: the database cannot be used now (the store logged the incident once)."""
    reason = exc.reason if isinstance(exc, StorageError) else str(exc)
    return JSONResponse({"detail": f"storage: {reason}"}, status_code=503)


async def _record_error(request: Request, exc: Exception) -> JSONResponse:
    """409: a record that does not validate was refused, or a stored one no longer does."""
    return JSONResponse({"detail": str(exc)}, status_code=409)


def _exit_on(settings: Settings, message: str) -> None:
    """With ``exit_on_startup_error`` (the CLI): one line and exit code 2; else the caller raises."""
    if settings.exit_on_startup_error:
        log.error("%s", message)
        logging.shutdown()
        os._exit(2)  # uvicorn would print a traceback for any exception raised here


def _open_store(settings: Settings) -> Store:
    """The store, migrated, this station claimed (refused while its server is alive), then its trials left
    running by a dead server recovered: nothing is recovered before the claim."""
    store = open_store(settings.store_url(), station=settings.station_name())
    try:
        if store.revision_before != store.revision:
            log.info("store %s at schema %s (was %s)", store.url.display, store.revision,
                     store.revision_before or "new")
        store.claim_station(url=settings.dashboard_url(), host=socket.gethostname(), pid=os.getpid())
        if adopted := store.adopt_unassigned():
            log.info("%d trials from before stations now belong to station %s", adopted, store.station)
        for trial_id in recover_trials(store, rate_hz=float(settings.rate)):
            log.warning("trial %d was running when the server stopped: marked aborted, metrics from its samples",
                        trial_id)
    except BaseException:
        store.close()
        raise
    return store


def _release(store: Store, heartbeat: StationHeartbeat | None, lock: StationLock) -> None:
    """Give the station up: no more beats, offline at once (if the row is still ours), store closed, unlocked."""
    if heartbeat is not None:
        heartbeat.stop()
    try:
        store.station_stopped()
    except StorageError:
        pass  # the heartbeat will age instead; the store logged the incident
    store.close()
    lock.release()


async def _validation_error(request: Request, exc: Exception) -> JSONResponse:
    errors = exc.errors() if isinstance(exc, RequestValidationError) else []
    detail = [{**e, "input": _echo(e.get("input")), **({"ctx": _echo(e["ctx"])} if "ctx" in e else {})}
              for e in errors]
    return JSONResponse({"detail": jsonable_encoder(detail)}, status_code=422)


def _open_data_dir(data_dir: Path) -> None:
    """Create ``data_dir`` and check it is a writable directory (``StartupError`` otherwise)."""
    try:
        data_dir.mkdir(parents=True, exist_ok=True)
        probe = data_dir / ".write-test"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise StartupError(f"--data-dir {data_dir} is not a writable directory ({exc.strerror or exc}); "
                           "choose another with --data-dir") from None


def _start_scene(start_scene: SceneStarter | None, runtime: Runtime, replayer: Replay,
                 port: int | None) -> tuple[Any, str | None]:
    """Start the scene if one was given and a port is set; (handle, url) or (None, None)."""
    if start_scene is None or port is None:
        return None, None
    try:
        handle = start_scene(scene_source(runtime.snapshot, lambda: runtime.active_trial_id, replayer), port=port)
    except Exception as exc:  # noqa: BLE001 - the scene is optional; the rig runs without it
        log.error("the 3-D scene did not start (%s); the rig runs without it", exc)
        return None, None
    url = str(handle.url)
    if not url.rstrip("/").endswith(f":{port}"):
        log.warning("3-D scene port %d is busy; the scene is at %s", port, url)
    log.info("3-D scene %s", url)
    return handle, url


async def _start_rig(settings: Settings) -> tuple[Store, StationHeartbeat, StationLock, str, Runtime]:
    """Data dir, station lock, store (migrated, station claimed, trials left running recovered), heartbeat,
    token and the running rig.

    Raises ``StartupError`` with one line saying what is wrong and what to do.
    """
    _open_data_dir(settings.data_dir)
    try:  # before the store is opened: a second server of this station touches nothing
        lock = StationLock(settings.data_dir, settings.station_name())
    except StationLockedError as exc:
        raise StartupError(str(exc)) from None
    except OSError as exc:
        raise StartupError(f"cannot lock --data-dir {settings.data_dir} ({exc.strerror or exc}); "
                           "choose another with --data-dir") from None
    try:
        store = await asyncio.to_thread(_open_store, settings)
    except StationInUseError as exc:
        lock.release()
        raise StartupError(str(exc)) from None
    except (StorageError, ValueError) as exc:
        lock.release()
        raise StartupError(f"cannot open the store: {exc}") from None
    heartbeat = StationHeartbeat(store)
    heartbeat.start()
    try:
        token, created = load_or_create_token(settings.data_dir, explicit=settings.instructor_token)
    except TokenError as exc:
        _release(store, heartbeat, lock)
        raise StartupError(str(exc)) from None
    if created:
        log.warning("instructor token (stored in %s/instructor_token, shown once): %s", settings.data_dir, token)
    runtime = Runtime(RuntimeConfig(params=settings.initial_params(), data_dir=settings.data_dir,
                                    device=settings.device, force_sensor=settings.force_sensor,
                                    rate_hz=float(settings.rate), stale_sensor_s=settings.stale_sensor_s), store)
    try:
        await asyncio.to_thread(runtime.start)  # design_stack is slow; keep the event loop free
    except Exception as exc:  # noqa: BLE001 - one line that names the fix, not a traceback
        _release(store, heartbeat, lock)
        raise StartupError(f"cannot start the rig: {exc}") from None
    return store, heartbeat, lock, token, runtime


def create_app(settings: Settings | None = None, *, static_dir: Path | None = None,
               start_scene: SceneStarter | None = None) -> FastAPI:
    """The SinuSim app for ``settings``, serving ``static_dir`` and starting ``start_scene`` if given."""
    settings = settings if settings is not None else Settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        try:
            store, heartbeat, lock, token, runtime = await _start_rig(settings)
        except StartupError as exc:
            _exit_on(settings, f"cannot start: {exc}")
            raise
        anyio.to_thread.current_default_thread_limiter().total_tokens = WORKER_THREADS
        hub = TelemetryHub(runtime.snapshot, rate_hz=runtime.rate_hz, frame_rate_hz=settings.frame_rate_hz,
                           max_clients=settings.max_telemetry_clients)
        hub.start()
        replayer = Replay(store)
        scene, viser_url = _start_scene(start_scene, runtime, replayer, settings.viser_port)
        app.state.settings, app.state.store, app.state.runtime = settings, store, runtime
        app.state.assessor, app.state.replay = Assessor(store, store), replayer
        # Requests are accepted once the scores are read (10,000 trials: 0.1-0.3 s), so no view meets the cold
        # read; a store too large for WARM_UP_WAIT_S goes on warming in the background.
        await asyncio.to_thread(app.state.assessor.warm_up().join, WARM_UP_WAIT_S)
        app.state.instructor_token, app.state.telemetry, app.state.viser_url = token, hub, viser_url
        try:
            yield
        finally:
            if scene is not None:
                scene.stop()
            await hub.stop()
            await asyncio.to_thread(runtime.stop)
            _release(store, heartbeat, lock)

    app = FastAPI(title="SinuSim", version="0.1.0", lifespan=lifespan,
                  description="Haptic training simulator for endoscopic sinus surgery: rig, trials, telemetry.")
    app.add_exception_handler(RequestValidationError, _validation_error)
    app.add_exception_handler(StorageError, _storage_error)
    app.add_exception_handler(RecordError, _record_error)
    app.add_middleware(GuardMiddleware, policy=policy_of(
        allowed_hosts=(*settings.allowed_hosts, settings.host), allowed_origins=settings.allowed_origins,
        max_body_bytes=settings.max_body_bytes, upload_body_bytes=settings.upload_body_bytes,
        upload_prefixes=(profiles.UPLOAD_PREFIX,), max_active_requests=settings.max_active_requests))
    for module in (health, params, presets, trials, subjects, stations, sim, state, telemetry, auth, profiles, assessment, replay):
        app.include_router(module.router)
    if static_dir is not None and (static_dir / "index.html").is_file():
        app.mount("/static", StaticFiles(directory=static_dir), name="static")
        index_html = static_dir / "index.html"

        @app.get("/", include_in_schema=False)
        def index() -> FileResponse:
            return FileResponse(index_html)

    return app

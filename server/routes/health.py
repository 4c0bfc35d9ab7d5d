"""``GET /api/health``: loop timing, devices, controller, redesign and the running trial."""

from __future__ import annotations

import math

from fastapi import APIRouter, Request

from sinusim.devices.base import DeviceState
from sinusim.server.deps import RuntimeDep, StoreDep
from sinusim.server.runtime import Runtime
from sinusim.server.schemas import (
    CalibrationHealth,
    ControllerHealth,
    DeviceHealth,
    HealthPublic,
    LoopHealth,
    RedesignHealth,
    SensorHealth,
    StorageHealth,
    TrialRef,
    WatchdogPublic,
)
from sinusim.server.routes.strict import StrictJsonRoute

router = APIRouter(prefix="/api", tags=["health"], route_class=StrictJsonRoute)


def redesign_health(runtime: Runtime) -> RedesignHealth:
    r = runtime.redesign
    return RedesignHealth(state=r.state, progress=r.progress, error=r.error, detail=r.detail)  # type: ignore[arg-type]


@router.get("/health", response_model=HealthPublic)
async def health(request: Request, runtime: RuntimeDep, store: StoreDep) -> HealthPublic:
    """On the event loop, no worker thread: the runtime's memory and the store's status (no database query)."""
    stats = runtime.loop_stats()
    snap = runtime.snapshot()
    dev, sen = runtime.device_status(), runtime.sensor_status()
    solves, fallbacks, solve_p99 = runtime.controller_counters()
    params = runtime.params
    tripped = bool(stats and stats.watchdog_tripped)
    faults = {dev.state, sen.state} & {DeviceState.FAULT, DeviceState.DISCONNECTED}
    safety = snap.safety if snap is not None else "starting"
    stored = store.status()
    # The writer's problem: a failing write, or rows it dropped lately (unwritable, or over its bound).
    writer_problem = runtime.writer.problem
    storage = StorageHealth(state="fault" if stored.state == "fault" or writer_problem else "ok",
                            reason=writer_problem if stored.reason and writer_problem.startswith(stored.reason)
                            else "; ".join(r for r in (stored.reason, writer_problem) if r),
                            engine=stored.engine,  # type: ignore[arg-type]
                            url=stored.url, station=stored.station, pending_samples=runtime.writer.pending,
                            dropped_samples=runtime.writer.dropped, dropped_events=runtime.writer.dropped_events)
    if tripped or faults or storage.state == "fault":
        overall = "fault"
    elif safety or runtime.redesign.state == "failed":
        overall = "degraded"
    else:
        overall = "ok"
    trial_id = runtime.active_trial_id  # recording now, so its record is running (no database read)
    trial = TrialRef(id=trial_id, state="running") if trial_id is not None else None
    age_s = snap.sensor_age_s if snap is not None else math.inf
    progress = runtime.calibration_progress
    return HealthPublic(
        status=overall,
        loop=LoopHealth(
            rate_hz=runtime.rate_hz,
            period_p99_ms=stats.period_error_p99_ms if stats else 0.0,
            compute_p99_ms=stats.compute_p99_ms if stats else 0.0,
            deadline_misses=stats.deadline_misses if stats else 0,
            consecutive_misses=stats.consecutive_misses if stats else 0,
            watchdog=WatchdogPublic(tripped=tripped, reason=stats.watchdog_reason if stats else ""),
        ),
        device=DeviceHealth(kind=runtime.device_kind, state=dev.state.value, reason=dev.reason),
        sensor=SensorHealth(kind=runtime.sensor_kind, state=sen.state.value, reason=sen.reason,
                            age_ms=age_s * 1e3 if math.isfinite(age_s) else None),
        controller=ControllerHealth(name=params.controller.name, model=params.controller.model, solves=solves,
                                    fallbacks=fallbacks, solve_ms_p99=solve_p99,
                                    last_status=snap.status if snap is not None else ""),
        redesign=redesign_health(runtime),
        calibration=CalibrationHealth(running=progress is not None, progress=progress or 0.0),
        storage=storage,
        trial=trial,
        safety=safety,
        viser_url=request.app.state.viser_url,
    )

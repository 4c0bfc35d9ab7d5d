"""The runtime's value types: its configuration, the per-tick snapshot, the redesign status, its conflict error.

Separate from :mod:`server.runtime` so that readers of the snapshot (the
telemetry hub, the scene) and the routes need not import the runtime.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path

from sinusim.controller.assessment.protocol import TaskProtocol
from sinusim.controller.params import RigParams
from sinusim.server.schemas import TrialDesign


class ConflictError(RuntimeError):
    """The request conflicts with the current state (HTTP 409)."""


@dataclass(frozen=True)
class ActiveTrial:
    """The trial the loop records."""

    id: int
    t0_s: float  # perf_counter time of its first tick [s]
    started_at: datetime
    task: TaskProtocol | None = None  # followed in the loop thread only
    #: Each design it ran with, from its start; appended by the loop thread at a swap, so that its metrics
    #: judge each sample by the bound then in force.
    designs: list[TrialDesign] = field(default_factory=list)


@dataclass(frozen=True)
class RuntimeConfig:
    """How the runtime is built.

    ``device`` / ``force_sensor`` are spec strings of :mod:`devices.factory`;
    ``stale_sensor_s`` the largest force-sample age that still allows force [s];
    ``ramp_s`` the safety ramp duration [s].
    """

    params: RigParams
    data_dir: Path
    device: str = "sim"
    force_sensor: str = "sim"
    rate_hz: float = 200.0
    stale_sensor_s: float = 0.1
    miss_threshold: int = 20
    ramp_s: float = 0.3


@dataclass(frozen=True, slots=True)
class RuntimeSnapshot:
    """State after one tick (SI units). ``t_s`` is ``time.perf_counter`` time [s];
    ``u_n`` the force actually commanded (after the safety envelope);
    ``safety`` why force is being held at zero ('' when it is not)."""

    tick: int
    t_s: float
    position_m: float
    reference_m: float
    reference_velocity_m_s: float
    force_n: float
    u_n: float
    u_requested_n: float
    region: int
    phase: str
    fracture: bool
    fracture_just_happened: bool
    tissue_force_n: float
    solve_ms: float
    status: str
    trial_id: int | None
    trial_t_s: float | None
    safety: str
    device_state: str
    sensor_state: str
    sensor_age_s: float
    # The task (docs/ASSESSMENT.md): its phase ('' outside a trial), the depth past the fracture
    # point [mm], where the orbit begins [m] and the trial time of the fracture [s] (None before it).
    task_phase: str = ""
    plunge_mm: float = 0.0
    orbit_m: float = float("nan")
    fracture_t_s: float | None = None
    replay: str = ""  # set on snapshots of a replayed trial ("trial 12 at 1x"); '' when live


@dataclass(frozen=True)
class RedesignStatus:
    """The last controller/observer redesign: ``idle`` (none since start), ``running``, ``done`` or ``failed``;
    ``detail`` says what was designed and how long it took once it is ``done``."""

    state: str = "idle"  # idle | running | done | failed
    progress: float = 1.0
    error: str = ""
    detail: str = ""

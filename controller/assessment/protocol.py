"""The trainee's task and its protocol: a small state machine over per-tick signals.

The task "orbital floor: fracture and stop" asks the trainee to indent the
orbital floor at a steady rate, feel it break, and stop at once: release
the push (or pull back) before the tool plunges into the orbit behind it.

:class:`TaskProtocol` follows one trial through the phases of
:class:`TaskPhase` from four signals per tick (time, tool position, the
operator's force and the tissue phase of :class:`TissuePhase`):

    ready ─► approach ─► contact ─► loading ─► fracture ─► stop ─► done
                 ▲          │          │            ▲        │
                 └──────────┴──────────┘            └────────┘
              (tool left the surface)          (pushed again before done)

``done`` follows ``release_hold_s`` of a released (force <= ``release_force_n``)
or retracted (``retract_mm`` back from the deepest point, the force below
half the force at the fracture) tool after the
fracture, or ``timeout_s`` after the start, whichever comes first. The same
class runs online in the server's loop (to end a trial by itself) and
offline over stored samples (for the metrics), so both agree by construction.
``step`` never raises: a non-finite input is treated as the previous value.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from sinusim.controller.models.tissue import TissueParams, fracture_displacement_mm
from sinusim.controller.schema_ui import ui

MM_PER_M = 1000.0
#: Before a fracture, the orbit is drawn behind the floor where it breaks at this rate [mm/min]
#: (the middle of the 40-100 mm/min range the law was fitted on).
NOMINAL_RATE_MM_MIN = 60.0
#: A pull-back counts as a retraction only with the force below this fraction of the force at the fracture.
RETRACT_FORCE_FRACTION = 0.5


def expected_orbit_m(tissue: TissueParams) -> float:
    """Where the floor gives way at the nominal rate, i.e. where the orbit begins [m] (device coordinates)."""
    return float(tissue.surface_position_mm + fracture_displacement_mm(NOMINAL_RATE_MM_MIN, tissue)) / MM_PER_M


class TaskPhase(str, enum.Enum):
    """Where the trainee is in the task."""

    READY = "ready"
    APPROACH = "approach"
    CONTACT = "contact"
    LOADING = "loading"
    FRACTURE = "fracture"
    STOP = "stop"
    DONE = "done"


TASK_PHASES: tuple[str, ...] = tuple(p.value for p in TaskPhase)

#: The tasks the rig knows (name -> title and the instructions shown to the trainee).
TASKS: dict[str, tuple[str, str]] = {
    "orbital-floor-fracture-stop": (
        "Orbital floor: fracture and stop",
        "Advance the tool to the orbital floor and indent it at a slow, steady rate. You will feel the floor "
        "give way: the instant it breaks, stop pushing and release (or pull back). Do not plunge into the "
        "orbit behind it. The trial ends by itself once you have released.",
    ),
}

EndReason = Literal["released", "retracted", "timeout", ""]


class TaskParams(BaseModel):
    """The task and its protocol's settings (the trial ends by itself on release or on the timeout)."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    name: Literal["orbital-floor-fracture-stop"] = Field(
        "orbital-floor-fracture-stop", title="Task", description="The task: indent the orbital floor, feel it break, stop.",
        json_schema_extra=ui(order=1))
    auto_end: bool = Field(True, title="End trials by themselves",
                           description="End the trial by itself after the release, or on the timeout.",
                           json_schema_extra=ui(order=2))
    timeout_s: float = Field(30.0, gt=1.0, le=600.0, title="Time limit",
                             description="A trial ends by itself this long after its start [s].",
                             json_schema_extra=ui(order=3, unit="s"))
    release_force_n: float = Field(
        0.5, gt=0.0, le=5.0, title="Released below", description="An operator force at or below this counts as released [N].",
        json_schema_extra=ui(order=4, unit="N"))
    retract_mm: float = Field(
        1.0, gt=0.0, le=20.0, title="Retracted after",
        description="Pulling back this far from the deepest point counts as retracted [mm].",
        json_schema_extra=ui(order=5, unit="mm"))
    release_hold_s: float = Field(
        0.5, ge=0.0, le=10.0, title="Held released for",
        description="Released or retracted for this long after the fracture ends the trial [s].",
        json_schema_extra=ui(order=6, unit="s"))
    approach_mm: float = Field(
        0.2, gt=0.0, le=10.0, title="Approach after",
        description="The tool moving this far from where it rested starts the approach [mm].",
        json_schema_extra=ui(order=10, level="expert", unit="mm"))
    contact_mm: float = Field(
        0.5, gt=0.0, le=10.0, title="Loading after",
        description="Indentation past the surface after which contact becomes loading [mm].",
        json_schema_extra=ui(order=11, level="expert", unit="mm"))

    @property
    def title(self) -> str:
        return TASKS[self.name][0]

    @property
    def instructions(self) -> str:
        return TASKS[self.name][1]


@dataclass(frozen=True, slots=True)
class TaskStep:
    """What one tick did to the protocol.

    ``plunge_mm`` is how far the tool is past the fracture point now (0 before
    the fracture or when it is not past it) [mm]; ``changed`` is true on the
    tick a phase begins; ``end_reason`` is set once ``done``.
    """

    phase: TaskPhase
    changed: bool
    plunge_mm: float
    end_reason: EndReason


@dataclass(frozen=True)
class PhaseMark:
    """A phase and the trial time it began [s]."""

    phase: TaskPhase
    t_s: float


class TaskProtocol:
    """Follow one trial through the task's phases.

    Parameters
    ----------
    params : TaskParams
        Thresholds and the timeout.
    surface_position_m : float
        The tissue surface along the tool axis [m] (contact depth is measured from it).
    """

    def __init__(self, params: TaskParams | None = None, *, surface_position_m: float) -> None:
        if not math.isfinite(surface_position_m):
            raise ValueError(f"surface_position_m must be finite, got {surface_position_m!r}")
        self.params = params if params is not None else TaskParams()
        self.surface_position_m = float(surface_position_m)
        self.reset()

    def reset(self) -> None:
        """A new trial: ready, no marks."""
        self.phase = TaskPhase.READY
        self.marks: list[PhaseMark] = []
        self.end_reason: EndReason = ""
        self.t0_s: float | None = None
        self.start_m: float | None = None
        self.fracture_t_s: float | None = None
        self.fracture_m: float | None = None
        self.fracture_force_n = 0.0
        self.deepest_m = -math.inf
        self.release_t_s: float | None = None  # the first release after the fracture (reaction time)
        self._released_since: float | None = None
        self._last = (0.0, 0.0, 0.0)

    def _enter(self, phase: TaskPhase, t_s: float) -> bool:
        if phase is self.phase:
            return False
        self.phase = phase
        self.marks.append(PhaseMark(phase, t_s))
        return True

    def step(self, t_s: float, position_m: float, force_n: float, tissue_phase: str) -> TaskStep:
        """Advance by one tick; ``tissue_phase`` is ``no_contact``, ``loading`` or ``fractured``."""
        lt, lx, lf = self._last
        t = t_s if math.isfinite(t_s) else lt
        x = position_m if math.isfinite(position_m) else lx
        f = force_n if math.isfinite(force_n) else lf
        self._last = (t, x, f)
        if self.t0_s is None:
            self.t0_s, self.start_m = t, x
            self.marks.append(PhaseMark(TaskPhase.READY, t))
        p = self.params
        changed = False
        if self.phase is not TaskPhase.DONE:
            changed = self._advance(t, x, f, tissue_phase)
            if self.phase is not TaskPhase.DONE and p.auto_end and t - self.t0_s >= p.timeout_s:
                self.end_reason = "timeout"
                changed = self._enter(TaskPhase.DONE, t) or changed
        return TaskStep(self.phase, changed, self.plunge_mm(x), self.end_reason)

    def plunge_mm(self, position_m: float) -> float:
        """Depth past the fracture point [mm]; 0 before the fracture or when short of it."""
        if self.fracture_m is None:
            return 0.0
        return max(0.0, (position_m - self.fracture_m) * MM_PER_M)

    def _advance(self, t: float, x: float, f: float, tissue_phase: str) -> bool:
        p = self.params
        ph = self.phase
        if tissue_phase == "fractured" and self.fracture_t_s is None:
            self.fracture_t_s, self.fracture_m, self.deepest_m, self.fracture_force_n = t, x, x, f
            return self._enter(TaskPhase.FRACTURE, t)
        if self.fracture_t_s is None:
            depth_mm = (x - self.surface_position_m) * MM_PER_M
            if tissue_phase == "loading":
                target = TaskPhase.LOADING if depth_mm >= p.contact_mm or ph is TaskPhase.LOADING else TaskPhase.CONTACT
                return self._enter(target, t)
            moved = abs(x - (self.start_m or x)) * MM_PER_M >= p.approach_mm or f > p.release_force_n
            if ph is TaskPhase.READY and not moved:
                return False
            return self._enter(TaskPhase.APPROACH, t)
        # After the fracture: released (light force) or retracted (pulled back from the deepest point).
        self.deepest_m = max(self.deepest_m, x)
        released = f <= p.release_force_n
        # Pulled back while still leaning hard on the tool is the rig (e.g. its travel stop) pushing back,
        # not the trainee retracting: a retraction also needs the force below half the fracture force.
        retracted = ((self.deepest_m - x) * MM_PER_M >= p.retract_mm
                     and f <= RETRACT_FORCE_FRACTION * self.fracture_force_n)
        if released or retracted:
            if self._released_since is None:
                self._released_since = t
                if self.release_t_s is None:
                    self.release_t_s = t
            changed = self._enter(TaskPhase.STOP, t)
            if p.auto_end and t - self._released_since >= p.release_hold_s:
                self.end_reason = "released" if released else "retracted"
                changed = self._enter(TaskPhase.DONE, t) or changed
            return changed
        self._released_since = None
        return self._enter(TaskPhase.FRACTURE, t)

    @property
    def done(self) -> bool:
        return self.phase is TaskPhase.DONE

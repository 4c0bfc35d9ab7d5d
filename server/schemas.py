"""Pydantic schemas of the HTTP/WS API, the stored rows and the exports.

Follows the ``*Base`` / ``*Create`` / ``*Public`` ladder: ``Base`` holds the
fields a client may set, ``Create`` is the request body (unknown fields
rejected), ``Public`` what the server returns and stores. Parameters are
the models of :mod:`controller.params`, never redefined here.
"""

from __future__ import annotations

import copy
import unicodedata
from datetime import datetime
from typing import Any, Literal, NamedTuple

from pydantic import BaseModel, ConfigDict, Field, create_model, field_validator
from pydantic_core import PydanticUndefined

from sinusim.controller.assessment.proficiency import ProficiencyRules
from sinusim.controller.assessment.protocol import TaskParams
from sinusim.controller.estimation.identification import MAX_EXCITATION_N, MULTISINE_PERIOD_S
from sinusim.controller.models.plant import ArmParams
from sinusim.controller.params import GROUPS, RigParams

TrialState = Literal["pending", "running", "completed", "aborted"]
TRIAL_STATES: tuple[str, ...] = ("pending", "running", "completed", "aborted")

#: One stored sample per control step, in this column order (also the CSV and WS order).
SAMPLE_FIELDS: tuple[str, ...] = (
    "t", "position_m", "reference_m", "force_n", "u_n", "u_requested_n",
    "region", "phase", "tissue_force_n", "solve_ms", "status",
)
#: Unit of each ``SAMPLE_FIELDS`` column ("-" = dimensionless or text).
SAMPLE_UNITS: tuple[str, ...] = ("s", "m", "m", "N", "N", "N", "-", "-", "N", "ms", "-")

#: One recorded tick, as ``SAMPLE_FIELDS``; ``force_n`` is None while the sensor had no fresh reading.
SampleRow = tuple[float, float, float, float | None, float, float, int, str, float, float, str]


class TrialDesign(NamedTuple):
    """A design a trial ran with, from ``t_s`` on (trial time [s]): its input bound [N] and controller name."""

    t_s: float
    u_max_n: float
    controller: str


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


def person_name(value: str) -> str:
    """A subject's name as typed, made one name: Unicode NFC, runs of white space as one space, none at the ends.

    Control and invisible format characters (NUL, zero-width space, right-to-left override, ...) are refused:
    they would make two subjects look alike in every list. Applied where names come in (``SubjectCreate``,
    ``TrialCreate``), not to stored records, so nothing stored before becomes unreadable.
    """
    value = " ".join(unicodedata.normalize("NFC", value).split())
    bad = sorted({c for c in value if unicodedata.category(c) in ("Cc", "Cf", "Co", "Cs")})
    if bad:
        codes = ", ".join(f"U+{ord(c):04X}" for c in bad)
        raise ValueError(f"a name cannot contain control or invisible characters ({codes})")
    return value


def same_person(a: str, b: str) -> bool:
    """Whether two (normalised) names are one subject: they differ at most in letter case."""
    return a.casefold() == b.casefold()


# -- events -----------------------------------------------------------------------
class EventBase(_Strict):
    t: float = Field(description="Time since the trial started [s].")
    kind: str = Field(min_length=1, max_length=64, description="Event kind, e.g. started, params, fault.")
    detail: str = Field("", max_length=4000, description="Human-readable detail.")


class EventCreate(EventBase):
    """An event to store for one trial."""

    trial_id: int


class EventPublic(EventBase):
    """An event as returned in a trial."""


# -- metrics ----------------------------------------------------------------------
class PhaseMarkPublic(BaseModel):
    """A task phase and the trial time it began."""

    phase: Literal["ready", "approach", "contact", "loading", "fracture", "stop", "done"]
    t_s: float = Field(description="Trial time the phase began [s].")


class TraineeMetricsPublic(BaseModel):
    """The trainee's metrics of one trial (docs/ASSESSMENT.md); null where undefined."""

    model_config = ConfigDict(extra="forbid")

    status: Literal["complete", "no_contact", "no_fracture"] = Field(
        description="complete (contact and fracture), no_contact, or no_fracture; incomplete trials are not scored.")
    released: bool = Field(description="The trainee released or retracted after the fracture.")
    end_reason: str = Field(description="Why the task protocol ended the trial: released, retracted, timeout or ''.")
    peak_force_n: float | None = Field(description="Largest operator force [N].")
    fracture_force_n: float | None = Field(description="Operator force at the fracture [N].")
    overshoot_n: float | None = Field(description="Largest force after the fracture less the force at it, >= 0 [N].")
    plunge_depth_mm: float | None = Field(description="Deepest tool position after the fracture past the fracture point [mm].")
    reaction_time_s: float | None = Field(description="Time from the fracture to the release [s].")
    indentation_rate_mm_s: float | None = Field(description="Mean indentation rate while loading [mm/s].")
    indentation_rate_cv: float | None = Field(description="Coefficient of variation of the 100 ms rates while loading [-].")
    time_in_contact_s: float | None = Field(description="Time below the tissue surface [s].")
    time_to_fracture_s: float | None = Field(description="Time from the first contact to the fracture [s].")
    contact_t_s: float | None = Field(description="Trial time of the first contact [s].")
    fracture_t_s: float | None = Field(description="Trial time of the fracture [s].")
    release_t_s: float | None = Field(description="Trial time of the first release after the fracture [s].")
    phases: list[PhaseMarkPublic] = Field(description="The task phases and when each began.")


class TrialMetrics(BaseModel):
    """Metrics of one trial (``sinusim.controller.assessment.metrics.compute_metrics`` of its stored samples; null where undefined)."""

    model_config = ConfigDict(extra="forbid")

    rmsd_percent: float | None = Field(description="100 RMS(position - reference) / reference range [%].")
    rms_error_mm: float | None = Field(None, description="RMS(position - reference), the RMSD's numerator [mm].")
    reference_span_mm: float | None = Field(
        None, description="Range of the reference, the RMSD's denominator: a small one makes a large RMSD [mm].")
    max_abs_u: float = Field(description="Largest |u| commanded [N].")
    u_max: float = Field(description="Motor force bound u_max [N].")
    constraint_violations: int = Field(description="Steps with |u_requested| > u_max.")
    fracture_detected: bool
    fracture_time_s: float | None = Field(description="Time of the first fractured sample [s].")
    fracture_force_n: float | None = Field(description="Operator force at the first fractured sample [N].")
    plunge_depth_mm: float | None = Field(description="Tool travel in the 300 ms after fracture [mm].")
    peak_force_n: float | None = Field(description="Largest operator force measured [N].")
    solve_ms_median: float | None = Field(description="Median controller solve time [ms].")
    solve_ms_p99: float | None = Field(description="99th percentile controller solve time [ms].")
    fallbacks: int = Field(description="Steps where the MPC fell back to the last feasible law.")
    controller: str
    model: str
    rate_hz: float = Field(description="Control rate [Hz].")
    trainee: TraineeMetricsPublic | None = Field(
        None, description="The trainee's metrics (docs/ASSESSMENT.md); the fields above are the rig's figures.")


# -- trials -----------------------------------------------------------------------
class TrialBase(_Strict):
    subject: str = Field("", max_length=200, description="Subject identifier.")
    condition: str = Field("", max_length=200, description="Experimental condition label.")
    notes: str = Field("", max_length=4000, description="Free notes.")


class TrialCreate(TrialBase):
    """Body of ``POST /api/trials``."""

    @field_validator("subject")
    @classmethod
    def _subject(cls, value: str) -> str:
        return person_name(value)


class TrialPublic(TrialBase):
    """A trial as returned and exported."""

    model_config = ConfigDict(extra="forbid")

    id: int
    state: TrialState
    created_at: datetime
    started_at: datetime | None = None
    ended_at: datetime | None = None
    params: RigParams
    events: list[EventPublic] = Field(default_factory=list)
    metrics: TrialMetrics | None = None
    sample_count: int = 0
    station: str = Field("", description="The station (`sinusim serve --station`) that created or ran the trial.")
    rate_hz: float | None = Field(None, description="Control rate it ran at [Hz]; null before it starts.")
    duration_s: float | None = Field(None, description="From start to end [s]; null until it ends.")


class TrialsPublic(BaseModel):
    """A page of trials."""

    items: list[TrialPublic]
    total: int = Field(description="Trials matching the filters, on every station (unreadable ones included).")
    unreadable: list[int] = Field(default_factory=list, description=(
        "Ids of matching trials on this page whose stored record no longer validates (logged, left out of items)."))


class SamplesPublic(BaseModel):
    """Decimated samples of one trial: ``rows[i]`` follows ``fields``."""

    fields: list[str]
    units: list[str]
    rows: list[list[Any]]


# -- presets ------------------------------------------------------------------------
class PresetPublic(BaseModel):
    name: str
    created_at: datetime


# -- operator profiles -----------------------------------------------------------------
class ProfilePublic(BaseModel):
    """An operator force profile the simulated operator can replay (``operator.profile``)."""

    name: str
    source: Literal["shipped", "uploaded"]
    samples: int = Field(description="Rows of the t,force CSV.")
    duration_s: float = Field(description="Time from the first to the last row [s].")


# -- subjects and arm calibration -------------------------------------------------------
class SubjectBase(_Strict):
    name: str = Field(min_length=1, max_length=200, description="Subject identifier, as in a trial's `subject`.")


class SubjectCreate(SubjectBase):
    """Body of ``POST /api/subjects``."""

    @field_validator("name")
    @classmethod
    def _name(cls, value: str) -> str:
        value = person_name(value)
        if not value:
            raise ValueError("a name is required (white space alone is not a name)")
        return value


class CalibrationCreate(_Strict):
    """Body of ``POST /api/subjects/{id}/calibrate``: the excitation the device applies."""

    duration_s: float = Field(
        30.0, ge=2 * MULTISINE_PERIOD_S, le=120.0,
        description="Excitation length [s]: the first 10 s multisine period settles, the rest is measured.")
    amplitude_n: float = Field(2.0, gt=0.0, le=MAX_EXCITATION_N, description="Peak excitation force [N] (at most 2 N).")
    apply: bool = Field(True, description="Re-design the controller and observer for the estimate and swap them in, "
                                          "if the estimate converged and the design is certified.")


class ArmCalibrationPublic(BaseModel):
    """An identified arm with its quality, as stored with the subject."""

    model_config = ConfigDict(extra="forbid")

    arm: ArmParams = Field(description="The estimate (m, k1, k2, b1, b2).")
    converged: bool = Field(description="Fit >= 90 %, ambiguity <= 0.05 and every relative std <= 2 % (2.5 sigma within 5 %).")
    fit_percent: float = Field(description="Output-error fit of the handle position [%].")
    relative_std: dict[str, float] = Field(description="Standard deviation of each parameter relative to it [-].")
    ambiguity: float = Field(description="Largest relative difference to another arm that fits as well [-]; 0 if none.")
    alternative: ArmParams | None = Field(description="That other arm.")
    rls_relative_change: float = Field(description="Largest relative change of the online RLS estimate over the last 2 s.")
    samples: int
    duration_s: float = Field(description="Excitation length [s].")
    amplitude_n: float = Field(description="Peak excitation force [N].")
    rate_hz: float = Field(description="Sample rate of the record [Hz].")
    calibrated_at: datetime
    applied: bool = Field(description="Whether this estimate was swapped into the controller when it was made or "
                                      "applied; the arm in use now is `controller.arm_source`.")
    detail: str = Field(description="Why it was or was not applied.")
    station: str = Field("", description="The station that made the calibration (set by the server).")


class SubjectPublic(SubjectBase):
    """A subject and its latest arm calibration."""

    id: int
    calibration: ArmCalibrationPublic | None = None


class SubjectsPublic(BaseModel):
    items: list[SubjectPublic]
    total: int


# -- params ------------------------------------------------------------------------
#: Fields of a parameter group that only the server sets (an arm calibration or apply): a PUT may leave them out
#: or send them back unchanged, as GET returned them; any other value is 422.
SERVER_SET_FIELDS: dict[str, frozenset[str]] = {"controller": frozenset({"arm_source"})}


def whole_body(model: type[BaseModel], *, server_set: frozenset[str] = frozenset()) -> type[BaseModel]:
    """``model`` as a PUT body: every field required, in nested models too; ``server_set`` fields optional.

    A PUT replaces the whole group, so an omitted field is a 422 ``missing``
    naming it rather than a silent reset to its default.
    """
    fields: dict[str, Any] = {}
    for name, info in model.model_fields.items():
        annotation = info.annotation
        if isinstance(annotation, type) and issubclass(annotation, BaseModel):
            annotation = whole_body(annotation)
        field = copy.copy(info)
        if name in server_set:
            annotation = annotation | None  # type: ignore[operator]
            field.default, field.default_factory = None, None
            field.description = f"{info.description or ''} Set by the server: leave it out or send it unchanged."
            field.json_schema_extra = {"readOnly": True}
        else:
            field.default, field.default_factory = PydanticUndefined, None
        fields[name] = (annotation, field)
    return create_model(f"{model.__name__}Put", __base__=model, __doc__=model.__doc__, **fields)


#: The body model of ``PUT /api/params/{group}``, per group.
GROUP_PUT_BODIES: dict[str, type[BaseModel]] = {
    group: whole_body(model, server_set=SERVER_SET_FIELDS.get(group, frozenset())) for group, model in GROUPS.items()
}


class ParamsUpdatePublic(BaseModel):
    """Answer to ``PUT /api/params/{group}``."""

    group: str
    applied: Literal["now", "redesigning", "next_trial"] = Field(
        description="now: from the next control tick; redesigning: once the controller is re-designed (see "
                    "/api/health); next_trial: the task, changed while a trial runs, applies from the next start.")
    params: dict[str, Any]


# -- simulated operator --------------------------------------------------------------
class PushBase(_Strict):
    push_n: float = Field(ge=0, le=8, description="Push of the simulated operator [N].")


class PushCreate(PushBase):
    """Body of ``POST /api/sim/push``."""


class PushPublic(PushBase):
    """The push now targeted."""


# -- health -------------------------------------------------------------------------
class WatchdogPublic(BaseModel):
    tripped: bool
    reason: str


class LoopHealth(BaseModel):
    rate_hz: float
    period_p99_ms: float = Field(description="99th percentile start lateness of a tick [ms].")
    compute_p99_ms: float = Field(description="99th percentile tick compute time [ms].")
    deadline_misses: int
    consecutive_misses: int
    watchdog: WatchdogPublic


class DeviceHealth(BaseModel):
    kind: str
    state: str
    reason: str


class SensorHealth(DeviceHealth):
    age_ms: float | None = Field(description="Age of the latest force sample [ms]; null before the first.")


class ControllerHealth(BaseModel):
    name: str
    model: str
    solves: int
    fallbacks: int
    solve_ms_p99: float
    last_status: str


class RedesignHealth(BaseModel):
    state: Literal["idle", "running", "done", "failed"] = Field(
        description="idle: none since the server started; done: the last one succeeded and is in use.")
    progress: float = Field(ge=0, le=1)
    error: str
    detail: str = Field("", description="What was designed and how long it took, once done.")


class CalibrationHealth(BaseModel):
    running: bool = Field(description="An arm calibration is exciting the device now (the controller is off).")
    progress: float = Field(ge=0, le=1, description="Fraction of the excitation done.")


class StorageHealth(BaseModel):
    state: Literal["ok", "fault"] = Field(description="fault: the last write failed, or the database file is gone.")
    reason: str = Field(description="Why, e.g. 'disk full (database or disk is full)'; empty when ok.")
    engine: Literal["sqlite", "postgresql"]
    url: str = Field(description="The store URL, without its password.")
    station: str = Field(description="This station's name.")
    pending_samples: int = Field(description="Samples queued or waiting for a retry.")
    dropped_samples: int = Field(0, description="Samples not recorded since the server started (unwritable, or "
                                                "the queue full while the database did not answer).")
    dropped_events: int = Field(0, description="Trial events not recorded since the server started.")


class TrialRef(BaseModel):
    id: int
    state: TrialState


class HealthPublic(BaseModel):
    status: Literal["ok", "degraded", "fault"]
    loop: LoopHealth
    device: DeviceHealth
    sensor: SensorHealth
    controller: ControllerHealth
    redesign: RedesignHealth
    calibration: CalibrationHealth
    storage: StorageHealth
    trial: TrialRef | None
    safety: str = Field(description="Why the force is held at zero, empty when it is not.")
    viser_url: str | None


# -- the state every page mirrors ------------------------------------------------------
class TrialSummary(BaseModel):
    """The trial a page shows: the running one, else the newest."""

    id: int
    state: TrialState
    subject: str
    condition: str
    sample_count: int


class PresetState(BaseModel):
    name: str = Field(description="The preset last loaded or saved on this server.")
    modified: bool = Field(description="The parameters applied now differ from it.")


class StatePublic(BaseModel):
    """``GET /api/state`` and each message of ``WS /ws/state``: what every control of the page shows."""

    type: Literal["state"] = "state"
    boot_id: str = Field(description="Changes when the server restarts.")
    push_n: float | None = Field(description="Push target of the simulated operator [N]; null without one.")
    operator_mode: str = Field(description="interactive (the push acts) or profile.")
    trial: TrialSummary | None
    phase: str = Field(description="Tissue phase now: no_contact, loading or fractured.")
    fracture: bool
    calibration: CalibrationHealth
    preset: PresetState | None
    redesign: RedesignHealth
    params_version: str = Field(description="Changes whenever any applied parameter changes.")
    safety: str = Field(description="Why the force is held at zero, empty when it is not.")


# -- telemetry --------------------------------------------------------------------
FRAME_FIELDS: tuple[str, ...] = (
    "seq", "t", "force_n", "reference_m", "position_m", "u_n", "region", "phase",
    "fracture", "solve_ms", "trial_id", "trial_t", "tissue_force_n", "safety",
    "task_phase", "plunge_mm", "orbit_m", "fracture_t",
)


class TelemetryHello(BaseModel):
    type: Literal["hello"] = "hello"
    schema_version: int = 1
    rate_hz: float
    frame_rate_hz: float
    fields: list[str]


# -- assessment (docs/ASSESSMENT.md) ---------------------------------------------------
class TaskPublic(BaseModel):
    """The trainee's task: its settings (the ``task`` parameter group), title, instructions and phases."""

    params: TaskParams
    title: str
    instructions: str
    phases: list[str] = Field(description="The protocol's phases, in order.")


class ExpertUpdate(_Strict):
    """Body of ``PUT /api/assessment/experts/{subject_id}``."""

    expert: bool = Field(description="Whether the subject's trials set the thresholds.")


class ExpertPublic(BaseModel):
    subject_id: int
    name: str


class ExpertsPublic(BaseModel):
    items: list[ExpertPublic]


class ThresholdPublic(BaseModel):
    """One metric's definition and its threshold in force, with where it came from."""

    key: str
    label: str
    unit: str
    category: Literal["safety", "quality", "efficiency"]
    direction: Literal["lower", "band"] = Field(description="lower: pass at or below upper; band: within lower-upper.")
    why: str
    lower: float | None = Field(description="Lowest passing value [unit]; null: no lower bound.")
    upper: float | None = Field(description="Highest passing value [unit]; null: no upper bound.")
    source: Literal["expert", "manual", "none"] = Field(description="From the experts' trials, set by hand, or none yet.")
    rule: str = Field(description="The rule that set it, in words.")
    n: int = Field(description="Expert trials with a value for this metric.")
    median: float | None = Field(description="Median of the experts' values [unit].")
    mad: float | None = Field(description="Median absolute deviation of the experts' values [unit].")


class ThresholdsPublic(BaseModel):
    rules: ProficiencyRules
    experts: list[ExpertPublic]
    items: list[ThresholdPublic]


class MetricVerdictPublic(BaseModel):
    key: str
    value: float | None = Field(description="The trial's value [unit of the metric].")
    passed: bool | None = Field(description="Within the threshold; null: no threshold.")


class TrialAssessmentPublic(BaseModel):
    """One trial judged against the thresholds in force."""

    trial_id: int
    subject: str
    created_at: datetime
    status: Literal["complete", "no_contact", "no_fracture"]
    verdict: Literal["pass", "fail", "incomplete", "not_assessed", "skipped"] = Field(
        description="pass: every safety metric passes; incomplete: no fracture; skipped: no contact; "
                    "not_assessed: a safety metric has no threshold yet.")
    failed_safety: list[str]
    metrics: list[MetricVerdictPublic]
    rmsd_percent: float | None = Field(description="Tracking RMSD: the rig's quality, not the trainee's [%].")


class ProficiencyPublic(BaseModel):
    k_consecutive: int
    attempts: int = Field(description="Trials that count: with contact and with every safety threshold set.")
    passes: int
    current_streak: int
    best_streak: int
    proficient: bool
    proficient_at_trial: int | None = Field(description="The trial that completed the K-th consecutive pass.")


class CurvePublic(BaseModel):
    """A trainee's learning curve: every completed trial in order, judged, and the thresholds."""

    subject_id: int
    name: str
    expert: bool
    proficiency: ProficiencyPublic
    thresholds: list[ThresholdPublic]
    trials: list[TrialAssessmentPublic]


class MetricSummaryPublic(BaseModel):
    n: int
    last: float | None
    best: float | None = Field(description="Lowest; for a band metric, nearest the band's middle.")
    trend_per_trial: float | None = Field(description="Least-squares slope over the last 5 trials [unit per trial].")
    improving: bool | None = Field(description="Whether the trend points the better way; null: fewer than 2 trials, or a change over the window below the metric's meaningful difference (steady).")


class CohortRowPublic(BaseModel):
    subject_id: int
    name: str
    expert: bool
    trials: int = Field(description="Completed trials.")
    last_trial_at: datetime | None
    proficiency: ProficiencyPublic
    metrics: dict[str, MetricSummaryPublic]


class CohortPublic(BaseModel):
    """The instructor's table: trainees x metrics."""

    metrics: list[ThresholdPublic]
    items: list[CohortRowPublic]


class ReplayUpdate(_Strict):
    """Body of ``PUT /api/replay``: start or steer the replay of a stored trial in the 3-D scene."""

    trial_id: int = Field(ge=1, le=2**62, description="The trial to replay.")
    t_s: float | None = Field(None, ge=0, le=86400, description="Seek to this trial time [s]; null: keep the cursor.")
    speed: float = Field(1.0, ge=0.25, le=2.0, description="Playback speed [x real time], 0.25-2.")
    playing: bool = Field(True, description="Advance the cursor at `speed`, or hold it.")


class ReplayPublic(BaseModel):
    trial_id: int
    t_s: float = Field(description="The cursor now [s].")
    duration_s: float = Field(description="The trial's length [s].")
    speed: float
    playing: bool


# -- stations ---------------------------------------------------------------------------
class StationTrial(BaseModel):
    id: int
    state: TrialState
    subject: str = Field(description="The trainee of that trial.")


class StationPublic(BaseModel):
    """One station (`sinusim serve --station NAME`) of the store."""

    name: str
    url: str = Field(description="Its live dashboard.")
    host: str
    online: bool = Field(description="Its heartbeat (every 2 s) is younger than 10 s and it did not stop.")
    heartbeat_at: datetime
    heartbeat_age_s: float = Field(description="Seconds since its last heartbeat [s].")
    started_at: datetime
    this: bool = Field(description="The station answering this request.")
    trial: StationTrial | None = Field(description="Its running trial, else its latest; null if it has none.")


class StationsPublic(BaseModel):
    items: list[StationPublic]
    station: str = Field(description="The name of the station answering.")

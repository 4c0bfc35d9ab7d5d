"""The tunable parameter groups, defined once for the code, REST, storage and export.

Groups: ``tissue`` (eq 1-2), ``controller`` (Section 4.2 and the variant),
``observer`` (eq 6), ``operator`` (the simulated rig's arm, load cell and
operator), ``virtual_tool`` (the admittance tool) and ``task`` (the trainee's
task and when a trial ends by itself, docs/ASSESSMENT.md). ``RigParams`` holds
them all; ``REDESIGN_FIELDS`` names the changes that need an offline
re-design rather than a swap at a step boundary.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from sinusim.controller.assessment.protocol import TaskParams
from sinusim.controller.models.plant import ArmParams
from sinusim.controller.models.tissue import TissueParams
from sinusim.controller.models.virtual_env import VirtualToolParams
from sinusim.controller.mpc.qmm import MpcParams
from sinusim.controller.schema_ui import ui

ControllerName = Literal["qmm-du", "qmm-du-fast", "qmm-du-ipm", "qmm-du-rt", "qmm-u", "kothare", "pd"]
CONTROLLER_NAMES: tuple[str, ...] = ("qmm-du", "qmm-du-fast", "qmm-du-ipm", "qmm-du-rt", "qmm-u", "kothare", "pd")


class ControllerParams(MpcParams):
    """Which controller runs, on which model set, with the MPC settings."""

    # The rig's default is the 1 kHz law: the same LMIs as qmm-du, within 0.02 % RMSD of the exact IPM on the
    # population benchmark with the derived set, never falling back, and the only variant whose step fits a
    # 1 ms tick here (docs/BENCHMARKS.md, "Population benchmark").
    name: ControllerName = Field("qmm-du-rt", title="Controller", description="Controller: qmm-du (the paper, cvxpy reference), qmm-du-fast (same problem, direct Clarabel), qmm-du-ipm (same problem, dedicated numpy interior-point solver), qmm-du-rt (same LMIs, closed-form first move, 1 kHz), qmm-u, kothare or pd.",
                                 json_schema_extra=ui(order=1))
    model: Literal["paper", "derived"] = Field("derived", title="Model set",
                                               description="Model set the controller and observer use: the paper's "
                                                           "published matrices, or derived from its equations.",
                                               json_schema_extra=ui(order=2))
    arm: ArmParams = Field(
        default_factory=ArmParams,
        title="Trainee's arm assumed",
        description="Arm model (eq 33) the derived model set assumes: the mean arm of Table 3 unless a calibration "
                    "identified the trainee's. The paper set has the Table 3 arm built into eqs (35)-(37).",
        json_schema_extra=ui(order=10, level="expert"),
    )
    arm_source: str = Field("table-3", min_length=1, max_length=200, title="Arm from",
                            description="Where the arm comes from: table-3, or the subject and time of its calibration.",
                            json_schema_extra=ui(order=4, read_only=True))
    formulation: Literal["offset-free", "paper"] = Field(
        "offset-free", title="MPC formulation",
        description="offset-free (ours, docs/CONTROLLER.md section 9): the observer estimates a constant input "
                    "disturbance d (in N) that corrects the feed-forward, the tail bounds the deviation input by u_max, "
                    "a failed solve falls back to the closed-form qmm-du-rt move. paper: the paper's formulation "
                    "(no disturbance state, tail bound u_max - |offset| floored at tail_bound_min_n, fallback to the "
                    "last tail law), kept for the reproduction of Table 4.",
        json_schema_extra=ui(order=3, level="expert"),
    )


class ObserverParams(BaseModel):
    """Robust observer design, eq (6)."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    decay_rate: float = Field(
        0.9, gt=0.05, le=0.9999, title="Observer decay rate rho",
        description="Decay rate rho per 5 ms (the paper's Ts) of the closed-loop position observer; the same decay per second at other rates (docs/CONTROLLER.md).",
        json_schema_extra=ui(order=1, level="expert"),
    )
    # 0.945, not 0.95: with the paper's set d must follow a feed-forward error that grows with the reference rate
    # (its ramp force is 3.1x the plant's), and 0.945 is the fastest rate before the gain jumps (d gain 6 -> 8 -> 51
    # N/mm at 0.95 / 0.945 / 0.94; at 0.94 the exact MPC limit-cycles). The derived set certifies only ~0.975 either
    # way, and takes the least-H2 gain 0.01 slower than its edge (docs/CONTROLLER.md, section 9.1).
    disturbance_decay_rate: float = Field(
        0.945, gt=0.05, le=0.9999, title="Decay rate with the disturbance state",
        description="Requested decay rate rho per 5 ms of the observer augmented with the input disturbance "
                    "(formulation offset-free), certified by the same LMI; 0.05-0.9999, dimensionless. 0.945 is certified "
                    "with the paper's set (the fastest before the gain grows sharply; 0.95 before, tuned on the "
                    "population benchmark, docs/BENCHMARKS.md). Where it cannot be certified (the derived set, whose arm's "
                    "slow mode is nearly unobservable, certifies ~0.975), the fastest certified rate on a 0.005 grid up to "
                    "0.05 above it is found (further: the design fails) and the gain of least guaranteed H2 cost 0.01 "
                    "slower than that is used (docs/CONTROLLER.md, section 9.1).",
        json_schema_extra=ui(order=2, level="expert"),
    )
    disturbance_limit_n: float = Field(
        15.0, ge=0, le=30, title="Disturbance estimate limit",
        description="The disturbance estimate d_hat is clipped to +/- this, 0-30, so that a wrong estimate "
                    "cannot run the feed-forward away [N].",
        json_schema_extra=ui(order=3, level="expert"),
    )


class OperatorParams(BaseModel):
    """The simulated rig: the operator's arm, its push and the load cell."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    arm: ArmParams = Field(default_factory=ArmParams, title="Simulated operator's arm",
                           description="The true arm of the simulated operator (Table 3 by default).",
                           json_schema_extra=ui(order=20, level="expert"))
    mode: Literal["profile", "interactive"] = Field(
        "interactive", title="Who pushes",
        description="interactive: the push set from the dashboard (slider or arrow keys); profile: a recorded force "
                    "profile replayed from trial start.",
        json_schema_extra=ui(order=1),
    )
    profile: str = Field("medium", min_length=1, max_length=200, title="Force profile",
                         description="Shipped profile name or path to a t,force CSV (profile mode).",
                         json_schema_extra=ui(order=2))
    push_n: float = Field(0.0, ge=0, le=8, title="Push",
                          description="Interactive push of the simulated operator [N].",
                          json_schema_extra=ui(order=3, unit="N"))
    push_rate_n_per_s: float = Field(4.0, gt=0, le=100, title="How fast the hand follows the push",
                                     description="How fast the simulated hand follows the push target [N/s].",
                                     json_schema_extra=ui(order=4, unit="N/s"))
    sensor_noise_n: float = Field(0.01, ge=0, le=1, title="Load-cell noise",
                                  description="Load-cell noise, standard deviation [N].",
                                  json_schema_extra=ui(order=10, level="expert", unit="N"))
    sensor_quantum_n: float = Field(0.005, ge=0, le=0.5, title="Load-cell resolution",
                                    description="Load-cell quantisation step [N].",
                                    json_schema_extra=ui(order=11, level="expert", unit="N"))
    sensor_rate_hz: float = Field(125.0, gt=1, le=10000, title="Load-cell sample rate",
                                  description="Load-cell sample rate; held between samples [Hz].",
                                  json_schema_extra=ui(order=12, level="expert", unit="Hz"))
    start_position_m: float = Field(-0.015, ge=-0.05, le=0.05, title="Tool rest position",
                                    description="Where the tool rests at the start of a trial [m].",
                                    json_schema_extra=ui(order=13, level="expert", unit="m", display_unit="mm",
                                                         display_factor=1e3))


class RigParams(BaseModel):
    """All parameter groups."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    tissue: TissueParams = Field(default_factory=TissueParams)
    controller: ControllerParams = Field(default_factory=ControllerParams)
    observer: ObserverParams = Field(default_factory=ObserverParams)
    operator: OperatorParams = Field(default_factory=OperatorParams)
    virtual_tool: VirtualToolParams = Field(default_factory=VirtualToolParams)
    task: TaskParams = Field(default_factory=TaskParams)


GROUPS: dict[str, type[BaseModel]] = {
    "tissue": TissueParams,
    "controller": ControllerParams,
    "observer": ObserverParams,
    "operator": OperatorParams,
    "virtual_tool": VirtualToolParams,
    "task": TaskParams,
}

#: Groups whose change needs design_stack() (slow, off the loop); the rest swap in at a step boundary.
REDESIGN_GROUPS: frozenset[str] = frozenset({"controller", "observer"})

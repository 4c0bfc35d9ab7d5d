"""The online control pipeline of one tick, shared by the simulator and the server loop.

Per tick (Fig. 5): the measured operator force drives the virtual tool
(admittance) to give the reference r; the measured position selects the
region p(y); the observer's estimate, shifted by the steady-ramp target
z_s(r, r'), is the controller's state; the controller's deviation input is
added to the feed-forward F_s(r') - F_measured; the motor force is clamped
to |u| <= u_max; the observer then takes the applied device force.

``design_stack`` runs offline (observer LMI, controller design) and may
raise; ``ControlStack.step`` never raises and returns a finite force.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sinusim.controller.estimation.observer import ObserverDesign, decay_rate_at, design_observer
from sinusim.controller.models.plant import model_set
from sinusim.controller.models.tissue import TissuePhase
from sinusim.controller.models.tracking import MM_PER_M, TrackingModel, build_tracking_model
from sinusim.controller.models.virtual_env import VirtualEnvironment
from sinusim.controller.mpc.fast_qmm import design_fast_qmm
from sinusim.controller.mpc.ipm_qmm import design_ipm_qmm
from sinusim.controller.mpc.pd import PdController, design_pd
from sinusim.controller.mpc.qmm import MpcParams, MpcStep, QmmController, design_qmm
from sinusim.controller.mpc.rt_qmm import design_rt_qmm
from sinusim.controller.params import RigParams

Controller = QmmController | PdController


@dataclass(frozen=True)
class StackDesign:
    """Frozen result of the offline design."""

    params: RigParams
    rate_hz: float
    tracking: TrackingModel
    observer: ObserverDesign
    controller: Controller

    @property
    def ts(self) -> float:
        return 1.0 / self.rate_hz


@dataclass(frozen=True)
class StackOutput:
    """Everything one tick produced (SI units unless named otherwise)."""

    reference_m: float
    reference_velocity_m_s: float
    position_m: float
    force_n: float
    u_n: float
    u_requested_n: float
    region: int
    phase: TissuePhase
    fracture_just_happened: bool
    tissue_force_n: float
    solve_ms: float
    status: str
    cost_bound: float


def design_stack(params: RigParams, *, rate_hz: float = 200.0) -> StackDesign:
    """Design the observer and controller for ``params`` at ``rate_hz`` (offline; may raise ValueError).

    The derived model set uses the arm ``params.controller.arm`` (Table 3,
    or a calibrated trainee's); the observer is certified or this raises.
    """
    if not (math.isfinite(rate_hz) and 1.0 <= rate_hz <= 5000.0):
        raise ValueError(f"rate_hz must be within 1-5000 Hz, got {rate_hz}")
    cp = params.controller
    ms = model_set(cp.model, ts=1.0 / rate_hz, arm=cp.arm)
    tm = build_tracking_model(ms)
    obs = design_observer(list(tm.A), list(tm.C), rho=decay_rate_at(params.observer.decay_rate, ms.ts))
    if cp.name == "pd":
        ctl: Controller = design_pd(tm, u_max_n=cp.u_max_n)
    else:
        mpc = MpcParams(**{k: v for k, v in cp.model_dump().items() if k in MpcParams.model_fields})
        if cp.name == "qmm-du-fast":
            ctl = design_fast_qmm(tm, mpc)
        elif cp.name == "qmm-du-ipm":
            ctl = design_ipm_qmm(tm, mpc)
        elif cp.name == "qmm-du-rt":
            ctl = design_rt_qmm(tm, mpc)
        else:
            ctl = design_qmm(cp.name, tm, mpc)
    return StackDesign(params, rate_hz, tm, obs, ctl)


class ControlStack:
    """Online state of one rig: virtual environment, observer, controller memory."""

    def __init__(self, design: StackDesign, *, start_m: float = 0.0) -> None:
        self.design = design
        self.venv = VirtualEnvironment(design.params.virtual_tool, design.params.tissue, start_m=start_m)
        self.reset(start_m)

    def reset(self, start_m: float = 0.0) -> None:
        """Tool at rest at ``start_m`` [m]: reference, estimate and u(k-1) cleared."""
        tm = self.design.tracking
        self.venv.reset(start_m)
        self.z_hat = np.zeros(tm.n_states)
        self.z_hat[-1] = start_m * MM_PER_M
        self.delta_prev = 0.0
        self.u_prev_n = 0.0
        self.design.controller.reset()
        self.steps = 0

    def swap_design(self, design: StackDesign) -> None:
        """Use a new design from the next tick on; the estimate and the reference carry over."""
        design.controller.reset()
        self.design = design
        self.venv.tool = design.params.virtual_tool
        self.venv.tissue.set_params(design.params.tissue)

    def step(self, position_m: float, force_n: float) -> StackOutput:
        """One tick with the measured position [m] and operator force [N]."""
        d = self.design
        tm, ts = d.tracking, d.ts
        u_max = d.params.controller.u_max_n
        f_meas = force_n if math.isfinite(force_n) else 0.0
        pos = position_m if math.isfinite(position_m) else float(self.z_hat[-1]) / MM_PER_M
        ve = self.venv.step(f_meas, ts)
        y_mm = float(pos) * MM_PER_M
        region = tm.region_of(y_mm)
        z_s, f_s = tm.target(region, ve.reference_m * MM_PER_M, ve.reference_velocity_m_s * MM_PER_M)
        innovation = d.observer.L[:, 0] * (y_mm - float((tm.C[region] @ self.z_hat)[0]))
        # The motor force a zero deviation means: steady-ramp force less the operator's.
        offset = f_s - f_meas
        xi = self.z_hat - z_s
        if d.controller.augmented:
            xi = np.append(xi, self.delta_prev)
        tail = u_max - abs(offset)
        res: MpcStep = d.controller.step(xi, region, innovation=innovation, u_offset_n=offset, tail_bound_n=tail)
        u_req = offset + res.du
        u = min(max(u_req, -u_max), u_max) if math.isfinite(u_req) else 0.0
        self.delta_prev = u - offset
        # Observer, eq (5): the device feels the motor force plus the operator's.
        f_dev = u + f_meas
        self.z_hat = tm.A[region] @ self.z_hat + tm.B[region][:, 0] * f_dev + innovation
        if not np.all(np.isfinite(self.z_hat)):
            self.z_hat = np.zeros(tm.n_states)
            self.z_hat[-1] = y_mm
        self.u_prev_n = u
        self.steps += 1
        return StackOutput(
            reference_m=ve.reference_m,
            reference_velocity_m_s=ve.reference_velocity_m_s,
            position_m=float(pos),
            force_n=f_meas,
            u_n=u,
            u_requested_n=u_req if math.isfinite(u_req) else 0.0,
            region=region,
            phase=ve.phase,
            fracture_just_happened=ve.fracture_just_happened,
            tissue_force_n=ve.tissue_force_n,
            solve_ms=res.solve_ms,
            status=res.status,
            cost_bound=res.cost_bound,
        )

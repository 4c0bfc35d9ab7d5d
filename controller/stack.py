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

from sinusim.controller import paper
from sinusim.controller.estimation.observer import ObserverDesign, decay_rate_at, design_observer
from sinusim.controller.models.plant import model_set
from sinusim.controller.models.tissue import TissuePhase
from sinusim.controller.models.tracking import MM_PER_M, EstimatorModel, TrackingModel, build_tracking_model, estimator_model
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
    estimator: EstimatorModel

    @property
    def ts(self) -> float:
        return 1.0 / self.rate_hz


@dataclass(frozen=True)
class StackOutput:
    """Everything one tick produced (SI units unless named otherwise).

    ``reference_m`` and ``reference_velocity_m_s`` are the virtual tool at this tick's sample time, the same
    instant as ``position_m`` (the MPC aims at where the tool will be one tick later, the newest information the
    measured force gives). ``tissue_force_n``, ``phase`` and ``fracture_just_happened`` describe the tissue over
    this tick's interval (at its end).
    """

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
    disturbance_n: float = 0.0


def design_stack(params: RigParams, *, rate_hz: float = 200.0, offline: bool = False,
                 solve_budget_s: float | None = None) -> StackDesign:
    """Design the observer and controller for ``params`` at ``rate_hz`` (offline; may raise ValueError).

    The derived model set uses the arm ``params.controller.arm`` (Table 3,
    or a calibrated trainee's); the observer is certified or this raises.
    ``offline``: for simulations, no wall-clock solver time limit, so that a
    result does not depend on the host's load (a real-time loop keeps it).
    ``solve_budget_s``: for a real-time loop, the MPC's solve also stops after
    this long and its step falls back (a late move would miss the tick's
    deadline); the params' own ``solver_time_limit_s`` is unchanged.
    With the offset-free formulation the observer runs on the model with
    the input disturbance, and the QMM solvers fall back to the closed-form
    qmm-du-rt move for the current state.
    """
    if not (math.isfinite(rate_hz) and 1.0 <= rate_hz <= 5000.0):
        raise ValueError(f"rate_hz must be within 1-5000 Hz, got {rate_hz}")
    if solve_budget_s is not None and (offline or not (math.isfinite(solve_budget_s) and solve_budget_s > 0)):
        raise ValueError(f"solve_budget_s must be a positive time for an online design, got {solve_budget_s}")
    cp = params.controller
    offset_free = cp.formulation == "offset-free"
    ms = model_set(cp.model, ts=1.0 / rate_hz, arm=cp.arm)
    tm = build_tracking_model(ms)
    est = estimator_model(tm, disturbance=offset_free)
    if offset_free:
        obs = design_disturbance_observer(est, params.observer.disturbance_decay_rate, ms.ts)
    else:
        obs = design_observer(list(est.A), list(est.C), rho=decay_rate_at(params.observer.decay_rate, ms.ts))
    if cp.name == "pd":
        ctl: Controller = design_pd(tm, u_max_n=cp.u_max_n)
    else:
        mpc = MpcParams(**{k: v for k, v in cp.model_dump().items() if k in MpcParams.model_fields})
        if offline:
            mpc = mpc.model_copy(update={"solver_time_limit_s": math.inf})
        # The budget is the online solves'; qmm-du-rt's one solve is its offline design, which keeps the limit.
        online = mpc if solve_budget_s is None else mpc.model_copy(
            update={"solver_time_limit_s": min(mpc.solver_time_limit_s, solve_budget_s)})
        if cp.name == "qmm-du-fast":
            ctl = design_fast_qmm(tm, online)
        elif cp.name == "qmm-du-ipm":
            ctl = design_ipm_qmm(tm, online)
        elif cp.name == "qmm-du-rt":
            ctl = design_rt_qmm(tm, mpc)
        else:
            ctl = design_qmm(cp.name, tm, online)
        if offset_free and cp.name != "qmm-du-rt":
            ctl.fallback_law = design_rt_qmm(tm, mpc) if ctl.augmented else None
    return StackDesign(params, rate_hz, tm, obs, ctl, est)


#: Step and extent of the decay-rate grid searched above the requested one for the disturbance observer (per 5 ms):
#: a request far below what can be certified (e.g. 0.06) is an error, not silently replaced.
RHO_STEP = 0.005
RHO_SEARCH = 0.05
#: The slowest rate searched: nearer 1 the LMI's margin makes it numerically infeasible (0.9999 per 5 ms failed at 1 kHz).
RHO_TOP = 0.995
#: Where the requested rate cannot be certified, the design asks for the fastest certified grid rate plus this (per
#: 5 ms): at the edge itself every gain explodes (the H2 bound is 573 at the derived set's edge 0.975, 77 at 0.985,
#: 56 with no rate asked, at 0.3 N of force noise), and off it the H2 gain falls smoothly as the rate loosens
#: (docs/CONTROLLER.md, section 9.1).
RHO_EDGE_MARGIN = 0.01
#: Noise of the H2 objective, per 5 ms tick (random walks: scaled by sqrt(ts / 5 ms) at other rates). Force the model
#: does not predict [N] (the arm and device it does not know, the operator between ticks): 1 N, chosen on the
#: population's tuning seed 1 over three plants (0.1 / 0.3 / 1 / 3 N screened with qmm-du-rt) and held out on seeds 3
#: and 5 (docs/BENCHMARKS.md); step of the disturbance [N], the "about 0.02 N per tick" of issue #15's measured fix
#: (0.005-0.05 made no difference); position noise [mm], the order of the encoder's resolution.
H2_FORCE_NOISE_N = 1.0
H2_DISTURBANCE_STEP_N = 0.02
H2_POSITION_NOISE_MM = 0.01


def design_disturbance_observer(est: EstimatorModel, rho_per_5ms: float, ts: float) -> ObserverDesign:
    """The certified observer with the disturbance state (offline; raises ValueError).

    At the requested decay rate if it can be certified there: the smallest-trace gain, as for the position
    observer (the paper's set, 0.945). Otherwise (the derived set: the arm's slow, nearly unobservable mode
    bounds the rate near 0.975) the fastest certified rate on a 0.005 grid up to 0.05 above the request is found
    (further is an error), and the gain is the one of least guaranteed H2 cost certified ``RHO_EDGE_MARGIN`` slower:
    the smallest-trace gains near that edge are erratic (d gain 8.0 / 2.3 / 11.3 / 4.8 N/mm at 0.975-0.99) and, at
    the edge, limit-cycle on a plant whose gain differs from the model's (docs/CONTROLLER.md, section 9.1).
    """
    def design(rho: float) -> ObserverDesign:
        return design_observer(list(est.A), list(est.C), rho=decay_rate_at(rho, ts))

    try:
        return design(rho_per_5ms)
    except ValueError:
        pass
    steps = round(RHO_SEARCH / RHO_STEP)
    grid = [min(rho_per_5ms + k * RHO_STEP, RHO_TOP) for k in range(1, steps + 1)]
    design(grid[-1])  # raises if even the top of the search cannot be certified
    lo, hi = 0, len(grid) - 1  # bisection: grid[hi] certified, everything below grid[lo] not
    while lo < hi:
        mid = (lo + hi) // 2
        try:
            design(grid[mid])
            hi = mid
        except ValueError:
            lo = mid + 1
    rho = min(grid[hi] + RHO_EDGE_MARGIN, RHO_TOP)
    walk = math.sqrt(ts / paper.SAMPLE_TIME_S)
    n = est.n_states
    noise = [np.hstack([H2_FORCE_NOISE_N * walk * b, H2_DISTURBANCE_STEP_N * walk * np.eye(n)[:, [n - 1]]]) for b in est.B]
    return design_observer(list(est.A), list(est.C), rho=decay_rate_at(rho, ts), objective="h2",
                           process_noise=noise, measurement_noise=H2_POSITION_NOISE_MM)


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
        self.z_hat = np.zeros(self.design.estimator.n_states)
        self.z_hat[tm.n_states - 1] = start_m * MM_PER_M
        self.delta_prev = 0.0
        self.u_prev_n = 0.0
        self.design.controller.reset()
        self.steps = 0

    def swap_design(self, design: StackDesign) -> None:
        """Use a new design from the next tick on; the estimate and the reference carry over.

        The disturbance estimate carries over if both designs have one, starts at 0 if only the new one does.
        """
        design.controller.reset()
        n_new, n_old = design.estimator.n_states, self.z_hat.shape[0]
        if n_new != n_old:
            z = np.zeros(n_new)
            k = min(n_new, n_old)
            z[:k] = self.z_hat[:k]
            self.z_hat = z
        self.design = design
        self.venv.tool = design.params.virtual_tool
        self.venv.tissue.set_params(design.params.tissue)

    def step(self, position_m: float, force_n: float) -> StackOutput:
        """One tick with the measured position [m] and operator force [N]."""
        d = self.design
        tm, ts, est = d.tracking, d.ts, d.estimator
        nz = tm.n_states
        cp = d.params.controller
        u_max = cp.u_max_n
        f_meas = force_n if math.isfinite(force_n) else 0.0
        pos = position_m if math.isfinite(position_m) else float(self.z_hat[nz - 1]) / MM_PER_M
        # Recorded at the sample time, so that y(t_k) is compared with r(t_k), not with the next tick's target.
        r_now_m, r_dot_now_m_s = self.venv.r, self.venv.r_dot
        ve = self.venv.step(f_meas, ts)
        y_mm = float(pos) * MM_PER_M
        region = tm.region_of(y_mm)
        z_s, f_s = tm.target(region, ve.reference_m * MM_PER_M, ve.reference_velocity_m_s * MM_PER_M)
        innovation = d.observer.L[:, 0] * (y_mm - float((est.C[region] @ self.z_hat)[0]))
        # The motor force a zero deviation means: steady-ramp force less the operator's, less the
        # estimated disturbance (offset-free: the device then feels F_s + d_hat - d = F_s on average).
        d_hat = float(self.z_hat[nz]) if est.disturbance else 0.0
        offset = f_s - f_meas - d_hat
        xi = self.z_hat[:nz] - z_s
        if d.controller.augmented:
            xi = np.append(xi, self.delta_prev)
        # Tail bound: the paper's u_max - |offset| collapses when the feed-forward is large; the
        # offset-free formulation bounds the tail's deviation by u_max (docs/CONTROLLER.md 9.3).
        tail = u_max if cp.formulation == "offset-free" else u_max - abs(offset)
        res: MpcStep = d.controller.step(xi, region, innovation=innovation[:nz], u_offset_n=offset, tail_bound_n=tail)
        u_req = offset + res.du
        u = min(max(u_req, -u_max), u_max) if math.isfinite(u_req) else 0.0
        self.delta_prev = u - offset
        # Observer, eq (5): the device feels the motor force plus the operator's.
        f_dev = u + f_meas
        self.z_hat = est.A[region] @ self.z_hat + est.B[region][:, 0] * f_dev + innovation
        if est.disturbance:
            lim = d.params.observer.disturbance_limit_n
            self.z_hat[nz] = min(max(self.z_hat[nz], -lim), lim)
        if not np.all(np.isfinite(self.z_hat)):
            self.z_hat = np.zeros(est.n_states)
            self.z_hat[nz - 1] = y_mm
        self.u_prev_n = u
        self.steps += 1
        return StackOutput(
            reference_m=r_now_m,
            reference_velocity_m_s=r_dot_now_m_s,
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
            disturbance_n=d_hat,
        )

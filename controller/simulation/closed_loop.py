"""Closed-loop simulation: the true plant, the load cell and the control stack.

The true plant is the continuous-time piecewise-linear cascade of eq (3)
and eq (33) with the *true* arm of the simulated operator, in SI states
[v_d, v_h, w, p]. It is integrated exactly (ZOH per substep) at >= 1 kHz,
and its region switches on the true position p at every substep. The
device feels the motor force plus the operator force; the load cell
measures the operator force with noise and quantisation at its own rate,
held between samples. The control stack runs at Ts on what it measures.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from sinusim.controller.assessment.metrics import TrialMetrics, compute_metrics
from sinusim.controller.models.plant import (
    ArmParams,
    DeviceParams,
    continuous_from_discrete,
    continuous_region_model,
    paper_model_set,
    zoh,
)
from sinusim.controller.models.tracking import with_position_state
from sinusim.controller.params import OperatorParams, RigParams
from sinusim.controller.stack import ControlStack, StackDesign, design_stack

MIN_PLANT_RATE_HZ = 1000.0
#: The device's end stop, a stiff spring-damper at the travel limit (+/- 50 mm, like the virtual
#: tool's): stiffness [N/m] and damping [N s/m], critically damped for the ~0.5 kg device.
END_STOP_STIFFNESS_N_PER_M = 5000.0
END_STOP_DAMPING_N_S_PER_M = 100.0


def substeps_per_tick(ts: float) -> int:
    """Plant substeps per control tick of ``ts`` [s]: the true plant runs at >= 2 x MIN_PLANT_RATE_HZ."""
    return max(1, math.ceil(ts * MIN_PLANT_RATE_HZ * 2 - 1e-9))


class TruePlant:
    """Exact piecewise-linear integration of the device and the operator's arm.

    Parameters
    ----------
    arm : ArmParams
        The operator's true arm (the ``derived`` plant only).
    substep_s : float
        Integration step [s] (<= 1 ms); inputs are held over it.
    model : {"derived", "paper"}
        ``derived``: eq (3) with eq (33) and ``arm``. ``paper``: the continuous
        equivalent of eqs (35)-(37) (matrix logarithm), its arm baked in; it
        lets the controller be checked on the paper's own model.
    """

    def __init__(self, arm: ArmParams, *, substep_s: float, device: DeviceParams | None = None,
                 model: str = "derived", travel_limit_m: float = 0.05) -> None:
        self.device = device if device is not None else DeviceParams()
        self.h = substep_s
        self.travel_limit_m = travel_limit_m
        if model == "derived":
            cont = [continuous_region_model(a, b, arm) for a, b in zip(self.device.damping_per_s, self.device.gain_per_kg)]
        elif model == "paper":
            cont = [continuous_from_discrete(r) for r in paper_model_set().regions]
        else:
            raise ValueError(f"unknown plant {model!r}: expected 'derived' or 'paper'")
        self._ad, self._bd = [], []
        for c in cont:
            d = zoh(with_position_state(c), substep_s)
            self._ad.append(d.A.copy())
            self._bd.append(d.B[:, 0].copy())
        # The velocity output of eq (34) (hand velocity), padded for the position state.
        self._c_vel = np.append(cont[0].C[0], 0.0)
        self.x = np.zeros(4)

    def reset(self, position_m: float) -> None:
        """At rest at ``position_m`` [m]."""
        self.x = np.zeros(4)
        self.x[3] = position_m

    @property
    def position_m(self) -> float:
        return float(self.x[3])

    @property
    def velocity_m_s(self) -> float:
        return float(self._c_vel @ self.x)

    def region(self) -> int:
        return self.region_at(float(self.x[3]))

    def region_at(self, position_m: float) -> int:
        """The device region (0, 1, 2) at ``position_m`` [m]."""
        lo, hi = self.device.region_bounds_m
        return 0 if position_m < lo else (2 if position_m > hi else 1)

    def substep_matrices(self, region: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(A, b) of one substep in ``region``: x+ = A x + b f for the total device force f [N] (no end stop)."""
        return self._ad[region], self._bd[region]

    def substep(self, force_n: float) -> None:
        """Advance one substep under the total device force ``force_n`` [N] (plus the end stop's)."""
        j = self.region()
        over = abs(self.x[3]) - self.travel_limit_m
        if over > 0.0:
            v = self.velocity_m_s
            force_n += -math.copysign(END_STOP_STIFFNESS_N_PER_M * over, self.x[3]) - END_STOP_DAMPING_N_S_PER_M * v
        self.x = self._ad[j] @ self.x + self._bd[j] * force_n


class LoadCell:
    """Sample-and-hold force sensor with noise and quantisation."""

    def __init__(self, params: OperatorParams, *, seed: int = 0) -> None:
        self.p = params
        self.rng = np.random.default_rng(seed)
        self.period = 1.0 / params.sensor_rate_hz
        self.next_t = 0.0
        self.value = 0.0
        self.sample_t = -math.inf

    def read(self, t: float, true_force_n: float) -> float:
        """The held reading at time ``t`` [s]."""
        if t + 1e-12 >= self.next_t:
            v = true_force_n + self.p.sensor_noise_n * self.rng.standard_normal()
            q = self.p.sensor_quantum_n
            self.value = round(v / q) * q if q > 0 else v
            self.sample_t = t
            self.next_t += self.period
        return self.value


@dataclass(frozen=True)
class SimResult:
    """Per-control-step traces of one run (SI units)."""

    controller: str
    model: str
    plant: str
    rate_hz: float
    t: NDArray[np.float64]
    position_m: NDArray[np.float64]
    reference_m: NDArray[np.float64]
    force_measured_n: NDArray[np.float64]
    force_true_n: NDArray[np.float64]
    u_n: NDArray[np.float64]
    u_requested_n: NDArray[np.float64]
    u_max_n: float
    region: NDArray[np.int64]
    phase: tuple[str, ...]
    tissue_force_n: NDArray[np.float64]
    solve_ms: NDArray[np.float64]
    status: tuple[str, ...]
    cost_bound: NDArray[np.float64]
    step_ms: NDArray[np.float64]  # wall time of each ControlStack.step, the controller's solve included [ms]


ForceFn = Callable[[float], float]


def simulate(
    operator_force: ForceFn,
    duration_s: float,
    *,
    params: RigParams | None = None,
    rate_hz: float = 200.0,
    design: StackDesign | None = None,
    seed: int = 0,
    plant: str = "derived",
    device: DeviceParams | None = None,
    progress: Callable[[float], None] | None = None,
) -> SimResult:
    """Run the closed loop for ``duration_s`` [s] under ``operator_force(t)`` [N].

    ``design`` (from ``design_stack``) may be passed to reuse an offline design;
    ``plant`` chooses the true plant (see ``TruePlant``), and ``device`` its device
    (the ``derived`` plant; default eq (3)'s), which the controller's model does not know.
    """
    params = params if params is not None else RigParams()
    design = design if design is not None else design_stack(params, rate_hz=rate_hz, offline=True)
    ts = design.ts
    n_sub = substeps_per_tick(ts)
    true_plant = TruePlant(params.operator.arm, substep_s=ts / n_sub, device=device, model=plant,
                           travel_limit_m=params.virtual_tool.travel_limit_m)
    start = params.operator.start_position_m
    true_plant.reset(start)
    cell = LoadCell(params.operator, seed=seed)
    stack = ControlStack(design, start_m=start)
    steps = int(math.floor(duration_s / ts + 1e-9))
    out = {k: np.zeros(steps) for k in ("t", "y", "r", "fm", "ft", "u", "ureq", "tf", "solve", "cost", "step")}
    region = np.zeros(steps, dtype=np.int64)
    phase: list[str] = []
    status: list[str] = []
    for k in range(steps):
        t = k * ts
        f_true = operator_force(t)
        f_meas = cell.read(t, f_true)
        t0 = time.perf_counter()
        s = stack.step(true_plant.position_m, f_meas)
        out["step"][k] = (time.perf_counter() - t0) * 1e3
        for i in range(n_sub):
            true_plant.substep(s.u_n + operator_force(t + i * true_plant.h))
        out["t"][k], out["y"][k], out["r"][k] = t, s.position_m, s.reference_m
        out["fm"][k], out["ft"][k], out["u"][k], out["ureq"][k] = f_meas, f_true, s.u_n, s.u_requested_n
        out["tf"][k], out["solve"][k], out["cost"][k] = s.tissue_force_n, s.solve_ms, s.cost_bound
        region[k] = s.region
        phase.append(s.phase.value)
        status.append(s.status)
        if progress is not None and k % 50 == 0:
            progress((k + 1) / steps)
    return SimResult(
        controller=params.controller.name,
        model=params.controller.model,
        plant=plant,
        rate_hz=design.rate_hz,
        t=out["t"],
        position_m=out["y"],
        reference_m=out["r"],
        force_measured_n=out["fm"],
        force_true_n=out["ft"],
        u_n=out["u"],
        u_requested_n=out["ureq"],
        u_max_n=params.controller.u_max_n,
        region=region,
        phase=tuple(phase),
        tissue_force_n=out["tf"],
        solve_ms=out["solve"],
        status=tuple(status),
        cost_bound=out["cost"],
        step_ms=out["step"],
    )


def metrics_of(result: SimResult) -> TrialMetrics:
    """Metrics of a simulated run."""
    return compute_metrics(
        t=result.t,
        position_m=result.position_m,
        reference_m=result.reference_m,
        force_n=result.force_measured_n,
        u_n=result.u_n,
        u_requested_n=result.u_requested_n,
        phase=result.phase,
        solve_ms=result.solve_ms,
        status=result.status,
        u_max=result.u_max_n,
        controller=result.controller,
        model=result.model,
        rate_hz=result.rate_hz,
    )

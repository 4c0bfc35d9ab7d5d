"""Computations behind the reproduction report (Section 4 of the paper); no plotting, no files.

* ``observer_step_experiment``: Section 4.1, Figs. 6-7: a 5 N step into the
  switched 3-state model, x(0) = [0 0 0.001], x_hat(0) = [0 0 0.0015],
  observers with our certified gain and with the paper's two gains of eq (38).
* ``switch_jumps``: the measured effect of the delta-u cost: the largest
  |delta-u| and the total variation of u in a window around each region switch.
* ``calibration_benefit``: arms 30 % away from Table 3, each calibrated in
  the simulator; tracking RMSD on each profile with the controller designed
  for the mean arm, for the identified arm and for the true arm.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from sinusim.controller import paper
from sinusim.controller.assessment.metrics import rmsd_percent
from sinusim.controller.estimation.identification import identify_arm, simulate_calibration
from sinusim.controller.estimation.observer import Observer, design_observer, paper_observer_gains
from sinusim.controller.models.plant import ArmParams, model_set
from sinusim.controller.params import ControllerParams, OperatorParams, RigParams
from sinusim.controller.simulation.closed_loop import simulate
from sinusim.controller.simulation.profiles import load_profile
from sinusim.controller.stack import design_stack


@dataclass(frozen=True)
class ObserverExperiment:
    """Traces of the Section 4.1 experiment: output y and each observer's estimate."""

    model: str
    t: NDArray[np.float64]
    y: NDArray[np.float64]
    region: NDArray[np.int64]
    estimates: dict[str, NDArray[np.float64]]
    spectral_radius: dict[str, tuple[float, ...]]
    rho: float


def observer_step_experiment(
    *, model: str = "paper", duration_s: float = 1.5, start_position_m: float = -0.015
) -> ObserverExperiment:
    """Run the 5 N step through the switched model with three observer gains.

    The region is selected from the position, integrated from the output
    velocity from ``start_position_m``, so the step crosses both boundaries.
    """
    ms = model_set(model)
    a = [r.A for r in ms.regions]
    b = [r.B for r in ms.regions]
    c = [r.C for r in ms.regions]
    ours = design_observer(a, c, rho=paper.OBSERVER_DECAY_RATE)
    gains = {"ours": ours.L}
    if model == "paper":
        pg = paper_observer_gains()
        gains["paper L_p (eq 38)"] = pg["L_printed"]
        gains["paper P_e^-1 Y_e (eq 38)"] = pg["L_from_P_and_Y"]
    from sinusim.controller.estimation.observer import spectral_radii

    radii = {k: spectral_radii(g, a, c) for k, g in gains.items()}
    observers = {k: Observer(a, b, c, g, x0=np.array(paper.OBSERVER_XHAT0)) for k, g in gains.items()}
    x = np.array(paper.OBSERVER_X0, dtype=float)
    steps = int(round(duration_s / ms.ts))
    t = np.arange(steps) * ms.ts
    ys = np.zeros(steps)
    regs = np.zeros(steps, dtype=np.int64)
    est = {k: np.zeros(steps) for k in gains}
    pos = start_position_m
    u = np.array([paper.OBSERVER_STEP_N])
    for k in range(steps):
        j = int(ms.region_of(pos))
        y = float((c[j] @ x)[0])
        ys[k], regs[k] = y, j
        for name, ob in observers.items():
            est[name][k] = float(ob.output(j)[0])
            ob.step(j, u, y)
        x = a[j] @ x + b[j] @ u
        pos += ms.ts * y
    return ObserverExperiment(model, t, ys, regs, est, radii, ours.rho)


@dataclass(frozen=True)
class SwitchJumps:
    """Control smoothness around region switches."""

    switches: int
    max_abs_du_n: float
    mean_total_variation_n: float


def switch_jumps(u_n: NDArray[np.float64], region: NDArray[np.int64], *, ts: float, window_s: float = 0.05) -> SwitchJumps:
    """Largest |u(k) - u(k-1)| and mean total variation of u within +/- ``window_s`` of each switch."""
    u = np.asarray(u_n, dtype=float)
    reg = np.asarray(region)
    idx = np.flatnonzero(np.diff(reg) != 0) + 1
    if idx.size == 0:
        return SwitchJumps(0, float("nan"), float("nan"))
    w = max(1, int(round(window_s / ts)))
    du = np.abs(np.diff(u, prepend=u[0]))
    max_du, tvs = 0.0, []
    for k in idx:
        lo, hi = max(k - w, 1), min(k + w + 1, u.size)
        seg = du[lo:hi]
        max_du = max(max_du, float(seg.max()))
        tvs.append(float(seg.sum()))
    return SwitchJumps(int(idx.size), max_du, float(np.mean(tvs)))


def away_arms(count: int, *, away: float = 0.3, seed: int = 0) -> list[tuple[float, ...]]:
    """``count`` distinct factor sets (m, k1, k2, b1, b2), each factor 1 +/- ``away``, in a seeded order."""
    combos = list(itertools.product((1.0 - away, 1.0 + away), repeat=5))
    order = np.random.default_rng(seed).permutation(len(combos))
    return [combos[i] for i in order[: min(count, len(combos))]]


@dataclass(frozen=True)
class IdentificationRow:
    """One simulated calibration: how close the estimate came, and what it said about itself."""

    arm_factors: tuple[float, ...]
    estimate: ArmParams
    converged: bool
    ambiguity: float
    max_relative_std: float
    max_error_percent: float  # largest |identified / true - 1| over the five parameters
    fit_percent: float


def identification_sweep(arm_factors: Sequence[tuple[float, ...]], *, calibration_s: float = 30.0,
                         seed: int = 0) -> list[IdentificationRow]:
    """Calibrate each arm once in the simulator (seed ``seed + i``) and compare the estimate with the truth."""
    rows = []
    for i, factors in enumerate(arm_factors):
        truth = ArmParams().scaled(tuple(factors))  # type: ignore[arg-type]
        est = identify_arm(simulate_calibration(truth, duration_s=calibration_s, seed=seed + i))
        error = float(np.max(np.abs(est.arm.values() / truth.values() - 1.0))) * 100.0
        rows.append(IdentificationRow(tuple(factors), est.arm, est.converged, est.ambiguity, max(est.relative_std),
                                      error, est.fit_percent))
    return rows


@dataclass(frozen=True)
class BenefitRow:
    """One arm on one profile: how much calibrating it helps tracking."""

    arm_factors: tuple[float, ...]
    profile: str
    converged: bool
    ambiguity: float
    max_error_percent: float  # largest |identified / true - 1| over the five parameters
    rmsd_mean_arm_percent: float
    rmsd_identified_percent: float
    rmsd_true_arm_percent: float


def calibration_benefit(
    identified: Sequence[IdentificationRow],
    *,
    profiles: Sequence[str] = ("slow", "medium", "fast"),
    controller: str = "qmm-du-rt",
    rate_hz: float = 200.0,
    seed: int = 0,
    progress: Callable[[float], None] | None = None,
) -> list[BenefitRow]:
    """Track each profile with the true arm in the plant and three designs per calibrated arm.

    The controller and observer assume the mean arm (Table 3), the identified
    arm (``identified``, from ``identification_sweep``) or the true arm (the
    best a calibration could achieve).
    """
    rows: list[BenefitRow] = []
    base = ControllerParams(name=controller, model="derived")  # type: ignore[arg-type]
    mean_design = design_stack(RigParams(controller=base), rate_hz=rate_hz, offline=True)
    for i, ident in enumerate(identified):
        true_arm = ArmParams().scaled(ident.arm_factors)  # type: ignore[arg-type]
        designs = {
            "mean": mean_design,
            "identified": design_stack(RigParams(controller=base.model_copy(update={"arm": ident.estimate})), offline=True,
                                       rate_hz=rate_hz),
            "true": design_stack(RigParams(controller=base.model_copy(update={"arm": true_arm})), rate_hz=rate_hz, offline=True),
        }
        for name in profiles:
            prof = load_profile(name)
            rmsd = {}
            for key, design in designs.items():
                params = design.params.model_copy(update={"operator": OperatorParams(arm=true_arm, profile=name)})
                res = simulate(prof.force_at, prof.duration_s, params=params, design=design, seed=seed)
                rmsd[key] = rmsd_percent(res.position_m, res.reference_m)
            rows.append(BenefitRow(ident.arm_factors, name, ident.converged, ident.ambiguity, ident.max_error_percent,
                                   rmsd["mean"], rmsd["identified"], rmsd["true"]))
        if progress is not None:
            progress((i + 1) / len(identified))
    return rows

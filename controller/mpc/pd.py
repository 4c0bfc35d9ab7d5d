"""PD (impedance) tracking baseline, tuned offline on the tracking model.

delta = -k_p (p_hat - r) - k_d (v_hat - r'), on top of the same
feed-forward as the MPC (the steady-ramp force minus the measured operator
force). ``design_pd`` grid-searches (k_p, k_d) on the nominal (middle)
region for the smallest integrated squared error of a 1 mm step under the
input bound, so the baseline is tuned, not guessed.
"""

from __future__ import annotations

import math
import time

import numpy as np
from numpy.typing import NDArray

from sinusim.controller.models.tracking import TrackingModel
from sinusim.controller.mpc.qmm import MpcStep


class PdController:
    """Online PD step; same call shape as ``QmmController.step``."""

    variant = "pd"
    augmented = False

    def __init__(self, tm: TrackingModel, kp_n_per_mm: float, kd_n_s_per_mm: float, *, u_max_n: float) -> None:
        self.tm = tm
        self.kp = kp_n_per_mm
        self.kd = kd_n_s_per_mm
        self.u_max_n = u_max_n
        self.n = tm.n_states
        # Gain on the deviation state per region: the model's own hand velocity (its velocity
        # output, ``velocity_row``: the state v_h in the derived set, a mix in the paper's) and position.
        self.gains = []
        for row in tm.velocity_row:
            g = -kd_n_s_per_mm * row[None, :].copy()
            g[0, -1] = -kp_n_per_mm
            self.gains.append(g)
        self.gain = self.gains[tm.n_regions // 2]
        self.fallback_law = None
        self.reset()

    def reset(self) -> None:
        self.fallbacks = 0
        self.solves = 0

    def step(self, xi: NDArray[np.float64], region: int, *, innovation: NDArray[np.float64],
             u_offset_n: float, tail_bound_n: float) -> MpcStep:
        t0 = time.perf_counter()
        x = np.where(np.isfinite(xi), xi, 0.0)
        gain = self.gains[region] if 0 <= region < len(self.gains) else self.gain
        delta = float((gain @ x)[0])
        delta = min(max(delta, -self.u_max_n - u_offset_n), self.u_max_n - u_offset_n)
        self.solves += 1
        return MpcStep(delta, gain, float("nan"), "optimal", (time.perf_counter() - t0) * 1e3)


def _step_cost(tm: TrackingModel, kp: float, kd: float, u_max: float, steps: int) -> float:
    region = tm.n_regions // 2
    a, b, vel = tm.A[region], tm.B[region][:, 0], tm.velocity_row[region]
    x = np.zeros(tm.n_states)
    x[-1] = -1.0  # 1 mm below the reference
    cost = 0.0
    for _ in range(steps):
        u = min(max(-kp * x[-1] - kd * float(vel @ x), -u_max), u_max)
        x = a @ x + b * u
        cost += x[-1] ** 2
        if not math.isfinite(cost) or cost > 1e9:
            return math.inf
    return cost * tm.ts


def design_pd(tm: TrackingModel, *, u_max_n: float) -> PdController:
    """Tune (k_p, k_d) by grid search on a 1 mm step (1.5 s) of the middle region."""
    steps = int(round(1.5 / tm.ts))
    best = (math.inf, 0.0, 0.0)
    for kp in np.geomspace(0.05, 50.0, 25):
        for kd in np.geomspace(0.005, 5.0, 25):
            c = _step_cost(tm, float(kp), float(kd), u_max_n, steps)
            if c < best[0]:
                best = (c, float(kp), float(kd))
    if not math.isfinite(best[0]):
        raise ValueError("no stable PD gains found on the grid")
    return PdController(tm, best[1], best[2], u_max_n=u_max_n)

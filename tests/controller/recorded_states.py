"""Closed-loop states recorded from a randomised operator, for the solver-agreement tests."""

from __future__ import annotations

import math
from functools import cache
from typing import Any

import numpy as np

from sinusim.controller.mpc import ipm_kernel
from sinusim.controller.mpc.ipm_qmm import IpmQmmController
from sinusim.controller.params import ControllerParams, RigParams
from sinusim.controller.simulation.closed_loop import simulate
from sinusim.controller.simulation.operators import draw_population, operator_profile
from sinusim.controller.stack import StackDesign, design_stack


@cache
def recorded_run(controller: str, model: str, formulation: str) -> tuple[StackDesign, tuple[tuple[Any, ...], ...]]:
    """Every controller call of a closed-loop run of the first operator of population (10, 2) who keeps pushing
    after the fracture (the plunge, the travel stop, saturated first moves), as (xi, region, kwargs), at the shipped
    defaults."""
    op = next(o for o in draw_population(10, 2) if "keeps-pushing" in o.tags)
    prof = operator_profile(op)
    cp = ControllerParams(name=controller, model=model, formulation=formulation)  # type: ignore[arg-type]
    design = design_stack(RigParams(controller=cp), offline=True)
    calls: list[tuple[Any, ...]] = []
    step = design.controller.step

    def spy(xi: np.ndarray, region: int, **kw: Any) -> Any:
        calls.append((xi.copy(), region, {k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in kw.items()}))
        return step(xi, region, **kw)

    design.controller.step = spy  # type: ignore[method-assign]
    simulate(prof.force_at, prof.duration_s, params=op.rig_params(controller=cp), design=design, seed=op.seed)
    design.controller.step = step  # type: ignore[method-assign]
    return design, tuple(calls)


#: The plunge: calls whose feed-forward exceeds any the loading needs (5-7 N on these runs; 11-18 N in the plunge).
PLUNGE_FEED_FORWARD_N = 8.0
#: Calls either side of the plunge taken one by one: the fracture's approach, the travel stop, the release.
PLUNGE_MARGIN = 100
#: Elsewhere (the steady loading, the rest after the release) one call in this many.
EASY_STRIDE = 5


def plunge_and_every_nth(calls: tuple[tuple[Any, ...], ...]) -> list[int]:
    """Indices of the calls a reference checks: every call of the plunge and ``PLUNGE_MARGIN`` either side, one in
    ``EASY_STRIDE`` elsewhere. Every state where a solver has disagreed with the reference on any host so far lay
    in the plunge (calls 675-863 of 1112); the reference's solve is most of these tests' time."""
    plunge = [i for i, (_, _, kw) in enumerate(calls) if abs(kw["u_offset_n"]) > PLUNGE_FEED_FORWARD_N]
    if not plunge:
        raise ValueError("the recorded run has no plunge")
    lo, hi = plunge[0] - PLUNGE_MARGIN, plunge[-1] + PLUNGE_MARGIN
    return [i for i in range(len(calls)) if lo <= i <= hi or i % EASY_STRIDE == 0]


def capture_solves(ipm: IpmQmmController) -> list[tuple[int, np.ndarray, tuple[Any, ...], dict[str, float]]]:
    """Record (region, theta, result, kwargs) of every ``solve_lmi`` of ``ipm`` from now on (theta: its data)."""
    solved: list[tuple[int, np.ndarray, tuple[Any, ...], dict[str, float]]] = []
    solve = ipm.solve_lmi

    def spy(free: np.ndarray, region: int, **kw: float) -> tuple[Any, ...]:
        out = solve(free, region, **kw)
        solved.append((region, ipm._theta.copy(), out, kw))
        return out

    ipm.solve_lmi = spy  # type: ignore[method-assign]
    return solved


def worst_lmi_eig(ipm: IpmQmmController, region: int, theta: np.ndarray, phi: np.ndarray, y: np.ndarray, gamma: float,
                  du: float) -> float:
    """The smallest eigenvalue over the IPM's LMI blocks at the (scaled) point (Phi, Y, gamma, du), each relative to
    max(1, the block's largest entry): >= 0 where the point is feasible."""
    x = np.concatenate([phi[ipm._iu, ipm._ju], y.ravel(), [gamma, du]])
    return min(float(np.linalg.eigvalsh(0.5 * (b + b.T))[0]) / max(1.0, float(np.abs(b).max()))
               for b in ipm._blocks(region, x, theta))


def ipm_certified_gap(ipm: IpmQmmController, region: int, theta: np.ndarray) -> float:
    """How far the last accepted solve of ``ipm`` (compiled) can be above the optimum of its problem, relative to its
    gamma, certified by weak duality from its final dual iterate Z (inf unless Z >= 0 to rounding).

    For every feasible x with gamma(x) <= the solve's gamma_I: gamma(x) = -<F0, Z> + <Z, S(x)> + rd'x
    >= -<F0, Z> - |rd| R, where rd = c - F'(Z) is the dual residual and R bounds |x| there: Phi <= gamma I
    (implied by the middle-region vertex LMI, ``sinusim.controller.mpc.ipm_qmm``), so |Phi|_F <= sqrt(n) gamma_I;
    the tail bound gives |e Phi + Y|^2 <= u_tail^2 gamma_I; du lies within its bounds. Independent of the reference:
    where the reference is itself off (a point outside the LMIs), this still tells whether the IPM's is optimal.
    """
    if not ipm.compiled:
        raise ValueError("ipm_certified_gap reads the compiled kernel's workspace")
    lmi = ipm._full if ipm.stats.full else ipm._relaxed
    x = ipm._warm[lmi.with_eq13][1]
    f0, d = ipm._scaled(lmi, region, theta)
    dd = d.reshape(lmi.nb, lmi.N)
    z = ipm._work[lmi.with_eq13].mats[ipm_kernel.Z] * dd[:, :, None] * dd[:, None, :]  # D Z D: the dual of S, not D S D
    if min(float(np.linalg.eigvalsh(b)[0]) for b in z) < -1e-12 * max(1.0, float(np.abs(z).max())):
        return math.inf
    rd = ipm._c - lmi.fmat[region] @ z.ravel()
    n, gamma = ipm.n, float(x[ipm._i_gamma])
    u2, du_lo, du_hi = theta[n + 3], theta[n + 1], theta[n + 2]
    radius = math.sqrt(n * gamma**2 + (math.sqrt(u2 * gamma) + float(np.linalg.norm(ipm._e_t_inv)) * gamma) ** 2
                       + gamma**2 + max(du_lo**2, du_hi**2))
    lower = -float(f0 @ z.ravel()) - float(np.linalg.norm(rd)) * radius
    return (gamma - lower) / abs(gamma)

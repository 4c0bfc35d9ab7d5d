"""qmm-du-rt: robust invariance of its ellipsoid, bounds and set membership over a run, fallback."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sinusim.controller.models.plant import model_set
from sinusim.controller.models.tracking import TrackingModel, build_tracking_model
from sinusim.controller.mpc.qmm import MpcParams
from sinusim.controller.mpc.rt_qmm import RtQmmController, design_rt_qmm
from sinusim.controller.params import ControllerParams, RigParams
from sinusim.controller.simulation.closed_loop import simulate
from sinusim.controller.simulation.profiles import load_profile
from sinusim.controller.stack import design_stack

PARAMS = MpcParams()


@pytest.fixture(scope="module")
def tm() -> TrackingModel:
    return build_tracking_model(model_set("derived"))


@pytest.fixture(scope="module")
def rt(tm: TrackingModel) -> RtQmmController:
    return design_rt_qmm(tm, PARAMS)


def _augmented(tm: TrackingModel, region: int) -> tuple[np.ndarray, np.ndarray]:
    """xi(k+1) = A xi + B du for xi = [z; u(k-1)], written out independently of the controller."""
    nz = tm.n_states
    a = np.zeros((nz + 1, nz + 1))
    a[:nz, :nz] = tm.A[region]
    a[:nz, nz:] = tm.B[region]
    a[nz, nz] = 1.0
    return a, np.append(tm.B[region][:, 0], 1.0)


def test_ellipsoid_robustly_invariant_under_tail_law(rt: RtQmmController, tm: TrackingModel) -> None:
    q = np.diag(np.diag(rt._q_orig))
    for region in range(tm.n_regions):
        a, b = _augmented(tm, region)
        a_cl = a + np.outer(b, rt.psi[0])
        # Robust Lyapunov decrease with the stage cost: A_cl' P A_cl - P + Q + r Psi' Psi <= 0.
        lhs = a_cl.T @ rt.P @ a_cl - rt.P + q + rt.r * rt.psi.T @ rt.psi
        assert np.linalg.eigvalsh(0.5 * (lhs + lhs.T)).max() <= 1e-6 * np.abs(rt.P).max()
    # Tail input bound on the level set: max |h xi| over xi' P xi <= alpha equals u_t.
    h = rt.psi[0].copy()
    h[-1] += 1.0
    for u_t in (0.5, 5.0):
        alpha = rt.level_per_n2 * u_t**2
        assert math.sqrt(alpha * h @ np.linalg.solve(rt.P, h)) == pytest.approx(u_t, rel=1e-9)


def test_run_respects_bound_and_stays_in_set() -> None:
    params = RigParams(controller=ControllerParams(name="qmm-du-rt"))
    design = design_stack(params)
    ctl = design.controller
    assert isinstance(ctl, RtQmmController)
    tm = design.tracking
    seen: list[tuple[np.ndarray, int, dict[str, object], object]] = []
    inner = ctl.step

    def recording(xi: np.ndarray, region: int, **kw: object) -> object:
        res = inner(xi, region, **kw)  # type: ignore[arg-type]
        seen.append((xi.copy(), region, dict(kw), res))
        return res

    ctl.step = recording  # type: ignore[method-assign]
    prof = load_profile("medium")
    run = simulate(prof.force_at, 8.0, params=params, design=design)
    u_max = params.controller.u_max_n
    assert np.all(np.abs(run.u_n) <= u_max + 1e-12)
    in_set = 0
    for xi, region, kw, res in seen:
        off = float(kw["u_offset_n"])  # type: ignore[arg-type]
        assert abs(off + res.du) <= u_max + 1e-9  # type: ignore[attr-defined]
        in_set += ctl.in_invariant_set(xi, float(kw["tail_bound_n"]))  # type: ignore[arg-type]
        if res.status == "optimal":  # type: ignore[attr-defined]
            a, b = _augmented(tm, region)
            inn = np.append(np.asarray(kw["innovation"]), 0.0)
            nxt = a @ xi + inn + b * (res.du - xi[-1])  # type: ignore[attr-defined]
            assert ctl.in_invariant_set(nxt, float(kw["tail_bound_n"]))  # type: ignore[arg-type]
    assert in_set == len(seen)
    assert ctl.fallbacks == 0


def test_outside_the_ellipsoid_relaxes_and_non_finite_falls_back(rt: RtQmmController, tm: TrackingModel) -> None:
    rt.reset()
    xi = np.zeros(rt.n)
    xi[tm.n_states - 1] = 1e4  # 10 m of error: far outside the ellipsoid
    offset, region = 8.0, 1
    res = rt.step(xi, region, innovation=np.zeros(tm.n_states), u_offset_n=offset, tail_bound_n=2.0)
    assert res.status == "relaxed:outside ellipsoid" and not res.fallback and rt.relaxed == 1
    assert math.isfinite(res.du) and -PARAMS.u_max_n - 1e-12 <= offset + res.du <= PARAMS.u_max_n + 1e-12

    def cost(du: float) -> float:  # J(du) = xi'Q xi + r du^2 + xi1' P xi1
        nxt = rt._m[region] @ xi + rt._bx[region] * du
        return float(xi @ rt._q_orig @ xi + rt.r * du * du + nxt @ rt.P @ nxt)

    # The relaxed move minimises the same J under the input bound: no worse than the clamped tail law.
    tail = min(max(float((rt.psi @ xi)[0]), -PARAMS.u_max_n - offset), PARAMS.u_max_n - offset)
    assert res.cost_bound == pytest.approx(cost(res.du), rel=1e-9)
    assert cost(res.du) <= cost(tail) * (1 + 1e-12)
    res = rt.step(np.full(rt.n, np.nan), 0, innovation=np.zeros(tm.n_states), u_offset_n=0.0, tail_bound_n=9.0)
    assert res.fallback and math.isfinite(res.du) and abs(res.du) <= PARAMS.u_max_n
    assert rt.fallbacks == 1
    rt.reset()
    assert rt.fallbacks == 0 and rt.solves == 0


def test_first_move_matches_scalar_minimiser(rt: RtQmmController, tm: TrackingModel) -> None:
    """Inside the set and away from the bounds, du minimises r du^2 + xi1' P xi1 (checked on a grid)."""
    rt.reset()
    xi = np.zeros(rt.n)
    xi[tm.n_states - 1] = 0.2
    res = rt.step(xi, 1, innovation=np.zeros(tm.n_states), u_offset_n=0.0, tail_bound_n=PARAMS.u_max_n)
    assert res.status == "optimal"
    a, b = _augmented(tm, 1)
    grid = np.linspace(res.du - 1.0, res.du + 1.0, 2001)
    cost = [rt.r * d**2 + (a @ xi + b * d) @ rt.P @ (a @ xi + b * d) for d in grid]
    assert grid[int(np.argmin(cost))] == pytest.approx(res.du, abs=2e-3)

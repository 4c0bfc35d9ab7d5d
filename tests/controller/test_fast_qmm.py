"""qmm-du-fast: same optimum as the cvxpy reference, fallback semantics, registration."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest

from sinusim.controller.models.plant import model_set
from sinusim.controller.models.tracking import TrackingModel, build_tracking_model
from sinusim.controller.mpc.fast_qmm import DirectQmmController, FastQmmController, design_fast_qmm
from sinusim.controller.mpc.ipm_qmm import IpmQmmController, design_ipm_qmm
from sinusim.controller.mpc.qmm import MpcParams, QmmController, design_qmm
from sinusim.controller.params import ControllerParams, RigParams
from sinusim.controller.stack import design_stack
from tests.controller.qmm_inputs import random_step_inputs

PARAMS = MpcParams()


@pytest.fixture(scope="module")
def tm() -> TrackingModel:
    return build_tracking_model(model_set("derived"))


@pytest.fixture(scope="module")
def pair(tm: TrackingModel) -> tuple[QmmController, FastQmmController]:
    return design_qmm("qmm-du", tm, PARAMS), design_fast_qmm(tm, PARAMS)


@pytest.mark.parametrize("region", [0, 1, 2])
def test_agrees_with_reference(pair: tuple[QmmController, FastQmmController], tm: TrackingModel, region: int) -> None:
    """At the shipped tolerance (1e-6 gap and feasibility) gamma agrees to ~1e-4; the optimum is
    flat in du, so both solvers stop up to ~1e-2 N from the exact first move (see the tight test)."""
    ref, fast = pair
    rng = np.random.default_rng(100 + region)
    for _ in range(4):
        kw = random_step_inputs(rng, tm, u_max_n=PARAMS.u_max_n)
        xi = kw.pop("xi")
        a = ref.step(xi, region, **kw)  # type: ignore[arg-type]
        b = fast.step(xi, region, **kw)  # type: ignore[arg-type]
        assert a.status == "optimal" and b.status == "optimal"
        assert b.cost_bound == pytest.approx(a.cost_bound, rel=2e-4)
        assert b.du == pytest.approx(a.du, abs=2e-2)


@pytest.mark.parametrize(("design", "seed", "regions", "cost_rel"), [
    (design_fast_qmm, 7, (0, 2), 1e-5),
    (lambda tm, p: design_ipm_qmm(tm, p, max_iter=80), 17, (0, 1, 2), 1e-6),
], ids=["clarabel", "ipm"])
def test_agrees_with_reference_tight_tolerance(tm: TrackingModel, design: Callable[..., DirectQmmController], seed: int,
                                               regions: tuple[int, ...], cost_rel: float) -> None:
    tight = MpcParams(solver_tol=1e-9, solver_max_iter=300)
    ref, direct = design_qmm("qmm-du", tm, tight), design(tm, tight)
    rng = np.random.default_rng(seed)
    for region in regions:
        kw = random_step_inputs(rng, tm, u_max_n=PARAMS.u_max_n)
        xi = kw.pop("xi")
        a = ref.step(xi, region, **kw)  # type: ignore[arg-type]
        b = direct.step(xi, region, **kw)  # type: ignore[arg-type]
        assert a.status == "optimal" and b.status == "optimal"
        assert b.cost_bound == pytest.approx(a.cost_bound, rel=cost_rel)
        assert b.du == pytest.approx(a.du, abs=1e-3)
        assert np.allclose(b.psi, a.psi, rtol=1e-2, atol=1e-2 * np.abs(a.psi).max())


@pytest.mark.parametrize("design", [design_fast_qmm, design_ipm_qmm], ids=["clarabel", "ipm"])
def test_forced_solver_failure_falls_back_clamped(tm: TrackingModel, monkeypatch: pytest.MonkeyPatch,
                                                  design: Callable[..., DirectQmmController]) -> None:
    ctl = design(tm, PARAMS)
    xi = np.zeros(ctl.n)
    xi[tm.n_states - 1] = 0.5
    ok = ctl.step(xi, 1, innovation=np.zeros(tm.n_states), u_offset_n=0.0, tail_bound_n=PARAMS.u_max_n)
    assert ok.status == "optimal"

    def broken(*_a: object, **_kw: object) -> None:
        raise RuntimeError("solver crashed")

    monkeypatch.setattr(ctl, "solve_lmi", broken)
    offset = 9.5
    big = xi * 1e3  # the last law would ask for far more than the bound allows
    res = ctl.step(big, 1, innovation=np.zeros(tm.n_states), u_offset_n=offset, tail_bound_n=0.5)
    assert res.fallback and "solver crashed" in res.status
    assert math.isfinite(res.du) and math.isnan(res.cost_bound)
    assert -PARAMS.u_max_n - 1e-12 <= offset + res.du <= PARAMS.u_max_n + 1e-12
    assert np.array_equal(res.psi, ok.psi)  # the last feasible law
    assert ctl.fallbacks == 1 and ctl.solves == 1
    ctl.reset()
    assert ctl.fallbacks == 0 and ctl.solves == 0 and not ctl.last_psi.any()


def test_clarabel_failure_reaches_the_fallback(tm: TrackingModel, monkeypatch: pytest.MonkeyPatch) -> None:
    fast = design_fast_qmm(tm, PARAMS)

    class Broken:
        def update(self, **_kw: object) -> None:
            raise RuntimeError("solver crashed")

    monkeypatch.setattr(fast, "_solvers", [Broken()] * len(fast._solvers))
    res = fast.step(np.ones(fast.n), 1, innovation=np.zeros(tm.n_states), u_offset_n=0.0, tail_bound_n=5.0)
    assert res.fallback and "solver crashed" in res.status and math.isfinite(res.du)


@pytest.mark.parametrize("design", [design_fast_qmm, design_ipm_qmm], ids=["clarabel", "ipm"])
def test_non_finite_input_falls_back(tm: TrackingModel, design: Callable[..., DirectQmmController]) -> None:
    ctl = design(tm, PARAMS)
    res = ctl.step(np.full(ctl.n, np.nan), 0, innovation=np.zeros(tm.n_states), u_offset_n=1.0, tail_bound_n=9.0)
    assert res.fallback and math.isfinite(res.du) and ctl.fallbacks == 1


@pytest.mark.parametrize(("name", "cls"), [("qmm-du-fast", FastQmmController), ("qmm-du-ipm", IpmQmmController)])
def test_registered_in_stack(name: str, cls: type) -> None:
    d = design_stack(RigParams(controller=ControllerParams(name=name)))  # type: ignore[arg-type]
    assert isinstance(d.controller, cls) and d.controller.augmented

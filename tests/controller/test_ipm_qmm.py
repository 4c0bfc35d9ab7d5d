"""qmm-du-ipm (numpy interior-point method): same optimum as the cvxpy reference, fallback semantics."""

from __future__ import annotations

import logging
import math
import sys
import time

import numpy as np
import pytest

from sinusim.controller.models.plant import model_set
from sinusim.controller.models.tracking import TrackingModel, build_tracking_model
from sinusim.controller.mpc import ipm_qmm
from sinusim.controller.mpc.fast_qmm import FastQmmController, design_fast_qmm
from sinusim.controller.mpc.ipm_qmm import IpmQmmController, design_ipm_qmm
from sinusim.controller.mpc.qmm import MpcParams, QmmController, design_qmm
from tests.controller.qmm_inputs import random_step_inputs

#: The solver mechanics (compiled vs numpy, warm start, caps) at the tolerance and tuning they were measured at
#: (1e-6, position weight 1000), offline (no wall-clock limit on a shared host); the shipped 1e-9 and the
#: equality with the reference on recorded states: tests/controller/test_offset_free.py.
PARAMS = MpcParams(solver_tol=1e-6, position_weight=1000.0).model_copy(update={"solver_time_limit_s": math.inf})


@pytest.fixture(scope="module")
def tm() -> TrackingModel:
    return build_tracking_model(model_set("derived"))


@pytest.fixture(scope="module")
def trio(tm: TrackingModel) -> tuple[QmmController, FastQmmController, IpmQmmController]:
    return design_qmm("qmm-du", tm, PARAMS), design_fast_qmm(tm, PARAMS), design_ipm_qmm(tm, PARAMS)


@pytest.mark.parametrize("region", [0, 1, 2])
def test_agrees_with_reference_and_fast(trio: tuple[QmmController, FastQmmController, IpmQmmController], tm: TrackingModel, region: int) -> None:
    """Shipped tolerance (1e-6): the same bounds as qmm-du-fast's test (the optimum is flat in du)."""
    ref, fast, ipm = trio
    rng = np.random.default_rng(200 + region)
    for _ in range(4):
        kw = random_step_inputs(rng, tm, u_max_n=PARAMS.u_max_n)
        xi = kw.pop("xi")
        a = ref.step(xi, region, **kw)  # type: ignore[arg-type]
        f = fast.step(xi, region, **kw)  # type: ignore[arg-type]
        b = ipm.step(xi, region, **kw)  # type: ignore[arg-type]
        assert a.status == "optimal" and f.status == "optimal" and b.status == "optimal"
        assert ipm.stats.status == "solved" and 0 < ipm.iterations <= 40
        assert b.cost_bound == pytest.approx(a.cost_bound, rel=2e-4)
        assert b.cost_bound == pytest.approx(f.cost_bound, rel=2e-4)
        assert b.du == pytest.approx(a.du, abs=2e-2)
        assert -PARAMS.u_max_n - 1e-9 <= kw["u_offset_n"] + b.du <= PARAMS.u_max_n + 1e-9  # type: ignore[operator]


def test_eq13_second_pass_when_violated(tm: TrackingModel) -> None:
    """eq (13) is implied for epsilon <= 1 (module docstring); at epsilon = 5 (past the validated
    range, hence model_construct) it binds, the relaxed optimum violates it and the full problem is solved."""
    p = MpcParams.model_construct(**{**PARAMS.model_dump(), "epsilon": 5.0})
    ref, ipm = design_qmm("qmm-du", tm, p), design_ipm_qmm(tm, p)
    rng = np.random.default_rng(3)
    kw = random_step_inputs(rng, tm, u_max_n=PARAMS.u_max_n)
    xi = kw.pop("xi")
    a = ref.step(xi, 1, **kw)  # type: ignore[arg-type]
    b = ipm.step(xi, 1, **kw)  # type: ignore[arg-type]
    assert a.status == "optimal" and b.status == "optimal" and ipm.stats.full
    assert b.cost_bound == pytest.approx(a.cost_bound, rel=2e-4)


def test_iteration_cap_falls_back(tm: TrackingModel) -> None:
    ipm = design_ipm_qmm(tm, PARAMS, max_iter=5)
    kw = random_step_inputs(np.random.default_rng(5), tm, u_max_n=PARAMS.u_max_n)
    xi = kw.pop("xi")
    res = ipm.step(xi, 0, **kw)  # type: ignore[arg-type]
    assert res.fallback and "max_iter" in res.status and math.isfinite(res.du)
    assert ipm.iterations == 5


def test_zero_state_solves(trio: tuple[QmmController, FastQmmController, IpmQmmController], tm: TrackingModel) -> None:
    """At rest (xi = 0) the scaled bounds are ~1e4 and u_tail^2 ~1e10; the row scaling keeps it solvable."""
    ref, _, ipm = trio
    kw = {"innovation": np.zeros(tm.n_states), "u_offset_n": 0.0, "tail_bound_n": PARAMS.u_max_n}
    a = ref.step(np.zeros(ipm.n), 1, **kw)  # type: ignore[arg-type]
    b = ipm.step(np.zeros(ipm.n), 1, **kw)  # type: ignore[arg-type]
    assert a.status == "optimal" and b.status == "optimal"
    assert b.du == pytest.approx(a.du, abs=1e-9) and abs(b.cost_bound) < 1e-12 and abs(a.cost_bound) < 1e-12


@pytest.mark.parametrize("epsilon", [PARAMS.epsilon, 5.0], ids=["relaxed", "eq13"])
def test_compiled_agrees_with_numpy(tm: TrackingModel, epsilon: float) -> None:
    """The numba kernel runs the numpy loop's algorithm: the same solve up to rounding, on random
    feasible states of every region (and, at epsilon = 5, through the second pass with eq (13)), under the gap
    test alone: the move test iterates on to where rounding decides the last iterations (see the next test)."""
    pytest.importorskip("numba")
    from sinusim.controller.mpc import ipm_kernel

    p = MpcParams.model_construct(**{**PARAMS.model_dump(), "epsilon": epsilon})
    jit, ref = design_ipm_qmm(tm, p, move_tol_n=math.inf), design_ipm_qmm(tm, p, compiled=False, move_tol_n=math.inf)
    assert jit.compiled and not ref.compiled
    rng = np.random.default_rng(23)
    n_full = 0
    for k in range(18):
        # A cold solve, then a warm one from its iterate: both paths from the same point each time
        # (over a longer history their iterates drift apart within the tolerance).
        jit.reset()
        ref.reset()
        for region in (k % 3, (k + 1) % 3):
            kw = random_step_inputs(rng, tm, u_max_n=PARAMS.u_max_n)
            xi = kw.pop("xi")
            a = ref.step(xi, region, **kw)  # type: ignore[arg-type]
            b = jit.step(xi, region, **kw)  # type: ignore[arg-type]
            assert a.status == "optimal" and b.status == "optimal"
            assert jit.stats.full == ref.stats.full
            n_full += int(jit.stats.full)
            assert b.du == pytest.approx(a.du, abs=1e-6)  # same offset: the applied force u within 1e-6 N
            assert b.cost_bound == pytest.approx(a.cost_bound, rel=1e-7)
            assert abs(jit.iterations - ref.iterations) <= 1
    assert (n_full > 0) == (epsilon > 1.0)
    assert len(ipm_kernel.solve.signatures) == 1  # one specialisation: nothing compiled in the loop


def test_kernel_move_is_the_polished_move(tm: TrackingModel) -> None:
    """The kernel's stopping test watches the move ``step`` returns: ``ipm_kernel.move`` = ``polish_move``."""
    pytest.importorskip("numba")
    from sinusim.controller.mpc import ipm_kernel

    ipm = design_ipm_qmm(tm, PARAMS)
    rng = np.random.default_rng(31)
    n = ipm.n
    for k in range(12):
        kw = random_step_inputs(rng, tm, u_max_n=PARAMS.u_max_n)
        xi = kw.pop("xi")
        assert ipm.step(xi, k % 3, **kw).status == "optimal"  # type: ignore[arg-type]
        x, mv = ipm._warm[False][1], ipm._mv
        phi, _, gamma, _ = ipm._unpack(x)
        expected = ipm.polish_move(mv[6 : 6 + n], mv[6 + n :], phi, gamma, mv[1], mv[2])
        assert ipm_kernel.move(x, mv, ipm._mw) == pytest.approx(expected, rel=1e-12, abs=1e-15)


def test_move_test_settles_the_move(tm: TrackingModel) -> None:
    """With the move test (the default) both paths stop only once the polished move has settled: at the shipped
    tolerance they agree to 2 MOVE_TOL_N (each within about MOVE_TOL_N of the limit), and the solve takes at
    least the iterations of the gap test alone."""
    pytest.importorskip("numba")
    p = MpcParams(position_weight=1000.0).model_copy(update={"solver_time_limit_s": math.inf})
    jit, ref = design_ipm_qmm(tm, p, warm_start=False), design_ipm_qmm(tm, p, compiled=False, warm_start=False)
    gap_only = design_ipm_qmm(tm, p, warm_start=False, move_tol_n=math.inf)
    rng = np.random.default_rng(29)
    for k in range(9):
        kw = random_step_inputs(rng, tm, u_max_n=p.u_max_n)
        xi = kw.pop("xi")
        a, b, c = (ctl.step(xi, k % 3, **kw) for ctl in (ref, jit, gap_only))  # type: ignore[arg-type]
        assert a.status == b.status == c.status == "optimal", (k, jit.stats, ref.stats)
        assert abs(b.du - a.du) <= 2 * ipm_qmm.MOVE_TOL_N, (k, jit.stats, ref.stats, b.du - a.du)
        assert jit.iterations >= gap_only.iterations


def test_compiled_iteration_cap_and_zero_state(tm: TrackingModel) -> None:
    """The kernel's cap and its start at rest, as the numpy path's (test_iteration_cap_falls_back, test_zero_state_solves)."""
    pytest.importorskip("numba")
    capped = design_ipm_qmm(tm, PARAMS, max_iter=5)
    assert capped.compiled
    kw = random_step_inputs(np.random.default_rng(5), tm, u_max_n=PARAMS.u_max_n)
    xi = kw.pop("xi")
    res = capped.step(xi, 0, **kw)  # type: ignore[arg-type]
    assert res.fallback and "max_iter" in res.status and capped.iterations == 5
    jit, ref = design_ipm_qmm(tm, PARAMS), design_ipm_qmm(tm, PARAMS, compiled=False)
    rest = {"innovation": np.zeros(tm.n_states), "u_offset_n": 0.0, "tail_bound_n": PARAMS.u_max_n}
    a = ref.step(np.zeros(ref.n), 1, **rest)  # type: ignore[arg-type]
    b = jit.step(np.zeros(jit.n), 1, **rest)  # type: ignore[arg-type]
    assert b.status == "optimal" and b.du == pytest.approx(a.du, abs=1e-9) and abs(b.cost_bound) < 1e-12


def test_without_numba_iterates_in_numpy(tm: TrackingModel, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture) -> None:
    monkeypatch.setitem(sys.modules, "sinusim.controller.mpc.ipm_kernel", None)  # import fails as if numba were missing
    monkeypatch.setattr(ipm_qmm, "_kernel", ipm_qmm._kernel.__wrapped__)  # uncached
    with caplog.at_level(logging.WARNING, logger="sinusim.controller.mpc.ipm_qmm"):
        ipm = design_ipm_qmm(tm, PARAMS)
    assert not ipm.compiled and "numba kernel unavailable" in caplog.text
    kw = random_step_inputs(np.random.default_rng(8), tm, u_max_n=PARAMS.u_max_n)
    xi = kw.pop("xi")
    res = ipm.step(xi, 2, **kw)  # type: ignore[arg-type]
    assert res.status == "optimal" and ipm.stats.status == "solved"


@pytest.mark.parametrize("compiled", [True, False], ids=["kernel", "numpy"])
def test_warm_start_same_optimum_fewer_iterations_and_reset(tm: TrackingModel, compiled: bool) -> None:
    """Slowly moving inputs, as consecutive ticks are: the warm start lands on the cold start's optimum
    (to the tolerance) in fewer iterations; after reset() a solve is the cold one again."""
    if compiled:
        pytest.importorskip("numba")
    warm, cold = design_ipm_qmm(tm, PARAMS, compiled=compiled), design_ipm_qmm(tm, PARAMS, compiled=compiled, warm_start=False)
    rng = np.random.default_rng(41)
    kw = random_step_inputs(rng, tm, u_max_n=PARAMS.u_max_n)
    xi0 = kw.pop("xi")
    it_warm = it_cold = 0
    for k in range(30):
        xi = xi0 * (1.0 + 0.01 * k) + rng.normal(0, 0.01, xi0.shape)
        a = cold.step(xi, 1, **kw)  # type: ignore[arg-type]
        b = warm.step(xi, 1, **kw)  # type: ignore[arg-type]
        assert a.status == "optimal" and b.status == "optimal"
        assert b.cost_bound == pytest.approx(a.cost_bound, rel=2e-4)
        assert b.du == pytest.approx(a.du, abs=2e-2)  # the optimum is flat in du (as against the reference)
        it_warm += warm.iterations
        it_cold += cold.iterations
    assert it_warm < 0.8 * it_cold, (it_warm, it_cold)
    warm.reset()
    a = cold.step(xi0, 1, **kw)  # type: ignore[arg-type]
    b = warm.step(xi0, 1, **kw)  # type: ignore[arg-type]
    assert warm.iterations == cold.iterations and b.du == pytest.approx(a.du, abs=1e-9)


def test_failed_warm_start_is_retried_cold(tm: TrackingModel) -> None:
    ipm, cold = design_ipm_qmm(tm, PARAMS), design_ipm_qmm(tm, PARAMS, warm_start=False)
    kw = random_step_inputs(np.random.default_rng(43), tm, u_max_n=PARAMS.u_max_n)
    xi = kw.pop("xi")
    assert ipm.step(xi, 0, **kw).status == "optimal"  # type: ignore[arg-type]
    compiled, x = ipm._warm[False]
    ipm._warm[False] = (compiled, np.full_like(x, np.nan))  # an iterate the warm solve cannot start from
    b = ipm.step(xi, 0, **kw)  # type: ignore[arg-type]
    a = cold.step(xi, 0, **kw)  # type: ignore[arg-type]
    assert b.status == "optimal" and ipm.stats.status == "solved" and ipm.fallbacks == 0
    assert b.du == pytest.approx(a.du, abs=1e-9) and ipm.iterations >= cold.iterations


def test_a_solve_cut_at_its_deadline_falls_back_and_the_next_one_continues_from_its_iterate(tm: TrackingModel) -> None:
    """The rig cuts a solve at its share of the tick (``design_stack(solve_budget_s=...)``): that step takes the
    fallback move, and the next solve continues from the cut iterate (fewer iterations than a cold start, which
    is what a failed solve would otherwise leave) and lands on the cold solver's optimum."""
    cold, ipm = design_ipm_qmm(tm, PARAMS, warm_start=False), design_ipm_qmm(tm, PARAMS)
    kw = random_step_inputs(np.random.default_rng(47), tm, u_max_n=PARAMS.u_max_n)
    xi = kw.pop("xi")
    t0 = time.perf_counter()
    a = cold.step(xi, 1, **kw)  # type: ignore[arg-type]
    ipm.time_limit_s = 0.4 * (time.perf_counter() - t0)
    for _ in range(3):  # a host stall can cut the solve before it has got anywhere: cut it again
        ipm.reset()
        cut = ipm.step(xi, 1, **kw)  # type: ignore[arg-type]
        if ipm.iterations >= 3:
            break
    assert a.status == "optimal" and cut.fallback and "time_limit" in cut.status and math.isfinite(cut.du)
    assert ipm.stats.status == "time_limit" and 3 <= ipm.iterations < cold.iterations
    ipm.time_limit_s = math.inf
    b = ipm.step(xi, 1, **kw)  # type: ignore[arg-type]
    assert b.status == "optimal" and ipm.stats.status == "solved" and ipm.iterations < cold.iterations
    assert b.cost_bound == pytest.approx(a.cost_bound, rel=2e-4)
    assert b.du == pytest.approx(a.du, abs=2e-2)  # the optimum is flat in du (as in the warm-start test)


def test_an_online_design_takes_the_loops_solve_budget_and_keeps_the_params() -> None:
    from sinusim.controller.params import ControllerParams, RigParams
    from sinusim.controller.stack import design_stack

    params = RigParams(controller=ControllerParams(name="qmm-du-ipm"))
    limit_s = params.controller.solver_time_limit_s
    assert design_stack(params, rate_hz=200.0).controller.time_limit_s == limit_s  # type: ignore[attr-defined]
    cut = design_stack(params, rate_hz=200.0, solve_budget_s=0.003)
    assert cut.controller.time_limit_s == 0.003 and cut.params.controller.solver_time_limit_s == limit_s  # type: ignore[attr-defined]
    assert design_stack(params, rate_hz=200.0, solve_budget_s=2 * limit_s).controller.time_limit_s == limit_s  # type: ignore[attr-defined]
    assert design_stack(params, rate_hz=200.0, offline=True).controller.time_limit_s == math.inf  # type: ignore[attr-defined]
    for bad, kw in ((math.nan, {}), (0.0, {}), (0.003, {"offline": True})):
        with pytest.raises(ValueError, match="solve_budget_s must be a positive time for an online design"):
            design_stack(params, rate_hz=200.0, solve_budget_s=bad, **kw)  # type: ignore[arg-type]

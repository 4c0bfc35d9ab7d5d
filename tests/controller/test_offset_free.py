"""Offset-free QMM-du (docs/CONTROLLER.md section 9): the certified augmented observer, the tail bound under a
large feed-forward, the IPM against the reference on recorded closed-loop states, the fallback law."""

from __future__ import annotations

import math

import cvxpy as cp
import numpy as np
import pytest

from sinusim.controller.estimation.observer import certify, decay_rate_at, design_observer
from sinusim.controller.models.plant import model_set
from sinusim.controller.models.tracking import build_tracking_model, estimator_model
from sinusim.controller.mpc.ipm_qmm import REDUCED_TOL_GAP, design_ipm_qmm
from sinusim.controller.mpc.qmm import MpcParams, QmmController, design_qmm
from sinusim.controller.mpc.rt_qmm import design_rt_qmm
from sinusim.controller.params import ObserverParams
from sinusim.controller.simulation.closed_loop import metrics_of, simulate
from sinusim.controller.simulation.profiles import load_profile, rig_params_for
from sinusim.controller.stack import (
    H2_DISTURBANCE_STEP_N,
    H2_FORCE_NOISE_N,
    H2_POSITION_NOISE_MM,
    RHO_EDGE_MARGIN,
    RHO_STEP,
    design_disturbance_observer,
)
from tests.controller.recorded_states import (
    capture_solves,
    ipm_certified_gap,
    plunge_and_every_nth,
    recorded_run,
    worst_lmi_eig,
)

TS = 0.005
#: Offline, as design_stack(offline=True): no wall-clock limit, so the shared host's load cannot fail a solve.
OFFLINE = MpcParams().model_copy(update={"solver_time_limit_s": math.inf})
#: Clarabel's tolerance for the reference in the IPM-equality test: tight enough that its first move is accurate to
#: ~1e-6 N (it ends "optimal_inaccurate" near 1e-11, which cvxpy and the controller accept).
REFERENCE_TOL = 1e-12
#: ... and without its equilibration: with it, on 13 of the 1112 states of the recorded run the reference stopped
#: 1e-8 to 2e-7 (relative) above the IPM's feasible cost bound, with moves 1e-4 to 9e-4 N away; without it, it is
#: never above the IPM's bound there (docs/BENCHMARKS.md, item 3).
REFERENCE_OPTIONS = {"equilibrate_enable": False}
#: Where the moves differ by more than 1e-4 N: with its first move pinned to the IPM's, the reference's own bound may
#: rise by this (relative) plus twice its scatter when re-solved pinned to its own move (measured: offset-free at
#: most 3.1e-9 against scatters of up to 1.6e-8; paper 2.5e-7 against 2.0e-7). ~4e-3 N off costs 1e-8 there.
FLAT_OPTIMUM_REL = 1e-8


@pytest.mark.parametrize(("model", "rho_max"), [("paper", 0.955), ("derived", 0.985)])
def test_augmented_observer_is_certified_and_estimates_the_disturbance(model: str, rho_max: float) -> None:
    tm = build_tracking_model(model_set(model))
    est = estimator_model(tm, disturbance=True)
    obs = design_disturbance_observer(est, 0.95, TS)
    assert obs.certified and obs.rho <= rho_max
    # Checked again here with numpy, not by the solver: (A_j - L C_j)' P (A_j - L C_j) <= rho^2 P at every vertex.
    assert certify(obs.L, obs.P, est.A, est.C, obs.rho)
    assert not certify(obs.L, obs.P, est.A, est.C, 0.5 * obs.rho)
    # A constant input disturbance the model misses (2 N) is estimated under arbitrary switching.
    rng = np.random.default_rng(0)
    x, xh, d = np.zeros(est.n_states), np.zeros(est.n_states), 2.0
    x[-1] = d
    e0 = x - xh
    v0 = math.sqrt(e0 @ obs.P @ e0)
    for k in range(600):
        j = int(rng.integers(0, 3))
        f = float(rng.normal(0, 1))
        y = est.C[j] @ x
        xh = est.A[j] @ xh + est.B[j][:, 0] * f + obs.L @ (y - est.C[j] @ xh)
        x = est.A[j] @ x + est.B[j][:, 0] * f
        # The certificate's bound: |e(k)|_P <= rho^k |e(0)|_P.
        e = x - xh
        assert math.sqrt(e @ obs.P @ e) <= obs.rho ** (k + 1) * v0 * (1 + 1e-9) + 1e-12
    assert xh[-1] == pytest.approx(d, abs=1e-3)


def test_default_disturbance_rate_is_the_paper_sets_knee_and_the_derived_set_stays_off_its_edge() -> None:
    """The default request is certified as asked with the paper's set, with a disturbance gain of the order of the
    next slower grid rate's (past the knee it multiplies, and the exact MPC limit-cycles, docs/BENCHMARKS.md). The
    derived set cannot be certified that fast: its gain is the least-H2 one RHO_EDGE_MARGIN slower than its fastest
    certified rate (docs/CONTROLLER.md 9.1)."""
    default = ObserverParams().disturbance_decay_rate
    paper_est = estimator_model(build_tracking_model(model_set("paper")), disturbance=True)
    obs = design_disturbance_observer(paper_est, default, TS)
    slower = design_disturbance_observer(paper_est, default + 0.005, TS)
    assert obs.rho == pytest.approx(default) and obs.objective == "trace"
    assert abs(obs.L[-1, 0]) <= 2.0 * abs(slower.L[-1, 0])
    derived_est = estimator_model(build_tracking_model(model_set("derived")), disturbance=True)
    derived = design_disturbance_observer(derived_est, default, TS)
    edge = min(r for r in np.arange(0.95, 1.0, RHO_STEP) if _certifiable(derived_est, r))
    assert derived.objective == "h2" and derived.certified
    assert derived.rho == pytest.approx(decay_rate_at(edge + RHO_EDGE_MARGIN, TS))
    assert certify(derived.L, derived.P, derived_est.A, derived_est.C, derived.rho)
    # The rate asked shapes the H2 gain smoothly: its disturbance gain falls as the rate loosens. At the edge, the
    # smallest-trace gain (the rule before) passes about twice the disturbance gain, the one that swung d_hat by
    # +-9 N at ~5 Hz on the paper's plant.
    n = derived_est.n_states
    noise = [np.hstack([H2_FORCE_NOISE_N * b, H2_DISTURBANCE_STEP_N * np.eye(n)[:, [n - 1]]]) for b in derived_est.B]
    d_gains = [abs(design_observer(list(derived_est.A), list(derived_est.C), rho=r, objective="h2", process_noise=noise,
                                   measurement_noise=H2_POSITION_NOISE_MM).L[-1, 0])
               for r in (edge + RHO_EDGE_MARGIN, edge + RHO_EDGE_MARGIN + RHO_STEP, edge + RHO_EDGE_MARGIN + 2 * RHO_STEP)]
    assert d_gains[0] == pytest.approx(abs(derived.L[-1, 0]), rel=1e-3)
    assert d_gains[0] > d_gains[1] > d_gains[2]
    at_edge = design_observer(list(derived_est.A), list(derived_est.C), rho=edge)
    assert abs(at_edge.L[-1, 0]) > 1.5 * abs(derived.L[-1, 0])


def _certifiable(est, rho: float) -> bool:
    try:
        design_observer(list(est.A), list(est.C), rho=float(rho))
    except ValueError:
        return False
    return True


def test_offset_free_holds_on_the_papers_plant_with_the_derived_model() -> None:
    """The derived model on the paper's plant (half the device's high-frequency gain, an underdamped arm): the
    offset-free loop tracks instead of limit-cycling between the force limits (3.4 % and 37 % of the time at
    +-10 N with the smallest-trace gain at the edge; the paper's formulation gets 0.3 %)."""
    prof = load_profile("medium")
    params = rig_params_for("medium", controller="qmm-du-rt", model="derived", formulation="offset-free")
    res = simulate(prof.force_at, prof.duration_s, params=params, plant="paper")
    m = metrics_of(res)
    saturated = float(np.mean(np.abs(res.u_n) >= res.u_max_n - 1e-9))
    assert m.rmsd_percent < 1.0, m.rmsd_percent
    assert saturated < 0.05, saturated


def test_tail_bound_stays_feasible_under_a_large_feed_forward() -> None:
    """The offset-free tail (|delta| <= u_max in the tail) stays feasible as the feed-forward nears and passes
    u_max, where the paper's u_max - |offset| collapses; the first move stays exactly |u| <= u_max."""
    tm = build_tracking_model(model_set("paper"))
    p = OFFLINE
    ref, ipm = design_qmm("qmm-du", tm, p), design_ipm_qmm(tm, p)
    rng = np.random.default_rng(4)
    paper_failed = 0
    for offset in (-14.0, -9.9, -9.5, -8.0, 8.0, 9.5, 9.9, 14.0):
        xi = np.concatenate([rng.uniform(-20, 20, 3), rng.uniform(-2, 2, 1), [0.0]])
        kw = {"innovation": rng.normal(0, 0.05, 4), "u_offset_n": offset}
        for ctl in (ref, ipm):
            ipm.reset()
            res = ctl.step(xi, 2, tail_bound_n=p.u_max_n, **kw)  # type: ignore[arg-type]
            assert res.status == "optimal", (offset, res.status)
            assert abs(offset + res.du) <= p.u_max_n + 1e-9
        paper_failed += ref.step(xi, 2, tail_bound_n=p.u_max_n - abs(offset), **kw).fallback  # type: ignore[arg-type]
    assert paper_failed >= 1  # the collapse the re-reading removes (docs/CONTROLLER.md 9.3)


def _reference_bound_at_move(ref: QmmController, du_scaled: float) -> float:
    """The reference's scaled cost bound on the data of its last step with the first move pinned to ``du_scaled``."""
    lo, hi = ref._u_lo.value, ref._u_hi.value
    ref._u_lo.value = ref._u_hi.value = du_scaled
    try:
        return float(ref._gamma.value) if ref.solve_problem() in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) else math.nan
    finally:
        ref._u_lo.value, ref._u_hi.value = lo, hi


@pytest.mark.slow
@pytest.mark.parametrize("formulation", ["offset-free", "paper"])
def test_ipm_equals_the_reference_on_every_recorded_state(formulation: str) -> None:
    """On every call of the plunge of a closed-loop run recorded at the shipped defaults (paper model, an operator who
    plunges into the travel stop) and 100 calls either side, and on one call in 5 elsewhere
    (``plunge_and_every_nth``), against cvxpy/Clarabel at ``REFERENCE_TOL`` without equilibration
    (``REFERENCE_OPTIONS``):

    * where both fall back, by the same law to the same move;
    * where both solve, the same cost bound to 1e-4 relative, and the same first move to 1e-4 N or, on a flat
      optimum, a move optimal to ``FLAT_OPTIMUM_REL`` in the bound: pinned there, the reference's own bound rises by
      no more than that plus twice the scatter of its bound re-solved pinned to its own move; or, where the
      reference is the one that is off (its point outside the LMIs), the IPM's point with its move is feasible and
      its own dual certifies it optimal to ``FLAT_OPTIMUM_REL`` (``ipm_certified_gap``). On the plunge states where
      the moves differ (6-13 per run, by up to 6e-3 N) the optimum's curvature in the move is ~2e-4 per N^2
      (relative), so 1e-4 N would take a bound accurate to ~2e-12, and the IPM breaks down at ~1e-9 there
      (docs/BENCHMARKS.md, item 3): this is weaker than item 3's letter on those states. Which states these are
      depends on the host's rounding: on an AMD EPYC host one offset-free state (752) had a reference 8.5e-10
      outside the LMIs and 3.4e-7 below the IPM's bound, which its dual certifies optimal to 5.6e-9.

    The offset-free formulation (shipped) has no other exception. The paper's has these, at the edge of feasibility
    in the plunge (docs/BENCHMARKS.md): 3 states where only the IPM breaks down ("numerical", dual residual ~1e-4
    with the dual at ~1e3), 2 where only Clarabel fails, 2 whose bounds differ by 1.5e-3 and 3.3e-3 relative with
    equal moves, where the reference's lower bound comes from a point that violates its LMIs by 2e-7 to 1e-6
    (relative; its median is 3e-10; asserted: beyond 2e-8), and, on the AMD host, 2 solves accepted at the reduced
    tolerance (``inaccurate``, as the reference's own optimal_inaccurate) whose moves are optimal to 3.7e-8 and
    1.5e-8, within that tolerance but not within ``FLAT_OPTIMUM_REL``."""
    design, calls = recorded_run("qmm-du-ipm", "paper", formulation)
    tm, p = design.tracking, design.controller.params
    ref = design_qmm("qmm-du", tm, p.model_copy(update={"solver_tol": REFERENCE_TOL, "solver_max_iter": 500}),
                     solver_options=REFERENCE_OPTIONS)
    ipm = design_ipm_qmm(tm, p)
    if formulation == "offset-free":
        ref.fallback_law = ipm.fallback_law = design_rt_qmm(tm, p)
    solved = capture_solves(ipm)
    one_sided, cost_apart, flat, certified, loose = [], [], [], [], []
    checked = plunge_and_every_nth(calls)
    assert len(checked) < 0.6 * len(calls)
    for i in checked:
        xi, region, kw = calls[i]
        ref.reset()  # the same (empty) history for both: the paper's fallback law is the last accepted tail law
        ipm.reset()
        a, b = ref.step(xi, region, **kw), ipm.step(xi, region, **kw)
        if a.fallback or b.fallback:
            if a.fallback and b.fallback:
                assert b.du == pytest.approx(a.du, abs=1e-12), i
            else:
                one_sided.append(i)
            continue
        # the reference's scaling of its last step (QmmController.step): moves in its units are (du - base) / root
        root = math.sqrt(max(float((ref.T @ xi) @ (ref.T @ xi)), 1e-8))
        base = xi[-1] if ref.augmented else 0.0
        if b.cost_bound != pytest.approx(a.cost_bound, rel=1e-4):
            reg, theta, _, _ = solved[-1]
            violation = worst_lmi_eig(ipm, reg, theta, ref._Phi.value, ref._Y.value, float(ref._gamma.value),
                                      (a.du - base) / root)
            cost_apart.append(i)
            assert a.cost_bound < b.cost_bound and violation < -2e-8, (i, a.cost_bound, b.cost_bound, violation)
        if abs(b.du - a.du) > 1e-4:
            flat.append(i)
            gamma_free = float(ref._gamma.value)
            lo, hi = float(ref._u_lo.value), float(ref._u_hi.value)
            at_ipm = _reference_bound_at_move(ref, min(max((b.du - base) / root, lo), hi))
            scatter = 2.0 * abs(_reference_bound_at_move(ref, (a.du - base) / root) - gamma_free)
            if at_ipm - gamma_free <= FLAT_OPTIMUM_REL * gamma_free + scatter:
                continue  # the reference itself finds the IPM's move optimal to FLAT_OPTIMUM_REL
            reg, theta, (phi, y, gamma, _), _ = solved[-1]
            own_point = worst_lmi_eig(ipm, reg, theta, phi, y, gamma, (b.du - base) / root)
            if ipm_certified_gap(ipm, reg, theta) <= FLAT_OPTIMUM_REL and own_point >= -1e-12:
                certified.append(i)  # the IPM's point, with its move, is optimal to FLAT_OPTIMUM_REL by its own dual
                continue
            # Accepted at the reduced tolerance (as the reference's optimal_inaccurate): optimal to that.
            assert ipm.stats.status == "inaccurate" and at_ipm - gamma_free <= REDUCED_TOL_GAP * gamma_free + scatter, (
                i, a.du, b.du, ipm.stats.status, (at_ipm - gamma_free) / gamma_free)
            loose.append(i)
    assert flat  # the plunge's flat optima are in the run (6 offset-free, 13 paper on one host, 7 and 5 on another)
    if formulation == "offset-free":
        assert one_sided == [] and cost_apart == [] and loose == [], (one_sided, cost_apart, loose, certified)
    else:
        # 5, 2 and 2 on one host; the margin is for another host's rounding at the edge of feasibility
        assert len(one_sided) <= 8 and len(cost_apart) <= 4 and len(loose) <= 4, (one_sided, cost_apart, loose)


@pytest.mark.slow
@pytest.mark.parametrize("formulation", ["offset-free", "paper"])
def test_ipm_point_satisfies_every_lmi_on_every_recorded_state(formulation: str) -> None:
    """Without a reference: on every call of a closed-loop run recorded at the shipped defaults (the plunge and the
    travel stop included), the IPM either returns a point that satisfies each of its LMI blocks to ten times its
    tolerance, or ten times its primal residual where it was accepted at the reduced tolerance (smallest eigenvalue
    >= -10 tol of the block's largest entry; the reference's points are at -3e-10 at the median and down to -1e-6)
    with |u| <= u_max, or falls back: offset-free to the closed-form qmm-du-rt move
    for the state (it never has to on this run)."""
    design, calls = recorded_run("qmm-du-ipm", "paper", formulation)
    tm, p = design.tracking, design.controller.params
    ipm = design_ipm_qmm(tm, p)
    law = design_rt_qmm(tm, p) if formulation == "offset-free" else None
    ipm.fallback_law = law
    solved = capture_solves(ipm)
    fallbacks = 0
    for xi, region, kw in calls:
        ipm.reset()
        solved.clear()
        res = ipm.step(xi, region, **kw)
        assert abs(kw["u_offset_n"] + res.du) <= p.u_max_n + 1e-9  # the move is exactly bounded, fallback or not
        if res.fallback:
            fallbacks += 1
            if law is not None:
                assert res.du == law.step(xi, region, **kw).du
            continue
        reg, theta, (phi, y, gamma, _), sk = solved[-1]
        du = ipm.polish_move(theta[: ipm.n], ipm.B_v[reg][:, 0], phi, gamma, sk["du_lo"], sk["du_hi"])
        # A solve accepted at the reduced tolerance (as the reference's optimal_inaccurate) is as feasible as its
        # own primal residual says: one paper-set state on an AMD host, at -1.7e-8 with a residual of 2.6e-7.
        accepted = p.solver_tol if ipm.stats.status == "solved" else max(p.solver_tol, ipm.stats.pinf)
        assert worst_lmi_eig(ipm, reg, theta, phi, y, gamma, du) >= -10.0 * accepted, ipm.stats
    if formulation == "offset-free":
        assert fallbacks == 0
    else:
        assert fallbacks <= 0.1 * len(calls)  # the paper's collapsed tail: 73 of 1112 here, 70 where Clarabel fails too


def test_failed_solve_falls_back_to_the_closed_form_move(monkeypatch: pytest.MonkeyPatch) -> None:
    tm = build_tracking_model(model_set("derived"))
    p = OFFLINE
    ctl, law = design_qmm("qmm-du", tm, p), design_rt_qmm(tm, p)
    ctl.fallback_law = law
    xi = np.array([5.0, 3.0, 0.2, 4.0, 2.0])
    kw = {"innovation": np.zeros(4), "u_offset_n": 6.0, "tail_bound_n": p.u_max_n}
    expected = law.step(xi, 1, **kw)

    def boom(*a: object, **k: object) -> None:
        raise RuntimeError("solver crashed")

    monkeypatch.setattr(ctl._prob, "solve", boom)
    res = ctl.step(xi, 1, **kw)  # type: ignore[arg-type]
    assert res.fallback and "solver crashed" in res.status and ctl.fallbacks == 1
    assert res.du == pytest.approx(expected.du) and abs(6.0 + res.du) <= p.u_max_n + 1e-12


def test_pd_uses_the_models_own_velocity_output() -> None:
    derived = build_tracking_model(model_set("derived"))
    row = derived.velocity_row[1]
    assert row[1] == pytest.approx(1.0) and np.count_nonzero(np.abs(row) > 1e-12) == 1  # the state v_h
    paper_tm = build_tracking_model(model_set("paper"))
    # The paper's states are not [v_d, v_h, w]: the velocity is C_i x (eq 35-37), scaled.
    assert np.count_nonzero(np.abs(paper_tm.velocity_row[1][:3]) > 1e-9) >= 2
    # On the steady ramp at 1 mm/s (the target of section 2) the velocity output is 1 mm/s, in every region.
    for tm in (derived, paper_tm):
        for j in range(3):
            assert float(tm.velocity_row[j] @ tm.ramp_state_per_mm_s[j]) == pytest.approx(1.0, rel=1e-6)


def test_the_true_plant_meets_a_spring_damper_travel_stop() -> None:
    from sinusim.controller.models.plant import ArmParams
    from sinusim.controller.simulation.closed_loop import TruePlant

    plant = TruePlant(ArmParams(), substep_s=5e-4, travel_limit_m=0.05)
    plant.reset(0.045)
    pos, vel = [], []
    for _ in range(4000):  # 2 s of a 10 N push into the stop
        plant.substep(10.0)
        pos.append(plant.position_m)
        vel.append(plant.velocity_m_s)
    assert max(pos) > 0.05  # it reaches the stop ...
    assert max(pos) < 0.056 and abs(pos[-1] - (0.05 + 10.0 / 5000.0)) < 5e-4  # ... and rests on its spring
    assert abs(vel[-1]) < 1e-3
    # No velocity reset: the speed changes by a bounded amount per substep.
    assert max(abs(a - b) for a, b in zip(vel, vel[1:])) < 0.01

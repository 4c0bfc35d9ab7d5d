"""QMM-delta-u MPC and its baselines: constraints, feasibility, fallback."""

import math

import numpy as np
import pytest

from sinusim.controller.models.plant import model_set
from sinusim.controller.models.tracking import build_tracking_model
from sinusim.controller.mpc.pd import design_pd
from sinusim.controller.mpc.qmm import MpcParams, design_qmm

TM = build_tracking_model(model_set("derived"))
U_MAX = MpcParams().u_max_n


@pytest.fixture(scope="module", params=["qmm-du", "qmm-u", "kothare"])
def ctl(request):
    return design_qmm(request.param, TM)


def _random_state(rng, n, augmented):
    xi = np.zeros(n)
    xi[: TM.n_states] = rng.normal(0, [5.0, 5.0, 0.5, 1.0])
    if augmented:
        xi[-1] = rng.uniform(-2, 2)
    return xi


def test_input_constraint_holds_for_random_states(ctl):
    rng = np.random.default_rng(7)
    for _ in range(12):
        xi = _random_state(rng, ctl.n, ctl.augmented)
        region = int(rng.integers(0, 3))
        offset = rng.uniform(-6, 6)
        res = ctl.step(xi, region, innovation=np.zeros(TM.n_states), u_offset_n=offset, tail_bound_n=U_MAX - abs(offset))
        assert math.isfinite(res.du)
        assert abs(offset + res.du) <= U_MAX + 1e-6
        if res.status == "optimal":
            assert res.cost_bound >= float(xi @ ctl._q_orig @ xi) - 1e-6 or ctl.variant == "kothare"


def test_cost_bound_matches_the_nominal_lqr_cost_when_unconstrained():
    import scipy.linalg

    c = design_qmm("qmm-du", TM)
    xi = np.zeros(c.n)
    xi[3] = 0.2  # small enough that no constraint is active
    res = c.step(xi, 1, innovation=np.zeros(4), u_offset_n=0.0, tail_bound_n=U_MAX)
    a, b = c.A_v[1], c.B_v[1]
    p = scipy.linalg.solve_discrete_are(
        np.linalg.inv(c.T) @ a @ c.T, np.linalg.inv(c.T) @ b, c._q_orig, np.array([[c.r]])
    )
    lqr = float(xi @ p @ xi)
    # Robust over three vertices: never below the nominal LQR cost, and close to it.
    assert lqr * 0.999 <= res.cost_bound <= lqr * 1.2


def test_recursive_feasibility_and_decreasing_bound_over_a_nominal_run():
    c = design_qmm("qmm-du", TM)
    rng = np.random.default_rng(3)
    z = np.array([4.0, 3.0, 0.2, -1.5])
    delta_prev = 0.0
    bounds = []
    for k in range(60):
        region = int(rng.integers(0, 3))  # arbitrary switching inside the polytope
        xi = np.append(z, delta_prev)
        res = c.step(xi, region, innovation=np.zeros(4), u_offset_n=0.0, tail_bound_n=U_MAX)
        assert res.status == "optimal", f"step {k}: {res.status}"
        bounds.append(res.cost_bound)
        z = TM.A[region] @ z + TM.B[region][:, 0] * res.du
        delta_prev = res.du
    # gamma(k+1) <= gamma(k) (up to solver tolerance): the shifted solution stays feasible.
    assert all(b1 <= b0 * (1 + 1e-3) + 1e-6 for b0, b1 in zip(bounds, bounds[1:]))
    assert bounds[-1] < 0.9 * bounds[0]


def test_forced_solver_failure_falls_back_to_last_law_clamped(monkeypatch):
    c = design_qmm("qmm-du", TM)
    xi = np.array([0.0, 0.0, 0.0, 1.0, 0.0])
    ok = c.step(xi, 1, innovation=np.zeros(4), u_offset_n=0.0, tail_bound_n=U_MAX)
    assert ok.status == "optimal"

    def boom(*a, **k):
        raise RuntimeError("solver crashed")

    monkeypatch.setattr(c._prob, "solve", boom)
    big = xi * 1e4
    res = c.step(big, 1, innovation=np.zeros(4), u_offset_n=3.0, tail_bound_n=7.0)
    assert res.fallback and "solver crashed" in res.status
    assert math.isfinite(res.du) and abs(3.0 + res.du) <= U_MAX + 1e-12
    assert c.fallbacks == 1
    nan = c.step(np.full(5, np.nan), 1, innovation=np.zeros(4), u_offset_n=0.0, tail_bound_n=U_MAX)
    assert nan.fallback and math.isfinite(nan.du) and c.fallbacks == 2
    c.reset()
    assert c.fallbacks == 0 and not np.any(c.last_psi)


class _Panic(BaseException):
    """What a Rust solver raises when it panics (pyo3's PanicException derives from BaseException)."""


def test_a_solver_panic_falls_back_and_an_interrupt_still_interrupts(monkeypatch):
    c = design_qmm("qmm-du", TM)
    xi = np.array([0.0, 0.0, 0.0, 1.0, 0.0])
    real = c.step(np.zeros(5), 1, innovation=np.zeros(4), u_offset_n=0.0, tail_bound_n=1e9)  # panicked Clarabel 0.11
    assert math.isfinite(real.du) and abs(real.du) <= U_MAX + 1e-12

    def panic(*a, **k):
        raise _Panic("index out of bounds")

    monkeypatch.setattr(c._prob, "solve", panic)
    res = c.step(xi, 1, innovation=np.zeros(4), u_offset_n=2.0, tail_bound_n=8.0)
    assert res.fallback and "index out of bounds" in res.status and abs(2.0 + res.du) <= U_MAX + 1e-12

    def interrupt(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(c._prob, "solve", interrupt)
    with pytest.raises(KeyboardInterrupt):
        c.step(xi, 1, innovation=np.zeros(4), u_offset_n=0.0, tail_bound_n=U_MAX)


def test_pd_is_tuned_and_respects_the_bound():
    pd = design_pd(TM, u_max_n=U_MAX)
    assert pd.kp > 0 and pd.kd > 0
    res = pd.step(np.array([0, 0, 0, -50.0]), 1, innovation=np.zeros(4), u_offset_n=4.0, tail_bound_n=6.0)
    assert res.du == pytest.approx(U_MAX - 4.0)


def test_unknown_variant_raises():
    with pytest.raises(ValueError, match="unknown"):
        design_qmm("lqg", TM)

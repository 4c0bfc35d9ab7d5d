"""Robust observer, corrected eq (6), certificate, bisection, eq (38)."""

import numpy as np
import pytest

from sinusim.controller import paper
from sinusim.controller.estimation.observer import (
    Observer,
    certify,
    design_observer,
    paper_observer_gains,
    smallest_certified_rho,
    spectral_radii,
)
from sinusim.controller.models.plant import model_set
from sinusim.controller.models.tracking import build_tracking_model


def _vertices(name):
    ms = model_set(name)
    return [r.A for r in ms.regions], [r.C for r in ms.regions], [r.B for r in ms.regions]


@pytest.mark.parametrize("name", ["paper", "derived"])
def test_observer_certified_at_sqrt_07(name):
    a, c, _ = _vertices(name)
    d = design_observer(a, c, rho=paper.OBSERVER_DECAY_RATE)
    assert d.certified
    assert certify(d.L, d.P, a, c, paper.OBSERVER_DECAY_RATE)
    assert max(d.spectral_radius_per_region) <= paper.OBSERVER_DECAY_RATE + 1e-9


def test_certificate_rejects_a_perturbed_gain_and_a_non_pd_matrix():
    a, c, _ = _vertices("paper")
    d = design_observer(a, c)
    assert not certify(d.L * 1.5, d.P, a, c, d.rho)
    assert not certify(d.L, -d.P, a, c, d.rho)
    assert not certify(d.L, d.P, a, c, 0.5)


def test_bisection_finds_smallest_certified_rate():
    a, c, _ = _vertices("paper")
    best = smallest_certified_rho(a, c, lo=0.5, hi=0.95, tol=2e-3)
    assert best.certified and best.rho < paper.OBSERVER_DECAY_RATE
    with pytest.raises(ValueError, match="infeasible"):
        design_observer(a, c, rho=best.rho - 0.01)


def test_paper_printed_gain_is_not_stabilising_but_p_inverse_y_is():
    a, c, _ = _vertices("paper")
    g = paper_observer_gains()
    assert min(spectral_radii(g["L_printed"], a, c)) > 1.0
    radii = spectral_radii(g["L_from_P_and_Y"], a, c)
    assert max(radii) < 1.0 and min(radii) > paper.OBSERVER_DECAY_RATE


def test_observer_converges_under_switching_and_rejects_nan():
    a, c, b = _vertices("paper")
    d = design_observer(a, c)
    ob = Observer(a, b, c, d.L, x0=np.array([0.0, 0.0, 0.0015]))
    x = np.array([0.0, 0.0, 0.001])
    rng = np.random.default_rng(1)
    for _ in range(200):
        j = int(rng.integers(0, 3))
        u = np.array([5.0])
        ob.step(j, u, c[j] @ x)
        x = a[j] @ x + b[j] @ u
    assert np.linalg.norm(ob.x_hat - x) < 1e-9 * max(1.0, np.linalg.norm(x))
    before = ob.x_hat.copy()
    ob.step(0, np.array([np.nan]), 0.0)
    assert ob.rejected == 1 and np.array_equal(ob.x_hat, before)


def test_closed_loop_observer_on_the_position_model_is_certified_at_default():
    from sinusim.controller.params import ObserverParams

    tm = build_tracking_model(model_set("derived"))
    d = design_observer(list(tm.A), list(tm.C), rho=ObserverParams().decay_rate)
    assert d.certified and np.all(np.abs(d.L) < 1e3)


def test_bad_observer_inputs_raise():
    a, c, _ = _vertices("paper")
    with pytest.raises(ValueError, match="rho"):
        design_observer(a, c, rho=1.5)
    with pytest.raises(ValueError, match="C"):
        design_observer(a, c[:2])
    with pytest.raises(ValueError, match=r"A\[1\] contains NaN"):
        design_observer([a[0], np.full((3, 3), np.nan), a[2]], c)


def _h2_cost(L, a, g, s_y):
    """The exact steady error variance sum |e|^2 of e+ = (A - L C) e + G w - s_y L v for one vertex (numpy)."""
    import scipy.linalg

    a_cl, b_w = a[0] - L @ a[1], np.hstack([g, -s_y * L])
    x = scipy.linalg.solve_discrete_lyapunov(a_cl, b_w @ b_w.T)
    return float(np.trace(x))


def test_h2_objective_is_the_kalman_gain_on_one_vertex_and_bounds_the_cost_on_every_vertex():
    """On one vertex with a rate that does not bind, the least guaranteed H2 cost is the steady Kalman predictor's;
    on the polytope, the certified gain's exact cost at every vertex is at most the bound the LMI guarantees."""
    import scipy.linalg

    tm = build_tracking_model(model_set("derived"))
    a_list, c_list = list(tm.A), list(tm.C)
    g_list = [np.hstack([0.3 * b, 0.05 * np.eye(tm.n_states)[:, [0]]]) for b in tm.B]
    s_y = 0.01
    one = design_observer(a_list[1:2], c_list[1:2], rho=0.9999, objective="h2", process_noise=g_list[1:2],
                          measurement_noise=s_y)
    a, c, g = a_list[1], c_list[1], g_list[1]
    x = scipy.linalg.solve_discrete_are(a.T, c.T, g @ g.T, np.array([[s_y**2]]))
    kalman = a @ x @ c.T / (c @ x @ c.T + s_y**2).item()
    # The cost is flat near its minimum (the arm's nearly unobservable mode), so compare costs, not gains.
    assert _h2_cost(one.L, (a, c), g, s_y) <= _h2_cost(kalman, (a, c), g, s_y) * 1.01
    np.testing.assert_allclose(one.L[0], kalman[0], rtol=5e-2)
    assert one.objective == "h2"
    poly = design_observer(a_list, c_list, rho=0.99, objective="h2", process_noise=g_list, measurement_noise=s_y)
    assert poly.certified and certify(poly.L, poly.P, a_list, c_list, 0.99)
    bound = max(float(np.trace(gj.T @ poly.P @ gj)) for gj in g_list) + s_y**2 * (poly.L.T @ poly.P @ poly.L).item()
    for aj, cj, gj in zip(a_list, c_list, g_list):
        assert _h2_cost(poly.L, (aj, cj), gj, s_y) <= bound * (1 + 1e-6)
    with pytest.raises(ValueError, match="process_noise"):
        design_observer(a_list, c_list, rho=0.99, objective="h2", measurement_noise=s_y)
    with pytest.raises(ValueError, match="measurement_noise"):
        design_observer(a_list, c_list, rho=0.99, objective="h2", process_noise=g_list, measurement_noise=float("nan"))

"""Haptic interface, arm and plant builder, eq (3), (33)-(37), Table 3."""

import numpy as np
import pytest
from pydantic import ValidationError

from sinusim.controller import paper
from sinusim.controller.models.plant import (
    ArmParams,
    DeviceParams,
    ModelSet,
    StateSpace,
    arm_filter,
    continuous_region_model,
    derived_model_set,
    model_set,
    paper_model_set,
    zoh,
)


def _tf_at(sys, s):
    n = sys.n_states
    return (sys.C @ np.linalg.solve(s * np.eye(n) - sys.A, sys.B))[0, 0]


@pytest.mark.parametrize("region", [0, 1, 2])
def test_continuous_model_realises_eq34(region):
    arm = ArmParams()
    a, b = paper.DEVICE_DAMPING_PER_S[region], paper.DEVICE_GAIN_PER_KG[region]
    sys = continuous_region_model(a, b, arm)
    num, den = arm_filter(arm)
    for s in (0.3j, 2.0 + 5j, 40j):
        want = b / (s + a) * np.polyval(num, s) / np.polyval(den, s)
        assert _tf_at(sys, s) == pytest.approx(want, rel=1e-10)


def test_arm_denominator_uses_k1_plus_k2():
    # eq (33)/(34) print "k_h1 + h_h2"; it is k_h1 + k_h2.
    _, den = arm_filter(ArmParams())
    assert den[2] == pytest.approx(paper.ARM_K1_N_PER_M + paper.ARM_K2_N_PER_M)
    poles = np.sort(np.roots(den).real)
    assert poles == pytest.approx([-17.85, -4.22], abs=0.01)


@pytest.mark.parametrize("ts", [0.005, 0.001])
def test_zoh_eigenvalues_are_exp_of_continuous_poles(ts):
    ms = derived_model_set(ts=ts)
    for cont, disc in zip(ms.continuous, ms.regions):
        want = np.sort_complex(np.exp(cont.poles() * ts))
        got = np.sort_complex(disc.poles())
        assert np.max(np.abs(want - got)) < 1e-9


def test_zoh_matches_step_response_integration():
    sys = continuous_region_model(22.0, 1.916, ArmParams())
    d = zoh(sys, 0.005)
    # One ZOH step from rest under 1 N equals the integral of expm(A t) B.
    from scipy.integrate import solve_ivp

    sol = solve_ivp(lambda t, x: sys.A @ x + sys.B[:, 0], (0, 0.005), np.zeros(3), rtol=1e-12, atol=1e-14)
    assert sol.y[:, -1] == pytest.approx(d.B[:, 0], rel=1e-8, abs=1e-14)


@pytest.mark.parametrize("name", ["paper", "derived"])
def test_every_vertex_controllable_and_observable(name):
    for r in model_set(name).regions:
        assert r.is_controllable() and r.is_observable()


def test_paper_matrices_equal_eqs_35_to_37_to_every_digit():
    ms = paper_model_set()
    a1 = 1e-3 * np.array([[879.7, -64.3, -42.61], [150.3, 994.8, -3.482], [6.141, 79.86, 999.9]])
    a2 = 1e-3 * np.array([[853.1, -71.38, -57.73], [148.1, 994.2, -4.74], [6.141, 79.86, 999.9]])
    a3 = 1e-3 * np.array([[789.9, -88.16, -93.57], [142.7, 992.8, -7.779], [5.934, 79.81, 999.8]])
    b = 1e-3 * np.array([[2.349, 0.1919, 0.005171], [2.314, 0.19, 0.005133], [2.230, 0.1854, 0.00504]])
    c = np.array([[0, 0.3891, 0.2637], [0, 0.3691, 0.2502], [0, 0.2483, 0.1683]])
    for i, a in enumerate((a1, a2, a3)):
        assert np.array_equal(ms.regions[i].A, a) or np.allclose(ms.regions[i].A, a, rtol=0, atol=1e-15)
        assert np.allclose(ms.regions[i].B[:, 0], b[i], rtol=0, atol=1e-18)
        assert np.allclose(ms.regions[i].C[0], c[i], rtol=0, atol=0)
    assert ms.ts == 0.005


def test_paper_set_resampled_to_1ms_keeps_its_dynamics():
    p5, p1 = paper_model_set(), paper_model_set(ts=0.001)
    for a, b in zip(p5.regions, p1.regions):
        assert np.allclose(np.linalg.matrix_power(b.A, 5), a.A, atol=1e-9)
        assert a.dc_gain() == pytest.approx(b.dc_gain(), rel=1e-6)


def test_region_switching_at_the_boundaries():
    ms = derived_model_set()
    y = np.array([-0.05, -0.010001, -0.010, 0.0, 0.010, 0.010001, 0.05])
    assert ms.region_of(y).tolist() == [0, 0, 1, 1, 1, 2, 2]
    assert ms.region_of(-0.0100001) == 0 and ms.region_of(0.0) == 1
    assert ms.region_bounds_m == paper.REGION_BOUNDS_M


def test_one_millisecond_sample_time_works():
    ms = derived_model_set(ts=0.001)
    assert ms.ts == 0.001
    assert all(np.all(np.abs(r.poles()) < 1) for r in ms.regions)


def test_bad_inputs_raise_clear_errors():
    with pytest.raises(ValueError, match="ts"):
        derived_model_set(ts=-0.005)
    with pytest.raises(ValueError, match="ts"):
        derived_model_set(ts=float("nan"))
    with pytest.raises(ValueError, match="A contains NaN"):
        StateSpace(np.array([[np.nan]]), np.array([[1.0]]), np.array([[1.0]]))
    with pytest.raises(ValueError, match="C must have shape"):
        StateSpace(np.eye(2), np.ones((2, 1)), np.ones((1, 3)))
    good = derived_model_set().regions
    with pytest.raises(ValueError, match="increasing"):
        ModelSet("x", good, (0.01, -0.01))
    with pytest.raises(ValueError, match="boundaries"):
        ModelSet("x", good, (0.0,))
    with pytest.raises(ValidationError):
        DeviceParams(region_bounds_m=(0.01, 0.01))
    with pytest.raises(ValidationError):
        ArmParams(mass_kg=float("nan"))
    with pytest.raises(ValueError, match="unknown model set"):
        model_set("matlab")

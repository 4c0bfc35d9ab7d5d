"""Tissue fracture law, eq (1)-(2) and Tables 1-2."""

import math

import numpy as np
import pytest
from pydantic import ValidationError

from sinusim.controller import paper
from sinusim.controller.models.tissue import (
    TissueModel,
    TissueParams,
    TissuePhase,
    clamp_rate,
    cutting_force_gf,
    cutting_slope_gf_per_mm,
    fracture_displacement_mm,
    fracture_force_gf,
    loading_force_gf,
    static_force_gf,
    static_stiffness_gf_per_mm,
)

P = TissueParams()
P_RAW = TissueParams(rate_filter_s=0.0)  # the law itself, no rate filter


@pytest.mark.parametrize("x", [0.0, 1.0, 7.5, 14.46, 20.0])
def test_static_force_matches_table1(x):
    assert static_force_gf(x, P) == pytest.approx(0.008 * x**3 + 2.087 * x**2 + 8.766 * x, rel=1e-12)


@pytest.mark.parametrize("v", [10.0, 100.0, 287.5, 500.0])
def test_rate_polynomials_match_table1(v):
    assert fracture_displacement_mm(v, P) == pytest.approx(0.0001 * v**2 - 0.0575 * v + 19.21)
    assert fracture_force_gf(v, P) == pytest.approx(0.001 * v**2 - 1.176 * v + 697.1)
    assert cutting_slope_gf_per_mm(v, P) == pytest.approx(
        1e-7 * v**4 - 7e-5 * v**3 + 0.0101 * v**2 + 0.0485 * v - 79.313
    )


def test_fracture_force_is_continuous_with_static_force_at_100_mm_min():
    # The unit reading of SPEC-NOTES: F_s(x_f(100)) ~ F_f(100) ~ 5.8 N.
    xf = fracture_displacement_mm(100.0, P)
    assert static_force_gf(xf, P) == pytest.approx(fracture_force_gf(100.0, P), rel=0.01)
    assert fracture_force_gf(100.0, P) * paper.GRAM_FORCE_N == pytest.approx(5.78, abs=0.01)


def test_loading_force_viscous_term_constant_and_local():
    x, v = 5.0, 200.0
    vt = v * P.relaxation_b / P.relaxation_k
    want = static_force_gf(x, P) + P.relaxation_k * vt * (1 - math.exp(-x / vt))
    assert loading_force_gf(x, v, P) == pytest.approx(want)
    local = TissueParams(stiffness_mode="local")
    k = 3 * 0.008 * x**2 + 2 * 2.087 * x + 8.766
    assert loading_force_gf(x, v, local) == pytest.approx(static_force_gf(x, P) + k * vt * (1 - math.exp(-x / vt)))
    assert loading_force_gf(-1.0, v, P) == 0.0


def test_loading_force_is_vectorised():
    f = loading_force_gf(np.array([0.0, 2.0, 4.0]), np.array([100.0, 100.0, 100.0]), P)
    assert f.shape == (3,) and f[0] == 0.0 and f[1] < f[2]


@pytest.mark.parametrize("mode", ["constant", "local"])
def test_a_float_gets_exactly_the_arrays_numbers_and_stays_a_float(mode):
    """The law runs on Python floats with math (the rig's 20 substeps a tick) and on arrays with numpy: the same
    numbers to the bit, edge values included, and np.polyval's."""
    p = TissueParams(stiffness_mode=mode)
    rng = np.random.default_rng(3)
    x = np.concatenate([rng.uniform(-5.0, 30.0, 400), [0.0, -0.0, 1e-300, np.inf, -np.inf, np.nan, 1e300]])
    v = np.concatenate([rng.uniform(-800.0, 900.0, 400), [0.0, -0.0, 10.0, np.inf, -np.inf, np.nan, 600.0]])
    laws = {
        "F_s": lambda a, b: static_force_gf(a, p), "dF_s": lambda a, b: static_stiffness_gf_per_mm(a, p),
        "x_f": lambda a, b: fracture_displacement_mm(b, p), "F_f": lambda a, b: fracture_force_gf(b, p),
        "a": lambda a, b: cutting_slope_gf_per_mm(b, p), "v": lambda a, b: clamp_rate(b, p),
        "F_1": lambda a, b: loading_force_gf(a, b, p), "F_2": lambda a, b: cutting_force_gf(a, 150.0, 12.0, p),
    }
    with np.errstate(all="ignore"):
        assert np.array_equal(static_force_gf(x, p), np.polyval(p.static_force_coeffs_gf, x), equal_nan=True)
        assert np.array_equal(cutting_slope_gf_per_mm(v, p), np.polyval(p.cutting_slope_coeffs_gf_per_mm, v),
                              equal_nan=True)
        for name, law in laws.items():
            on_array = law(x, v)
            on_floats = [law(float(a), float(b)) for a, b in zip(x, v)]
            assert all(type(f) is float for f in on_floats), name
            on_np64 = [law(np.float64(a), np.float64(b)) for a, b in zip(x, v)]
            assert np.array_equal(np.array(on_floats), on_array, equal_nan=True), name
            assert np.array_equal(np.array(on_np64, dtype=float), on_array, equal_nan=True), name


def _push(model, v_m_s, *, start_mm=-8.0, stop_mm=25.0, dt=1e-3):
    pos = start_mm / 1000
    out = []
    while pos * 1000 < stop_mm:
        out.append((pos, model.step(pos, v_m_s, dt)))
        pos += v_m_s * dt
    return out


@pytest.mark.parametrize("v_mm_min", [60.0, 100.0, 400.0])
def test_fracture_happens_at_xf_of_rate_and_latches(v_mm_min):
    model = TissueModel(P_RAW)
    trace = _push(model, v_mm_min / 60000)
    first = next(i for i, (_, s) in enumerate(trace) if s.fracture_just_happened)
    xf = fracture_displacement_mm(v_mm_min, P)
    assert trace[first][1].indentation_mm == pytest.approx(xf, abs=v_mm_min / 60000 * 1e-3 * 1000 + 1e-9)
    assert trace[first - 1][1].indentation_mm < xf
    assert model.fracture_rate_mm_min == pytest.approx(v_mm_min)
    # Latched: pulling back out leaves it fractured, and only reset() heals it.
    model.step(-0.02, -0.01, 1e-3)
    assert model.phase is TissuePhase.FRACTURED
    model.reset()
    assert model.step(-0.02, 0.0, 1e-3).phase is TissuePhase.NO_CONTACT


def test_phase_sequence_no_contact_loading_fractured():
    model = TissueModel(P)
    phases = [s.phase for _, s in _push(model, 100 / 60000)]
    compressed = [p for i, p in enumerate(phases) if i == 0 or p != phases[i - 1]]
    assert compressed == [TissuePhase.NO_CONTACT, TissuePhase.LOADING, TissuePhase.FRACTURED]


def test_cutting_force_after_fracture_follows_slope_and_drops():
    model = TissueModel(P)
    trace = _push(model, 100 / 60000, stop_mm=P.surface_position_mm + 20)
    i = next(i for i, (_, s) in enumerate(trace) if s.fracture_just_happened)
    peak = trace[i][1].force_n
    later = trace[i + 3000][1]  # 3 s later at 100 mm/min: 5 mm further
    a = cutting_slope_gf_per_mm(model.fracture_rate_mm_min, P)
    want = (fracture_force_gf(model.fracture_rate_mm_min, P) + a * (later.indentation_mm - model.fracture_x_mm)) * paper.GRAM_FORCE_N
    assert later.force_n == pytest.approx(want, rel=1e-9)
    assert later.force_n < peak


def test_a_fast_push_plunges_after_the_fracture_instead_of_meeting_a_wall():
    """Table 1's a(v) is positive above ~505 mm/min; a 20 N push at the top of the modelled range must still cut."""
    from sinusim.controller.models.virtual_env import VirtualEnvironment

    assert cutting_slope_gf_per_mm(P.rate_max_mm_min, P) > 0  # the law as printed, at the clamp
    venv = VirtualEnvironment(tissue=P, start_m=-0.015)
    fractured_at_mm, last_m = None, None
    for k in range(800):  # 10 N/s up to 20 N: ~600 mm/min at the fracture
        state = venv.step(min(10.0 * k * 0.005, 20.0), 0.005)
        if state.fracture_just_happened:
            fractured_at_mm = state.reference_m * 1e3
            assert venv.tissue.fracture_rate_mm_min == pytest.approx(P.rate_max_mm_min)
        if fractured_at_mm is not None:
            f_f = fracture_force_gf(venv.tissue.fracture_rate_mm_min, P) * paper.GRAM_FORCE_N
            assert state.tissue_force_n <= f_f + 1e-9  # the cut is never stiffer than the fracture
        last_m = state.reference_m
    assert fractured_at_mm is not None
    assert last_m * 1e3 > fractured_at_mm + 20  # plunged on towards the travel stop


def test_backing_off_just_before_the_fracture_does_not_break_the_floor():
    """A trainee who stops 0.4 mm short of x_f and withdraws quickly: the floor holds (with |v|, the withdrawal's
    rate of ~100-300 mm/min lowered x_f below the tool and broke it), and its rate term is the slowest rate's."""
    model = TissueModel(P)
    xf = float(fracture_displacement_mm(70, P))
    trace = _push(model, 70 / 60000, stop_mm=P.surface_position_mm + xf - 0.4)
    assert not any(s.fracture_just_happened for _, s in trace)
    pos = trace[-1][0]
    for _ in range(150):  # 0.15 s back out at 1000 mm/min (2.5 mm)
        state = model.step(pos, -1000 / 60000, 1e-3)
        assert not state.fracture_just_happened and state.phase is not TissuePhase.FRACTURED
        pos -= 1000 / 60000 * 1e-3
    assert model.rate_mm_min < -100  # the filtered rate did pass through the range that lowered x_f
    # Withdrawn, the floor pushes back with its static force and the slowest rate's term, not a fast push's.
    x = state.indentation_mm
    slowest = float(loading_force_gf(x, P.rate_min_mm_min, P)) * paper.GRAM_FORCE_N
    assert state.force_n == pytest.approx(slowest, rel=1e-9)
    as_a_push = float(loading_force_gf(x, abs(model.rate_mm_min), P)) * paper.GRAM_FORCE_N  # the |v| reading
    assert as_a_push - state.force_n > 0.09  # B (|v| - rate_min), ~0.11 N here


def test_rate_seen_by_law_is_the_rate_at_fracture_not_later():
    model = TissueModel(P)
    _push(model, 50 / 60000, stop_mm=P.surface_position_mm + fracture_displacement_mm(50, P) + 0.01)
    xf_latched = model.fracture_x_mm
    model.step((P.surface_position_mm + 18) / 1000, 500 / 60000, 1e-3)
    assert model.fracture_x_mm == xf_latched


@pytest.mark.parametrize(
    "kwargs",
    [
        {"relaxation_k": float("nan")},
        {"relaxation_b": -1.0},
        {"surface_position_mm": float("inf")},
        {"stiffness_mode": "cubic"},
        {"rate_min_mm_min": 700.0},
        {"static_force_coeffs_gf": (1.0, 2.0)},
        {"unknown": 1.0},
    ],
)
def test_bad_tissue_params_raise(kwargs):
    with pytest.raises(ValidationError):
        TissueParams(**kwargs)


def test_rate_filter_keeps_velocity_noise_from_moving_xf():
    rng = np.random.default_rng(0)
    noisy, clean, raw = TissueModel(P), TissueModel(P), TissueModel(P_RAW)
    v = 70 / 60000
    pos = -0.008
    while pos < 0.02:
        jitter = v * 0.5 * rng.standard_normal()
        noisy.step(pos, v + jitter, 1e-3)
        raw.step(pos, v + jitter, 1e-3)
        clean.step(pos, v, 1e-3)
        pos += v * 1e-3
    assert noisy.fractured and clean.fractured
    assert abs(noisy.fracture_x_mm - clean.fracture_x_mm) < 0.1
    # Without the filter the same noise moves x_f by much more.
    assert abs(raw.fracture_x_mm - clean.fracture_x_mm) > abs(noisy.fracture_x_mm - clean.fracture_x_mm)

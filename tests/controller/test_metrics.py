"""Metric definitions on hand-made signals."""

import math

import numpy as np
import pytest

from sinusim.controller.assessment.metrics import compute_metrics, rmsd_percent


def test_rmsd_percent_definition():
    r = np.linspace(0.0, 0.02, 101)
    y = r + 0.0002  # constant 0.2 mm error over a 20 mm range
    assert rmsd_percent(y, r) == pytest.approx(1.0)
    assert rmsd_percent(r, r) == 0.0
    assert math.isnan(rmsd_percent(np.zeros(3), np.zeros(3)))
    with pytest.raises(ValueError):
        rmsd_percent([1.0], [1.0, 2.0])


def _traces(n=200, ts=0.005):
    t = np.arange(n) * ts
    y = np.where(t < 0.5, 0.0, (t - 0.5) * 0.02)  # moves 20 mm/s after 0.5 s
    phase = ["loading" if tt < 0.5 else "fractured" for tt in t]
    f = np.where(t < 0.5, 5.0, 1.0)
    f[50] = 6.5
    u = np.zeros(n)
    ureq = np.zeros(n)
    ureq[[10, 11]] = 12.0
    return dict(t=t, position_m=y, reference_m=y + 0.001, force_n=f, u_n=u, u_requested_n=ureq, phase=phase,
                solve_ms=np.full(n, 2.0), status=["optimal"] * 198 + ["fallback:x", "fallback:y"], u_max=10.0,
                controller="pd", model="derived", rate_hz=200.0)


def test_fracture_plunge_peak_violations_fallbacks():
    m = compute_metrics(**_traces())
    assert m.fracture_detected and m.fracture_time_s == pytest.approx(0.5)
    assert m.fracture_force_n == 1.0
    assert m.plunge_depth_mm == pytest.approx(6.0)  # 20 mm/s for 300 ms
    assert m.peak_force_n == 6.5
    assert m.constraint_violations == 2 and m.fallbacks == 2
    assert m.solve_ms_median == 2.0


def test_no_fracture_gives_nan_and_json_null():
    tr = _traces()
    tr["phase"] = ["loading"] * 200
    m = compute_metrics(**tr)
    assert not m.fracture_detected and math.isnan(m.plunge_depth_mm)
    assert m.to_dict()["plunge_depth_mm"] is None


def test_length_mismatch_raises():
    tr = _traces()
    tr["phase"] = tr["phase"][:-1]
    with pytest.raises(ValueError, match="same length"):
        compute_metrics(**tr)


def test_the_rmsd_comes_with_its_error_and_span_so_a_trial_that_barely_moved_reads_right():
    m = compute_metrics(**_traces())  # 1 mm off a reference that spans 9.9 mm (20 mm/s for 0.495 s)
    assert m.rms_error_mm == pytest.approx(1.0) and m.reference_span_mm == pytest.approx(9.9)
    assert m.rmsd_percent == pytest.approx(100 * 1.0 / 9.9)
    tr = _traces()
    tr["reference_m"] = 5e-5 * np.sin(np.arange(200) / 10.0)  # a push too small to move the tool: 0.1 mm span
    tr["position_m"] = tr["reference_m"] + 2e-6
    still = compute_metrics(**tr)
    assert still.rmsd_percent > 1.0 and still.rms_error_mm == pytest.approx(0.002)
    assert still.reference_span_mm == pytest.approx(0.1, rel=0.01)


def test_a_tick_without_a_force_reading_is_left_out_of_the_peak():
    tr = _traces()
    tr["force_n"] = tr["force_n"].copy()
    tr["force_n"][60:80] = np.nan  # a stale sensor spell
    assert compute_metrics(**tr).peak_force_n == 6.5
    tr["force_n"][:] = np.nan
    assert compute_metrics(**tr).to_dict()["peak_force_n"] is None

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

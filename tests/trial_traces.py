"""Synthetic trials with known trainee metrics, shared by the controller and server tests."""

from __future__ import annotations

import numpy as np

RATE_HZ = 200.0
SURFACE_M = -0.005


def tissue_phases(x_mm: np.ndarray, t: np.ndarray, fracture_t: float | None) -> list[str]:
    """no_contact above the default surface (-5 mm), loading below it, fractured from ``fracture_t`` on."""
    out = []
    for xi, ti in zip(x_mm, t):
        if fracture_t is not None and ti >= fracture_t - 1e-12:
            out.append("fractured")
        else:
            out.append("loading" if xi > SURFACE_M * 1000 + 1e-12 else "no_contact")
    return out


def textbook_trial(*, duration_s: float = 6.0, plunge_mm: float = 4.0, reaction_s: float = 0.25,
                   overshoot_n: float = 0.5) -> dict:
    """Approach 1 s at 10 mm/s, load 3 s at 2 mm/s (1 -> 6 N), fracture at 4 s at 1 mm, plunge
    ``plunge_mm`` in 0.2 s with ``overshoot_n`` more force over 0.1 s, release at 4 s + ``reaction_s``."""
    t = np.round(np.arange(int(duration_s * RATE_HZ) + 1) / RATE_HZ, 9)
    x_mm = np.select(
        [t < 1.0, t < 4.0, t < 4.2],
        [-15.0 + 10.0 * t, -5.0 + 2.0 * (t - 1.0), 1.0 + plunge_mm / 0.2 * (t - 4.0)],
        default=1.0 + plunge_mm,
    )
    f = np.select(
        [t < 1.0, t < 4.0, t < 4.0 + reaction_s],
        [np.full_like(t, 0.4), 1.0 + (5.0 / 3.0) * (t - 1.0), 6.0 + overshoot_n * np.minimum(1.0, (t - 4.0) / 0.1)],
        default=0.0,
    )
    return dict(t=t, position_m=x_mm / 1000.0, force_n=f, phase=tissue_phases(x_mm, t, 4.0))


def sample_rows(trace: dict) -> list[tuple]:
    """The trace as stored sample rows (schemas.SAMPLE_FIELDS order), the rig tracking exactly."""
    rows = []
    for t, x, f, ph in zip(trace["t"], trace["position_m"], trace["force_n"], trace["phase"]):
        rows.append((float(t), float(x), float(x), float(f), 0.0, 0.0, 1, ph, float(f) if ph != "no_contact" else 0.0,
                     0.1, "ok"))
    return rows

"""Arm identification: the regression, the filter, RLS, refinement and bad excitation."""

import numpy as np
import pytest

from controller.identification import (
    MAX_EXCITATION_N,
    ArmRls,
    CalibrationData,
    ExcitationError,
    StateVariableFilter,
    arm_from_theta,
    check_excitation,
    identify_arm,
    multisine,
    simulate_calibration,
    theta_of_arm,
)
from controller.plant import ArmParams

# An arm 30 % away from Table 3 whose grip zero -k1/b1 does not sit on a pole of eq (33).
AWAY = ArmParams().scaled((1.3, 0.7, 1.3, 1.3, 0.7))


def test_multisine_stays_within_the_safe_excitation():
    peak = max(abs(multisine(t)) for t in np.arange(0, 20, 0.001))
    assert 1.4 < peak <= 1.5 + 1e-9 < MAX_EXCITATION_N


def test_state_variable_filter_differentiates_a_sine():
    ts, w = 1e-3, 40.0
    f = StateVariableFilter(ts, bandwidth_rad_s=w)
    om = 2.0
    t = np.arange(0, 10, ts)
    out = np.array([f.step(np.sin(om * tt)).copy() for tt in t])
    # Well below the corner the filter is ~unity: q_f ~ sin, q_f' ~ om cos.
    assert np.max(np.abs(out[-2000:, 0] - np.sin(om * t[-2000:] - 4 * om / w))) < 0.01
    assert np.max(np.abs(out[-2000:, 1] - om * np.cos(om * t[-2000:] - 4 * om / w))) < 0.03


def test_theta_round_trip_maps_back_to_the_arm():
    for arm in (ArmParams(), AWAY):
        back = arm_from_theta(theta_of_arm(arm))
        for k, v in arm.model_dump().items():
            assert getattr(back, k) == pytest.approx(v, rel=1e-6)


def test_rls_equation_error_fits_noise_free_calibration():
    d = simulate_calibration(AWAY, duration_s=10.0, force_noise_n=0.0, position_noise_m=0.0)
    rls = ArmRls(d.ts, forgetting=1.0, bandwidth_rad_s=15.0)
    for x, f in zip(d.position_m, d.force_n):
        rls.update(x, f)
    assert rls.fit_percent > 97.0
    rls.reset_covariance()
    assert np.allclose(rls.P, np.eye(6) * rls.p0)


def test_identified_arm_within_5_percent_with_noise():
    d = simulate_calibration(AWAY, duration_s=20.0, force_noise_n=0.005, position_noise_m=1e-6, seed=1)
    est = identify_arm(d)
    for k, v in AWAY.model_dump().items():
        assert getattr(est.arm, k) == pytest.approx(v, rel=0.05), k
    assert est.fit_percent > 99.0


def test_no_motion_and_saturation_are_rejected():
    n = 5000
    still = CalibrationData(1e-3, np.zeros(n), np.random.default_rng(0).normal(0, 0.01, n), np.full(n, 0.5))
    with pytest.raises(ExcitationError, match="no motion"):
        check_excitation(still)
    d = simulate_calibration(AWAY, duration_s=5.0)
    saturated = CalibrationData(d.ts, d.position_m, d.force_n, np.full(d.command_n.shape, MAX_EXCITATION_N))
    with pytest.raises(ExcitationError, match="saturation"):
        identify_arm(saturated)

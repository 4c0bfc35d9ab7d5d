"""Arm identification: the regression, the filter, RLS, refinement and bad excitation."""

import numpy as np
import pytest

from sinusim.controller.estimation.identification import (
    MAX_EXCITATION_N,
    MULTISINE_FREQS_HZ,
    ArmRls,
    CalibrationData,
    ExcitationError,
    HeldHandlePlant,
    StateVariableFilter,
    arm_from_theta,
    arm_response,
    check_excitation,
    frequency_response,
    identify_arm,
    multisine,
    simulate_calibration,
    theta_of_arm,
)
from sinusim.controller.models.plant import ArmParams

# Arms 30 % away from Table 3 whose grip zero -k1/b1 does not sit on a pole of eq (33).
AWAY = ArmParams().scaled((1.3, 0.7, 1.3, 1.3, 0.7))
AWAY_ARMS = [AWAY, ArmParams().scaled((0.7, 0.7, 1.3, 1.3, 0.7)), ArmParams().scaled((1.3, 0.7, 1.3, 0.7, 0.7))]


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


@pytest.mark.parametrize("arm", AWAY_ARMS, ids=["away-a", "away-b", "away-c"])
def test_identified_arm_within_5_percent_with_noise(arm):
    d = simulate_calibration(arm, duration_s=20.0, force_noise_n=0.005, position_noise_m=1e-6, seed=1)
    est = identify_arm(d)
    for k, v in arm.model_dump().items():
        assert getattr(est.arm, k) == pytest.approx(v, rel=0.05), k
    assert est.fit_percent > 99.0
    assert est.converged and est.ambiguity <= 0.05 and max(est.relative_std) <= 0.05


def test_table3_arm_is_reported_ambiguous_and_the_prior_picks_the_right_valley():
    # Table 3's grip zero -k1/b1 = -4.30 rad/s nearly cancels the pole at -4.22 rad/s: a second,
    # very different arm explains x/F as well. The estimate must say so, not claim convergence.
    truth = ArmParams()
    est = identify_arm(simulate_calibration(truth, duration_s=20.0, seed=0))
    assert not est.converged
    assert est.ambiguity > 0.5 and est.alternative is not None
    assert np.max(np.abs(est.alternative.values() / truth.values() - 1)) > 0.3
    assert np.max(np.abs(est.arm.values() / truth.values() - 1)) < 0.05  # nearest the prior


def test_held_handle_plant_reads_the_static_grip_force():
    # A constant motor force F: at rest the handle sits where the springs in series balance it,
    # and the hand pushes back with exactly -F.
    arm = AWAY
    plant = HeldHandlePlant(arm, substep_s=1e-3)
    plant.reset(0.0)
    for _ in range(20000):
        plant.substep(1.0)
    k_series = arm.k1_n_per_m * arm.k2_n_per_m / (arm.k1_n_per_m + arm.k2_n_per_m)
    assert plant.position_m == pytest.approx(1.0 / k_series, rel=1e-3)
    assert plant.force_n == pytest.approx(-1.0, abs=1e-3)


def test_frequency_response_matches_the_arm_and_needs_two_periods():
    d = simulate_calibration(AWAY, duration_s=20.0, force_noise_n=0.0, position_noise_m=0.0)
    w, h = frequency_response(d)
    assert np.allclose(w, 2 * np.pi * np.asarray(MULTISINE_FREQS_HZ))
    assert np.allclose(h, arm_response(AWAY.values(), w), rtol=0.01)
    short = simulate_calibration(AWAY, duration_s=15.0)
    with pytest.raises(ExcitationError, match="two multisine periods"):
        frequency_response(short)


def test_no_motion_and_saturation_are_rejected():
    n = 5000
    still = CalibrationData(1e-3, np.zeros(n), np.random.default_rng(0).normal(0, 0.01, n), np.full(n, 0.5))
    with pytest.raises(ExcitationError, match="no motion"):
        check_excitation(still)
    d = simulate_calibration(AWAY, duration_s=5.0)
    saturated = CalibrationData(d.ts, d.position_m, d.force_n, np.full(d.command_n.shape, MAX_EXCITATION_N))
    with pytest.raises(ExcitationError, match="saturation"):
        identify_arm(saturated)
    loose = CalibrationData(d.ts, d.position_m, np.zeros_like(d.force_n), d.command_n)
    with pytest.raises(ExcitationError, match="no force"):
        identify_arm(loose)

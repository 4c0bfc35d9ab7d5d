"""Stamper kinematics: FK/IK consistency, Jacobian and J^T force mapping."""

from __future__ import annotations

import numpy as np
import pytest

from sinusim.devices.falcon import kinematics as kin


def _grid(half_m: float = 0.04, n: int = 9) -> np.ndarray:
    axis = np.linspace(-half_m, half_m, n)
    g = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), axis=-1).reshape(-1, 3)
    return g + kin.WORKSPACE_CENTRE_M


def _axis_lines() -> np.ndarray:
    lines = []
    for k in range(3):
        line = np.tile(kin.WORKSPACE_CENTRE_M, (11, 1))
        line[:, k] += np.linspace(-1, 1, 11) * kin.WORKSPACE_HALF_RANGE_M[k]
        lines.append(line)
    return np.concatenate(lines)


@pytest.mark.parametrize("points", [_grid(), _axis_lines()], ids=["cube+-40mm", "axes+-50mm"])
def test_fk_of_ik_is_identity_over_workspace(points: np.ndarray) -> None:
    theta = kin.inverse_kinematics(points)
    assert np.isfinite(theta).all()
    np.testing.assert_allclose(kin.forward_kinematics(theta), points, atol=1e-9, rtol=0)


def test_fk_through_encoder_ticks_round_trip() -> None:
    points = _grid(n=5)
    ticks = kin.angles_to_ticks(kin.inverse_kinematics(points))
    np.testing.assert_allclose(kin.forward_kinematics(kin.ticks_to_angles(ticks)), points, atol=1e-9, rtol=0)
    # One tick moves the grip well under a millimetre (resolution sanity check).
    moved = kin.forward_kinematics(kin.ticks_to_angles(ticks[0] + [1, 0, 0]))
    assert 1e-6 < np.linalg.norm(moved - points[0]) < 1e-3


def test_fk_outside_workspace_raises() -> None:
    with pytest.raises(ValueError, match="did not converge"):
        kin.forward_kinematics(np.array([3.0, 3.0, 3.0]))
    with pytest.raises(ValueError, match="last axis of 3"):
        kin.forward_kinematics(np.zeros(2))


def test_joint_jacobian_matches_finite_differences_of_ik() -> None:
    h = 1e-7
    for p in _grid(n=4):
        numeric = np.stack(
            [(kin.inverse_kinematics(p + h * e) - kin.inverse_kinematics(p - h * e)) / (2 * h) for e in np.eye(3)], axis=-1
        )
        np.testing.assert_allclose(kin.joint_jacobian(p), numeric, rtol=1e-5, atol=1e-5)


def test_force_mapping_is_jacobian_transpose_by_virtual_work() -> None:
    rng = np.random.default_rng(7)
    h = 1e-6
    for p in _grid(n=3):
        force = rng.uniform(-8, 8, 3)
        torque = kin.force_to_torque(p, force)
        # tau_i = F . dp/dtheta_i, the latter by finite differences of FK.
        theta = kin.inverse_kinematics(p)
        for i in range(3):
            d = np.zeros(3)
            d[i] = h
            dp = (kin.forward_kinematics(theta + d, guess_m=p) - kin.forward_kinematics(theta - d, guess_m=p)) / (2 * h)
            assert torque[i] == pytest.approx(float(force @ dp), rel=1e-5, abs=1e-7)
        np.testing.assert_allclose(kin.torque_to_force(p, torque), force, rtol=1e-9, atol=1e-9)


def test_motor_units_scale_and_saturate_without_bending_the_force() -> None:
    p = kin.WORKSPACE_CENTRE_M + [0.01, -0.02, 0.015]
    small = kin.force_to_motor_units(p, [1.0, 0.5, -0.2])
    np.testing.assert_allclose(small, np.rint(kin.force_to_torque(p, [1.0, 0.5, -0.2]) * kin.MOTOR_UNITS_PER_NM))
    huge = kin.force_to_motor_units(p, [1000.0, 500.0, -200.0])
    assert np.abs(huge).max() == kin.MOTOR_UNITS_MAX
    direction = kin.torque_to_force(p, kin.motor_units_to_torque(huge))
    np.testing.assert_allclose(direction / np.linalg.norm(direction), np.array([1000, 500, -200]) / np.linalg.norm([1000, 500, -200]), atol=1e-4)


def test_vectorised_shapes() -> None:
    pts = _grid(n=3).reshape(3, 9, 3)
    assert kin.inverse_kinematics(pts).shape == (3, 9, 3)
    assert kin.jacobian(pts).shape == (3, 9, 3, 3)
    assert kin.force_to_motor_units(pts, np.ones(3)).shape == (3, 9, 3)

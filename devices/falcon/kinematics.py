"""Novint Falcon kinematics after libnifalcon's "Stamper" model.

Follows ``src/kinematic/FalconKinematicStamper.cpp`` and the geometry constants
of ``include/falcon/core/FalconGeometry.h`` (R. E. Stamper, PhD thesis 97-4),
with two deliberate differences, both checked by the tests against finite
differences:

* the z column of the velocity Jacobian is ``sin(theta2) * sin(theta3) / den``;
  libnifalcon writes ``sin(theta2) * sin(theta2)``, which disagrees with the
  derivative of its own inverse kinematics;
* forward kinematics is a full Newton iteration to 1e-12 rad instead of
  libnifalcon's damped iteration stopping at 0.01 rad, so ``fk(ik(p)) == p``
  to well below a micrometre.

Frames and units: Cartesian positions are in metres in libnifalcon's device
frame (x to the user's right, y up, z away from the user along the grip's
push direction; the workspace centre is about ``WORKSPACE_CENTRE_M``). Joint
angles ``theta1`` are the upper-arm angles in radians, one per leg in the
leg order of ``PHI_RAD``. Encoder readings are ticks (int16 on the wire).
Motor commands are the firmware's signed 16-bit units.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

# --- FalconGeometry.h (metres, degrees where noted) -------------------------
WHEEL_SLOTS_NUMBER = 320.0
SHAFT_DIAMETER_M = 0.01425
SMALL_ARM_DIAMETER_M = 0.110
THETA_OFFSET_DEG = 35.0
A_M = 0.060
B_M = 0.1025
C_M = 0.014
D_M = 0.01125
E_M = D_M
F_M = -0.025
R_M = 0.037233758
S_M = -0.027330909
_OFFSET_ANGLE_RAD = np.pi / 12.0
PHI_RAD = np.array(
    [np.pi / 2 + _OFFSET_ANGLE_RAD, -np.pi / 6 + _OFFSET_ANGLE_RAD, -5 * np.pi / 6 + _OFFSET_ANGLE_RAD]
)

#: Arm angle per encoder tick [rad/tick]: FalconKinematic::getTheta in radians.
RAD_PER_TICK = np.deg2rad((SHAFT_DIAMETER_M * np.pi / (WHEEL_SLOTS_NUMBER * 4)) / (np.pi * SMALL_ARM_DIAMETER_M / 360.0))

#: Motor units per joint torque [1/(N m)]; FalconKinematicStamper::getForces
#: multiplies by 10000 and negates (motor sign convention of the firmware).
MOTOR_UNITS_PER_NM = -10000.0
MOTOR_UNITS_MAX = 32767

#: Centre of the usable workspace [m] and a box inside which the model is valid.
WORKSPACE_CENTRE_M = np.array([0.0, 0.0, 0.12])
WORKSPACE_HALF_RANGE_M = np.array([0.05, 0.05, 0.045])

_FK_TOL_RAD = 1e-12
_FK_MAX_ITER = 60


def _leg_frames(position_m: NDArray[np.float64]) -> NDArray[np.float64]:
    """Leg-frame (u, v, w) coordinates of ``position_m`` (..., 3) -> (..., 3 legs, 3) [m]."""
    c, s = np.cos(PHI_RAD), np.sin(PHI_RAD)
    x, y, z = position_m[..., 0, None], position_m[..., 1, None], position_m[..., 2, None]
    u = c * x + s * y - R_M
    v = -s * x + c * y - S_M
    w = np.broadcast_to(z, u.shape)
    return np.stack([u, v, w], axis=-1)


def inverse_kinematics_full(position_m: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """All three joint angles of every leg for a Cartesian position.

    Parameters
    ----------
    position_m : array_like, shape (..., 3)
        End-effector position [m].

    Returns
    -------
    theta1, theta2, theta3 : ndarray, shape (..., 3)
        Upper-arm, elbow and parallelogram angles of each leg [rad] (NaN
        outside the reachable workspace).
    """
    p = _leg_frames(np.asarray(position_m, dtype=float))
    pu, pv, pw = p[..., 0], p[..., 1], p[..., 2]
    a, b, c, d, e = A_M, B_M, C_M, D_M, E_M
    with np.errstate(invalid="ignore"):
        theta3 = np.arccos((pv + F_M) / b)  # only the + branch fits the Falcon
        s3 = np.sin(theta3)
        common = pw**2 + pu**2 + 2 * c * pu + a**2 + c**2 - d**2 - e**2 - b**2 * s3**2 - 2 * b * e * s3 - 2 * b * d * s3 - 2 * d * e
        l0 = common - 2 * a * pu - 2 * a * c
        l1 = -4 * a * pw
        l2 = common + 2 * a * pu + 2 * a * c
        t = (-l1 - np.sqrt(l1**2 - 4 * l0 * l2)) / (2 * l2)
        theta1 = 2 * np.arctan(t)
        theta2 = np.arccos((-pu + a * np.cos(theta1) - c) / (-d - e - b * s3))
    return theta1, theta2, theta3


def inverse_kinematics(position_m: ArrayLike) -> NDArray[np.float64]:
    """Upper-arm joint angles for a Cartesian position.

    Parameters
    ----------
    position_m : array_like, shape (..., 3)
        End-effector position [m].

    Returns
    -------
    ndarray, shape (..., 3)
        ``theta1`` of each leg [rad]; NaN where the position is unreachable.
    """
    return inverse_kinematics_full(position_m)[0]


def joint_jacobian(position_m: ArrayLike) -> NDArray[np.float64]:
    """Joint-velocity Jacobian ``d theta1 / d p``.

    Parameters
    ----------
    position_m : array_like, shape (..., 3)
        End-effector position [m].

    Returns
    -------
    ndarray, shape (..., 3, 3)
        Row ``i`` is the gradient of leg ``i``'s ``theta1`` [rad/m].
    """
    t1, t2, t3 = inverse_kinematics_full(position_m)
    s3 = np.sin(t3)
    # den as in FalconKinematicStamper::jacobian; implicit differentiation of
    # the leg closure equations gives the same x/y rows and sin(t2)*sin(t3)
    # for the z row.
    den = -A_M * s3 * (np.sin(t1) * np.cos(t2) - np.sin(t2) * np.cos(t1))
    cphi, sphi = np.cos(PHI_RAD), np.sin(PHI_RAD)
    jx = (cphi * np.cos(t2) * s3 - sphi * np.cos(t3)) / den
    jy = (sphi * np.cos(t2) * s3 + cphi * np.cos(t3)) / den
    jz = np.sin(t2) * s3 / den
    return np.stack([jx, jy, jz], axis=-1)


def jacobian(position_m: ArrayLike) -> NDArray[np.float64]:
    """Cartesian Jacobian ``d p / d theta1`` (the inverse of ``joint_jacobian``).

    Parameters
    ----------
    position_m : array_like, shape (..., 3)
        End-effector position [m].

    Returns
    -------
    ndarray, shape (..., 3, 3)
        ``J[..., k, i]`` = change of coordinate ``k`` [m] per radian of leg ``i``.
    """
    return np.linalg.inv(joint_jacobian(position_m))


def forward_kinematics(theta1_rad: ArrayLike, *, guess_m: ArrayLike | None = None) -> NDArray[np.float64]:
    """Cartesian position for upper-arm angles, by Newton iteration on the IK.

    Parameters
    ----------
    theta1_rad : array_like, shape (..., 3)
        Upper-arm angle of each leg [rad].
    guess_m : array_like, shape (..., 3) or (3,), optional
        Starting position [m]; the workspace centre by default. Passing the
        previous sample makes the 1 kHz loop converge in one or two steps.

    Returns
    -------
    ndarray, shape (..., 3)
        Position [m].

    Raises
    ------
    ValueError
        If the iteration does not converge (angles outside the workspace).
    """
    theta = np.asarray(theta1_rad, dtype=float)
    if theta.shape[-1:] != (3,):
        raise ValueError(f"theta1_rad must have a last axis of 3 legs, got shape {theta.shape}")
    start = WORKSPACE_CENTRE_M if guess_m is None else np.asarray(guess_m, dtype=float)
    pos = np.array(np.broadcast_to(start, theta.shape), dtype=float)
    err = theta - inverse_kinematics(pos)
    err_norm = np.linalg.norm(err, axis=-1)
    # Per-point step size, halved on overshoot as libnifalcon's
    # gradientAdjustment does, so far starts never leave the workspace.
    alpha = np.ones(theta.shape[:-1])
    for _ in range(_FK_MAX_ITER):
        if np.all(err_norm < _FK_TOL_RAD):
            return pos
        step = np.einsum("...ki,...i->...k", jacobian(pos), err)
        trial = pos + alpha[..., None] * step
        trial_err = theta - inverse_kinematics(trial)
        trial_norm = np.linalg.norm(trial_err, axis=-1)
        better = np.isfinite(trial_norm) & (trial_norm < err_norm)
        pos = np.where(better[..., None], trial, pos)
        err = np.where(better[..., None], trial_err, err)
        err_norm = np.where(better, trial_norm, err_norm)
        alpha = np.where(better, 1.0, alpha / 2.0)
    raise ValueError(
        f"forward kinematics did not converge for theta1 = {np.array2string(theta, precision=4)} rad "
        "(angles outside the Falcon workspace?)"
    )


def ticks_to_angles(ticks: ArrayLike) -> NDArray[np.float64]:
    """Encoder ticks -> upper-arm angles (FalconKinematic::getTheta).

    Parameters
    ----------
    ticks : array_like, shape (..., 3)
        Encoder readings [ticks].

    Returns
    -------
    ndarray
        Angles [rad].
    """
    return np.asarray(ticks, dtype=float) * RAD_PER_TICK + np.deg2rad(THETA_OFFSET_DEG)


def angles_to_ticks(theta1_rad: ArrayLike) -> NDArray[np.float64]:
    """Upper-arm angles -> encoder ticks (inverse of ``ticks_to_angles``, not rounded).

    Parameters
    ----------
    theta1_rad : array_like
        Angles [rad].

    Returns
    -------
    ndarray
        Encoder position [ticks], fractional.
    """
    return (np.asarray(theta1_rad, dtype=float) - np.deg2rad(THETA_OFFSET_DEG)) / RAD_PER_TICK


def force_to_torque(position_m: ArrayLike, force_n: ArrayLike) -> NDArray[np.float64]:
    """Joint torques producing a Cartesian force: ``tau = J^T F``.

    Parameters
    ----------
    position_m : array_like, shape (..., 3)
        End-effector position [m].
    force_n : array_like, shape (..., 3)
        Force on the grip [N].

    Returns
    -------
    ndarray, shape (..., 3)
        Upper-arm torques [N m].
    """
    return np.einsum("...ki,...k->...i", jacobian(position_m), np.asarray(force_n, dtype=float))


def torque_to_force(position_m: ArrayLike, torque_nm: ArrayLike) -> NDArray[np.float64]:
    """Cartesian force from joint torques: ``F = J^-T tau`` (used by the fake).

    Parameters
    ----------
    position_m : array_like, shape (..., 3)
        End-effector position [m].
    torque_nm : array_like, shape (..., 3)
        Upper-arm torques [N m].

    Returns
    -------
    ndarray, shape (..., 3)
        Force on the grip [N].
    """
    return np.einsum("...ik,...i->...k", joint_jacobian(position_m), np.asarray(torque_nm, dtype=float))


def torque_to_motor_units(torque_nm: ArrayLike) -> NDArray[np.int64]:
    """Joint torques -> firmware motor units, saturating without bending the force.

    Like FalconKinematicStamper::getForces, all three torques are scaled down
    together when one would saturate, so the force keeps its direction.

    Parameters
    ----------
    torque_nm : array_like, shape (..., 3)
        Upper-arm torques [N m].

    Returns
    -------
    ndarray of int, shape (..., 3)
        Motor commands in [-32767, 32767] [firmware units].
    """
    units = np.asarray(torque_nm, dtype=float) * MOTOR_UNITS_PER_NM
    peak = np.max(np.abs(units), axis=-1, keepdims=True)
    scale = np.where(peak > MOTOR_UNITS_MAX, MOTOR_UNITS_MAX / np.maximum(peak, 1e-300), 1.0)
    return np.rint(units * scale).astype(np.int64)


def motor_units_to_torque(units: ArrayLike) -> NDArray[np.float64]:
    """Firmware motor units -> joint torques [N m] (inverse of the linear map)."""
    return np.asarray(units, dtype=float) / MOTOR_UNITS_PER_NM


def force_to_motor_units(position_m: ArrayLike, force_n: ArrayLike) -> NDArray[np.int64]:
    """Cartesian force [N] at ``position_m`` [m] -> firmware motor units (J^T, scaled)."""
    return torque_to_motor_units(force_to_torque(position_m, force_n))

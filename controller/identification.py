"""Operator-arm identification: recursive normalised least squares with forgetting.

The five-parameter arm (Table 3) holds the handle through a grip (k1, b1)
and is tied to the body by (k2, b2); its mass is m. With the handle moved by
x, the operator-tool force the load cell reads is F = -Z(s) x with

    Z(s) = (b1 s + k1)(m s^2 + b2 s + k2) / (m s^2 + (b1 + b2) s + k1 + k2),

the impedance whose motion ratio x_h/x is eq (33). With y = -F and
K = k1 + k2, multiplying out gives a regression linear in six ratios:

    y = theta . psi,
    theta = [m, b1 + b2, m b1, b1 b2 + m k1, b1 k2 + b2 k1, k1 k2] / K,
    psi   = [-y'', -y', x''', x'', x', x],

where every derivative is taken through the same state-variable filter
1/(s + w_f)^4, so no raw derivative of a noisy signal is ever formed.
``ArmRls`` estimates theta online; ``arm_from_theta`` maps theta back to
(m, k1, k2, b1, b2) by bounded least squares (bounds keep it physical).

``simulate_calibration`` is the calibration step in the simulator: the
device (eq 3, middle region) applies a small multisine (<= 2 N) while the
arm holds the handle; the hand's reaction is felt by the device.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.optimize
import scipy.signal
from numpy.typing import NDArray

from controller import paper
from controller.plant import ArmParams, DeviceParams

N_THETA = 6
#: Physical bounds on (m, k1, k2, b1, b2) [kg, N/m, N/m, N s/m, N s/m].
ARM_LOWER = np.array([0.05, 1.0, 1.0, 0.1, 0.1])
ARM_UPPER = np.array([10.0, 2000.0, 2000.0, 300.0, 300.0])
#: Largest excitation force of the calibration step [N] (issue: at most 2 N).
MAX_EXCITATION_N = 2.0


class ExcitationError(ValueError):
    """The calibration data cannot identify the arm; the message says why."""


@dataclass(frozen=True)
class ArmEstimate:
    """An identified arm with its quality indicators."""

    arm: ArmParams
    theta: NDArray[np.float64]
    converged: bool
    relative_change: float
    fit_percent: float
    samples: int


class StateVariableFilter:
    """w^4 s^i / (s + w)^4, i = 0..3 (unit DC gain), for one sampled signal, by first-order hold.

    The signal is taken as piecewise linear between samples (FOH), not held
    (ZOH): a held signal delays the derivatives by half a sample, which is
    enough to bias the ill-conditioned arm regression.
    """

    def __init__(self, ts: float, *, bandwidth_rad_s: float) -> None:
        w = bandwidth_rad_s
        den = np.poly([-w] * 4)  # s^4 + a3 s^3 + ... + a0
        block = np.zeros((6, 6))
        block[:3, 1:4] = np.eye(3) * ts
        block[3, :4] = -den[::-1][:4] * ts
        block[3, 4] = ts * w**4  # the input enters the last state; unit DC gain keeps psi of order x
        block[4, 5] = 1.0  # u(tau) = u0 + (u1 - u0) tau / ts
        e = scipy.linalg.expm(block)
        self._ad, self._g1, self._g2 = e[:4, :4], e[:4, 4], e[:4, 5]
        self.state = np.zeros(4)  # the filtered signal and its first three derivatives
        self._last: float | None = None

    def step(self, value: float) -> NDArray[np.float64]:
        """Filter one sample; returns [q_f, q_f', q_f'', q_f''']."""
        u0 = value if self._last is None else self._last
        self.state = self._ad @ self.state + self._g1 * u0 + self._g2 * (value - u0)
        self._last = value
        return self.state


class ArmRls:
    """Recursive normalised least squares with forgetting, for theta.

    Parameters
    ----------
    ts : float
        Sample time [s].
    forgetting : float
        Forgetting factor lambda (0.95-1).
    bandwidth_rad_s : float
        State-variable filter corner w_f [rad/s].
    excitation_threshold : float
        Forgetting (and the update of P) happens only when the normalised
        regressor carries more information than this: wind-up protection.
    """

    def __init__(self, ts: float, *, forgetting: float = 0.9995, bandwidth_rad_s: float = 40.0,
                 p0: float = 1e4, trace_max: float = 1e6, excitation_threshold: float = 1e-8,
                 prior: ArmParams | None = None) -> None:
        if not 0.9 <= forgetting <= 1.0:
            raise ValueError(f"forgetting must be within 0.9-1, got {forgetting}")
        self.ts = ts
        self.lam = forgetting
        self.p0 = p0
        self.trace_max = trace_max
        self.excitation_threshold = excitation_threshold
        self._fx = StateVariableFilter(ts, bandwidth_rad_s=bandwidth_rad_s)
        self._fy = StateVariableFilter(ts, bandwidth_rad_s=bandwidth_rad_s)
        self.theta = theta_of_arm(prior if prior is not None else ArmParams())
        self.reset_covariance()
        self.samples = 0
        self._sq_err = 0.0
        self._sq_y = 0.0

    def reset_covariance(self) -> None:
        """P = p0 I: the estimate adapts fast again (e.g. for a new operator)."""
        self.P = np.eye(N_THETA) * self.p0

    def update(self, position_m: float, force_n: float) -> float:
        """One sample: handle position [m] and operator-tool force [N]; returns the a-priori error."""
        xf = self._fx.step(position_m * 1e3)  # mm keeps the regressors of order one
        yf = self._fy.step(-force_n)
        psi = np.array([-yf[2], -yf[1], xf[3], xf[2], xf[1], xf[0]])
        y = yf[0]
        norm = 1.0 + float(psi @ psi)
        psi_n, y_n = psi / math.sqrt(norm), y / math.sqrt(norm)
        err = y_n - float(self.theta @ psi_n)
        ppsi = self.P @ psi_n
        info = float(psi_n @ ppsi)
        if info > self.excitation_threshold:
            gain = ppsi / (self.lam + info)
            self.theta = self.theta + gain * err
            self.P = (self.P - np.outer(gain, ppsi)) / self.lam
            self.P = 0.5 * (self.P + self.P.T)
            tr = float(np.trace(self.P))
            if tr > self.trace_max:  # bounded trace: forgetting cannot blow P up
                self.P *= self.trace_max / tr
        self.samples += 1
        self._sq_err += err * err
        self._sq_y += y_n * y_n
        return err

    @property
    def fit_percent(self) -> float:
        """100 (1 - |e| / |y|) over the run, on the normalised signals."""
        return 100.0 * (1.0 - math.sqrt(self._sq_err / self._sq_y)) if self._sq_y > 0 else 0.0


def theta_of_arm(arm: ArmParams) -> NDArray[np.float64]:
    """The regression parameters theta of an arm (x in mm, so the x terms carry 1e-3)."""
    m, k1, k2 = arm.mass_kg, arm.k1_n_per_m, arm.k2_n_per_m
    b1, b2 = arm.b1_n_s_per_m, arm.b2_n_s_per_m
    kk = k1 + k2
    return np.array([m, b1 + b2, 1e-3 * m * b1, 1e-3 * (b1 * b2 + m * k1), 1e-3 * (b1 * k2 + b2 * k1), 1e-3 * k1 * k2]) / kk


def arm_from_theta(theta: NDArray[np.float64], *, initial: ArmParams | None = None) -> ArmParams:
    """The physical arm whose theta is closest to ``theta`` (bounded, relative residuals)."""
    x0 = np.log(np.array(list((initial or ArmParams()).model_dump().values())))
    x0 = np.clip(x0, np.log(ARM_LOWER) + 1e-9, np.log(ARM_UPPER) - 1e-9)
    scale = np.maximum(np.abs(theta), 1e-12)

    def resid(logp: NDArray[np.float64]) -> NDArray[np.float64]:
        p = np.exp(logp)
        arm = ArmParams(mass_kg=p[0], k1_n_per_m=p[1], k2_n_per_m=p[2], b1_n_s_per_m=p[3], b2_n_s_per_m=p[4])
        return (theta_of_arm(arm) - theta) / scale

    sol = scipy.optimize.least_squares(resid, x0, bounds=(np.log(ARM_LOWER), np.log(ARM_UPPER)), xtol=1e-12, ftol=1e-12)
    p = np.exp(sol.x)
    return ArmParams(mass_kg=p[0], k1_n_per_m=p[1], k2_n_per_m=p[2], b1_n_s_per_m=p[3], b2_n_s_per_m=p[4])


MULTISINE_FREQS_HZ: tuple[float, ...] = (0.3, 0.5, 0.7, 1.1, 1.7, 2.3, 2.9, 4.3, 6.1, 8.3)
_PHASES = np.arange(len(MULTISINE_FREQS_HZ)) ** 2 * math.pi / len(MULTISINE_FREQS_HZ)  # Schroeder: low crest factor
_GRID = np.linspace(0.0, 10.0, 20001)  # one period of the 0.1 Hz common base frequency
_PEAK = float(np.max(np.abs(np.sum(np.sin(2 * np.pi * np.outer(_GRID, MULTISINE_FREQS_HZ) + _PHASES), axis=1))))


def multisine(t: float, *, amplitude_n: float = 1.5) -> float:
    """Excitation force [N]: a Schroeder multisine whose peak is exactly ``amplitude_n``."""
    s = float(np.sum(np.sin(2 * np.pi * np.asarray(MULTISINE_FREQS_HZ) * t + _PHASES)))
    return amplitude_n * s / _PEAK


@dataclass(frozen=True)
class CalibrationData:
    """Samples of a calibration run."""

    ts: float
    position_m: NDArray[np.float64]
    force_n: NDArray[np.float64]
    command_n: NDArray[np.float64]


def simulate_calibration(
    arm: ArmParams,
    *,
    duration_s: float = 20.0,
    ts: float = 0.001,
    excitation: Callable[[float], float] = multisine,
    force_noise_n: float = 0.005,
    position_noise_m: float = 1e-6,
    seed: int = 0,
    device: DeviceParams | None = None,
) -> CalibrationData:
    """The arm holds the handle while the device applies ``excitation`` (middle region of eq 3).

    Coupled, exact ZOH: device v' = -a v + b (u + F), hand m v_h' = -F - k2 x_h - b2 v_h,
    F = k1 (x_h - x) + b1 (v_h - v) is what the load cell reads.
    """
    dev = device if device is not None else DeviceParams()
    a, b = dev.damping_per_s[1], dev.gain_per_kg[1]
    m, k1, k2 = arm.mass_kg, arm.k1_n_per_m, arm.k2_n_per_m
    b1, b2 = arm.b1_n_s_per_m, arm.b2_n_s_per_m
    # states [x, v, x_h, v_h]; F = k1 (x_h - x) + b1 (v_h - v)
    fr = np.array([-k1, -b1, k1, b1])
    A = np.zeros((4, 4))
    A[0, 1] = 1.0
    A[1] = b * fr
    A[1, 1] -= a
    A[2, 3] = 1.0
    A[3] = (-fr - np.array([0, 0, k2, b2])) / m
    B = np.array([0.0, b, 0.0, 0.0])
    block = np.zeros((5, 5))
    block[:4, :4] = A
    block[:4, 4] = B
    e = scipy.linalg.expm(block * ts)
    ad, bd = e[:4, :4], e[:4, 4]
    rng = np.random.default_rng(seed)
    n = int(round(duration_s / ts))
    x = np.zeros(4)
    pos, force, cmd = np.zeros(n), np.zeros(n), np.zeros(n)
    for k in range(n):
        u = excitation(k * ts)
        pos[k] = x[0] + position_noise_m * rng.standard_normal()
        force[k] = float(fr @ x) + force_noise_n * rng.standard_normal()
        cmd[k] = u
        x = ad @ x + bd * u
    return CalibrationData(ts, pos, force, cmd)


def check_excitation(data: CalibrationData, *, force_limit_n: float = MAX_EXCITATION_N,
                     sensor_limit_n: float = paper.LOAD_CELL_CAPACITY_KGF * 9.80665) -> None:
    """Raise ``ExcitationError`` for data that cannot identify an arm."""
    if data.position_m.size < 100:
        raise ExcitationError(f"too few samples ({data.position_m.size}); record at least a few seconds")
    if not (np.all(np.isfinite(data.position_m)) and np.all(np.isfinite(data.force_n))):
        raise ExcitationError("the data contain NaN or infinite samples")
    if np.std(data.position_m) < 2e-5:
        raise ExcitationError(
            f"no motion: the handle moved {np.std(data.position_m) * 1e3:.3f} mm (std); hold the tool loosely and repeat"
        )
    sat_cmd = np.mean(np.abs(data.command_n) >= force_limit_n - 1e-9)
    sat_sensor = np.mean(np.abs(data.force_n) >= 0.98 * sensor_limit_n)
    if sat_cmd > 0.05 or sat_sensor > 0.01:
        raise ExcitationError(
            f"saturation: the command was at its {force_limit_n:g} N limit {sat_cmd:.0%} of the time and the "
            f"sensor at capacity {sat_sensor:.0%}; lower the excitation"
        )


def _position_response_mm(arm_values: NDArray[np.float64], force_n: NDArray[np.float64], ts: float) -> NDArray[np.float64]:
    """x = -F / Z(s) [mm] for a force record, by FOH discretisation (Z^-1 is strictly proper and stable)."""
    m, k1, k2, b1, b2 = arm_values
    num = np.polymul([b1, k1], [m, b2, k2])
    den = [m, b1 + b2, k1 + k2]
    a, b, c, d = scipy.signal.tf2ss(-1e3 * np.asarray(den), num)
    ss = scipy.signal.StateSpace(*scipy.signal.cont2discrete((a, b, c, d), ts, method="foh")[:4], dt=ts)
    tf = ss.to_tf()
    return scipy.signal.lfilter(np.ravel(tf.num), np.ravel(tf.den), force_n)


def refine_output_error(data: CalibrationData, initial: ArmParams) -> tuple[ArmParams, float]:
    """Bounded output-error least squares on the position, started from ``initial``.

    The equation-error regression of ``ArmRls`` is ill-conditioned in the
    direction where the zero -k1/b1 and the slow pole of eq (33) move
    together (they nearly cancel for Table 3); fitting the simulated
    position x = -F/Z(s) to the measured one is not, because its residual
    is white for sensor noise on x. Returns the arm and the fit [%].
    """
    x_mm = data.position_m * 1e3
    x_mm = x_mm - x_mm[0]
    names = ("mass_kg", "k1_n_per_m", "k2_n_per_m", "b1_n_s_per_m", "b2_n_s_per_m")
    p0 = np.clip(np.log([getattr(initial, n) for n in names]), np.log(ARM_LOWER) + 1e-9, np.log(ARM_UPPER) - 1e-9)

    def resid(lp: NDArray[np.float64]) -> NDArray[np.float64]:
        return _position_response_mm(np.exp(lp), data.force_n, data.ts) - x_mm

    sol = scipy.optimize.least_squares(resid, p0, bounds=(np.log(ARM_LOWER), np.log(ARM_UPPER)), max_nfev=400)
    p = np.exp(sol.x)
    fit = 100.0 * (1.0 - np.linalg.norm(sol.fun) / max(np.linalg.norm(x_mm - x_mm.mean()), 1e-12))
    return ArmParams(**dict(zip(names, p))), float(fit)


def identify_arm(data: CalibrationData, *, prior: ArmParams | None = None, window_s: float = 2.0,
                 tol: float = 0.02, **rls_kw: float) -> ArmEstimate:
    """Identify an arm: RLS online over ``data``, then output-error refinement.

    ``converged`` is true when the RLS estimate of theta settled (largest
    relative change of theta below ``tol`` over the last ``window_s``) and
    the refined model explains the motion (fit >= 90 %).
    """
    check_excitation(data)
    rls = ArmRls(data.ts, prior=prior, **rls_kw)
    n = data.position_m.size
    mark = max(0, n - int(window_s / data.ts))
    theta_mark = rls.theta.copy()
    for k in range(n):
        rls.update(float(data.position_m[k]), float(data.force_n[k]))
        if k == mark:
            theta_mark = rls.theta.copy()
    change = float(np.max(np.abs(rls.theta - theta_mark) / np.maximum(np.abs(rls.theta), 1e-12)))
    # Refine from the RLS estimate and from the prior; keep the better fit (the
    # output-error cost is not convex, and an RLS estimate off along the
    # ill-conditioned direction can start it in the wrong valley).
    arm, fit = max(
        (refine_output_error(data, s) for s in (arm_from_theta(rls.theta, initial=prior), prior or ArmParams())),
        key=lambda r: r[1],
    )
    return ArmEstimate(arm, rls.theta.copy(), change < tol and fit >= 90.0, change, fit, rls.samples)

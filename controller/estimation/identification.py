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

The RLS equation error is ill-conditioned for arms like Table 3's, whose
grip zero -k1/b1 nearly cancels the slow pole of eq (33): one parameter
direction (mostly m against k1) is then hardly seen in F/x. ``identify_arm``
therefore runs the RLS online (the paper's estimator, and a start point)
and fits the arm offline as well: the periodic multisine gives the measured
frequency response x/F at its ten lines, a multi-start fit of that response
finds every valley of the cost, and an output-error fit of the time record
refines the chosen one. When two distinct arms explain the data equally
well the one nearer the prior (Table 3) is kept and the estimate is
reported as ambiguous, never silently as converged.

``HeldHandlePlant`` is the calibration physics of the simulator: the device
(eq 3, by region) applies a small multisine (<= 2 N) while the arm holds
the handle through its grip, so the load cell reads the hand's reaction.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.optimize
import scipy.signal
import scipy.stats
from numpy.typing import NDArray

from sinusim.controller import paper
from sinusim.controller.models.plant import ArmParams, DeviceParams

N_THETA = 6
#: Physical bounds on (m, k1, k2, b1, b2) [kg, N/m, N/m, N s/m, N s/m].
ARM_LOWER = np.array([0.05, 1.0, 1.0, 0.1, 0.1])
ARM_UPPER = np.array([10.0, 2000.0, 2000.0, 300.0, 300.0])
#: Largest excitation force of the calibration step [N] (issue: at most 2 N).
MAX_EXCITATION_N = 2.0
#: Largest relative std of a converged estimate: 2.5 sigma stays within 5 % of the truth.
CONVERGED_STD = 0.02


class ExcitationError(ValueError):
    """The calibration data cannot identify the arm; the message says why."""


@dataclass(frozen=True)
class ArmEstimate:
    """An identified arm with its quality indicators.

    Attributes
    ----------
    arm : ArmParams
        The estimate.
    theta : ndarray
        The online RLS estimate of the six regression ratios.
    converged : bool
        ``fit_percent >= 90``, ``ambiguity <= 0.05`` and every relative
        standard deviation <= ``CONVERGED_STD`` (2.5 sigma within 5 %).
    rls_relative_change : float
        Largest relative change of the RLS theta over the last window.
    fit_percent : float
        Output-error fit of the handle position [%].
    relative_std : tuple of float
        Standard deviation of (m, k1, k2, b1, b2) relative to the estimate,
        from the Jacobian of the frequency-response fit and its residual variance.
    ambiguity : float
        Largest relative parameter difference to another arm that fits the
        frequency response about as well (0 when none does).
    alternative : ArmParams or None
        That other arm.
    samples : int
    """

    arm: ArmParams
    theta: NDArray[np.float64]
    converged: bool
    rls_relative_change: float
    fit_percent: float
    relative_std: tuple[float, float, float, float, float]
    ambiguity: float
    alternative: ArmParams | None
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
    scale = np.maximum(np.abs(theta), 1e-12)

    def resid(logp: NDArray[np.float64]) -> NDArray[np.float64]:
        return (theta_of_arm(ArmParams.from_values(np.exp(logp))) - theta) / scale

    sol = scipy.optimize.least_squares(resid, _log_start(initial or ArmParams()), bounds=_LOG_BOUNDS,
                                       xtol=1e-12, ftol=1e-12)
    return ArmParams.from_values(np.exp(sol.x))


_LOG_BOUNDS = (np.log(ARM_LOWER), np.log(ARM_UPPER))


def _inside(log_values: NDArray[np.float64]) -> NDArray[np.float64]:
    """Log parameters moved strictly inside the bounds (a start point of a bounded fit)."""
    return np.clip(log_values, _LOG_BOUNDS[0] + 1e-9, _LOG_BOUNDS[1] - 1e-9)


def _log_start(arm: ArmParams) -> NDArray[np.float64]:
    """log(m, k1, k2, b1, b2) of ``arm``, strictly inside the bounds."""
    return _inside(np.log(arm.values()))


#: The multisine's lines [Hz]: whole multiples of 0.1 Hz, so one period is 10 s.
MULTISINE_FREQS_HZ: tuple[float, ...] = (0.3, 0.5, 0.7, 1.1, 1.7, 2.3, 2.9, 4.3, 6.1, 8.3)
MULTISINE_PERIOD_S = 10.0
_PHASES = np.arange(len(MULTISINE_FREQS_HZ)) ** 2 * math.pi / len(MULTISINE_FREQS_HZ)  # Schroeder: low crest factor
_GRID = np.linspace(0.0, MULTISINE_PERIOD_S, 20001)
_PEAK = float(np.max(np.abs(np.sum(np.sin(2 * np.pi * np.outer(_GRID, MULTISINE_FREQS_HZ) + _PHASES), axis=1))))
_N_LINES, _N_ARM = len(MULTISINE_FREQS_HZ), 5
#: Minima of the frequency-response cost within this factor of the best are equally good fits: the
#: 95 % quantile of the cost increase a 5-parameter fit of 2 x 10 residuals sees from noise alone.
AMBIGUITY_COST_RATIO = 1.0 + float(scipy.stats.chi2.ppf(0.95, _N_ARM)) / (2 * _N_LINES - _N_ARM)


def multisine(t: float, *, amplitude_n: float = 1.5) -> float:
    """Excitation force [N]: a Schroeder multisine whose peak is exactly ``amplitude_n``."""
    s = float(np.sum(np.sin(2 * np.pi * np.asarray(MULTISINE_FREQS_HZ) * t + _PHASES)))
    return amplitude_n * s / _PEAK


@dataclass(frozen=True)
class CalibrationData:
    """Samples of a calibration run at a uniform sample time ``ts`` [s], the multisine starting at sample 0."""

    ts: float
    position_m: NDArray[np.float64]
    force_n: NDArray[np.float64]
    command_n: NDArray[np.float64]


class HeldHandlePlant:
    """The device (eq 3, by region) with the arm holding its handle through the grip (k1, b1).

    States [x, v, x_h, v_h] relative to the rest position: device
    v' = -a_i v + b_i (u + F), hand m v_h' = -F - k2 x_h - b2 v_h, and
    F = k1 (x_h - x) + b1 (v_h - v), the hand's force on the handle (what the
    load cell reads). Exact ZOH per region at ``substep_s``; the same
    interface as ``sinusim.controller.simulation.closed_loop.TruePlant``.
    """

    def __init__(self, arm: ArmParams, *, substep_s: float, device: DeviceParams | None = None) -> None:
        dev = device if device is not None else DeviceParams()
        m, k1, k2, b1, b2 = arm.values()
        self._fr = np.array([-k1, -b1, k1, b1])
        self._bounds = dev.region_bounds_m
        self._ad: list[NDArray[np.float64]] = []
        self._bd: list[NDArray[np.float64]] = []
        for a, b in zip(dev.damping_per_s, dev.gain_per_kg):
            block = np.zeros((5, 5))
            block[0, 1] = block[2, 3] = 1.0
            block[1, :4] = b * self._fr
            block[1, 1] -= a
            block[3, :4] = (-self._fr - np.array([0.0, 0.0, k2, b2])) / m
            block[1, 4] = b
            e = scipy.linalg.expm(block * substep_s)
            self._ad.append(e[:4, :4])
            self._bd.append(e[:4, 4])
        self.rest_position_m = 0.0
        self.x = np.zeros(4)

    def reset(self, position_m: float) -> None:
        """Handle and hand at rest at ``position_m`` [m]."""
        self.rest_position_m = float(position_m)
        self.x = np.zeros(4)

    @property
    def position_m(self) -> float:
        return self.rest_position_m + float(self.x[0])

    @property
    def velocity_m_s(self) -> float:
        return float(self.x[1])

    @property
    def force_n(self) -> float:
        """The hand's force on the handle [N]."""
        return float(self._fr @ self.x)

    def substep(self, motor_n: float) -> None:
        """Advance one substep under the motor force [N]."""
        p = self.position_m
        j = 0 if p < self._bounds[0] else (2 if p > self._bounds[1] else 1)
        self.x = self._ad[j] @ self.x + self._bd[j] * motor_n


def simulate_calibration(
    arm: ArmParams,
    *,
    duration_s: float = 20.0,
    ts: float = 0.001,
    amplitude_n: float = 1.5,
    force_noise_n: float = 0.005,
    position_noise_m: float = 1e-6,
    seed: int = 0,
    device: DeviceParams | None = None,
) -> CalibrationData:
    """The arm holds the handle while the device applies the multisine (``HeldHandlePlant``)."""
    plant = HeldHandlePlant(arm, substep_s=ts, device=device)
    rng = np.random.default_rng(seed)
    n = int(round(duration_s / ts))
    pos, force, cmd = np.zeros(n), np.zeros(n), np.zeros(n)
    for k in range(n):
        u = multisine(k * ts, amplitude_n=amplitude_n)
        pos[k] = plant.position_m + position_noise_m * rng.standard_normal()
        force[k] = plant.force_n + force_noise_n * rng.standard_normal()
        cmd[k] = u
        plant.substep(u)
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
    if np.std(data.force_n) < 1e-3:
        raise ExcitationError(
            f"no force: the sensor read {np.std(data.force_n) * 1e3:.2f} mN (std); is the trainee holding the tool?"
        )
    sat_cmd = np.mean(np.abs(data.command_n) >= force_limit_n - 1e-9)
    sat_sensor = np.mean(np.abs(data.force_n) >= 0.98 * sensor_limit_n)
    if sat_cmd > 0.05 or sat_sensor > 0.01:
        raise ExcitationError(
            f"saturation: the command was at its {force_limit_n:g} N limit {sat_cmd:.0%} of the time and the "
            f"sensor at capacity {sat_sensor:.0%}; lower the excitation"
        )


def frequency_response(data: CalibrationData) -> tuple[NDArray[np.float64], NDArray[np.complex128]]:
    """The measured x/F [mm/N] at the multisine lines, over the whole periods after the first.

    The first period holds the ramp-in and the transient; the DFT of whole
    periods of a periodic steady state has no leakage. Returns (w [rad/s], H).
    """
    n_per = int(round(MULTISINE_PERIOD_S / data.ts))
    if abs(n_per * data.ts - MULTISINE_PERIOD_S) > 1e-6:
        raise ExcitationError(f"the sample time {data.ts:g} s does not divide the {MULTISINE_PERIOD_S:g} s period")
    periods = data.position_m.size // n_per - 1
    if periods < 1:
        raise ExcitationError(f"record at least {2 * MULTISINE_PERIOD_S:g} s (two multisine periods); "
                              f"got {data.position_m.size * data.ts:.1f} s")
    seg = slice(data.position_m.size - periods * n_per, data.position_m.size)
    x_spec = np.fft.rfft(data.position_m[seg] * 1e3)
    f_spec = np.fft.rfft(data.force_n[seg])
    lines = np.round(np.asarray(MULTISINE_FREQS_HZ) * MULTISINE_PERIOD_S).astype(int) * periods
    level = np.abs(f_spec[lines]) / (periods * n_per / 2)
    if np.min(level) < 1e-3:
        weak = MULTISINE_FREQS_HZ[int(np.argmin(level))]
        raise ExcitationError(f"the force has no content at {weak:g} Hz ({np.min(level) * 1e3:.2f} mN): "
                              "was the multisine applied?")
    return 2 * np.pi * np.asarray(MULTISINE_FREQS_HZ), x_spec[lines] / f_spec[lines]


def arm_response(arm_values: NDArray[np.float64], w: NDArray[np.float64]) -> NDArray[np.complex128]:
    """x/F = -1/Z(jw) [mm/N] of an arm holding the handle."""
    m, k1, k2, b1, b2 = arm_values
    s = 1j * np.asarray(w)
    z = (b1 * s + k1) * (m * s**2 + b2 * s + k2) / (m * s**2 + (b1 + b2) * s + k1 + k2)
    return -1e3 / z


@dataclass(frozen=True)
class FrequencyFit:
    """One local minimum of the frequency-response fit."""

    arm: ArmParams
    cost: float
    relative_std: NDArray[np.float64]  # of (m, k1, k2, b1, b2), from the Jacobian and the residual variance


def fit_frequency_response(w: NDArray[np.float64], h: NDArray[np.complex128], *, starts: list[ArmParams],
                           random_starts: int = 40, seed: int = 0) -> list[FrequencyFit]:
    """Every distinct local minimum of sum |log(H_arm / H)|^2 / 2, best first.

    Multi-start (``starts`` and ``random_starts`` log-uniform within x/3.3 of
    the first start): ten complex points make each fit take milliseconds.
    The log residuals are about independent across lines, so the Jacobian
    gives honest relative standard deviations.
    """
    def resid(lp: NDArray[np.float64]) -> NDArray[np.float64]:
        e = np.log(arm_response(np.exp(lp), w) / h)
        return np.concatenate([e.real, e.imag])

    rng = np.random.default_rng(seed)
    base = _log_start(starts[0])
    points = [_log_start(a) for a in starts] + [base + rng.uniform(-1.2, 1.2, 5) for _ in range(random_starts)]
    sols = sorted((scipy.optimize.least_squares(resid, _inside(p), bounds=_LOG_BOUNDS) for p in points),
                  key=lambda s: s.cost)
    minima: list[FrequencyFit] = []
    kept: list[NDArray[np.float64]] = []
    for sol in sols:
        if any(np.max(np.abs(sol.x - x)) <= 0.05 for x in kept):
            continue
        kept.append(sol.x)
        sigma2 = 2.0 * sol.cost / (sol.fun.size - _N_ARM)
        try:
            rel_std = np.sqrt(np.diag(np.linalg.inv(sol.jac.T @ sol.jac)) * sigma2)
        except np.linalg.LinAlgError:
            rel_std = np.full(_N_ARM, np.inf)
        minima.append(FrequencyFit(ArmParams.from_values(np.exp(sol.x)), float(sol.cost), rel_std))
    return minima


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

    Fits the simulated position x = -F/Z(s) to the measured one over the
    whole record. Returns the arm and the fit [%].
    """
    x_mm = data.position_m * 1e3
    x_mm = x_mm - x_mm[0]

    def resid(lp: NDArray[np.float64]) -> NDArray[np.float64]:
        return _position_response_mm(np.exp(lp), data.force_n, data.ts) - x_mm

    sol = scipy.optimize.least_squares(resid, _log_start(initial), bounds=_LOG_BOUNDS, max_nfev=400)
    fit = 100.0 * (1.0 - np.linalg.norm(sol.fun) / max(np.linalg.norm(x_mm - x_mm.mean()), 1e-12))
    return ArmParams.from_values(np.exp(sol.x)), float(fit)


def identify_arm(data: CalibrationData, *, prior: ArmParams | None = None, window_s: float = 2.0,
                 **rls_kw: float) -> ArmEstimate:
    """Identify an arm from a multisine calibration (raises ``ExcitationError`` on bad data).

    1. ``ArmRls`` over the record (online estimate; its settling is reported).
    2. The measured frequency response, fitted from many starts: all valleys.
    3. Of the minima within ``AMBIGUITY_COST_RATIO`` of the best, the one
       nearest the prior (log distance) is refined by output error; the
       others define ``ambiguity``; its frequency fit gives ``relative_std``.
    """
    prior = prior if prior is not None else ArmParams()
    check_excitation(data)
    w, h = frequency_response(data)
    rls = ArmRls(data.ts, prior=prior, **rls_kw)
    n = data.position_m.size
    mark = max(0, n - int(window_s / data.ts))
    theta_mark = rls.theta.copy()
    for k in range(n):
        rls.update(float(data.position_m[k]), float(data.force_n[k]))
        if k == mark:
            theta_mark = rls.theta.copy()
    change = float(np.max(np.abs(rls.theta - theta_mark) / np.maximum(np.abs(rls.theta), 1e-12)))
    minima = fit_frequency_response(w, h, starts=[prior, arm_from_theta(rls.theta, initial=prior)])
    tied = [f for f in minima if f.cost <= AMBIGUITY_COST_RATIO * minima[0].cost]
    log_prior = np.log(prior.values())
    chosen = min(tied, key=lambda f: float(np.sum((np.log(f.arm.values()) - log_prior) ** 2)))
    others = [f.arm for f in tied if f is not chosen]
    spread = [float(np.max(np.abs(a.values() / chosen.arm.values() - 1.0))) for a in others]
    ambiguity = max(spread, default=0.0)
    alternative = others[int(np.argmax(spread))] if others else None
    arm, fit = refine_output_error(data, chosen.arm)
    std = tuple(float(v) for v in chosen.relative_std)
    converged = fit >= 90.0 and ambiguity <= 0.05 and max(std) <= CONVERGED_STD
    return ArmEstimate(arm, rls.theta.copy(), converged, change, fit, std, ambiguity,  # type: ignore[arg-type]
                       alternative, rls.samples)

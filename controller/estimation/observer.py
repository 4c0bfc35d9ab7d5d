"""Robust switched observer: the decay-rate LMI of eq (6), corrected.

The observer (eq 5) is x_hat(k+1) = A_j x_hat + B_j u + L (y - C_j x_hat),
with one gain L for every vertex j of the polytope, each with its own C_j.
Its error e(k+1) = (A_j - L C_j) e(k) (eq 7) decays at rate rho for any
switching sequence if there is P > 0 with

    (A_j - L C_j)^T P (A_j - L C_j) <= rho^2 P   for every j.

With Y = P L this is the LMI (Schur complement)

    [[rho^2 P, (P A_j - Y C_j)^T], [P A_j - Y C_j, P]] >= 0,

which is what eq (6) should read (see SPEC-NOTES and docs/REPRODUCTION.md).
``design_observer`` solves it with cvxpy + Clarabel; ``certify`` checks the
result with numpy eigenvalues and does not trust the solver.

Among the gains the LMI admits, ``objective`` picks the smallest trace(P),
the smallest |L|, or ("h2") the smallest guaranteed H2 cost of the error for
given process and measurement noise: with the same P and Y, for every j,

    [[P - I, (P A_j - Y C_j)^T], [P A_j - Y C_j, P]] >= 0,  [[Z, s_y Y^T], [s_y Y, P]] >= 0,

so that trace(G_j^T P G_j) + trace(Z) bounds the steady error variance
sum_k |e(k)|^2 under unit white noise through G_j and s_y for any switching
(a robust Kalman gain; docs/CONTROLLER.md, section 9.1).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import cvxpy as cp
import numpy as np
from numpy.typing import NDArray

from sinusim.controller import paper
from sinusim.controller.validation import finite_matrix, positive

# A certificate must hold with this relative slack (the LMI is solved with a margin).
CERTIFICATE_TOL = 1e-9


@dataclass(frozen=True)
class ObserverDesign:
    """A frozen observer gain and its certificate.

    Attributes
    ----------
    L : ndarray, shape (n, p)
        Observer gain.
    P : ndarray, shape (n, n)
        Common Lyapunov matrix of the certificate.
    rho : float
        Decay rate the design was asked for.
    certified : bool
        ``certify(L, P, ...)`` held at ``rho`` (checked with numpy, not the solver).
    spectral_radius_per_region : tuple of float
        max |eig(A_j - L C_j)| for each vertex.
    objective : {"trace", "gain", "h2"}
        Which gain among the certified ones was chosen (``design_observer``).
    """

    L: NDArray[np.float64]
    P: NDArray[np.float64]
    rho: float
    certified: bool
    spectral_radius_per_region: tuple[float, ...]
    objective: str = "trace"


def _vertices(
    a_list: Sequence[NDArray[np.float64]], c_list: Sequence[NDArray[np.float64]]
) -> tuple[list[NDArray[np.float64]], list[NDArray[np.float64]]]:
    if len(a_list) != len(c_list) or not a_list:
        raise ValueError(f"need one C per A and at least one vertex, got {len(a_list)} A and {len(c_list)} C")
    n = np.asarray(a_list[0]).shape[0]
    a = [finite_matrix(f"A[{j}]", m, shape=(n, n)) for j, m in enumerate(a_list)]
    c = [finite_matrix(f"C[{j}]", m, shape=(None, n)) for j, m in enumerate(c_list)]
    return a, c


def spectral_radii(
    L: NDArray[np.float64], a_list: Sequence[NDArray[np.float64]], c_list: Sequence[NDArray[np.float64]]
) -> tuple[float, ...]:
    """max |eig(A_j - L C_j)| for each vertex j."""
    a, c = _vertices(a_list, c_list)
    gain = np.asarray(L, dtype=float).reshape(a[0].shape[0], -1)
    return tuple(float(np.max(np.abs(np.linalg.eigvals(aj - gain @ cj)))) for aj, cj in zip(a, c))


def certify(
    L: NDArray[np.float64],
    P: NDArray[np.float64],
    a_list: Sequence[NDArray[np.float64]],
    c_list: Sequence[NDArray[np.float64]],
    rho: float,
    *,
    tol: float = CERTIFICATE_TOL,
) -> bool:
    """True if P > 0 and (A_j - L C_j)^T P (A_j - L C_j) <= rho^2 P at every vertex.

    Checked with symmetric eigenvalues, relative to ||P||; no solver output is trusted.
    """
    a, c = _vertices(a_list, c_list)
    n = a[0].shape[0]
    p = finite_matrix("P", P, shape=(n, n))
    p = 0.5 * (p + p.T)
    gain = np.asarray(L, dtype=float).reshape(n, -1)
    scale = float(np.max(np.abs(np.linalg.eigvalsh(p))))
    if np.min(np.linalg.eigvalsh(p)) <= tol * scale:
        return False
    for aj, cj in zip(a, c):
        acl = aj - gain @ cj
        m = rho**2 * p - acl.T @ p @ acl
        if np.min(np.linalg.eigvalsh(0.5 * (m + m.T))) < -tol * scale:
            return False
    return True


def _solve_lmi(
    a: list[NDArray[np.float64]],
    c: list[NDArray[np.float64]],
    rho: float,
    margin: float,
    objective: str,
    noise: tuple[list[NDArray[np.float64]], float] | None,
) -> tuple[NDArray[np.float64], NDArray[np.float64]] | None:
    n, p_out = a[0].shape[0], c[0].shape[0]
    P = cp.Variable((n, n), symmetric=True)
    Y = cp.Variable((n, p_out))
    gain2 = cp.Variable()  # "gain": the bound on |Y|^2; "h2": the bound on the process noise's share
    cons = [P >> np.eye(n)]
    if objective == "gain":
        # |L| <= |Y| because P >= I: bound Y to keep the gain (and the noise it passes) small.
        cons.append(cp.bmat([[gain2 * np.eye(p_out), Y.T], [Y, np.eye(n)]]) >> 0)
    closed = [P @ aj - Y @ cj for aj, cj in zip(a, c)]  # P A_cl at each vertex, A_cl = A_j - L C_j
    for m in closed:
        blk = cp.bmat([[rho**2 * P, m.T], [m, P]])
        cons.append(0.5 * (blk + blk.T) >> margin * np.eye(2 * n))
    if objective == "h2" and noise is not None:
        g_list, s_y = noise
        Z = cp.Variable((p_out, p_out), symmetric=True)
        for m, gj in zip(closed, g_list):
            gram = cp.bmat([[P - np.eye(n), m.T], [m, P]])  # P >= A_cl' P A_cl + I: P bounds the error's Gramian
            cons.append(0.5 * (gram + gram.T) >> 0)
            cons.append(cp.trace(gj.T @ P @ gj) <= gain2)
        meas = cp.bmat([[Z, s_y * Y.T], [s_y * Y, P]])  # Z >= s_y^2 L' P L, the measurement noise's share
        cons.append(0.5 * (meas + meas.T) >> 0)
        cost = gain2 + cp.trace(Z)
    else:
        # "trace": the smallest P keeps the certificate well scaled; "gain": the smallest gain.
        cost = cp.trace(P) if objective == "trace" else gain2
    prob = cp.Problem(cp.Minimize(cost), cons)
    try:
        with warnings.catch_warnings():
            # An inaccurate solution is fine here: certify() checks it with numpy.
            warnings.simplefilter("ignore", UserWarning)
            prob.solve(solver=cp.CLARABEL)
    except cp.SolverError:
        return None
    if prob.status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) or P.value is None:
        return None
    pv = 0.5 * (P.value + P.value.T)
    return np.linalg.solve(pv, Y.value), pv


def design_observer(
    a_list: Sequence[NDArray[np.float64]],
    c_list: Sequence[NDArray[np.float64]],
    *,
    rho: float = paper.OBSERVER_DECAY_RATE,
    margin: float = 1e-3,
    objective: str = "trace",
    process_noise: Sequence[NDArray[np.float64]] | None = None,
    measurement_noise: float = 0.0,
) -> ObserverDesign:
    """Solve the corrected eq (6) for one gain L at decay rate ``rho``.

    Offline: may be slow, raises ``ValueError`` if the LMI is infeasible or the
    result does not pass ``certify``.

    Parameters
    ----------
    a_list, c_list : sequence of ndarray
        The vertices A_j (n x n) and C_j (p x n).
    rho : float
        Decay rate, 0 < rho <= 1 (default sqrt(0.7), Section 4.1).
    margin : float
        Strictness of the LMI (times the identity), relative to P >= I.
    objective : {"trace", "gain", "h2"}
        Among feasible designs, the smallest trace(P), the smallest |L|, or the smallest guaranteed H2 cost of the
        error (module docstring) for ``process_noise`` and ``measurement_noise``.
    process_noise : sequence of ndarray, optional
        For "h2": per vertex, G_j (n x q), the unit white noise's entry into the state.
    measurement_noise : float
        For "h2": standard deviation of the measurement noise, in the output's unit.
    """
    if objective not in ("trace", "gain", "h2"):
        raise ValueError(f"objective must be 'trace', 'gain' or 'h2', got {objective!r}")
    rho = positive("rho", rho)
    if rho > 1.0:
        raise ValueError(f"rho must be <= 1 for a converging observer, got {rho}")
    a, c = _vertices(a_list, c_list)
    noise = None
    if objective == "h2":
        if process_noise is None or len(process_noise) != len(a):
            raise ValueError(f"objective 'h2' needs one process_noise matrix per vertex ({len(a)})")
        g_list = [finite_matrix(f"process_noise[{j}]", g, shape=(a[0].shape[0], None)) for j, g in enumerate(process_noise)]
        if not (math.isfinite(measurement_noise) and measurement_noise > 0):
            raise ValueError(f"objective 'h2' needs measurement_noise > 0, got {measurement_noise}")
        noise = (g_list, float(measurement_noise))
    sol = _solve_lmi(a, c, rho, margin, objective, noise)
    if sol is None:
        raise ValueError(f"observer LMI infeasible at rho = {rho:.6g}")
    L, P = sol
    ok = certify(L, P, a, c, rho)
    if not ok:
        raise ValueError(f"observer LMI solved at rho = {rho:.6g} but the numpy certificate failed")
    return ObserverDesign(L, P, rho, True, spectral_radii(L, a, c), objective)


def smallest_certified_rho(
    a_list: Sequence[NDArray[np.float64]],
    c_list: Sequence[NDArray[np.float64]],
    *,
    lo: float = 0.0,
    hi: float = 1.0,
    tol: float = 1e-3,
) -> ObserverDesign:
    """Bisection on rho for the smallest decay rate with a certified common gain."""
    a, c = _vertices(a_list, c_list)
    best: ObserverDesign | None = None
    try:
        best = design_observer(a, c, rho=hi)
    except ValueError:
        raise ValueError(f"no certified observer even at rho = {hi}") from None
    while hi - lo > tol:
        mid = 0.5 * (lo + hi)
        try:
            best = design_observer(a, c, rho=mid)
            hi = mid
        except ValueError:
            lo = mid
    return best


def decay_rate_at(rho: float, ts: float) -> float:
    """A decay rate given per paper sample (5 ms) as the same decay per second at ``ts`` [s]."""
    return positive("rho", rho) ** (positive("ts", ts) / paper.SAMPLE_TIME_S)


def paper_observer_gains() -> dict[str, NDArray[np.float64]]:
    """Eq (38): the printed L_p and the gain P_e^-1 Y_e from the same equation."""
    p = np.array(paper.PAPER_OBSERVER_P)
    y = np.array(paper.PAPER_OBSERVER_Y).reshape(3, 1)
    return {
        "L_printed": np.array(paper.PAPER_OBSERVER_L).reshape(3, 1),
        "L_from_P_and_Y": np.linalg.solve(p, y),
    }


class Observer:
    """Online switched observer (eq 5) with a frozen gain.

    ``step`` never raises: non-finite inputs leave the estimate unchanged and
    are counted in ``rejected``.
    """

    def __init__(self, a_list: Sequence[NDArray[np.float64]], b_list: Sequence[NDArray[np.float64]],
                 c_list: Sequence[NDArray[np.float64]], L: NDArray[np.float64],
                 *, x0: NDArray[np.float64] | None = None) -> None:
        self._a = [np.asarray(m, dtype=float) for m in a_list]
        self._b = [np.asarray(m, dtype=float) for m in b_list]
        self._c = [np.asarray(m, dtype=float) for m in c_list]
        n = self._a[0].shape[0]
        self._L = np.asarray(L, dtype=float).reshape(n, -1)
        self._x0 = np.zeros(n) if x0 is None else np.asarray(x0, dtype=float).copy()
        self.reset()

    def reset(self, x0: NDArray[np.float64] | None = None) -> None:
        """Back to the initial estimate (or ``x0``)."""
        self.x_hat = (self._x0 if x0 is None else np.asarray(x0, dtype=float)).copy()
        self.rejected = 0

    def innovation(self, region: int, y: NDArray[np.float64] | float) -> NDArray[np.float64]:
        """L (y - C_j x_hat): the correction the next step would apply."""
        return self._L @ (np.atleast_1d(y) - self._c[region] @ self.x_hat)

    def output(self, region: int) -> NDArray[np.float64]:
        """C_j x_hat."""
        return self._c[region] @ self.x_hat

    def step(self, region: int, u: NDArray[np.float64] | float, y: NDArray[np.float64] | float) -> NDArray[np.float64]:
        """Advance the estimate with the measurement ``y`` and the applied input ``u``."""
        u_arr, y_arr = np.atleast_1d(u), np.atleast_1d(y)
        if not (np.all(np.isfinite(u_arr)) and np.all(np.isfinite(y_arr))):
            self.rejected += 1
            return self.x_hat
        j = region
        self.x_hat = self._a[j] @ self.x_hat + self._b[j] @ u_arr + self._L @ (y_arr - self._c[j] @ self.x_hat)
        return self.x_hat

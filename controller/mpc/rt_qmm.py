"""1 kHz quasi-min-max law: offline robust ellipsoid, closed-form first move (``qmm-du-rt``).

Offline, the qmm-du LMIs (solved by ``FastQmmController.solve_lmi``, so the
same vertices, weights, eq (13) and tail bound) at a design state with no
first move and no stage cost (Kothare's problem: the design state inside the
ellipsoid, the cost bound minimised) give one robust pair (P = gamma Phi^-1, Psi = Y Phi^-1). The
vertex LMIs are homogeneous in (Phi, Y, gamma), so every level set
{xi : xi' P xi <= alpha} is robustly invariant under the tail law
du = Psi xi, and the tail's deviation input h xi (h = e_u + Psi) stays
within u_t on the level alpha = u_t^2 / (h P^-1 h').

Online (docs/CONTROLLER.md, "The 1 kHz law"), with the region known, the
first move minimises the scalar quadratic

    J(du) = xi' Q xi + r du^2 + xi1' P xi1,   xi1 = f + b du,

on the interval where |u_offset + delta| <= u_max and xi1' P xi1 <= alpha(k),
alpha(k) set by the tick's tail bound. If that interval is empty, the
ellipsoid constraint is dropped (status ``relaxed``): J is minimised under
the input bound alone. Non-finite input falls back to the tail law, clamped.
Pure numpy on preallocated arrays; no solver online.
"""

from __future__ import annotations

import math
import time

import numpy as np
from numpy.typing import NDArray

from sinusim.controller.models.tracking import TrackingModel
from sinusim.controller.mpc.fast_qmm import FastQmmController
from sinusim.controller.mpc.qmm import NOT_SOLVER_FAILURES, MpcParams, MpcStep, QmmController

#: Design state: this error in every z state (mm, mm/s or N), none in u(k-1). With the
#: position error alone the ellipsoid is 0.07-0.3 N thin along the arm's spring force
#: and the 1 kHz loop left it on most ticks; with 1 it holds the recorded runs.
DESIGN_STATE_ERROR = 1.0


class RtQmmController(QmmController):
    """Closed-form qmm-du first move over a fixed robust terminal ellipsoid (build with ``design_rt_qmm``).

    Attributes
    ----------
    P : ndarray
        Terminal cost matrix in xi coordinates (n x n).
    psi : ndarray
        Tail law Psi in xi coordinates (1 x n), also the fallback law.
    level_per_n2 : float
        Ellipsoid level per squared tail bound, 1 / (h P^-1 h') [1/N^2].
    design_gamma : float
        Cost bound at the design state.
    """

    def __init__(self, tm: TrackingModel, params: MpcParams) -> None:
        super().__init__("qmm-du", tm, params)

    # -- offline --------------------------------------------------------------
    def _build(self) -> None:
        n, nz = self.n, self.tm.n_states
        lmi = FastQmmController(self.tm, self.params)
        x0 = np.zeros(n)
        x0[:nz] = DESIGN_STATE_ERROR
        region = len(self.A_v) // 2
        try:
            phi, y, gamma, _ = lmi.solve_lmi(
                self.T @ x0, region, stage_sqrt=0.0, du_lo=0.0, du_hi=0.0, tail_bound_n=self.params.u_max_n
            )
        except ValueError as exc:
            raise ValueError(f"robust tail design infeasible: {exc}") from None
        p_zeta = gamma * np.linalg.inv(phi)
        p_zeta = 0.5 * (p_zeta + p_zeta.T)
        self.P = self.T.T @ p_zeta @ self.T
        self.psi = np.linalg.solve(phi.T, y.T).T @ self.T
        h = self.psi[0].copy()
        h[n - 1] += 1.0  # the tail bounds the applied deviation u(k-1) - u_s + du
        self.level_per_n2 = 1.0 / float(h @ np.linalg.solve(self.P, h))
        self.design_gamma = gamma
        # Per region: xi1 = M_p xi + [innovation; 0] + b_p du, all in xi coordinates.
        t_inv = np.linalg.inv(self.T)
        self._m = [t_inv @ a @ self.T for a in self.A_v]
        self._bx = [t_inv @ b[:, 0] for b in self.B_v]
        self._c2 = [float(b @ self.P @ b) for b in self._bx]
        self._f = np.zeros(n)
        self._pf = np.zeros(n)
        self._qx = np.zeros(n)
        self._qdiag = np.ascontiguousarray(np.diag(self._q_orig))

    def reset(self) -> None:
        """Counters cleared; the fallback law is the robust tail law."""
        super().reset()
        self.last_psi = self.psi
        self.relaxed = 0

    # -- online ---------------------------------------------------------------
    def step(
        self,
        xi: NDArray[np.float64],
        region: int,
        *,
        innovation: NDArray[np.float64],
        u_offset_n: float,
        tail_bound_n: float,
    ) -> MpcStep:
        """One 1 kHz step; the arguments and result are those of ``QmmController.step``.

        ``cost_bound`` is J(du), the bound on the infinite-horizon cost
        (valid when xi1 is in the ellipsoid, i.e. whenever the status is ``optimal``).
        """
        t0 = time.perf_counter()
        p = self.params
        base = float(xi[-1])
        try:
            if not (np.all(np.isfinite(xi)) and np.all(np.isfinite(innovation)) and math.isfinite(u_offset_n)):
                raise ValueError("non-finite input")
            f, pf = self._f, self._pf
            np.matmul(self._m[region], xi, out=f)
            f[: innovation.shape[0]] += innovation
            np.matmul(self.P, f, out=pf)
            c0 = float(f @ pf)
            c1 = float(self._bx[region] @ pf)
            c2 = self._c2[region]
            u_t = max(tail_bound_n, p.tail_bound_min_n)
            disc = c1 * c1 - c2 * (c0 - self.level_per_n2 * u_t * u_t)
            lo, hi = -p.u_max_n - u_offset_n - base, p.u_max_n - u_offset_n - base
            status = "optimal"
            if disc >= 0.0:
                root = math.sqrt(disc)
                lo_e, hi_e = max(lo, (-c1 - root) / c2), min(hi, (-c1 + root) / c2)
                if lo_e <= hi_e:
                    lo, hi = lo_e, hi_e
                else:
                    status = "relaxed:bound and ellipsoid disjoint"
            else:
                status = "relaxed:outside ellipsoid"
            # Relaxed: no move brings xi1 into the ellipsoid (e.g. the plunge after fracture). The
            # same J is minimised under the input bound alone, instead of holding a stale law.
            du = min(max(-c1 / (self.r + c2), lo), hi)
            np.multiply(self._qdiag, xi, out=self._qx)
            cost = float(xi @ self._qx) + self.r * du * du + c0 + du * (2.0 * c1 + c2 * du)
            self.solves += 1
            if status != "optimal":
                self.relaxed += 1
            return MpcStep(base + du, self.psi, cost, status, (time.perf_counter() - t0) * 1e3)
        except BaseException as exc:  # noqa: BLE001 - step() must never raise (see NOT_SOLVER_FAILURES)
            if isinstance(exc, NOT_SOLVER_FAILURES):
                raise
            self.fallbacks += 1
            return self._fallback(xi, base, u_offset_n, f"fallback:{exc}"[:80], t0)

    def in_invariant_set(self, xi: NDArray[np.float64], tail_bound_n: float) -> bool:
        """Whether xi' P xi <= alpha for the tail bound ``tail_bound_n`` [N], to rounding (for checks)."""
        u_t = max(tail_bound_n, self.params.tail_bound_min_n)
        return bool(xi @ self.P @ xi <= (1.0 + 1e-9) * self.level_per_n2 * u_t * u_t)


def design_rt_qmm(tm: TrackingModel, params: MpcParams | None = None) -> RtQmmController:
    """Offline robust tail design (one Clarabel solve; may raise ValueError)."""
    return RtQmmController(tm, params if params is not None else MpcParams())

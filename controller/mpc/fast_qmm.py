"""The qmm-du step as a fixed-pattern Clarabel problem (``qmm-du-fast``).

Same problem and optimum as ``QmmController("qmm-du", ...)`` (the cvxpy
reference in ``sinusim.controller.mpc.qmm``), posed once per current region directly in
Clarabel's conic form ``A x + s = b, s in K`` so that a tick only rewrites
``b`` (``solver.update(b=...)``): no cvxpy canonicalisation, no presolve, no
chordal decomposition, and the KKT pattern never changes.

Exact reductions against the reference (each proved in the docstring of
``_cone_slacks``):

* the three 16x16 vertex LMIs share their cost block: with one symmetric
  slack W, they become one 11x11 LMI W >= (Phi Q Phi + r Y'Y) / gamma and
  three 10x10 LMIs [Phi - W, S_j'; S_j, Phi] >= 0 (Clarabel's cost grows with
  the cube of each cone's n(n+1)/2: 3 x 136 -> 66 + 3 x 55);
* the tail bound's slack X <= u_tail^2 is eliminated (X = u_tail^2);
* the 8x8 LMI (11) is split, with one scalar tau, into a 6x6 LMI
  [tau, xi1'; xi1, Phi] >= 0 and a 4-dim second-order cone
  (1 - tau) gamma >= stage + r du^2.

Q is diagonal but full rank (every state, including u(k-1), is weighted), so
no row of Q^{1/2} Phi can be dropped. As in the reference, the data are
divided by |T xi|^2 before the solve (all LMIs are homogeneous of degree 2
in the state) so that gamma is of order one.
"""

from __future__ import annotations

import math
import time
import warnings

import clarabel
import numpy as np
import scipy.sparse
from numpy.typing import NDArray

from sinusim.controller.models.tracking import TrackingModel
from sinusim.controller.mpc.qmm import NOT_SOLVER_FAILURES, MpcParams, MpcStep, QmmController

#: Clarabel statuses whose point is used (the reference accepts cvxpy's optimal and optimal_inaccurate).
_ACCEPTED = frozenset({"Solved", "AlmostSolved"})


def _svec(m: NDArray[np.float64]) -> NDArray[np.float64]:
    """Clarabel's PSD-triangle vector: upper triangle, column-major, off-diagonals times sqrt(2)."""
    iu, ju = np.triu_indices(m.shape[0])
    order = np.lexsort((iu, ju))  # column-major
    iu, ju = iu[order], ju[order]
    return np.where(iu == ju, 1.0, math.sqrt(2.0)) * m[iu, ju]


class DirectQmmController(QmmController):
    """A qmm-du step whose LMIs are solved by ``solve_lmi`` directly, without cvxpy.

    The scaling and the result are the reference's: the data are divided by
    |T xi|^2 (all LMIs are homogeneous of degree 2 in the state) so that
    gamma is of order one whatever the error; ``step`` never raises and falls
    back to the last feasible law when ``solve_lmi`` raises.
    """

    _inn: NDArray[np.float64]
    _q_orig: NDArray[np.float64]

    def solve_lmi(self, free: NDArray[np.float64], region: int, *, stage_sqrt: float, du_lo: float, du_hi: float,
                  tail_bound_n: float, move_unit: float = 1.0) -> tuple[NDArray[np.float64], NDArray[np.float64], float, float]:
        """(phi, y, gamma, du) for the scaled data, or raise ValueError (see ``FastQmmController``).

        ``move_unit``: newtons per scaled unit of du (|T xi|), for a solver whose stopping test is on the move.
        """
        raise NotImplementedError

    def step(self, xi: NDArray[np.float64], region: int, *, innovation: NDArray[np.float64], u_offset_n: float,
             tail_bound_n: float) -> MpcStep:
        """One qmm-du step; the arguments and result are those of ``QmmController.step``."""
        t0 = time.perf_counter()
        p = self.params
        base = 0.0
        try:
            base = float(xi[-1])
            if not (np.all(np.isfinite(xi)) and np.all(np.isfinite(innovation)) and math.isfinite(u_offset_n)):
                raise ValueError("non-finite input")
            self._inn[:] = 0.0
            self._inn[: innovation.shape[0]] = innovation
            zeta = self.T @ xi
            scale = max(float(zeta @ zeta), 1e-8)
            root = math.sqrt(scale)
            du_lo, du_hi = (-p.u_max_n - u_offset_n - base) / root, (p.u_max_n - u_offset_n - base) / root
            free = (self.A_v[region] @ zeta + self.T @ self._inn) / root
            phi, y, gamma, du = self.solve_lmi(
                free,
                region,
                stage_sqrt=math.sqrt(max(float(xi @ self._q_orig @ xi), 0.0)) / root,
                du_lo=du_lo,
                du_hi=du_hi,
                tail_bound_n=max(tail_bound_n, p.tail_bound_min_n) / root,
                move_unit=root,
            )
            # The first move is the minimiser of the first-step bound for the solver's (Phi, gamma), clipped
            # to its bounds: unique, so every solver returns the same one, and |u| <= u_max is exact.
            du = self.polish_move(free, self.B_v[region][:, 0], phi, gamma, du_lo, du_hi)
            return self._accept(base, self.psi_of(phi, y), du * root, gamma * scale, t0)
        except BaseException as exc:  # noqa: BLE001 - step() must never raise (see NOT_SOLVER_FAILURES)
            if isinstance(exc, NOT_SOLVER_FAILURES):
                raise
            self.fallbacks += 1
            return self._fallback(xi, base if math.isfinite(base) else 0.0, u_offset_n, f"fallback:{exc}"[:80], t0,
                                  region=region, innovation=innovation, tail_bound_n=tail_bound_n)


class FastQmmController(DirectQmmController):
    """The qmm-du step solved by Clarabel directly (build with ``design_fast_qmm``).

    Reuses the reference's vertices, balancing transform T, weights,
    ``reset`` and fallback; replaces the cvxpy problem with one Clarabel
    solver per current region.

    Attributes
    ----------
    nx : int
        Number of decision variables: Phi and W (n(n+1)/2 each), Y (n), gamma, du, tau.
    iterations : int
        Interior-point iterations of the last solve.
    """

    def __init__(self, tm: TrackingModel, params: MpcParams) -> None:
        super().__init__("qmm-du", tm, params)

    # -- offline --------------------------------------------------------------
    def _build(self) -> None:
        n = self.n
        self._iu, self._ju = np.triu_indices(n)
        self._n_phi = len(self._iu)
        self._i_z = self._n_phi
        self._i_y = 2 * self._n_phi
        self._i_gamma = self._i_y + n
        self._i_du = self._i_gamma + 1
        self._i_tau = self._i_du + 1
        self.nx = self._i_tau + 1
        self._n_theta = n + 4  # free (n), sqrt(stage), u_lo, u_hi, u_tail^2
        self._e_t_inv = np.linalg.inv(self.T)[n - 1]  # u(k-1) - u_s = e T^-1 zeta
        self._solvers: list[clarabel.DefaultSolver] = []
        self._b0: list[NDArray[np.float64]] = []
        self._bm: list[NDArray[np.float64]] = []
        p = self.params
        settings = clarabel.DefaultSettings()
        settings.verbose = False
        settings.presolve_enable = False  # keeps the pattern fixed, so update() is allowed
        settings.chordal_decomposition_enable = False
        settings.max_iter = p.solver_max_iter
        settings.tol_gap_abs = p.solver_tol
        settings.tol_gap_rel = p.solver_tol
        settings.tol_feas = p.solver_tol
        settings.time_limit = p.solver_time_limit_s
        settings.direct_solve_method = "qdldl"  # faer (supernodal) measured 10-40 % slower at this size
        # Measured on recorded states: ~15 % faster, same optimum; dropping equilibration
        # as well was faster still but moved gamma by up to 1e-3 (docs/BENCHMARKS.md).
        settings.iterative_refinement_enable = False
        for region in range(len(self.A_v)):
            b0, a, bm, cones = self._affine_data(region)
            pmat = scipy.sparse.csc_matrix((self.nx, self.nx))
            q = np.zeros(self.nx)
            q[self._i_gamma] = 1.0  # minimise gamma
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                solver = clarabel.DefaultSolver(pmat, q, a, b0.copy(), cones, settings)
            if not solver.is_data_update_allowed():
                raise RuntimeError("Clarabel refuses data updates (presolve or chordal decomposition active)")
            self._solvers.append(solver)
            self._b0.append(b0)
            self._bm.append(bm)
        self._b = np.zeros_like(self._b0[0])
        self._theta = np.zeros(self._n_theta)
        self._inn = np.zeros(n)
        self.iterations = 0

    def _sym(self, v: NDArray[np.float64]) -> NDArray[np.float64]:
        m = np.zeros((self.n, self.n))
        m[self._iu, self._ju] = v
        return m + np.triu(m, 1).T

    def _unpack(self, x: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64], float, float, float]:
        """Phi, Y, gamma, du, tau from the decision vector."""
        phi = self._sym(x[: self._n_phi])
        return phi, x[self._i_y : self._i_gamma].reshape(1, self.n), float(x[self._i_gamma]), float(x[self._i_du]), float(x[self._i_tau])

    def _cone_slacks(self, region: int, x: NDArray[np.float64], theta: NDArray[np.float64]) -> list[NDArray[np.float64]]:
        """The cone slacks s(x, theta), affine in both; order: nonneg, SOC, PSD (svec).

        Equivalences with the reference (Phi > 0, gamma > 0 at any feasible point):

        * Vertex LMI j iff Phi - S_j' Phi^-1 S_j - C'C / gamma >= 0 (Schur; C = [Q^1/2 Phi; sqrt(r) Y],
          S_j = A_j Phi + B_j Y). Given it, W = C'C / gamma satisfies [W, C'; C, gamma I] >= 0 and
          Phi - W - S_j' Phi^-1 S_j >= 0, i.e. [Phi - W, S_j'; S_j, Phi] >= 0; conversely
          Phi - S_j' Phi^-1 S_j >= W >= C'C / gamma.
        * [X, g; g', Phi] >= 0 with X <= u2 holds for some X iff it holds with X = u2.
        * [1, xi1', v'; xi1, Phi, 0; v, 0, gamma I] >= 0 (eq 11, v = [sqrt(stage); sqrt(r) du])
          iff 1 - xi1' Phi^-1 xi1 >= v'v / gamma (Schur). With tau >= xi1' Phi^-1 xi1
          ([tau, xi1'; xi1, Phi] >= 0) and (1 - tau) gamma >= v'v this follows; conversely
          tau = xi1' Phi^-1 xi1 satisfies both. The rotated cone a b >= |v|^2, a, b >= 0 is
          the SOC |(a - b, 2 v)| <= a + b.
        """
        n, rs = self.n, math.sqrt(self.r)
        phi, y, gamma, du, tau = self._unpack(x)
        free, s_sqrt, u_lo, u_hi, u2 = theta[:n], theta[n], theta[n + 1], theta[n + 2], theta[n + 3]
        out = [np.array([u_hi - du, du - u_lo])]
        a_, b_ = 1.0 - tau, gamma
        out.append(np.array([a_ + b_, a_ - b_, 2.0 * s_sqrt, 2.0 * rs * du]))
        zc = np.zeros((n, 1))
        w = self._sym(x[self._i_z : self._i_y])
        cost = np.block([[w, phi @ self.q_sqrt, rs * y.T], [self.q_sqrt @ phi, gamma * np.eye(n), zc], [rs * y, zc.T, np.array([[gamma]])]])
        out.append(_svec(cost))
        for a, b in zip(self.A_v, self.B_v):
            s = a @ phi + b @ y
            out.append(_svec(np.block([[phi - w, s.T], [s, phi]])))
        out.append(_svec(gamma * np.eye(n) - self.params.epsilon * phi))  # eq (13)
        g = (self._e_t_inv @ phi)[None, :] + y  # tail input, eq (15)
        out.append(_svec(np.block([[np.array([[u2]]), g], [g.T, phi]])))
        nxt = (free + self.B_v[region][:, 0] * du)[:, None]  # eq (11), split
        out.append(_svec(np.block([[np.array([[tau]]), nxt.T], [nxt, phi]])))
        return out

    def _affine_data(
        self, region: int
    ) -> tuple[NDArray[np.float64], scipy.sparse.csc_matrix, NDArray[np.float64], list[object]]:
        """b0, A, M and the cones with s(x, theta) = b0 + M theta - A x (by exact affine evaluation)."""
        x0, t0 = np.zeros(self.nx), np.zeros(self._n_theta)
        base = self._cone_slacks(region, x0, t0)
        s0 = np.concatenate(base)
        a = np.empty((s0.size, self.nx))
        for i in range(self.nx):
            e = x0.copy()
            e[i] = 1.0
            a[:, i] = s0 - np.concatenate(self._cone_slacks(region, e, t0))
        m = np.empty((s0.size, self._n_theta))
        for j in range(self._n_theta):
            e = t0.copy()
            e[j] = 1.0
            m[:, j] = np.concatenate(self._cone_slacks(region, x0, e)) - s0
        n = self.n
        cones: list[object] = [clarabel.NonnegativeConeT(2), clarabel.SecondOrderConeT(4), clarabel.PSDTriangleConeT(2 * n + 1)]
        cones += [clarabel.PSDTriangleConeT(2 * n) for _ in self.A_v]
        cones += [clarabel.PSDTriangleConeT(d) for d in (n, n + 1, n + 1)]
        return s0, scipy.sparse.csc_matrix(a), m, cones

    # -- online ---------------------------------------------------------------
    def solve_lmi(
        self,
        free: NDArray[np.float64],
        region: int,
        *,
        stage_sqrt: float,
        du_lo: float,
        du_hi: float,
        tail_bound_n: float,
        move_unit: float = 1.0,
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], float, float]:
        """Solve the problem for given data; raise ValueError unless Clarabel solved it (``move_unit`` unused).

        Parameters
        ----------
        free : ndarray
            Next balanced state for du = 0, A_p T xi + T innovation.
        region : int
            Current region (selects the solver whose A holds B_p).
        stage_sqrt : float
            sqrt(xi' Q xi).
        du_lo, du_hi : float
            Bounds on the first move du [N].
        tail_bound_n : float
            Bound on the tail's deviation input [N] (already floored).

        Returns
        -------
        phi, y, gamma, du
            Phi and Y in balanced coordinates, the cost bound and the first move [N].
        """
        n, th = self.n, self._theta
        th[:n] = free
        th[n], th[n + 1], th[n + 2], th[n + 3] = stage_sqrt, du_lo, du_hi, tail_bound_n**2
        np.matmul(self._bm[region], th, out=self._b)
        self._b += self._b0[region]
        solver = self._solvers[region]
        solver.update(b=self._b)
        sol = solver.solve()
        self.iterations = int(sol.iterations)
        status = str(sol.status)
        if status not in _ACCEPTED:
            raise ValueError(status)
        phi, y, gamma, du, _ = self._unpack(np.asarray(sol.x))
        return phi, y, gamma, du


def design_fast_qmm(tm: TrackingModel, params: MpcParams | None = None) -> FastQmmController:
    """Build the per-region Clarabel solvers offline (may raise RuntimeError or ValueError)."""
    ctl = FastQmmController(tm, params if params is not None else MpcParams())
    ctl.step(np.zeros(ctl.n), 1, innovation=np.zeros(tm.n_states), u_offset_n=0.0, tail_bound_n=1.0)
    ctl.reset()
    return ctl

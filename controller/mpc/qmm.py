"""Quasi-min-max output-feedback MPC (delta-u cost) and its LMI baselines.

One builder serves three variants (derivation in docs/CONTROLLER.md):

``qmm-du`` (the paper)
    Augmented state xi = [z - z_s; u(k-1) - u_s], decision Delta u(k) with
    the current region's matrices known (Lu & Arkun 2000), the next estimate
    taken from the observer, innovation included (Park, Kim & Sugie 2011),
    and the tail Delta u(k+i) = Psi xi(k+i) robust over the polytope.
``qmm-u`` (Park et al. 2011 as published)
    The same with the state z - z_s and a cost on u.
``kothare`` (Kothare, Balakrishnan & Morari 1996)
    u(k) = F z(k) from the first step, every step uncertain.

``design_qmm`` builds the cvxpy problem once (parameters only change per
tick); ``QmmController.step`` solves it, never raises, and falls back to the
last feasible feedback law, clamped, when the solver fails.
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

import cvxpy as cp
import numpy as np
import scipy.linalg
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field

from sinusim.controller import paper
from sinusim.controller.models.tracking import TrackingModel
from sinusim.controller.schema_ui import ui

Variant = Literal["qmm-du", "qmm-u", "kothare"]

#: What a ``step`` lets through: an interrupt or an exit. Anything else is the solver failing, and it falls
#: back; that includes a Rust solver's panic (Clarabel's ``pyo3_runtime.PanicException``, e.g. on a non-finite
#: state), which derives from ``BaseException`` and so escapes ``except Exception``.
NOT_SOLVER_FAILURES: tuple[type[BaseException], ...] = (KeyboardInterrupt, SystemExit)


class MpcParams(BaseModel):
    """Weights, bound and solver settings of the LMI-based MPC (Section 4.2 defaults)."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    state_weight: float = Field(paper.MPC_STATE_WEIGHT, gt=0, le=1e6, title="State weight q",
                                description="Q = q I on the scaled state (Section 4.2).",
                                json_schema_extra=ui(order=20, level="expert", source="Section 4.2"))
    position_weight: float = Field(
        30000.0,
        gt=0,
        le=1e6,
        title="Position-error weight",
        description="Weight on the position error; our tuning, chosen on the population benchmark "
                    "(docs/BENCHMARKS.md; 1000 before, fitted to the three shipped profiles); the paper's 1.5 is too "
                    "weak here (REPRODUCTION.md D13) [1/mm^2].",
        json_schema_extra=ui(order=21, level="expert", unit="1/mm^2"),
    )
    input_weight: float = Field(paper.MPC_INPUT_WEIGHT, gt=0, le=1e6, title="Input weight R",
                                description="R on u or delta-u: higher gives a smoother, less aggressive motor "
                                            "[1/N^2] (Section 4.2).",
                                json_schema_extra=ui(order=22, level="expert", unit="1/N^2", source="Section 4.2"))
    epsilon: float = Field(paper.MPC_EPSILON, ge=0, le=1, title="Gamma lower bound epsilon",
                           description="Lower bound on Gamma = gamma Phi^-1, eq (13).",
                           json_schema_extra=ui(order=23, level="expert", source="eq 13"))
    u_max_n: float = Field(paper.FORCE_LIMIT_N, gt=0, le=20, title="Motor force limit",
                           description="The largest force the motor may apply to the trainee's hand, |u| <= u_max "
                                       "[N] (eq 8); the device's own limit applies too (the Falcon 8 N, the "
                                       "simulated rig 10 N).",
                           json_schema_extra=ui(order=3, unit="N", source="Section 4.2"))
    tail_bound_min_n: float = Field(
        0.2, gt=0, le=20, title="Smallest tail bound",
        description="Smallest input bound used for the tail when the feed-forward uses most of u_max [N].",
        json_schema_extra=ui(order=24, level="expert", unit="N"),
    )
    solver_max_iter: int = Field(100, ge=5, le=500, title="Solver iteration limit",
                                 description="Interior-point iteration limit.",
                                 json_schema_extra=ui(order=30, level="expert"))
    solver_tol: float = Field(1e-9, gt=0, le=1e-2, title="Solver tolerance",
                              description="Gap and feasibility tolerance of Clarabel and of the IPM; 1e-9 so that every "
                                          "solver returns the same first move (docs/CONTROLLER.md 9.4).",
                              json_schema_extra=ui(order=31, level="expert"))
    solver_time_limit_s: float = Field(
        1.0, gt=0, le=10, title="Solver time limit",
        description="Solver watchdog [s]; on the rig each solve also stops at its share of the loop's tick "
                    "(then the step takes the fallback move), and the loop has its own deadline watchdog.",
        json_schema_extra=ui(order=32, level="expert", unit="s"),
    )


@dataclass(frozen=True)
class MpcStep:
    """Result of one online step.

    Attributes
    ----------
    du : float
        Deviation input delta (about the target force) the controller asks for [N].
    psi : ndarray
        Feedback law of the tail, Psi(k) = Y Phi^-1 (in the variant's state).
    cost_bound : float
        gamma(k), the upper bound on the infinite-horizon cost (nan on fallback).
    status : str
        ``optimal``, ``fallback:<why>``.
    solve_ms : float
        Wall time of the solve [ms].
    """

    du: float
    psi: NDArray[np.float64]
    cost_bound: float
    status: str
    solve_ms: float

    @property
    def fallback(self) -> bool:
        return self.status.startswith("fallback")


def _psd(m: cp.Expression) -> cp.Constraint:
    return 0.5 * (m + m.T) >> 0


class QmmController:
    """Online LMI-MPC step over a frozen problem (build with ``design_qmm``)."""

    def __init__(self, variant: Variant, tm: TrackingModel, params: MpcParams, *,
                 solver_options: Mapping[str, Any] | None = None) -> None:
        self.variant: Variant = variant
        self.params = params
        #: Further Clarabel settings for every solve (offline use, e.g. a tight reference without equilibration).
        self.solver_options: dict[str, Any] = dict(solver_options or {})
        #: The law a failed solve falls back to (``step`` of a controller with the same call shape, e.g. the
        #: closed-form qmm-du-rt move); None: the last feasible tail law, clamped (the paper's formulation).
        self.fallback_law: QmmController | None = None
        self.tm = tm
        self.augmented = variant == "qmm-du"
        nz = tm.n_states
        n = nz + 1 if self.augmented else nz
        self.n = n
        a_v, b_v = [], []
        for a, b in zip(tm.A, tm.B):
            if self.augmented:
                aa = np.zeros((n, n))
                aa[:nz, :nz] = a
                aa[:nz, nz:] = b
                aa[nz, nz] = 1.0
                bb = np.vstack([b, [[1.0]]])
            else:
                aa, bb = a, b
            a_v.append(aa)
            b_v.append(bb)
        qdiag = np.full(n, params.state_weight)
        qdiag[nz - 1] = params.position_weight
        q = np.diag(qdiag)
        self.r = params.input_weight
        # The LMIs are solved in coordinates zeta = T xi where the nominal
        # (middle-region) LQR cost is |zeta|^2: in mm and N the Lyapunov
        # matrices span 6 decades and Clarabel stalls (docs/CONTROLLER.md).
        mid = len(a_v) // 2
        p_lqr = scipy.linalg.solve_discrete_are(a_v[mid], b_v[mid], q, np.array([[self.r]]))
        self.T = np.linalg.cholesky(0.5 * (p_lqr + p_lqr.T)).T
        t_inv = np.linalg.inv(self.T)
        self.A_v = [self.T @ a @ t_inv for a in a_v]
        self.B_v = [self.T @ b for b in b_v]
        qb = t_inv.T @ q @ t_inv
        self.q_sqrt = np.real(scipy.linalg.sqrtm(0.5 * (qb + qb.T)))
        self._q_orig = q
        self._build()
        self.reset()

    # -- offline --------------------------------------------------------------
    def _build(self) -> None:
        n, p = self.n, self.params
        Phi = cp.Variable((n, n), symmetric=True)
        Y = cp.Variable((1, n))
        gamma = cp.Variable()
        X = cp.Variable((1, 1))
        self._Phi, self._Y, self._gamma = Phi, Y, gamma
        self._tail_u2 = cp.Parameter(nonneg=True)
        cons: list[cp.Constraint] = []
        rs = math.sqrt(self.r)
        for a, b in zip(self.A_v, self.B_v):
            s = a @ Phi + b @ Y
            blk = cp.bmat(
                [
                    [Phi, s.T, Phi @ self.q_sqrt, rs * Y.T],
                    [s, Phi, np.zeros((n, n)), np.zeros((n, 1))],
                    [self.q_sqrt @ Phi, np.zeros((n, n)), gamma * np.eye(n), np.zeros((n, 1))],
                    [rs * Y, np.zeros((1, n)), np.zeros((1, n)), cp.reshape(gamma, (1, 1), order="C")],
                ]
            )
            cons.append(_psd(blk))
        cons.append(_psd(gamma * np.eye(n) - p.epsilon * Phi))  # eq (13)
        # Tail input bound, eq (15): u = G Phi^-1 xi with G = E Phi + Y (delta-u) or Y.
        if self.augmented:
            e = np.zeros((1, n))
            e[0, n - 1] = 1.0
            g = e @ np.linalg.inv(self.T) @ Phi + Y
        else:
            g = Y
        cons.append(_psd(cp.bmat([[X, g], [g.T, Phi]])))
        cons.append(X <= cp.reshape(self._tail_u2, (1, 1), order="C"))
        if self.variant == "kothare":
            self._xi = cp.Parameter(n)
            cons.append(_psd(cp.bmat([[np.ones((1, 1)), cp.reshape(self._xi, (1, n), order="C")], [cp.reshape(self._xi, (n, 1), order="C"), Phi]])))
            self._du = None
        else:
            # eq (11): gamma >= stage(k) + xi(k+1)^T gamma Phi^-1 xi(k+1), the next
            # estimate xi(k+1) = free + b_now * du being affine in the decision du.
            du = cp.Variable()
            self._du = du
            self._free = cp.Parameter(n)
            self._b_now = cp.Parameter(n)
            self._stage_sqrt = cp.Parameter(nonneg=True)  # sqrt(xi^T Q xi), known at k
            self._u_lo = cp.Parameter()
            self._u_hi = cp.Parameter()
            nxt = self._free + self._b_now * du
            blk = cp.bmat(
                [
                    [np.ones((1, 1)), cp.reshape(nxt, (1, n), order="C"), cp.reshape(self._stage_sqrt, (1, 1), order="C"), cp.reshape(rs * du, (1, 1), order="C")],
                    [cp.reshape(nxt, (n, 1), order="C"), Phi, np.zeros((n, 1)), np.zeros((n, 1))],
                    [cp.reshape(self._stage_sqrt, (1, 1), order="C"), np.zeros((1, n)), cp.reshape(gamma, (1, 1), order="C"), np.zeros((1, 1))],
                    [cp.reshape(rs * du, (1, 1), order="C"), np.zeros((1, n)), np.zeros((1, 1)), cp.reshape(gamma, (1, 1), order="C")],
                ]
            )
            cons.append(_psd(blk))
            # eq (14): the first move's own bound, exact (it may be asymmetric).
            cons += [du >= self._u_lo, du <= self._u_hi]
        self._prob = cp.Problem(cp.Minimize(gamma), cons)

    # -- online ---------------------------------------------------------------
    def reset(self) -> None:
        """Forget the last feasible law and the counters."""
        self.last_psi = np.zeros((1, self.n))
        self.fallbacks = 0
        self.solves = 0

    def step(
        self,
        xi: NDArray[np.float64],
        region: int,
        *,
        innovation: NDArray[np.float64],
        u_offset_n: float,
        tail_bound_n: float,
    ) -> MpcStep:
        """One QMM step.

        Parameters
        ----------
        xi : ndarray
            The variant's state: [z_hat - z_s(, u(k-1) - u_s)] in scaled units.
        region : int
            Current region p(y(k)).
        innovation : ndarray
            The observer's correction L (y - C z_hat) to the next estimate (z part).
        u_offset_n : float
            Motor force that a zero deviation input means [N]; the first move
            is bounded by |u_offset + delta| <= u_max.
        tail_bound_n : float
            Symmetric bound on the deviation input in the tail [N].
        """
        t0 = time.perf_counter()
        p = self.params
        base = xi[-1] if self.augmented else 0.0
        try:
            if not (np.all(np.isfinite(xi)) and np.all(np.isfinite(innovation)) and math.isfinite(u_offset_n)):
                raise ValueError("non-finite input")
            zeta = self.T @ xi
            # Every LMI is homogeneous in (Phi, Y, gamma, X) against the square of the
            # state, so the data are divided by s = |zeta|^2: gamma stays of order one
            # whatever the size of the error, which keeps Clarabel well conditioned.
            scale = max(float(zeta @ zeta), 1e-8)
            root = math.sqrt(scale)
            self._tail_u2.value = max(tail_bound_n, p.tail_bound_min_n) ** 2 / scale
            if self._du is None:
                self._xi.value = zeta / root
            else:
                inn = np.zeros(self.n)
                inn[: innovation.shape[0]] = innovation
                self._free.value = (self.A_v[region] @ zeta + self.T @ inn) / root
                self._b_now.value = self.B_v[region][:, 0]
                self._stage_sqrt.value = math.sqrt(max(float(xi @ self._q_orig @ xi), 0.0)) / root
                # Bound on the applied deviation delta = base + du.
                self._u_lo.value = (-p.u_max_n - u_offset_n - base) / root
                self._u_hi.value = (p.u_max_n - u_offset_n - base) / root
            status = self.solve_problem()
            if status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE):
                raise ValueError(status)
            psi = self.psi_of(self._Phi.value, self._Y.value)
            if self._du is None:
                du = float((psi @ xi)[0])
            else:
                du = self.polish_move(self._free.value, self._b_now.value, self._Phi.value, float(self._gamma.value),
                                      float(self._u_lo.value), float(self._u_hi.value)) * root
            return self._accept(base, psi, du, float(self._gamma.value) * scale, t0)
        except BaseException as exc:  # noqa: BLE001 - step() must never raise (see NOT_SOLVER_FAILURES)
            if isinstance(exc, NOT_SOLVER_FAILURES):
                raise
            self.fallbacks += 1
            return self._fallback(xi, base, u_offset_n, f"fallback:{exc}"[:80], t0, region=region, innovation=innovation,
                                  tail_bound_n=tail_bound_n)

    def solve_problem(self) -> str:
        """Solve the compiled problem for its parameters' current values; cvxpy's status (may raise SolverError)."""
        p = self.params
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            self._prob.solve(
                solver=cp.CLARABEL,
                max_iter=p.solver_max_iter,
                tol_gap_abs=p.solver_tol,
                tol_gap_rel=p.solver_tol,
                tol_feas=p.solver_tol,
                time_limit=p.solver_time_limit_s,
                **self.solver_options,
            )
        return str(self._prob.status)

    def polish_move(self, free: NDArray[np.float64], b: NDArray[np.float64], phi: NDArray[np.float64], gamma: float,
                    lo: float, hi: float) -> float:
        """The first move (scaled) that minimises the first-step bound for the solver's (Phi, gamma).

        At the optimum, eq (11) reads stage + r du^2 + xi1(du)' P xi1(du) <= gamma with P = gamma Phi^-1 and
        xi1 = free + b du: a convex scalar quadratic J(du). gamma is flat in du to first order, so an
        interior-point solver fixes du only to ~sqrt(tol); the minimiser of J on [lo, hi] satisfies eq (11) with
        the same (Phi, Y, gamma) (J(du*) <= J(du_solver) <= gamma), so it is an optimal first move too, and
        unique: every solver of the problem returns it to the accuracy of Phi (docs/CONTROLLER.md 9.4).
        """
        p = gamma * np.linalg.inv(0.5 * (phi + phi.T))
        pb = p @ b
        c2 = float(b @ pb)
        c1 = float(free @ pb)
        return min(max(-c1 / (self.r + c2), lo), hi)

    def psi_of(self, phi: NDArray[np.float64], y: NDArray[np.float64]) -> NDArray[np.float64]:
        """The feedback law Psi = Y Phi^-1 of a solve, back in xi coordinates."""
        return np.linalg.solve(phi.T, y.T).T @ self.T

    def _accept(self, base: float, psi: NDArray[np.float64], du: float, gamma: float, t0: float) -> MpcStep:
        """The result of a solve, which becomes the last feasible law; ValueError if it is not finite."""
        if not (math.isfinite(du) and math.isfinite(gamma) and np.all(np.isfinite(psi))):
            raise ValueError("non-finite solution")
        self.last_psi = psi
        self.solves += 1
        return MpcStep(base + du, psi, gamma, "optimal", (time.perf_counter() - t0) * 1e3)

    def _fallback(self, xi: NDArray[np.float64], base: float, u_offset_n: float, why: str, t0: float, *,
                  region: int = 1, innovation: NDArray[np.float64] | None = None, tail_bound_n: float = 0.0) -> MpcStep:
        """The move when the solve failed: ``fallback_law``'s for this state if set and finite, else the last
        feasible tail law, clamped to the first move's bound."""
        if self.fallback_law is not None and innovation is not None:
            law = self.fallback_law.step(xi, region, innovation=innovation, u_offset_n=u_offset_n, tail_bound_n=tail_bound_n)
            if not law.fallback and math.isfinite(law.du):
                return MpcStep(law.du, self.last_psi, float("nan"), why, (time.perf_counter() - t0) * 1e3)
        x = np.where(np.isfinite(xi), xi, 0.0)
        du = float((self.last_psi @ x)[0])
        delta = base + du if math.isfinite(du) else 0.0
        u_max = self.params.u_max_n
        delta = min(max(delta, -u_max - u_offset_n), u_max - u_offset_n)
        if not math.isfinite(delta):
            delta = 0.0
        return MpcStep(delta, self.last_psi, float("nan"), why, (time.perf_counter() - t0) * 1e3)


def design_qmm(variant: Variant, tm: TrackingModel, params: MpcParams | None = None, *,
               solver_options: Mapping[str, Any] | None = None) -> QmmController:
    """Build the controller offline (cvxpy problem compiled on a first solve).

    ``solver_options``: further Clarabel settings passed to every solve (e.g. ``{"equilibrate_enable": False}``).
    """
    if variant not in ("qmm-du", "qmm-u", "kothare"):
        raise ValueError(f"unknown LMI-MPC variant {variant!r}")
    ctl = QmmController(variant, tm, params if params is not None else MpcParams(), solver_options=solver_options)
    # Compile once now, so the first online step is not the slow one.
    ctl.step(np.zeros(ctl.n), 1, innovation=np.zeros(tm.n_states), u_offset_n=0.0, tail_bound_n=1.0)
    ctl.reset()
    return ctl

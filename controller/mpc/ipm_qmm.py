"""The qmm-du step by a small dedicated primal-dual interior-point method (``qmm-du-ipm``).

Same problem and optimum as ``QmmController("qmm-du", ...)`` (the cvxpy
reference in ``sinusim.controller.mpc.qmm``): the same LMIs, written once in the
standard LMI form

    minimise c'x  subject to  S(x) = F0(theta) + sum_i x_i F_i >= 0,

with x = (upper triangle of Phi, Y, gamma, du) (m = n(n+1)/2 + n + 2 = 22
for n = 5) and S block-diagonal: the three (3n+1)-square vertex LMIs, the
(n+3)-square LMI (11), the tail bound (15) with its slack X fixed to
u_tail^2 (exact, see ``sinusim.controller.mpc.fast_qmm``), eq (13) and the two bounds on
du (1x1 blocks). The blocks are packed into ``nb`` bins of one size
N = 3n+1 (unused diagonal set to the constant 1), so that every block
operation of an iteration is one batched numpy call. Only F0 depends on the
tick (theta = next free state, sqrt(stage), du bounds, u_tail^2); its affine
map and the F_i are built offline, per current region.

eq (13) (gamma I >= eps Phi) alone would need a fifth bin, and it is implied
by the other LMIs for eps <= 1 (MpcParams allows no more): with P = gamma
Phi^-1 and K = Y Phi^-1, the middle-region vertex LMI is P >= (A+BK)'P(A+BK)
+ Q + r K'K, so P >= P_K >= P_lqr (the cost of a stabilising K is at least
the LQR cost), and P_lqr = I in the balanced coordinates (T is its Cholesky
factor), so Phi <= gamma I. The problem is therefore solved without it; the
solution is checked against it (optimal for a relaxation and feasible means
optimal), and should the check fail, numerically or with eps > 1, the full
problem is solved. Exact either way.

The solver (``_ipm``) is an infeasible-start path-following method with the
HKM direction and Mehrotra's predictor-corrector:

* Schur complement M_ij = tr(F_i S^-1 F_j Z) = <H_i, H_j>, H_i = L^-1 F_i R
  (S = L L', Z = R R'): M = H H' is symmetric positive definite by
  construction, built with two batched matmuls and one gemm;
* exact step lengths from the smallest eigenvalues of L^-1 dS L^-T and
  R^-1 dZ R^-T (one batched eigvalsh for both); the predictor, which only
  sets the centring parameter, reuses the last iteration's;
* per tick, a diagonal congruence brings the state-dependent bounds to 1;
* solved means the tolerance met and the polished first move (``polish_move``, what ``step`` returns)
  changed by at most ``MOVE_TOL_N`` in the last iteration, or the tolerance held for ``MOVE_EXTRA_IT``
  more iterations (where the move is not settling, e.g. eq (13) binding): the move is far more sensitive
  than gamma (on recorded states it still moved by 1e-4 N at gap 1e-9) and converges linearly at the end;
* a fixed iteration cap and a wall-time limit; ``step`` never raises and
  falls back (``QmmController._fallback``) if the solve is not accepted;
* warm start (``warm_start``, on by default): each solve starts from the last
  accepted solve's iterate (x, S, Z) with S and Z shifted by ``WARM_SHIFT`` I
  into the cone's interior; the infeasible-start method accepts any such
  point, and the problem and stopping test are unchanged, so the optimum is
  the same to the tolerance. A warm solve that is not accepted is retried
  from the cold start; ``reset`` forgets the iterate.

The iterations run compiled (``sinusim.controller.mpc.ipm_kernel``, numba, without the
GIL) when numba imports, else, with a logged warning, in numpy
(``_iterate_numpy`` in ``sinusim.controller.mpc.ipm_iterations``, the reference implementation of the same loop; also
used while ``profile`` is set, for its phase timers). Both start from the
same data (``_scaled``) and end in the same acceptance test (``_ipm``).

As in the reference, the data are divided by |T xi|^2 (all LMIs are
homogeneous of degree 2 in the state) so that gamma is of order one.
"""

from __future__ import annotations

import functools
import importlib
import logging
import math
import time
import warnings
from dataclasses import dataclass, field
from types import ModuleType
from typing import Any

import numpy as np
from numpy.typing import NDArray

from sinusim.controller.models.tracking import TrackingModel
from sinusim.controller.mpc.fast_qmm import DirectQmmController
from sinusim.controller.mpc.ipm_iterations import COLD_STARTS, MOVE_EXTRA_IT, MOVE_TOL_N, START, WARM_SHIFT, NumpyIterations
from sinusim.controller.mpc.qmm import MpcParams

Array = NDArray[np.float64]
UArray = NDArray[np.uint64]
_log = logging.getLogger(__name__)


@dataclass
class IpmStats:
    """Counters of the last solve.

    Attributes
    ----------
    iterations : int
        Newton steps taken (both passes when eq (13) had to be added).
    status : str
        ``solved``, ``inaccurate`` (a looser tolerance met at the cap), ``max_iter``, ``time_limit`` or ``numerical``.
    pinf, dinf, gap : float
        Final relative primal and dual infeasibility and relative duality gap.
    full : bool
        Whether eq (13) had to be added (second pass).
    phase_s : dict
        Wall time per phase [s], filled only when ``IpmQmmController.profile`` is set.
    """

    iterations: int = 0
    status: str = "none"
    pinf: float = math.nan
    dinf: float = math.nan
    gap: float = math.nan
    full: bool = False
    phase_s: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class _PackedLmi:
    """S(x, theta) = f0c + f0t theta + x @ fmat for each region, packed in nb bins of N x N.

    Also, for the compiled kernel, the diagonal blocks of the bins (the padding as 1 x 1 blocks)
    and F_i sparse per block (see ``sinusim.controller.mpc.ipm_kernel.solve``).
    """

    nb: int
    N: int
    f0c: tuple[Array, ...]  # (nb N N,)
    f0t: tuple[Array, ...]  # (nb N N, n_theta)
    fmat: tuple[Array, ...]  # (m, nb N N)
    fcat: tuple[Array, ...]  # (nb, N, m N): [F_1 ... F_m] side by side, for L^-1 [F_1 ... F_m]
    rows: tuple[int, int, int]  # flat packed row of the tail bound's u_tail^2 entry, of u_hi - du, of du - u_lo
    with_eq13: bool
    blk: UArray  # (n_blocks, 3): bin, offset, size
    fptr: tuple[UArray, ...]  # (n_blocks m + 1,): block j's entries of F_i are fptr[j m + i] : fptr[j m + i + 1]
    fp: tuple[UArray, ...]  # (nnz,): row in the block
    fq: tuple[UArray, ...]  # (nnz,): column in the block
    fv: tuple[Array, ...]  # (nnz,): value


class IpmQmmController(NumpyIterations, DirectQmmController):
    """The qmm-du step solved by a dedicated SDP interior-point method (numba kernel, or numpy).

    Build with ``design_ipm_qmm``. Reuses the reference's vertices, balancing
    transform T, weights, ``reset`` and fallback.

    Attributes
    ----------
    m : int
        Number of scalar decision variables.
    iterations : int
        Interior-point iterations of the last solve.
    stats : IpmStats
        Details of the last solve.
    profile : bool
        Time the phases of each iteration (into ``stats.phase_s``); off by default. Runs the numpy path.
    compiled : bool
        Whether the iterations run in the numba kernel (asked for and numba available).
    compile_s : float
        Wall time of ``warm_up`` [s]: compiling the kernel, or loading it from numba's cache.
    warm_start : bool
        Start each solve from the last accepted one (see the module docstring).
    move_tol_n : float
        The stopping test's bound on the last change of the polished move [N] (``MOVE_TOL_N``; inf: off).
    """

    def __init__(
        self, tm: TrackingModel, params: MpcParams, *, max_iter: int = 40, tol: float | None = None, time_limit_s: float | None = None,
        compiled: bool = True, warm_start: bool = True, move_tol_n: float = MOVE_TOL_N,
    ) -> None:
        self.warm_start = warm_start
        self.move_tol_n = move_tol_n
        self._warm: dict[bool, tuple[bool, Array]] = {}  # per packing: (compiled, x) of the last accepted solve
        self._sz_warm: dict[bool, Array] = {}  # per packing: the numpy path's last [S; Z]
        self.max_iter = int(min(max_iter, params.solver_max_iter))
        self.tol = float(params.solver_tol if tol is None else tol)
        self.time_limit_s = params.solver_time_limit_s if time_limit_s is None else time_limit_s
        self.profile = False
        self.compiled = compiled and _kernel() is not None
        self.compile_s = 0.0
        super().__init__("qmm-du", tm, params)

    # -- offline --------------------------------------------------------------
    def _build(self) -> None:
        n = self.n
        self._iu, self._ju = np.triu_indices(n)
        self._n_phi = len(self._iu)
        self._i_y = self._n_phi
        self._i_gamma = self._i_y + n
        self._i_du = self._i_gamma + 1
        self.m = self._i_du + 1
        self._n_theta = n + 4  # free (n), sqrt(stage), u_lo, u_hi, u_tail^2
        self._e_t_inv = np.linalg.inv(self.T)[n - 1]  # u(k-1) - u_s = e T^-1 zeta
        self._c = np.zeros(self.m)
        self._c[self._i_gamma] = 1.0  # minimise gamma
        self._relaxed = self._pack(with_eq13=False)
        self._full = self._pack(with_eq13=True)
        self._work: dict[bool, Any] = {}  # ipm_kernel.Workspace per packing (by with_eq13)
        if self.compiled:
            ws = _kernel().Workspace  # type: ignore[union-attr]
            for lmi in (self._relaxed, self._full):
                self._work[lmi.with_eq13] = ws.empty(lmi.nb, lmi.N, self.m, max(len(v) for v in lmi.fv))
        self._theta = np.zeros(self._n_theta)
        self._mv = np.zeros(6 + 2 * n)  # the move data: r, lo, hi, N per unit, move_tol_n, MOVE_EXTRA_IT, free, b
        self._mw = np.zeros((n + 2, n))
        self._inn = np.zeros(n)
        self.iterations = 0
        self.stats = IpmStats()

    def _blocks(self, region: int, x: Array, theta: Array) -> list[Array]:
        """The reference's LMI blocks at (x, theta), each affine in both; eq (13) last."""
        n, rs = self.n, math.sqrt(self.r)
        phi, y, gamma, du = self._unpack(x)
        free, s_sqrt, u_lo, u_hi, u2 = theta[:n], theta[n], theta[n + 1], theta[n + 2], theta[n + 3]
        z, zc = np.zeros((n, n)), np.zeros((n, 1))
        out = []
        for a, b in zip(self.A_v, self.B_v):  # vertex LMIs, the reference's 4x4 block form
            s = a @ phi + b @ y
            out.append(
                np.block(
                    [
                        [phi, s.T, phi @ self.q_sqrt, rs * y.T],
                        [s, phi, z, zc],
                        [self.q_sqrt @ phi, z, gamma * np.eye(n), zc],
                        [rs * y, zc.T, zc.T, np.array([[gamma]])],
                    ]
                )
            )
        nxt = (free + self.B_v[region][:, 0] * du)[None, :]  # eq (11)
        v = np.array([[s_sqrt, rs * du]])
        out.append(np.block([[np.ones((1, 1)), nxt, v], [nxt.T, phi, np.zeros((n, 2))], [v.T, np.zeros((2, n)), gamma * np.eye(2)]]))
        g = (self._e_t_inv @ phi)[None, :] + y  # tail input bound, eq (15), X = u_tail^2
        out.append(np.block([[np.array([[u2]]), g], [g.T, phi]]))
        out.append(np.array([[u_hi - du]]))
        out.append(np.array([[du - u_lo]]))
        out.append(gamma * np.eye(n) - self.params.epsilon * phi)  # eq (13)
        return out

    def _pack(self, *, with_eq13: bool) -> _PackedLmi:
        """Bins (first fit, largest first) and the affine data, by exact evaluation at unit vectors."""
        m, nt = self.m, self._n_theta
        x0, t0 = np.zeros(m), np.zeros(nt)
        sizes = [b.shape[0] for b in self._blocks(0, x0, t0)][: None if with_eq13 else -1]
        nn = max(sizes)
        used: list[int] = []
        place = [(0, 0)] * len(sizes)
        for k in sorted(range(len(sizes)), key=lambda k: -sizes[k]):
            j = next((j for j, u in enumerate(used) if u + sizes[k] <= nn), len(used))
            if j == len(used):
                used.append(0)
            place[k] = (j, used[j])
            used[j] += sizes[k]
        nb = len(used)

        def packed(region: int, x: Array, theta: Array) -> Array:
            out = np.zeros((nb, nn, nn))
            for j, u in enumerate(used):
                out[j, np.arange(u, nn), np.arange(u, nn)] = 1.0  # constant padding
            for blk, (j, off) in zip(self._blocks(region, x, theta), place):  # without eq (13): zip drops it
                k = blk.shape[0]
                out[j, off : off + k, off : off + k] = blk
            return out

        # Diagonal blocks, bin by bin: the LMIs and the padding (1 x 1 each).
        blk = sorted([(j, off, sizes[k]) for k, (j, off) in enumerate(place)] + [(j, u, 1) for j in range(nb) for u in range(used[j], nn)])
        f0c, f0t, fmat, fcat = [], [], [], []
        fptr, fp, fq, fv = [], [], [], []
        for region in range(len(self.A_v)):
            f0 = packed(region, x0, t0)
            fi = np.stack([packed(region, e, t0) - f0 for e in np.eye(m)])
            ft = np.stack([(packed(region, x0, e) - f0).ravel() for e in np.eye(nt)], axis=1)
            f0c.append(f0.ravel())
            f0t.append(ft)
            fmat.append(np.ascontiguousarray(fi.reshape(m, -1)))
            fcat.append(np.ascontiguousarray(fi.transpose(1, 2, 0, 3).reshape(nb, nn, m * nn)))
            ptr, ps, qs, vs = [0], [], [], []
            for j, off, k in blk:
                for i in range(m):
                    sub = fi[i, j, off : off + k, off : off + k]
                    p, q = np.nonzero(sub)
                    ps.append(p)
                    qs.append(q)
                    vs.append(sub[p, q])
                    ptr.append(ptr[-1] + len(p))
            if ptr[-1] != np.count_nonzero(fi):  # every F_i is block-diagonal by construction
                raise AssertionError("F_i has entries outside the packed blocks")
            fptr.append(np.array(ptr, dtype=np.uint64))  # unsigned: see controller.ipm_kernel
            fp.append(np.concatenate(ps).astype(np.uint64))
            fq.append(np.concatenate(qs).astype(np.uint64))
            fv.append(np.concatenate(vs).astype(np.float64))
        rows = tuple(place[k][0] * nn + place[k][1] for k in (4, 5, 6))  # see _blocks
        return _PackedLmi(nb, nn, tuple(f0c), tuple(f0t), tuple(fmat), tuple(fcat), rows, with_eq13,  # type: ignore[arg-type]
                          np.array(blk, dtype=np.uint64), tuple(fptr), tuple(fp), tuple(fq), tuple(fv))

    def _unpack(self, x: Array) -> tuple[Array, Array, float, float]:
        n = self.n
        phi = np.zeros((n, n))
        phi[self._iu, self._ju] = x[: self._n_phi]
        phi = phi + np.triu(phi, 1).T
        return phi, x[self._i_y : self._i_gamma].reshape(1, n), float(x[self._i_gamma]), float(x[self._i_du])

    def reset(self) -> None:
        """Forget the last feasible law, the counters and the warm-start iterate."""
        super().reset()
        self._warm.clear()
        self._sz_warm.clear()

    # -- the solver -----------------------------------------------------------
    def _ipm(self, lmi: _PackedLmi, region: int, theta: Array, deadline: float, st: IpmStats) -> Array:
        """Solve one packed problem for ``theta``; return x (raise ValueError unless accepted)."""
        f0, d = self._scaled(lmi, region, theta)
        compiled = self.compiled and not self.profile
        last = self._warm.pop(lmi.with_eq13, None)
        x0 = last[1] if self.warm_start and last is not None and last[0] == compiled else None
        starts = list(COLD_STARTS)
        start = starts.pop(0)
        while True:
            if compiled:
                x, status = self._iterate_compiled(lmi, region, f0, d, deadline, st, x0, start)
            else:
                x, status = self._iterate_numpy(lmi, region, f0, d, deadline, st, x0, start)
            if status == "numerical" and max(st.pinf, st.dinf, st.gap) <= self.tol:
                status = "solved"  # the tolerance held; the move could not be refined further
            elif status in ("max_iter", "time_limit", "numerical") and _almost_solved(st, self.tol):
                status = "inaccurate"  # a looser tolerance met at the cap or at a breakdown
            if status in ("solved", "inaccurate") or status == "time_limit" or (x0 is None and (status != "numerical" or not starts)):
                break
            if x0 is None:  # a cold start that broke down: from the next starting point
                start = starts.pop(0)
            x0 = None  # a warm start that failed: once more from the cold start
        st.status = status
        if status in ("solved", "inaccurate", "time_limit"):
            # A solve cut at the deadline still leaves an interior iterate (with the workspace's S and Z): the next
            # tick continues from it, where a cold start would take longer still and time out again.
            self._warm[lmi.with_eq13] = (compiled, x.copy())
        if status not in ("solved", "inaccurate"):
            raise ValueError(f"ipm {status} after {st.iterations} it")
        return x

    def _scaled(self, lmi: _PackedLmi, region: int, theta: Array) -> tuple[Array, Array]:
        """F0(theta) (flat, before the congruence) and the congruence's diagonal d (flat)."""
        # Diagonal congruence D S D (same feasible set): the tail bound's u_tail^2 and the du
        # bounds become 1 (they grow as 1/|T xi| for small states), so that the start
        # S = Z = START I fits every block. Measured on the recorded states: the p99 of the
        # iteration count fell from 20 to 14 (max 26 to 14), and the state at rest now solves.
        n = self.n
        f0 = lmi.f0c[region] + lmi.f0t[region] @ theta
        d = np.ones(lmi.nb * lmi.N)
        d[lmi.rows[0]] = 1.0 / math.sqrt(max(theta[n + 3], 1e-12))
        d[lmi.rows[1]] = 1.0 / math.sqrt(max(abs(theta[n + 2]), 1.0))
        d[lmi.rows[2]] = 1.0 / math.sqrt(max(abs(theta[n + 1]), 1.0))
        return f0, d

    def _iterate_compiled(self, lmi: _PackedLmi, region: int, f0: Array, d: Array, deadline: float, st: IpmStats,
                          x0: Array | None, start: float = START) -> tuple[Array, str]:
        """The loop of ``_iterate_numpy`` in ``sinusim.controller.mpc.ipm_kernel`` (compiled, GIL released); (x, status).

        Warm (``x0`` given): S and Z are the workspace's, where the last solve left them.
        """
        k = _kernel()
        assert k is not None
        ws = self._work[lmi.with_eq13]
        nb, nn = lmi.nb, lmi.N
        x = np.zeros(self.m) if x0 is None else x0.copy()
        code = k.solve(f0.reshape(nb, nn, nn), d.reshape(nb, nn), self._c, lmi.blk, lmi.fptr[region], lmi.fp[region], lmi.fq[region],
                       lmi.fv[region], ws.mats, ws.xh, ws.mc, ws.mm, ws.vecs, ws.e32, ws.first, ws.cand, ws.fvs, ws.fidx, ws.act, x, self._mv,
                       self._mw, ws.out, self.max_iter, self.tol,
                       start if x0 is None else WARM_SHIFT, x0 is not None, k.now() + (deadline - time.perf_counter()))
        st.iterations += int(ws.out[0])
        st.pinf, st.dinf, st.gap = float(ws.out[1]), float(ws.out[2]), float(ws.out[3])
        return x, str(k.STATUS[code])

    def warm_up(self) -> None:
        """Compile the kernel, or load it from numba's on-disk cache, by one solve outside the loop.

        Should that fail (not a rejected solve: an error of numba's), warn and iterate in numpy.
        Sets ``compile_s``.
        """
        if not self.compiled:
            return
        t0 = time.perf_counter()
        free = np.zeros(self.n)
        free[0] = 1.0
        kw = {"stage_sqrt": 1.0, "du_lo": -1.0, "du_hi": 1.0, "tail_bound_n": 1.0}
        saved = self.time_limit_s
        self.time_limit_s = math.inf  # the first call compiles: the solve itself must not time out
        try:
            self.solve_lmi(free, 1, **kw)  # type: ignore[arg-type]
        except ValueError:
            pass  # compiled all the same
        except Exception as exc:  # noqa: BLE001 - numba's typing or lowering errors
            _log.warning("qmm-du-ipm: numba kernel failed to compile (%s: %s); iterating in numpy", type(exc).__name__, exc)
            self.compiled = False
        finally:
            self.time_limit_s = saved
        self.compile_s = time.perf_counter() - t0

    # -- online ---------------------------------------------------------------
    def solve_lmi(
        self, free: Array, region: int, *, stage_sqrt: float, du_lo: float, du_hi: float, tail_bound_n: float, move_unit: float = 1.0,
    ) -> tuple[Array, Array, float, float]:
        """Solve for given (scaled) data; arguments and result as ``FastQmmController.solve_lmi``.

        Raises ValueError unless the solve is accepted.
        """
        n, th = self.n, self._theta
        th[:n] = free
        th[n], th[n + 1], th[n + 2], th[n + 3] = stage_sqrt, du_lo, du_hi, tail_bound_n**2
        mv = self._mv
        mv[:6] = self.r, du_lo, du_hi, move_unit, self.move_tol_n, MOVE_EXTRA_IT
        mv[6 : 6 + n], mv[6 + n :] = free, self.B_v[region][:, 0]
        st = IpmStats()
        self.stats = st
        deadline = time.perf_counter() + self.time_limit_s
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)  # NaN from a failed Cholesky is handled
                x = self._ipm(self._relaxed, region, th, deadline, st)
                phi, y, gamma, du = self._unpack(x)
                # eq (13) holds at the relaxed optimum (to the tolerance): it is the full optimum.
                if np.linalg.eigvalsh(gamma * np.eye(n) - self.params.epsilon * phi)[0] < -self.tol * (1.0 + abs(gamma)):
                    st.full = True
                    x = self._ipm(self._full, region, th, deadline, st)
                    phi, y, gamma, du = self._unpack(x)
        finally:
            self.iterations = st.iterations
        return phi, y, gamma, du


#: The reference's acceptance of an inexact point: cvxpy accepts Clarabel's ``AlmostSolved``
#: (optimal_inaccurate), whose reduced tolerances are these (feasibility, gap); used here when the
#: iterations stop (cap, wall time or a breakdown near the optimum, seen on plunge states).
REDUCED_TOL_FEAS = 1e-4
REDUCED_TOL_GAP = 5e-5


def _almost_solved(st: IpmStats, tol: float) -> bool:
    return max(st.pinf, st.dinf) <= max(100.0 * tol, REDUCED_TOL_FEAS) and st.gap <= max(100.0 * tol, REDUCED_TOL_GAP)


@functools.cache
def _kernel() -> ModuleType | None:
    """``sinusim.controller.mpc.ipm_kernel``, or None (warned once) where numba cannot be imported."""
    try:
        ipm_kernel = importlib.import_module("sinusim.controller.mpc.ipm_kernel")
    except Exception as exc:  # noqa: BLE001 - ImportError, or numba/llvmlite failing to load here
        _log.warning("qmm-du-ipm: numba kernel unavailable (%s: %s); iterating in numpy (slower)", type(exc).__name__, exc)
        return None
    return ipm_kernel


def design_ipm_qmm(
    tm: TrackingModel, params: MpcParams | None = None, *, max_iter: int = 40, tol: float | None = None, time_limit_s: float | None = None,
    compiled: bool = True, warm_start: bool = True, move_tol_n: float = MOVE_TOL_N,
) -> IpmQmmController:
    """Build the packed LMI data offline and compile (or load) the kernel; ``tol`` and ``time_limit_s`` default to
    ``params.solver_tol`` and ``params.solver_time_limit_s`` (gap and feasibility tolerance, as the reference's Clarabel).

    ``compiled=False``: iterate in numpy (the reference implementation); ``warm_start=False``: every solve
    from the fixed starting point; ``move_tol_n``: see ``IpmQmmController``.
    """
    ctl = IpmQmmController(tm, params if params is not None else MpcParams(), max_iter=max_iter, tol=tol, time_limit_s=time_limit_s,
                           compiled=compiled, warm_start=warm_start, move_tol_n=move_tol_n)
    ctl.warm_up()
    ctl.step(np.zeros(ctl.n), 1, innovation=np.zeros(tm.n_states), u_offset_n=0.0, tail_bound_n=1.0)
    ctl.reset()
    return ctl

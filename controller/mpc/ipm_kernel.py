"""The iterations of the qmm-du interior-point method, compiled with numba (``sinusim.controller.mpc.ipm_qmm``).

``solve`` runs the loop of ``IpmQmmController._iterate_numpy`` step for step
(same starting point, residuals, HKM direction, Mehrotra predictor-corrector,
exact step lengths, fraction to the boundary, stopping tests, iteration cap
and wall-time limit) in one nopython call that does not hold the GIL. Only the
order of the floating-point sums differs, and the operations skip what is
zero by construction:

* every matrix is block-diagonal (the LMI blocks packed in a bin, and the
  padding diagonal as 1 x 1 blocks), so each operation runs block by block;
* F_i is stored sparse per block, so F(x), F'(W) and H_i = L^-1 F_i R cost
  the nonzeros, and M = H H' only the variables present in the block;
* Cholesky factors and their inverses are lower triangular.

Loops are written with the long index innermost over contiguous memory and
unsigned indices, so LLVM vectorises them without reassociating sums
(``fastmath=False``); products of whole 16 x 16 bins and the Gram matrix of
each block's H_i go to BLAS. The step lengths use LAPACK's ``eigvalsh`` on
whole bins, in single precision under the same rule as the numpy path (its
rounding shows in the result), but only on the bins that can decide the step
(``_max_steps``). The wall clock is
``clock_gettime(CLOCK_MONOTONIC)`` called from compiled code (``now`` reads
the same clock from Python). All arrays come from ``Workspace``, allocated
once per packing; the kernel writes only inside the blocks, so what lies
outside stays zero.

Compiled on first call and cached on disk (``cache=True``): a second process
loads the machine code instead of compiling.
"""

from __future__ import annotations

import ctypes
import math
import time
from dataclasses import dataclass

import llvmlite.binding as llvm
import numba
import numpy as np
from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic
from numpy.typing import NDArray

Array = NDArray[np.float64]
UArray = NDArray[np.uint64]

_JIT = {"cache": True, "fastmath": False, "nogil": True}
U0, U1, U2 = np.uint64(0), np.uint64(1), np.uint64(2)

#: Status codes returned by ``solve`` (their names as in ``IpmStats.status``).
STATUS = ("solved", "max_iter", "time_limit", "numerical")
SOLVED, MAX_ITER, TIME_LIMIT, NUMERICAL = range(4)

# Slots of Workspace.mats, each (nb, N, N).
S, Z, DS, DZ, L, R, LI, RI, SINV, SRZ, RP, W, FDX, T1, T2, BS, BZ, F0, G = range(19)
N_SLOTS = 19

if ctypes.sizeof(ctypes.c_long) != 8:  # the intrinsic below reads struct timespec as two int64
    raise ImportError("ipm_kernel needs a 64-bit platform")
_CLOCK = int(time.CLOCK_MONOTONIC)
# Resolve the libc symbol for code compiled now and for code loaded from the cache.
llvm.add_symbol("clock_gettime", ctypes.cast(ctypes.CDLL(None).clock_gettime, ctypes.c_void_p).value)


def now() -> float:
    """The clock that ``solve`` compares its deadline with [s]."""
    return time.clock_gettime(_CLOCK)


@intrinsic
def _monotonic(typingctx):  # type: ignore[no-untyped-def]  # numba's intrinsic protocol
    """clock_gettime(CLOCK_MONOTONIC) in seconds, from nopython code without the GIL."""

    def codegen(context, builder, sig, args):  # type: ignore[no-untyped-def]
        i32, i64, f64 = ir.IntType(32), ir.IntType(64), ir.DoubleType()
        fn = cgutils.get_or_insert_function(builder.module, ir.FunctionType(i32, [i32, i64.as_pointer()]), "clock_gettime")
        ts = cgutils.alloca_once(builder, i64, size=2)
        builder.call(fn, [ir.Constant(i32, _CLOCK), ts])
        sec = builder.sitofp(builder.load(ts), f64)
        nsec = builder.sitofp(builder.load(builder.gep(ts, [ir.Constant(i32, 1)])), f64)
        return builder.fadd(sec, builder.fmul(nsec, ir.Constant(f64, 1e-9)))

    return types.float64(), codegen


@dataclass
class Workspace:
    """Preallocated arrays of one packing (nb bins of N x N, m variables, nnz stored entries)."""

    mats: Array  # (N_SLOTS, nb, N, N)
    xh: Array  # (m N N,): H_i of one block, one k x k matrix per present variable
    mc: Array  # (m m,): H H' of one block, over its variables
    mm: Array  # (2, m, m): M and its Cholesky factor
    vecs: Array  # (3, m): right-hand side, dx, forward-substitution result
    e32: NDArray[np.float32]  # (N, N): a bin in single precision, for eigvalsh
    first: UArray  # (2,): the bins that held the least eigenvalue of the last step, for S and Z
    cand: Array  # (nb,): 1 for a bin that may hold the least eigenvalue
    fvs: Array  # (nnz,): the scaled entries of F
    fidx: UArray  # (nnz,): their flat indices in an (nb, N, N) stack
    act: UArray  # (m,): the variables present in a block
    out: Array  # (4,): iterations, pinf, dinf, gap

    @classmethod
    def empty(cls, nb: int, nn: int, m: int, nnz: int) -> Workspace:
        """Zeroed arrays (``solve`` relies on zeros outside the blocks)."""
        return cls(np.zeros((N_SLOTS, nb, nn, nn)), np.zeros(m * nn * nn), np.zeros(m * m), np.zeros((2, m, m)), np.zeros((3, m)),
                   np.zeros((nn, nn), np.float32), np.zeros(2, np.uint64), np.zeros(nb), np.zeros(nnz),
                   np.zeros(nnz, np.uint64), np.zeros(m, np.uint64), np.zeros(4))


# -- dense block helpers: a, b, out are (N, N) bins, the block is [o, o + k) ---------------------------
# Indices are uint64 throughout: numba wraps negative signed indices, and that select keeps LLVM from
# vectorising the loops (measured 3x on a 16 x 16 product). Hence U1 rather than 1 in index sums.
@numba.njit(**_JIT)
def _chol(a: Array, lo: Array, o: np.uint64, k: np.uint64, shift: float) -> bool:
    """Lower Cholesky factor of the block of ``a - shift I`` into ``lo``; False unless positive definite.

    Built as U = L' row by row in lo's upper triangle (each row an axpy over contiguous memory,
    which vectorises; the dot-product form does not), then transposed. ``a`` symmetric.
    """
    end = o + k
    for j in range(o, end):
        s = a[j, j] - shift
        for t in range(o, j):
            s -= lo[t, j] * lo[t, j]
        if not s > 0.0:  # also NaN
            return False
        djj = math.sqrt(s)
        lo[j, j] = djj
        for i in range(j + U1, end):
            lo[j, i] = a[j, i]
        for t in range(o, j):
            c = lo[t, j]
            for i in range(j + U1, end):
                lo[j, i] -= c * lo[t, i]
        r = 1.0 / djj
        for i in range(j + U1, end):
            lo[j, i] *= r
    for j in range(o, end):
        for i in range(j + U1, end):
            lo[i, j] = lo[j, i]
            lo[j, i] = 0.0
    return True


@numba.njit(**_JIT)
def _trinv(lo: Array, li: Array, o: np.uint64, k: np.uint64) -> bool:
    """li = lo^-1 on the block (both lower); row i is (e_i - sum_t lo_it li_t) / lo_ii. False unless finite."""
    ok = True
    for i in range(o, o + k):
        for j in range(o, i + U1):
            li[i, j] = 0.0
        li[i, i] = 1.0
        for t in range(o, i):
            c = lo[i, t]
            for j in range(o, t + U1):
                li[i, j] -= c * li[t, j]
        r = 1.0 / lo[i, i]
        for j in range(o, i + U1):
            li[i, j] *= r
            ok = ok and math.isfinite(li[i, j])
    return ok


@numba.njit(**_JIT)
def _ltl(li: Array, out: Array, o: np.uint64, k: np.uint64) -> None:
    """out = li' li on the block (li lower): S^-1 from L^-1."""
    if o == U0 and k == np.uint64(li.shape[0]):
        np.dot(li.T, li, out)
        return
    for a in range(o, o + k):
        for b in range(o, o + k):
            out[a, b] = 0.0
    for t in range(o, o + k):
        for a in range(o, t + U1):
            c = li[t, a]
            for b in range(o, t + U1):
                out[a, b] += c * li[t, b]


@numba.njit(**_JIT)
def _mm(a: Array, b: Array, out: Array, o: np.uint64, k: np.uint64, lower_a: bool) -> None:
    """out = a b on the block; ``lower_a``: a is lower triangular (its zeros skipped).

    A block filling its bin goes to BLAS (half the time of the loop at 16 x 16).
    """
    if o == U0 and k == np.uint64(a.shape[0]):
        np.dot(a, b, out)
        return
    for i in range(o, o + k):
        for j in range(o, o + k):
            out[i, j] = 0.0
        for t in range(o, i + U1 if lower_a else o + k):
            c = a[i, t]
            for j in range(o, o + k):
                out[i, j] += c * b[t, j]


@numba.njit(**_JIT)
def _congruence(li: Array, d: Array, tmp: Array, tmp2: Array, out: Array, o: np.uint64, k: np.uint64) -> None:
    """out = li d li' on the block (li lower, d symmetric), as li (li d)'."""
    if o == U0 and k == np.uint64(li.shape[0]):
        np.dot(li, d, tmp)
        np.dot(tmp, li.T, out)
        return
    _mm(li, d, tmp, o, k, True)
    for i in range(o, o + k):
        for j in range(o, o + k):
            tmp2[i, j] = tmp[j, i]
    _mm(li, tmp2, out, o, k, True)


# -- the affine map: CSR over (block, variable); entries local to the block ----------------------------
@numba.njit(**_JIT)
def _f_of(y: Array, blk: UArray, fptr: UArray, fidx: UArray, fvs: Array, out: Array) -> None:
    """out = sum_i y_i F_i (block entries only); fidx: each entry's flat index in the (nb, N, N) stack."""
    m = np.uint64(y.shape[0])
    flat = out.reshape(out.size)
    for j in range(np.uint64(blk.shape[0])):
        bb, o, k = blk[j, 0], blk[j, 1], blk[j, 2]
        for a in range(o, o + k):
            for b in range(o, o + k):
                out[bb, a, b] = 0.0
        for i in range(m):
            yi = y[i]
            for e in range(fptr[j * m + i], fptr[j * m + i + U1]):
                flat[fidx[e]] += fvs[e] * yi


@numba.njit(**_JIT)
def _f_adj(w: Array, blk: UArray, fptr: UArray, fidx: UArray, fvs: Array, out: Array) -> None:
    """out_i = <F_i, w>."""
    m = np.uint64(out.shape[0])
    flat = w.reshape(w.size)
    out[:] = 0.0
    for j in range(np.uint64(blk.shape[0])):
        for i in range(m):
            s = 0.0
            for e in range(fptr[j * m + i], fptr[j * m + i + U1]):
                s += fvs[e] * flat[fidx[e]]
            out[i] += s


@numba.njit(**_JIT)
def _dot_blocks(a: Array, b: Array, blk: UArray, alpha: float, da: Array, beta: float, db: Array) -> float:
    """<a + alpha da, b + beta db> over the blocks."""
    s = 0.0
    for j in range(np.uint64(blk.shape[0])):
        bb, o, k = blk[j, 0], blk[j, 1], blk[j, 2]
        for p in range(o, o + k):
            for q in range(o, o + k):
                s += (a[bb, p, q] + alpha * da[bb, p, q]) * (b[bb, p, q] + beta * db[bb, p, q])
    return s


# -- one iteration's pieces ----------------------------------------------------------------------------
@numba.njit(**_JIT)
def _schur(mats: Array, blk: UArray, fptr: UArray, fp: UArray, fq: UArray, fvs: Array, xh: Array, mc: Array,
           act: UArray, mmat: Array) -> None:
    """M = H H', H_i = L^-1 F_i R, accumulated block by block over the variables present."""
    m = np.uint64(mmat.shape[0])
    mmat[:, :] = 0.0
    g = mats[G, 0]
    nn = mats.shape[2]
    for j in range(np.uint64(blk.shape[0])):
        bb, o, k = blk[j, 0], blk[j, 1], blk[j, 2]
        kk = k * k
        full = o == U0 and k == np.uint64(nn)
        li, r = mats[LI, bb], mats[R, bb]
        na = U0
        for i in range(m):
            if fptr[j * m + i + U1] > fptr[j * m + i]:
                act[na] = i
                na += U1
        for ia in range(na):
            i = act[ia]
            for p in range(k):
                for q in range(k):
                    g[p, q] = 0.0
            for e in range(fptr[j * m + i], fptr[j * m + i + U1]):  # G = F_i R (R lower)
                p, q, v = fp[e], fq[e], fvs[e]
                for c in range(q + U1):
                    g[p, c] += v * r[o + q, o + c]
            if full:  # H_i = L^-1 G into xh[ia] (k x k): BLAS for a whole bin, else row by row
                np.dot(li, g, xh[ia * kk : (ia + U1) * kk].reshape((nn, nn)))
                continue
            for a in range(k):
                base = ia * kk + a * k
                for c in range(k):
                    xh[base + c] = 0.0
                for p in range(a + U1):
                    lv = li[o + a, o + p]
                    for c in range(k):
                        xh[base + c] += lv * g[p, c]
        if na == U0:
            continue
        hv = xh[: na * kk].reshape((int(na), int(kk)))
        mv = mc[: na * na].reshape((int(na), int(na)))
        np.dot(hv, hv.T, mv)  # BLAS: the Gram matrix of this block's H_i
        for ia in range(na):
            for ib in range(ia, na):
                mmat[act[ia], act[ib]] += mv[ia, ib]
    for i in range(m):
        for jj in range(i):
            mmat[i, jj] = mmat[jj, i]


@numba.njit(**_JIT)
def _direction(mats: Array, blk: UArray, fptr: UArray, fidx: UArray, fvs: Array, c: Array, lm: Array, vecs: Array) -> None:
    """HKM direction for the target in mats[W]: dx into vecs[1], [dS; dZ] into mats[DS], mats[DZ].

    M dx = F'w - c, dS = F(dx) + Rp, dZ = sym(w - Z - S^-1 F(dx) Z).
    """
    rhs, dx, y = vecs[0], vecs[1], vecs[2]
    m = rhs.shape[0]
    _f_adj(mats[W], blk, fptr, fidx, fvs, rhs)
    for i in range(m):
        rhs[i] -= c[i]
    for i in range(m):  # lm y = rhs, then lm' dx = y
        s = rhs[i]
        for t in range(i):
            s -= lm[i, t] * y[t]
        y[i] = s / lm[i, i]
    for i in range(m - 1, -1, -1):
        s = y[i]
        for t in range(i + 1, m):
            s -= lm[t, i] * dx[t]
        dx[i] = s / lm[i, i]
    _f_of(dx, blk, fptr, fidx, fvs, mats[FDX])
    for j in range(np.uint64(blk.shape[0])):
        bb, o, k = blk[j, 0], blk[j, 1], blk[j, 2]
        fdx, t1, t2, w, z = mats[FDX, bb], mats[T1, bb], mats[T2, bb], mats[W, bb], mats[Z, bb]
        _mm(mats[SINV, bb], fdx, t1, o, k, False)
        _mm(t1, z, t2, o, k, False)
        ds, dz, rp = mats[DS, bb], mats[DZ, bb], mats[RP, bb]
        for p in range(o, o + k):
            for q in range(o, o + k):
                ds[p, q] = fdx[p, q] + rp[p, q]
                t1[p, q] = w[p, q] - z[p, q] - t2[p, q]
        for p in range(o, o + k):
            for q in range(o, o + k):
                dz[p, q] = (t1[p, q] + t1[q, p]) * 0.5


@numba.njit(**_JIT)
def _bin_above(bm3: Array, lo3: Array, blk: UArray, bb: np.uint64, tau: float) -> bool:
    """Whether every eigenvalue of bin bb of bm3 exceeds tau (Cholesky of each block's B - tau I)."""
    for j in range(np.uint64(blk.shape[0])):
        if blk[j, 0] == bb and not _chol(bm3[bb], lo3[bb], blk[j, 1], blk[j, 2], tau):
            return False
    return True


@numba.njit(**_JIT)
def _eig_min(bm: Array, e32: NDArray[np.float32], single: bool) -> float:
    """The least eigenvalue of a bin as the numpy path computes it (LAPACK, float32 if ``single``)."""
    if single:
        for p in range(bm.shape[0]):
            for q in range(bm.shape[1]):
                e32[p, q] = np.float32(bm[p, q])
        return float(np.linalg.eigvalsh(e32)[0])
    return float(np.linalg.eigvalsh(bm)[0])


@numba.njit(**_JIT)
def _max_steps(mats: Array, blk: UArray, e32: NDArray[np.float32], first: UArray, cand: Array) -> tuple[float, float, bool]:
    """Largest steps keeping S + a dS, Z + a dZ PSD: -1 / lambda_min(L^-1 dS L^-T) etc. (inf if none).

    The eigenvalue is the numpy path's: LAPACK's eigvalsh of the whole bin, in single precision
    when every |entry| <= 1e3 (its rounding shows in the result at ~1e-5 N, so it is reproduced,
    not improved on). It is computed only for the bins that can hold the least one: a step of
    1/0.88 or more ends up as the same full step (``min(1, frac a)`` with frac >= 0.9, and
    ``min(a, 1)`` in frac), so a bin that passes a Cholesky test of B + 0.88 I is skipped, and so
    is one that passes B - (least so far + margin) I, the margin far above the float32 error.
    The bin that held the least eigenvalue last time is tried first (``first``, updated).
    False if not finite.
    """
    big = 0.0
    for j in range(np.uint64(blk.shape[0])):
        bb, o, k = blk[j, 0], blk[j, 1], blk[j, 2]
        _congruence(mats[LI, bb], mats[DS, bb], mats[T1, bb], mats[T2, bb], mats[BS, bb], o, k)
        _congruence(mats[RI, bb], mats[DZ, bb], mats[T1, bb], mats[T2, bb], mats[BZ, bb], o, k)
        for p in range(o, o + k):
            for q in range(o, o + k):
                v = max(abs(mats[BS, bb, p, q]), abs(mats[BZ, bb, p, q]))
                if not math.isfinite(v):
                    return 0.0, 0.0, False
                big = max(big, v)
    single = big <= 1e3
    margin = 1e-5 * (1.0 + big)
    nb = np.uint64(mats.shape[1])
    lam = np.empty(2)
    for side in range(2):
        bm3, lo3 = mats[BS + side], mats[T1]
        n_cand = 0
        for bb in range(nb):
            cand[bb] = 0.0 if _bin_above(bm3, lo3, blk, bb, -0.88) else 1.0
            n_cand += int(cand[bb])
        best = math.inf
        if n_cand > 0:
            arg = first[side]
            if cand[arg] == 0.0:
                for bb in range(nb):
                    if cand[bb] != 0.0:
                        arg = bb
                        break
            best = _eig_min(bm3[arg], e32, single)
            first[side] = arg
            for bb in range(nb):
                if bb != arg and cand[bb] != 0.0 and not _bin_above(bm3, lo3, blk, bb, best + margin):
                    lo = _eig_min(bm3[bb], e32, single)
                    if lo < best:
                        best = lo
                        first[side] = bb
        lam[side] = best
    ap = math.inf if lam[0] >= 0.0 else -1.0 / lam[0]
    ad = math.inf if lam[1] >= 0.0 else -1.0 / lam[1]
    return ap, ad, True


@numba.njit(**_JIT)
def move(x: Array, mv: Array, w: Array) -> float:
    """The polished first move of x, scaled (``QmmController.polish_move``; NaN unless Phi > 0).

    x = (upper triangle of Phi, Y, gamma, du); mv = (r, lo, hi, N per scaled unit, move tolerance [N], extra
    iterations, free (n), b (n)); w: (n + 2, n) work. du* = clip(-c1 / (r + c2), lo, hi) with P = gamma Phi^-1, c1 = free'P b,
    c2 = b'P b; with Phi = L L', c1 = gamma (L^-1 free)'(L^-1 b) and c2 = gamma |L^-1 b|^2.
    """
    n = w.shape[1]
    t = 0
    for i in range(n):
        for j in range(i, n):
            w[i, j] = w[j, i] = x[t]
            t += 1
    gamma = x[t + n]
    for j in range(n):  # L in the lower triangle of w[:n]
        s = w[j, j]
        for k in range(j):
            s -= w[j, k] * w[j, k]
        if not s > 0.0:
            return math.nan
        w[j, j] = math.sqrt(s)
        for i in range(j + 1, n):
            s = w[i, j]
            for k in range(j):
                s -= w[i, k] * w[j, k]
            w[i, j] = s / w[j, j]
    c1 = c2 = 0.0
    for i in range(n):  # w[n] = L^-1 free, w[n + 1] = L^-1 b
        sf, sb = mv[6 + i], mv[6 + n + i]
        for k in range(i):
            sf -= w[i, k] * w[n, k]
            sb -= w[i, k] * w[n + 1, k]
        w[n, i], w[n + 1, i] = sf / w[i, i], sb / w[i, i]
        c1 += w[n, i] * w[n + 1, i]
        c2 += w[n + 1, i] * w[n + 1, i]
    return min(max(-gamma * c1 / (mv[0] + gamma * c2), mv[1]), mv[2])


@numba.njit(**_JIT)
def solve(f0: Array, d: Array, c: Array, blk: UArray, fptr: UArray, fp: UArray, fq: UArray, fv: Array,
          mats: Array, xh: Array, mc: Array, mm: Array, vecs: Array, e32: NDArray[np.float32], first: UArray, cand: Array, fvs: Array, fidx: UArray,
          act: UArray, x: Array, mv: Array, mw: Array, out: Array, max_iter: int, tol: float, start: float, warm: bool,
          deadline: float) -> int:
    """Solve min c'x s.t. D (F0 + sum x_i F_i) D >= 0 from S = Z = start I; x in place; a status code.

    ``warm``: from the given x and S + start I, Z + start I, with S and Z as the last call on these
    arrays left them (the numpy path's warm start).

    f0 is (nb, N, N), d (nb, N) the diagonal congruence, blk (bin, offset, size) per block, and
    F_i's entries of block j are e in [fptr[j m + i], fptr[j m + i + 1]): (fp[e], fq[e]) -> fv[e].
    ``out`` receives the iterations and the final pinf, dinf, gap; ``deadline`` is on ``now``'s clock.
    Solved also needs the polished move (``move``, data mv, work mw) to have changed by at most mv[4] N in
    the last iteration, or the tolerance to have held for mv[5] iterations (the module docstring of
    ``sinusim.controller.mpc.ipm_qmm``).
    """
    m = np.uint64(x.shape[0])
    nblk = np.uint64(blk.shape[0])
    nb, nn = mats.shape[1], mats.shape[2]
    n_tot = nb * nn
    nn = np.uint64(nn)
    f0s, s, z, ds, dz, rp = mats[F0], mats[S], mats[Z], mats[DS], mats[DZ], mats[RP]
    lm, dx = mm[1], vecs[1]
    norm2 = 0.0
    for j in range(nblk):  # the congruence D S D, and the start
        bb, o, k = blk[j, 0], blk[j, 1], blk[j, 2]
        for i in range(m):
            for e in range(fptr[j * m + i], fptr[j * m + i + U1]):
                fvs[e] = fv[e] * (d[bb, o + fp[e]] * d[bb, o + fq[e]])
                fidx[e] = (bb * nn + o + fp[e]) * nn + o + fq[e]
        for p in range(o, o + k):
            for q in range(o, o + k):
                f0s[bb, p, q] = f0[bb, p, q] * (d[bb, p] * d[bb, q])
                norm2 += f0s[bb, p, q] * f0s[bb, p, q]
                if warm:
                    if p == q:
                        s[bb, p, q] += start
                        z[bb, p, q] += start
                else:
                    s[bb, p, q] = start if p == q else 0.0
                    z[bb, p, q] = start if p == q else 0.0
    norm_f0 = 1.0 + math.sqrt(norm2)
    if not warm:
        x[:] = 0.0
    status = MAX_ITER
    ap_prev = ad_prev = 1.0
    du_prev = math.nan
    held = 0  # iterations the tolerance has held
    for it in range(max_iter + 1):
        du = move(x, mv, mw)
        moved = abs(du - du_prev) * mv[3]
        du_prev = du
        _f_of(x, blk, fptr, fidx, fvs, rp)
        rr = 0.0
        for j in range(nblk):  # Rp = F0 + F(x) - S
            bb, o, k = blk[j, 0], blk[j, 1], blk[j, 2]
            for p in range(o, o + k):
                for q in range(o, o + k):
                    rp[bb, p, q] = f0s[bb, p, q] + rp[bb, p, q] - s[bb, p, q]
                    rr += rp[bb, p, q] * rp[bb, p, q]
        rd = vecs[0]
        _f_adj(z, blk, fptr, fidx, fvs, rd)
        dd = pobj = 0.0
        for i in range(m):
            rd[i] = c[i] - rd[i]
            dd += rd[i] * rd[i]
            pobj += c[i] * x[i]
        dobj = -_dot_blocks(f0s, z, blk, 0.0, f0s, 0.0, z)
        pinf, dinf = math.sqrt(rr) / norm_f0, math.sqrt(dd) / 2.0  # / (1 + |c|)
        gap = abs(pobj - dobj) / (1.0 + abs(pobj) + abs(dobj))
        out[0] = it
        out[1] = pinf
        out[2] = dinf
        out[3] = gap
        held = held + 1 if pinf <= tol and dinf <= tol and gap <= tol else 0
        if held > 0 and (moved <= mv[4] or held > mv[5]):
            status = SOLVED
            break
        if it == max_iter or _monotonic() > deadline:
            status = MAX_ITER if it == max_iter else TIME_LIMIT
            break
        mu = _dot_blocks(s, z, blk, 0.0, s, 0.0, z) / n_tot
        ok = True
        for j in range(nblk):  # S = L L', Z = R R', their inverses, S^-1
            bb, o, k = blk[j, 0], blk[j, 1], blk[j, 2]
            ok = ok and _chol(s[bb], mats[L, bb], o, k, 0.0) and _chol(z[bb], mats[R, bb], o, k, 0.0)
            ok = ok and _trinv(mats[L, bb], mats[LI, bb], o, k) and _trinv(mats[R, bb], mats[RI, bb], o, k)
            if not ok:
                break
            _ltl(mats[LI, bb], mats[SINV, bb], o, k)
        if not ok:
            status = NUMERICAL
            break
        _schur(mats, blk, fptr, fp, fq, fvs, xh, mc, act, mm[0])
        if not _chol(mm[0], lm, U0, m, 0.0):
            status = NUMERICAL
            break
        for j in range(nblk):  # S^-1 Rp Z; predictor target -S^-1 Rp Z
            bb, o, k = blk[j, 0], blk[j, 1], blk[j, 2]
            _mm(mats[SINV, bb], rp[bb], mats[T1, bb], o, k, False)
            _mm(mats[T1, bb], z[bb], mats[SRZ, bb], o, k, False)
            for p in range(o, o + k):
                for q in range(o, o + k):
                    mats[W, bb, p, q] = -mats[SRZ, bb, p, q]
        _direction(mats, blk, fptr, fidx, fvs, c, lm, vecs)
        if it > 0:  # sigma from the last corrector's step lengths (see the numpy path)
            ap, ad = ap_prev, ad_prev
        else:
            ap, ad, ok = _max_steps(mats, blk, e32, first, cand)
            if not ok:
                status = NUMERICAL
                break
        mu_aff = _dot_blocks(s, z, blk, min(ap, 1.0), ds, min(ad, 1.0), dz) / n_tot
        sigma = min(1.0, max(0.0, mu_aff / mu)) ** 3
        smu = sigma * mu
        for j in range(nblk):  # corrector target: sigma mu S^-1 - S^-1 dS dZ - S^-1 Rp Z
            bb, o, k = blk[j, 0], blk[j, 1], blk[j, 2]
            _mm(mats[SINV, bb], ds[bb], mats[T1, bb], o, k, False)
            _mm(mats[T1, bb], dz[bb], mats[T2, bb], o, k, False)
            for p in range(o, o + k):
                for q in range(o, o + k):
                    mats[W, bb, p, q] = smu * mats[SINV, bb, p, q] - mats[T2, bb, p, q] - mats[SRZ, bb, p, q]
        _direction(mats, blk, fptr, fidx, fvs, c, lm, vecs)
        ap, ad, ok = _max_steps(mats, blk, e32, first, cand)
        if not ok:
            status = NUMERICAL
            break
        frac = 0.9 + 0.09 * min(ap, ad, 1.0)
        ap, ad = min(1.0, frac * ap), min(1.0, frac * ad)
        ap_prev, ad_prev = ap, ad
        for i in range(m):
            x[i] += ap * dx[i]
        for j in range(nblk):
            bb, o, k = blk[j, 0], blk[j, 1], blk[j, 2]
            for p in range(o, o + k):
                for q in range(o, o + k):
                    s[bb, p, q] += ap * ds[bb, p, q]
                    z[bb, p, q] += ad * dz[bb, p, q]
    return status

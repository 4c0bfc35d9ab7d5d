"""The interior-point iterations of ``qmm-du-ipm`` in batched numpy, and the method's constants.

The reference implementation of the loop that ``sinusim.controller.mpc.ipm_kernel`` runs compiled
(see the docstring of ``sinusim.controller.mpc.ipm_qmm`` for the method); used where numba is missing
and while ``IpmQmmController.profile`` is set, for its phase timers. ``NumpyIterations`` is a mixin of
``IpmQmmController``, whose attributes it reads.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import blas, lapack

if TYPE_CHECKING:
    from sinusim.controller.mpc.ipm_qmm import IpmStats, _PackedLmi

try:  # the raw gufuncs: NaN per failed matrix instead of an exception, and no wrapper overhead
    from numpy.linalg import _umath_linalg as _ul

    _chol, _eigvalsh = _ul.cholesky_lo, _ul.eigvalsh_lo
except (ImportError, AttributeError):  # pragma: no cover - other numpy builds
    _chol, _eigvalsh = np.linalg.cholesky, np.linalg.eigvalsh

Array = NDArray[np.float64]
_trtri, _trsv = lapack.dtrtri, blas.dtrsv
#: Starting point S = Z = START I (infeasible start; the scaled data are of order one). On the
#: recorded states 1, 2, 5, 10 took a median of 11, 11, 12, 11 and at most 15, 13, 13, 13 iterations.
START = 10.0
#: Warm start: the last iterate's S and Z plus this times I. On 400 consecutive 200 Hz ticks of the
#: ``fast`` profile the iterations fell from a median of 12 (p99 13) to 7 (p99 11) for 0.01 and 0.1,
#: 8 (12) for 1e-3 and 10 (12) for 1; the first move differed from the cold start's by <= 1.4e-4 N.
WARM_SHIFT = 0.1
#: Cold starting points S = Z = s I tried in turn when a solve breaks down (a plunge state of a recorded run
#: ended "numerical" after 16 iterations from 10 and solved from 1).
COLD_STARTS = (START, 1.0, 100.0)
#: The stopping test's bound on the last iteration's change of the polished first move [N] (issue #15 item 3's
#: agreement is 1e-4 N; the last changes shrank by 0.3-0.5 per iteration on the recorded states).
MOVE_TOL_N = 1e-5
#: ... or the tolerance held for this many more iterations (4 at a rate of 0.5 divide the last change by 16).
MOVE_EXTRA_IT = 4


class NumpyIterations:
    """The numpy loop, as a mixin of ``IpmQmmController`` (whose attributes below it reads)."""

    m: int
    n: int
    _c: Array
    tol: float
    max_iter: int
    profile: bool
    move_tol_n: float
    _mv: Array
    _sz_warm: dict[bool, Array]
    # Annotations only (no attributes, so they shadow nothing in the MRO): the controller's methods.
    _unpack: Callable[[Array], tuple[Array, Array, float, float]]
    polish_move: Callable[[Array, Array, Array, float, float, float], float]

    def _iterate_numpy(self, lmi: _PackedLmi, region: int, f0: Array, d: Array, deadline: float, st: IpmStats,
                       x0: Array | None, start: float = START) -> tuple[Array, str]:
        """The interior-point loop in batched numpy (the reference implementation); (x, status).

        Warm (``x0`` given): from x0 and the last [S; Z] of this packing plus ``WARM_SHIFT`` I.
        """
        prof = self.profile
        ph = st.phase_s
        m, nb, nn = self.m, lmi.nb, lmi.N
        n_tot = nb * nn
        c = self._c
        fmat, fcat = lmi.fmat[region], lmi.fcat[region]
        d2 = d.reshape(nb, nn)
        w = d2[:, :, None] * d2[:, None, :]
        f0 = f0 * w.ravel()
        fmat = fmat * w.ravel()
        fcat = (fcat.reshape(nb, nn, m, nn) * w[:, :, None, :]).reshape(nb, nn, m * nn)
        norm_f0 = 1.0 + float(np.sqrt(f0 @ f0))
        if x0 is None:
            x = np.zeros(m)
            sz = np.tile(np.eye(nn) * start, (2 * nb, 1, 1))  # [S; Z] in one stack, for batched calls
        else:
            x = x0.copy()
            sz = self._sz_warm[lmi.with_eq13] + WARM_SHIFT * np.eye(nn)
        self._sz_warm[lmi.with_eq13] = sz  # updated in place: the last iterate, for the next warm start
        s, z = sz[:nb], sz[nb:]
        dsz = np.empty_like(sz)  # [dS; dZ]
        tol = self.tol
        lri = np.empty((2 * nb, nn, nn))
        it0 = st.iterations
        status = "max_iter"
        ap_prev = ad_prev = 1.0
        mv, du_prev, held = self._mv, math.nan, 0
        for it in range(self.max_iter + 1):
            phi, _, gamma, _ = self._unpack(x)
            try:
                du = self.polish_move(mv[6 : 6 + self.n], mv[6 + self.n :], phi, gamma, mv[1], mv[2])
            except np.linalg.LinAlgError:
                du = math.nan
            moved, du_prev = abs(du - du_prev) * mv[3], du
            t0 = time.perf_counter() if prof else 0.0
            zf = z.ravel()
            rp = f0 + x @ fmat - s.ravel()
            rd = c - fmat @ zf
            pobj, dobj = float(c @ x), -float(f0 @ zf)
            st.pinf = float(np.sqrt(rp @ rp)) / norm_f0
            st.dinf = float(np.sqrt(rd @ rd)) / 2.0  # / (1 + |c|)
            st.gap = abs(pobj - dobj) / (1.0 + abs(pobj) + abs(dobj))
            st.iterations = it0 + it
            held = held + 1 if st.pinf <= tol and st.dinf <= tol and st.gap <= tol else 0
            if held > 0 and (moved <= self.move_tol_n or held > MOVE_EXTRA_IT):
                status = "solved"
                break
            if it == self.max_iter or time.perf_counter() > deadline:
                status = "max_iter" if it == self.max_iter else "time_limit"
                break
            mu = float(s.ravel() @ zf) / n_tot
            # S = L L', Z = R R' in one batched call; the triangular inverses by LAPACK trtri.
            lr = _chol(sz)
            for k in range(2 * nb):
                lri[k], info = _trtri(lr[k], lower=1)
                if info != 0:
                    break
            if info != 0 or not np.isfinite(lri).all():
                status = "numerical"
                break
            li, r = lri[:nb], lr[nb:]
            sinv = li.transpose(0, 2, 1) @ li
            if prof:
                t0 = _tick(ph, "factor", t0)
            # Schur complement M = H H', H_i = L^-1 F_i R.
            h = (li @ fcat).reshape(nb, nn * m, nn) @ r
            hm = h.reshape(nb, nn, m, nn).transpose(2, 0, 1, 3).reshape(m, -1)
            lm = _chol(hm @ hm.T)
            if not np.isfinite(lm).all():
                status = "numerical"
                break
            if prof:
                t0 = _tick(ph, "schur", t0)
            rp3 = rp.reshape(nb, nn, nn)
            srz = sinv @ rp3 @ z  # S^-1 Rp Z
            # Predictor (sigma = 0).
            self._direction(lm, fmat, rp3, sinv, z, -srz, dsz)
            ds, dz = dsz[:nb], dsz[nb:]
            # sigma from the affine direction at the last corrector's step lengths: exact
            # predictor steps cost one more batched eigvalsh per iteration (~35 % of one) and
            # saved one iteration in 12 on the recorded states (median 11 vs 12, max 13 vs 14).
            if it > 0:
                ap, ad = ap_prev, ad_prev
            else:
                ap, ad = _max_steps(lri, dsz, nb)
            mu_aff = float(np.vdot(s + min(ap, 1.0) * ds, z + min(ad, 1.0) * dz)) / n_tot
            sigma = min(1.0, max(0.0, mu_aff / mu)) ** 3
            if prof:
                t0 = _tick(ph, "predictor", t0)
            # Corrector: centring plus Mehrotra's second-order term; exact step lengths.
            rc = sigma * mu * sinv - sinv @ ds @ dz
            dx = self._direction(lm, fmat, rp3, sinv, z, rc - srz, dsz)
            # Exact step lengths (batched Cholesky tests on a grid of 12 steps measured slower).
            ap, ad = _max_steps(lri, dsz, nb)
            frac = 0.9 + 0.09 * min(ap, ad, 1.0)  # fraction to the boundary, as in SDPT3 (0.95 + 0.04, 0.98 took more)
            ap, ad = min(1.0, frac * ap), min(1.0, frac * ad)
            ap_prev, ad_prev = ap, ad
            x += ap * dx
            s += ap * ds
            z += ad * dz
            if prof:
                t0 = _tick(ph, "corrector", t0)
        return x, status

    def _direction(self, lm: Array, fmat: Array, rp3: Array, sinv: Array, z: Array, w: Array, out: Array) -> Array:
        """HKM direction into ``out`` = [dS; dZ]; returns dx.

        M dx = F'w - c, dS = F(dx) + Rp, dZ = sym(w - Z - S^-1 F(dx) Z), where w is the
        complementarity target (sigma mu S^-1, less the corrector term) minus S^-1 Rp Z.
        """
        nb, nn = rp3.shape[0], rp3.shape[1]
        dx = _trsv(lm, _trsv(lm, fmat @ w.ravel() - self._c, lower=1), lower=1, trans=1)
        fdx = (dx @ fmat).reshape(nb, nn, nn)
        np.add(fdx, rp3, out=out[:nb])
        dz = w - z - sinv @ fdx @ z
        np.add(dz, dz.transpose(0, 2, 1), out=out[nb:])
        out[nb:] *= 0.5
        return dx


def _max_steps(lri: Array, dsz: Array, nb: int) -> tuple[float, float]:
    """Largest steps keeping S + a dS and Z + a dZ PSD: 1 / -lambda_min(L^-1 dS L^-T) etc. (inf if none)."""
    b = lri @ dsz @ lri.transpose(0, 2, 1)
    # Single precision when it is ample: a step length needs a few digits, and the 1 % kept
    # from the boundary covers the error (~1e-7 |B|); float32 eigvalsh measured ~40 % faster.
    lam = _eigvalsh(b.astype(np.float32) if np.abs(b).max() <= 1e3 else b)[:, 0]
    lp, ld = float(lam[:nb].min()), float(lam[nb:].min())
    return (math.inf if lp >= 0.0 else -1.0 / lp), (math.inf if ld >= 0.0 else -1.0 / ld)


def _tick(ph: dict[str, float], name: str, t0: float) -> float:
    t1 = time.perf_counter()
    ph[name] = ph.get(name, 0.0) + t1 - t0
    return t1

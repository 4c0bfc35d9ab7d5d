"""Step latency of qmm-du (cvxpy), qmm-du-fast (Clarabel) and the numpy IPM on the same recorded states.

    python -m bench.ipm_profile [--states 300] [--repeats 1] [--tight] [--out FILE]

Records closed-loop states as ``sinusim bench`` does (``bench.run.record_states``),
then calls the three controllers state by state, interleaved, so that all see
the same machine load. Prints one JSON object: per controller median, p99 and
max step time [ms], ratios to qmm-du from the same run, fallbacks and
iteration counts; the IPM's agreement with the reference (cost bound,
relative, floored at 1e-6; first move, absolute [N]; ``--tight``: also
of all three against the reference solved to 1e-9); and, from a second pass with the IPM's
phase timers on, where its time goes per iteration.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from typing import Any

import numpy as np

from bench.run import machine, record_states, rig_params
from controller.fast_qmm import FastQmmController
from controller.ipm_qmm import IpmQmmController, design_ipm_qmm
from controller.mpc import MpcParams, design_qmm
from controller.stack import design_stack


def _stats(ms: list[float]) -> dict[str, float]:
    a = np.array(ms)
    return {"median_ms": float(np.median(a)), "p99_ms": float(np.percentile(a, 99)), "max_ms": float(np.max(a))}


def run(n_states: int = 300, repeats: int = 1, *, tight: bool = False) -> dict[str, Any]:
    """The measurement; see the module docstring."""
    states = record_states(n_states)
    ref = design_stack(rig_params("qmm-du", "fast"))
    fast = design_stack(rig_params("qmm-du-fast", "fast")).controller
    cp = ref.params.controller
    mpc = MpcParams(**{k: v for k, v in cp.model_dump().items() if k in MpcParams.model_fields})
    ipm = design_ipm_qmm(ref.tracking, mpc)
    assert isinstance(fast, FastQmmController) and isinstance(ipm, IpmQmmController)
    ctls = {"qmm-du": ref.controller, "qmm-du-fast": fast, "qmm-du-ipm": ipm}
    times: dict[str, list[float]] = {k: [] for k in ctls}
    iters: dict[str, list[int]] = {"qmm-du-fast": [], "qmm-du-ipm": []}
    fallbacks = dict.fromkeys(ctls, 0)
    err_gamma, err_du, err_gamma_fast, err_du_fast = [], [], [], []
    full = 0
    for _ in range(repeats):
        for s in states:
            res = {}
            for name, ctl in ctls.items():
                t0 = time.perf_counter()
                r = ctl.step(s.xi, s.region, innovation=s.innovation, u_offset_n=s.u_offset_n, tail_bound_n=s.tail_bound_n)
                times[name].append((time.perf_counter() - t0) * 1e3)
                res[name] = r
                fallbacks[name] += int(r.fallback)
            iters["qmm-du-fast"].append(fast.iterations)
            iters["qmm-du-ipm"].append(ipm.stats.iterations)
            full += int(ipm.stats.full)
            a, f, b = res["qmm-du"], res["qmm-du-fast"], res["qmm-du-ipm"]
            # Relative cost error, floored: at rest (xi = 0) both bounds are ~1e-16.
            if not (a.fallback or b.fallback):
                err_gamma.append(abs(b.cost_bound - a.cost_bound) / max(abs(a.cost_bound), 1e-6))
                err_du.append(abs(b.du - a.du))
            if not (a.fallback or f.fallback):
                err_gamma_fast.append(abs(f.cost_bound - a.cost_bound) / max(abs(a.cost_bound), 1e-6))
                err_du_fast.append(abs(f.du - a.du))
    ref_st = _stats(times["qmm-du"])
    out: dict[str, Any] = {"machine": machine(), "states": len(states), "repeats": repeats, "controllers": {}}
    for name, ts in times.items():
        st = _stats(ts)
        st["ratio_median"] = st["median_ms"] / ref_st["median_ms"]
        st["ratio_p99"] = st["p99_ms"] / ref_st["p99_ms"]
        st["speedup_median"] = ref_st["median_ms"] / st["median_ms"]
        st["fallbacks"] = fallbacks[name]
        if name in iters:
            it = np.array(iters[name])
            st["iterations_median"], st["iterations_max"] = float(np.median(it)), int(it.max())
            st["ms_per_iteration_median"] = float(np.median(np.array(ts) / np.maximum(it, 1)))
        out["controllers"][name] = st
    out["controllers"]["qmm-du-ipm"]["eq13_second_pass"] = full

    def agree(g: list[float], d: list[float]) -> dict[str, float]:
        return {"n": len(g), "cost_rel_max": max(g, default=np.nan), "cost_rel_median": float(np.median(g)) if g else np.nan,
                "du_abs_max_n": max(d, default=np.nan), "du_abs_median_n": float(np.median(d)) if d else np.nan}

    out["agreement_vs_qmm_du"] = {"qmm-du-ipm": agree(err_gamma, err_du), "qmm-du-fast": agree(err_gamma_fast, err_du_fast)}
    if tight:
        # The same states against the reference at 1e-9 (closer to the exact optimum than either).
        tp = MpcParams(**{**mpc.model_dump(), "solver_tol": 1e-9, "solver_max_iter": 300})
        exact = design_qmm("qmm-du", ref.tracking, tp)
        errs: dict[str, tuple[list[float], list[float]]] = {"qmm-du": ([], []), "qmm-du-fast": ([], []), "qmm-du-ipm": ([], [])}
        for s in states:
            e = exact.step(s.xi, s.region, innovation=s.innovation, u_offset_n=s.u_offset_n, tail_bound_n=s.tail_bound_n)
            for name, ctl in ctls.items():
                r = ctl.step(s.xi, s.region, innovation=s.innovation, u_offset_n=s.u_offset_n, tail_bound_n=s.tail_bound_n)
                if not (e.fallback or r.fallback):
                    errs[name][0].append(abs(r.cost_bound - e.cost_bound) / max(abs(e.cost_bound), 1e-6))
                    errs[name][1].append(abs(r.du - e.du))
        out["agreement_vs_qmm_du_tol_1e-9"] = {k: agree(*v) for k, v in errs.items()}
    # Second pass, phase timers on (they add a few us per phase, so not mixed into the timings above).
    ipm.profile = True
    phase: dict[str, float] = {}
    n_it = 0
    for s in states:
        ipm.step(s.xi, s.region, innovation=s.innovation, u_offset_n=s.u_offset_n, tail_bound_n=s.tail_bound_n)
        n_it += ipm.stats.iterations
        for k, v in ipm.stats.phase_s.items():
            phase[k] = phase.get(k, 0.0) + v
    ipm.profile = False
    out["ipm_phase_us_per_iteration"] = {k: 1e6 * v / max(n_it, 1) for k, v in phase.items()}
    out["load_avg_after"] = os.getloadavg()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--states", type=int, default=300)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--out", default=None, help="also write the JSON here")
    ap.add_argument("--tight", action="store_true", help="also compare all three with the reference at tolerance 1e-9")
    a = ap.parse_args()
    res = run(a.states, a.repeats, tight=a.tight)
    text = json.dumps(res, indent=2, default=float)
    print(text)
    if a.out:
        with open(a.out, "w") as fh:
            fh.write(text + "\n")


if __name__ == "__main__":
    main()

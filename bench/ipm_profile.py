"""Step latency of qmm-du (cvxpy), qmm-du-fast (Clarabel) and the IPM (numpy and compiled) on the same recorded states.

    python -m sinusim.bench.ipm_profile [--states 300] [--repeats 1] [--alone-repeats 3] [--tight] [--out FILE]

Records closed-loop states as ``sinusim bench`` does (``sinusim.bench.run.record_states``),
then calls the four controllers state by state, interleaved, so that all see
the same machine load (``qmm-du-ipm``: the numpy iterations, ``qmm-du-ipm-jit``:
the numba kernel, what the stack runs; both from the cold start, see
``sinusim.bench.run.bench_latency`` for the warm start). As in ``sinusim.bench.run.bench_latency`` and the
control loop, the garbage collector is kept out of the timed calls. Prints one
JSON object: per controller median, p99 and max step time [ms], ratios to qmm-du
from the same run, fallbacks and iteration counts; the same for the kernel alone
(no other solver between its calls, as in the loop; also the least of the
repeats per state); its compile (or cache load) time; the IPMs' agreement with the reference (cost bound,
relative, floored at 1e-6; first move, absolute [N]; ``--tight``: also
of all four against the reference solved to 1e-12) and the kernel's with the
numpy path (also the iteration counts); and, from a second pass with the
numpy IPM's phase timers on, where its time goes per iteration.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import time
from typing import Any

import numpy as np

from sinusim.bench.run import machine, record_states, rig_params
from sinusim.bench.timing import gc_out_of_timing, stats_ms
from sinusim.controller.mpc.fast_qmm import FastQmmController
from sinusim.controller.mpc.ipm_qmm import IpmQmmController, design_ipm_qmm
from sinusim.controller.mpc.qmm import MpcParams, design_qmm
from sinusim.controller.stack import design_stack


def run(n_states: int = 300, repeats: int = 1, *, tight: bool = False, alone_repeats: int = 3) -> dict[str, Any]:
    """The measurement; see the module docstring."""
    states = record_states(n_states)
    ref = design_stack(rig_params("qmm-du", "fast"))
    fast = design_stack(rig_params("qmm-du-fast", "fast")).controller
    cp = ref.params.controller
    mpc = MpcParams(**{k: v for k, v in cp.model_dump().items() if k in MpcParams.model_fields})
    # Cold starts: the states are spread over the run, and warm iterates would make the two paths' histories differ.
    ipm = design_ipm_qmm(ref.tracking, mpc, compiled=False, warm_start=False)
    t0 = time.perf_counter()
    jit = design_ipm_qmm(ref.tracking, mpc, warm_start=False)
    design_jit_s = time.perf_counter() - t0
    assert isinstance(fast, FastQmmController) and isinstance(ipm, IpmQmmController)
    ctls = {"qmm-du": ref.controller, "qmm-du-fast": fast, "qmm-du-ipm": ipm, "qmm-du-ipm-jit": jit}
    ipms = {"qmm-du-ipm": ipm, "qmm-du-ipm-jit": jit}
    times: dict[str, list[float]] = {k: [] for k in ctls}
    iters: dict[str, list[int]] = {"qmm-du-fast": [], "qmm-du-ipm": [], "qmm-du-ipm-jit": []}
    fallbacks = dict.fromkeys(ctls, 0)
    errs_ref: dict[str, tuple[list[float], list[float]]] = {k: ([], []) for k in ("qmm-du-fast", *ipms)}
    jit_vs_np: tuple[list[float], list[float]] = ([], [])
    it_diff: list[int] = []
    full = dict.fromkeys(ipms, 0)
    with gc_out_of_timing():
        for _ in range(repeats):
            for s in states:
                res = {}
                for name, ctl in ctls.items():
                    t0 = time.perf_counter()
                    r = s.step(ctl)
                    times[name].append((time.perf_counter() - t0) * 1e3)
                    res[name] = r
                    fallbacks[name] += int(r.fallback)
                iters["qmm-du-fast"].append(fast.iterations)
                for name, c in ipms.items():
                    iters[name].append(c.stats.iterations)
                    full[name] += int(c.stats.full)
                a = res["qmm-du"]
                # Relative cost error, floored: at rest (xi = 0) both bounds are ~1e-16.
                for name, (eg, ed) in errs_ref.items():
                    if not (a.fallback or res[name].fallback):
                        eg.append(abs(res[name].cost_bound - a.cost_bound) / max(abs(a.cost_bound), 1e-6))
                        ed.append(abs(res[name].du - a.du))
                b, j = res["qmm-du-ipm"], res["qmm-du-ipm-jit"]
                if not (b.fallback or j.fallback):
                    jit_vs_np[0].append(abs(j.cost_bound - b.cost_bound) / max(abs(b.cost_bound), 1e-6))
                    jit_vs_np[1].append(abs(j.du - b.du))
                it_diff.append(jit.stats.iterations - ipm.stats.iterations)
                gc.collect(0)  # untimed, as in the loop
    ref_st = stats_ms(times["qmm-du"])
    out: dict[str, Any] = {"machine": machine(), "states": len(states), "repeats": repeats, "controllers": {}}
    out["jit"] = {"compiled": jit.compiled, "warm_up_s": jit.compile_s, "design_s": design_jit_s, **_cachestats_ms()}
    for name, ts in times.items():
        st = stats_ms(ts)
        st["ratio_median"] = st["median_ms"] / ref_st["median_ms"]
        st["ratio_p99"] = st["p99_ms"] / ref_st["p99_ms"]
        st["speedup_median"] = ref_st["median_ms"] / st["median_ms"]
        st["fallbacks"] = fallbacks[name]
        if name in iters:
            it = np.array(iters[name])
            st["iterations_median"], st["iterations_max"] = float(np.median(it)), int(it.max())
            st["ms_per_iteration_median"] = float(np.median(np.array(ts) / np.maximum(it, 1)))
        out["controllers"][name] = st
    for name in ipms:
        out["controllers"][name]["eq13_second_pass"] = full[name]

    def agree(g: list[float], d: list[float]) -> dict[str, float]:
        return {"n": len(g), "cost_rel_max": max(g, default=np.nan), "cost_rel_median": float(np.median(g)) if g else np.nan,
                "du_abs_max_n": max(d, default=np.nan), "du_abs_median_n": float(np.median(d)) if d else np.nan}

    out["agreement_vs_qmm_du"] = {k: agree(*v) for k, v in errs_ref.items()}
    diff = np.array(it_diff)
    out["agreement_jit_vs_numpy_ipm"] = {**agree(*jit_vs_np), "iterations_diff_min": int(diff.min()), "iterations_diff_max": int(diff.max()),
                                         "iterations_equal_fraction": float(np.mean(diff == 0))}
    if tight:
        # The same states against the reference at 1e-12 (at the shipped 1e-9 its move is off by up to 6.7e-4 N).
        tp = MpcParams(**{**mpc.model_dump(), "solver_tol": 1e-12, "solver_max_iter": 500})
        exact = design_qmm("qmm-du", ref.tracking, tp)
        errs: dict[str, tuple[list[float], list[float]]] = {k: ([], []) for k in ctls}
        for s in states:
            e = s.step(exact)
            for name, ctl in ctls.items():
                r = s.step(ctl)
                if not (e.fallback or r.fallback):
                    errs[name][0].append(abs(r.cost_bound - e.cost_bound) / max(abs(e.cost_bound), 1e-6))
                    errs[name][1].append(abs(r.du - e.du))
        out["agreement_vs_qmm_du_tol_1e-12"] = {k: agree(*v) for k, v in errs.items()}
    # The kernel alone, state after state, as in the loop (interleaved, the other solvers evict its data from the caches).
    # Each state alone_repeats times: all samples, and the least per state (what the solve itself takes,
    # without the machine's interruptions, which hit every solver of a run alike).
    alone = np.zeros((len(states), alone_repeats))
    with gc_out_of_timing(freeze=False):
        for r in range(alone_repeats):
            for i, s in enumerate(states):
                t0 = time.perf_counter()
                s.step(jit)
                alone[i, r] = (time.perf_counter() - t0) * 1e3
    out["qmm-du-ipm-jit_alone"] = {"repeats": alone_repeats, **stats_ms(list(alone.ravel())),
                                   "per_state_min": stats_ms(list(alone.min(axis=1)))}
    # Second pass, phase timers on (they add a few us per phase, so not mixed into the timings above).
    ipm.profile = True
    phase: dict[str, float] = {}
    n_it = 0
    for s in states:
        s.step(ipm)
        n_it += ipm.stats.iterations
        for k, v in ipm.stats.phase_s.items():
            phase[k] = phase.get(k, 0.0) + v
    ipm.profile = False
    out["ipm_numpy_phase_us_per_iteration"] = {k: 1e6 * v / max(n_it, 1) for k, v in phase.items()}
    out["load_avg_after"] = os.getloadavg()
    return out


def _cachestats_ms() -> dict[str, Any]:
    """numba's cache hits and misses of the kernel in this process (a hit: loaded from disk, not compiled)."""
    try:
        from sinusim.controller.mpc import ipm_kernel
    except ImportError:
        return {}
    st = ipm_kernel.solve.stats
    return {"cache_hits": sum(st.cache_hits.values()), "cache_misses": sum(st.cache_misses.values())}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--states", type=int, default=300)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--out", default=None, help="also write the JSON here")
    ap.add_argument("--alone-repeats", type=int, default=3, help="passes of the kernel alone over the states")
    ap.add_argument("--tight", action="store_true", help="also compare all four with the reference at tolerance 1e-12")
    a = ap.parse_args()
    res = run(a.states, a.repeats, tight=a.tight, alone_repeats=a.alone_repeats)
    text = json.dumps(res, indent=2, default=float)
    print(text)
    if a.out:
        with open(a.out, "w") as fh:
            fh.write(text + "\n")


if __name__ == "__main__":
    main()

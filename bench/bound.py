"""``sinusim bench --population N --seed S --bound OPS``: how close a controller comes to the best tracking possible.

For one closed-loop run of the population benchmark, the *clairvoyant bound*
is the smallest RMSD [% of the reference span] that any motor force sequence
with |u| <= u_max could reach on the true plant (the operator's own arm),
knowing the operator's force and the reference of the whole run in advance.
It is a box-constrained linear least-squares problem
(``scipy.optimize.lsq_linear``): the plant is linear in each region, and the
region sequence is the closed loop's (the region at the start of each tick;
the device's end stop is left out). The force is held over each tick as the
controller's is, and the operator's force enters at every substep.

The same bound with the closed loop's own moves kept up to a tick k0 and
free after it says how early a controller would have had to know what the
operator does: with k0 at the peak of |r'| (where the reference turns, e.g.
when the operator lets go after the fracture), and some ticks earlier.
A causal controller cannot reach the clairvoyant bound; it is a yardstick,
not a target.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import lsq_linear

from sinusim.bench.population import design_of, population_of, profile_of, rig_of
from sinusim.controller.assessment.metrics import rmsd_percent
from sinusim.controller.params import RigParams
from sinusim.controller.simulation.closed_loop import SimResult, TruePlant, simulate, substeps_per_tick

#: How long before the reference turns the bound's moves are set free [ms] (0: at the turn).
EARLY_MS: tuple[float, ...] = (0.0, 10.0, 25.0, 50.0)


def _tick_model(res: SimResult, params: RigParams, operator_force: Callable[[float], float]
                ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(y_free, G): the position at each tick start [m] with u = 0, and its response to the held force of each tick."""
    ts = 1.0 / res.rate_hz
    n_sub = substeps_per_tick(ts)
    h = ts / n_sub
    plant = TruePlant(params.operator.arm, substep_s=h, travel_limit_m=params.virtual_tool.travel_limit_m)
    k_n = res.u_n.size
    per_region = []
    for j in range(3):
        a, b = plant.substep_matrices(j)
        powers = [np.linalg.matrix_power(a, s) for s in range(n_sub + 1)]
        per_region.append((a, b, powers[n_sub], sum(powers[n_sub - 1 - s] @ b for s in range(n_sub))))
    x = np.zeros(4)
    x[3] = params.operator.start_position_m
    y_free = np.zeros(k_n)
    g = np.zeros((k_n, k_n))
    resp = np.zeros((4, k_n))  # column k: the state's response to a unit force held over tick k
    for k in range(k_n):
        y_free[k], g[k, :k] = x[3], resp[3, :k]
        a, b, a_tick, b_tick = per_region[plant.region_at(float(res.position_m[k]))]
        for s in range(n_sub):
            x = a @ x + b * operator_force(k * ts + s * h)
        resp[:, :k] = a_tick @ resp[:, :k]
        resp[:, k] = b_tick
    return y_free, g


def tracking_bound(res: SimResult, params: RigParams, operator_force: Callable[[float], float], *,
                   free_from: int = 0) -> float:
    """The smallest RMSD [%] with |u| <= u_max, the moves before tick ``free_from`` being the closed loop's."""
    if not 0 <= free_from < res.u_n.size:
        raise ValueError(f"free_from must be a tick of the run (0-{res.u_n.size - 1}), got {free_from}")
    y_free, g = _tick_model(res, params, operator_force)
    u_max = params.controller.u_max_n
    fixed = res.u_n[:free_from]
    rhs = res.reference_m - y_free - g[:, :free_from] @ fixed
    sol = lsq_linear(g[:, free_from:], rhs, bounds=(-u_max, u_max), method="trf", tol=1e-12, max_iter=5000)
    u = np.concatenate([fixed, sol.x])
    return rmsd_percent(y_free + g @ u, res.reference_m)


def turn_tick(res: SimResult) -> int:
    """The tick of the largest reference speed |r'| (where a plunge or a release turns)."""
    return int(np.argmax(np.abs(np.gradient(res.reference_m, 1.0 / res.rate_hz))))


def run_bounds(n: int, seed: int, operators: Sequence[int], *, controller: str, model: str,
               formulation: str = "offset-free", rate_hz: float = 200.0,
               progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Per operator of population (n, seed): the closed loop's RMSD, the clairvoyant bound, and the bound from
    ``EARLY_MS`` before the reference turns; JSON-ready."""
    for i in operators:
        if not 0 <= i < n:
            raise ValueError(f"operator {i} is not in a population of {n}")
    design = design_of(controller, model, formulation, rate_hz)
    rows = []
    for i in operators:
        spec, prof = population_of(n, seed)[i], profile_of(n, seed, i)
        params = spec.rig_params(controller=rig_of(controller, model, formulation).controller)
        res = simulate(prof.force_at, prof.duration_s, params=params, rate_hz=rate_hz, design=design, seed=spec.seed)
        k_turn = turn_tick(res)
        from_turn = {f"{ms:g}": tracking_bound(res, params, prof.force_at,
                                              free_from=max(0, k_turn - round(ms * 1e-3 * rate_hz)))
                     for ms in EARLY_MS}
        rows.append({"operator": i, "tags": list(spec.tags), "span_mm": float(np.ptp(res.reference_m) * 1e3),
                     "rmsd_percent": rmsd_percent(res.position_m, res.reference_m),
                     "clairvoyant_percent": tracking_bound(res, params, prof.force_at),
                     "turn_s": k_turn / rate_hz, "from_before_turn_percent": from_turn})
        if progress is not None:
            progress(f"op{i}: {rows[-1]['rmsd_percent']:.2f} % closed loop, {rows[-1]['clairvoyant_percent']:.2f} % bound")
    return {"population": n, "seed": seed, "controller": controller, "model": model, "formulation": formulation,
            "rate_hz": rate_hz, "early_ms": list(EARLY_MS), "rows": rows}


def format_bounds(res: dict[str, Any]) -> str:
    """The per-operator table as Markdown."""
    early = [f"{ms:g}" for ms in res["early_ms"]]
    head = ["operator", "span mm", f"{res['controller']} %", "clairvoyant %"] + [
        "from the turn %" if ms == "0" else f"from {ms} ms before %" for ms in early]
    lines = [f"population {res['population']}, seed {res['seed']}, {res['model']} model set, {res['rate_hz']:g} Hz", "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in res["rows"]:
        cells = [str(r["operator"]), f"{r['span_mm']:.2f}", f"{r['rmsd_percent']:.2f}", f"{r['clairvoyant_percent']:.2f}"]
        cells += [f"{r['from_before_turn_percent'][ms]:.2f}" for ms in early]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)

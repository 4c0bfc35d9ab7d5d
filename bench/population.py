"""``sinusim bench --population N --seed S``: every controller on N synthetic operators, both model sets.

The operators come from ``sinusim.controller.simulation.operators.draw_population(N, S)``
(arms Table 3 +-30 %, rates 40-100 mm/min, hesitations, overshoots, holds
near the fracture force, early and late reactions, operators who keep
pushing into the travel stop), so the same seed redraws the same population
and, since the runs are offline (no solver time limit, ``design_stack(offline=True)``)
and the load cell is seeded per operator, the same table.

Each operator meets its rig as one of ``PLANTS``: ``derived`` (its arm and eq (3)'s
device, the default), ``device`` (its arm and a device drawn for it,
``operators.draw_device``: damping and gain eq (3)'s +-30 %) or ``paper`` (the
paper's eqs 35-37, whose arm is underdamped and whose device answers with half
the derived set's high-frequency gain). No controller's model knows the plant.

Per controller, model set and plant it reports, over the operators:

* the RMSD [% of the reference span]: median, p95, max (and the worst operator);
* the share of time the motor force is saturated (|u| >= u_max - 1e-6 N);
* the force variation: the mean of |u(k) - u(k-1)| / Ts over the run [N/s];
* fallbacks per 1000 steps and constraint violations (|u| > u_max + 1e-9 N);
* the total variation of u at region switches (sum of |du| over the ticks on
  which the region changed and the one after) [N], median over operators.

Runs are spread over worker processes (each designs a controller once and
reuses it for every operator) and, with ``cache_dir``, each finished run is
stored as JSON under a key of (seed, operator, the whole design input (controller and observer tuning),
rate), so a long run that is stopped resumes where it was.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np

from sinusim.controller.params import CONTROLLER_NAMES, ControllerParams, RigParams
from sinusim.controller.simulation.closed_loop import SimResult, metrics_of, simulate
from sinusim.controller.simulation.operators import ARM_SPREAD, OperatorSpec, draw_device, draw_population, operator_profile
from sinusim.controller.stack import (
    H2_DISTURBANCE_STEP_N,
    H2_FORCE_NOISE_N,
    H2_POSITION_NOISE_MM,
    RHO_EDGE_MARGIN,
    StackDesign,
    design_stack,
)

MODELS: tuple[str, ...] = ("paper", "derived")
PLANTS: tuple[str, ...] = ("derived", "device", "paper")
SAT_TOL_N = 1e-6
VIOLATION_TOL_N = 1e-9


def run_metrics(res: SimResult) -> dict[str, float | int]:
    """The population metrics of one closed-loop run."""
    u = res.u_n
    ts = 1.0 / res.rate_hz
    du = np.abs(np.diff(u, prepend=0.0))
    switch = np.flatnonzero(np.diff(res.region) != 0) + 1
    at_switch = np.unique(np.concatenate([switch, switch + 1])) if switch.size else np.array([], dtype=int)
    at_switch = at_switch[at_switch < u.size]
    fallbacks = sum(s.startswith("fallback") for s in res.status)
    return {
        "rmsd_percent": float(metrics_of(res).rmsd_percent),
        "saturated_share": float(np.mean(np.abs(u) >= res.u_max_n - SAT_TOL_N)),
        "force_variation_n_per_s": float(np.mean(du[1:]) / ts) if u.size > 1 else 0.0,
        "fallbacks": int(fallbacks),
        "steps": int(u.size),
        "constraint_violations": int(np.sum(np.abs(u) > res.u_max_n + VIOLATION_TOL_N)),
        "tv_at_switches_n": float(np.sum(du[at_switch])) if at_switch.size else 0.0,
        "region_switches": int(switch.size),
        "reached_travel_stop": bool(np.max(np.abs(res.reference_m)) >= 0.0495),
    }


def _key(seed: int, i: int, controller: str, model: str, formulation: str, rate_hz: float, plant: str,
         arm_spread: float = ARM_SPREAD) -> str:
    # The whole design input (controller and observer tuning, the disturbance observer's design constants) is in the
    # key, so a changed default never reuses a run made with the old one; the version moves when a rule does.
    design = f"{H2_FORCE_NOISE_N}|{H2_DISTURBANCE_STEP_N}|{H2_POSITION_NOISE_MM}|{RHO_EDGE_MARGIN}"
    spread = f"|spread {arm_spread:g}" if arm_spread != ARM_SPREAD else ""  # the population keeps its keys
    text = f"{seed}|{i}|{rate_hz:g}|{plant}|{rig_of(controller, model, formulation).model_dump_json()}|{design}{spread}|v6"
    return hashlib.sha1(text.encode()).hexdigest()[:16]


@cache
def population_of(n: int, seed: int, arm_spread: float = ARM_SPREAD) -> tuple[OperatorSpec, ...]:
    """The N operators of ``seed`` (cached per process)."""
    return draw_population(n, seed, arm_spread=arm_spread)


@cache
def profile_of(n: int, seed: int, i: int, arm_spread: float = ARM_SPREAD):  # type: ignore[no-untyped-def]
    """Operator ``i``'s force profile (cached per process)."""
    return operator_profile(population_of(n, seed, arm_spread)[i])


def rig_of(controller: str, model: str, formulation: str) -> RigParams:
    """The shipped defaults with this controller, model set and formulation."""
    cp = ControllerParams(name=controller, model=model, formulation=formulation)  # type: ignore[arg-type]
    return RigParams(controller=cp)


@cache
def design_of(controller: str, model: str, formulation: str, rate_hz: float) -> StackDesign:
    """The offline design of ``rig_of(...)`` at ``rate_hz`` (cached per process)."""
    return design_stack(rig_of(controller, model, formulation), rate_hz=rate_hz, offline=True)


def _one(job: tuple[int, int, int, str, str, str, float, str, str | None, float]) -> dict[str, Any]:
    n, seed, i, controller, model, formulation, rate_hz, plant, cache_dir, spread = job
    key = _key(seed, i, controller, model, formulation, rate_hz, plant, spread)
    path = Path(cache_dir) / f"{key}.json" if cache_dir else None
    if path is not None and path.exists():
        return json.loads(path.read_text())
    spec = population_of(n, seed, spread)[i]
    prof = profile_of(n, seed, i, spread)
    design = design_of(controller, model, formulation, rate_hz)
    t0 = time.perf_counter()
    res = simulate(prof.force_at, prof.duration_s, params=spec.rig_params(controller=design.params.controller),
                   rate_hz=rate_hz, design=design, seed=spec.seed, plant="paper" if plant == "paper" else "derived",
                   device=draw_device(spec.seed) if plant == "device" else None)
    row: dict[str, Any] = {"operator": i, "operator_seed": spec.seed, "tags": list(spec.tags), "controller": controller,
                           "model": model, "plant": plant, "formulation": formulation, **run_metrics(res),
                           "wall_s": time.perf_counter() - t0}
    if path is not None:
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(row))
        os.replace(tmp, path)
    return row


def summarise(rows: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """The per-(controller, model, plant) table of a list of run rows, keyed "controller/model" on the default
    plant and "controller/model/plant" on the others."""
    out: dict[str, Any] = {}
    groups: dict[tuple[str, str, str], list[dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault((r["controller"], r["model"], r.get("plant", "derived")), []).append(r)
    for (c, m, pl), rs in sorted(groups.items()):
        rmsd = np.array([r["rmsd_percent"] for r in rs])
        steps = sum(r["steps"] for r in rs)
        worst = max(rs, key=lambda r: r["rmsd_percent"])
        out[f"{c}/{m}" if pl == "derived" else f"{c}/{m}/{pl}"] = {
            "controller": c, "model": m, "plant": pl, "operators": len(rs),
            "rmsd_median_percent": float(np.median(rmsd)),
            "rmsd_p95_percent": float(np.percentile(rmsd, 95)),
            "rmsd_max_percent": float(rmsd.max()),
            "worst_operator": int(worst["operator"]),
            "saturated_share": float(sum(r["saturated_share"] * r["steps"] for r in rs) / steps),
            "force_variation_n_per_s": float(np.mean([r["force_variation_n_per_s"] for r in rs])),
            "fallbacks_per_1000_steps": float(1000.0 * sum(r["fallbacks"] for r in rs) / steps),
            "constraint_violations": int(sum(r["constraint_violations"] for r in rs)),
            "tv_at_switches_median_n": float(np.median([r["tv_at_switches_n"] for r in rs])),
            "steps": int(steps),
        }
    return out


def run_population(
    n: int,
    seed: int,
    *,
    controllers: Sequence[str] = CONTROLLER_NAMES,
    models: Sequence[str] = MODELS,
    plants: Sequence[str] = ("derived",),
    formulation: str = "offset-free",
    rate_hz: float = 200.0,
    workers: int = 1,
    cache_dir: Path | None = None,
    arm_spread: float = ARM_SPREAD,
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Run the population benchmark; the result is JSON-ready (``table``, ``runs``, the settings).

    ``arm_spread`` draws the arms in 1 -/+ it around Table 3 instead of the issue's 0.3 (a robustness probe).
    """
    if not (isinstance(n, int) and 1 <= n <= 10000):
        raise ValueError(f"population must be an integer within 1-10000, got {n!r}")
    for c in controllers:
        if c not in CONTROLLER_NAMES:
            raise ValueError(f"unknown controller {c!r}: expected one of {', '.join(CONTROLLER_NAMES)}")
    for m in models:
        if m not in MODELS:
            raise ValueError(f"unknown model set {m!r}: expected paper or derived")
    for pl in plants:
        if pl not in PLANTS:
            raise ValueError(f"unknown plant {pl!r}: expected one of {', '.join(PLANTS)}")
    if formulation not in ("offset-free", "paper"):
        raise ValueError(f"unknown formulation {formulation!r}: expected offset-free or paper")
    if cache_dir is not None:
        cache_dir.mkdir(parents=True, exist_ok=True)
    # Operator by operator, so that a run stopped part-way (its cache kept) has every controller on the same operators.
    population_of(n, seed, arm_spread)  # a bad spread is refused here, before any worker starts
    jobs = [(n, seed, i, c, m, formulation, float(rate_hz), pl, str(cache_dir) if cache_dir else None, float(arm_spread))
            for i in range(n) for pl in plants for c in controllers for m in models]
    t0 = time.perf_counter()
    rows: list[dict[str, Any]] = []
    if workers <= 1:
        results = map(_one, jobs)
        for k, r in enumerate(results, 1):
            rows.append(r)
            if progress is not None:
                progress(f"{k}/{len(jobs)} {r['controller']}/{r['model']}/{r['plant']} op{r['operator']}: {r['rmsd_percent']:.2f} %")
    else:
        with ProcessPoolExecutor(max_workers=workers) as ex:
            for k, r in enumerate(ex.map(_one, jobs), 1):
                rows.append(r)
                if progress is not None:
                    progress(f"{k}/{len(jobs)} {r['controller']}/{r['model']}/{r['plant']} op{r['operator']}: {r['rmsd_percent']:.2f} %")
    ops = population_of(n, seed, arm_spread)
    return {
        "population": n, "seed": seed, "formulation": formulation, "rate_hz": rate_hz, "plants": list(plants),
        "arm_spread": arm_spread,
        "command": f"sinusim bench --population {n} --seed {seed}" + (f" --plants {','.join(plants)}" if tuple(plants) != ("derived",) else "")
                   + (f" --arm-spread {arm_spread:g}" if arm_spread != ARM_SPREAD else ""),
        "operators_keep_pushing": int(sum("keeps-pushing" in o.tags for o in ops)),
        "wall_s": time.perf_counter() - t0,
        "table": summarise(rows),
        "runs": rows,
    }


def format_population(res: dict[str, Any]) -> str:
    """The table as Markdown (the form docs/BENCHMARKS.md shows)."""
    lines = [f"population {res['population']}, seed {res['seed']}, arms 1 -/+ {res.get('arm_spread', ARM_SPREAD):g}, "
             f"formulation {res['formulation']}, {res['rate_hz']:g} Hz "
             f"({res['operators_keep_pushing']} keep pushing after the fracture); {res['wall_s']:.0f} s",
             "", "| controller | model | plant | RMSD median % | p95 % | max % (op) | saturated % | force variation N/s | "
             "fallbacks /1000 | violations | TV at switches N |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for row in res["table"].values():
        lines.append(f"| {row['controller']} | {row['model']} | {row['plant']} | {row['rmsd_median_percent']:.2f} | {row['rmsd_p95_percent']:.2f} | "
                     f"{row['rmsd_max_percent']:.2f} ({row['worst_operator']}) | {100 * row['saturated_share']:.1f} | "
                     f"{row['force_variation_n_per_s']:.1f} | {row['fallbacks_per_1000_steps']:.2f} | "
                     f"{row['constraint_violations']} | {row['tv_at_switches_median_n']:.2f} |")
    return "\n".join(lines)


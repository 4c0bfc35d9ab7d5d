"""``sinusim model``: print a model set (and its observer) as JSON."""

from __future__ import annotations

import argparse
import json
import math
from typing import Any

import numpy as np

from sinusim.cli.commands import CliError
from sinusim.controller import paper
from sinusim.controller.estimation.observer import decay_rate_at, design_observer
from sinusim.controller.models.plant import ModelSet, model_set


def describe_model_set(ms: ModelSet) -> dict[str, Any]:
    """The JSON object ``sinusim model --json`` prints (regions most negative first)."""
    regions = []
    for r in ms.regions:
        eig = r.poles()
        regions.append(
            {
                "A": r.A.tolist(),
                "B": r.B.tolist(),
                "C": r.C.tolist(),
                "eig_A": [{"modulus": float(abs(z)), "angle": float(np.angle(z))} for z in eig],
                "controllable": r.is_controllable(),
                "observable": r.is_observable(),
            }
        )
    return {
        "model": ms.name,
        "ts": ms.ts,
        "region_bounds_m": list(ms.region_bounds_m),
        "regions": regions,
        "observer": describe_observer(ms),
    }


def describe_observer(ms: ModelSet) -> dict[str, Any]:
    """The eq (6) observer of this set at the paper's decay rate, with its numpy certificate."""
    rho = decay_rate_at(paper.OBSERVER_DECAY_RATE, ms.ts)
    a = [r.A for r in ms.regions]
    c = [r.C for r in ms.regions]
    try:
        d = design_observer(a, c, rho=rho)
    except ValueError as exc:
        return {"L": None, "rho": rho, "certified": False, "spectral_radius_per_region": None, "error": str(exc)}
    return {
        "L": d.L[:, 0].tolist(),
        "rho": rho,
        "certified": d.certified,
        "spectral_radius_per_region": list(d.spectral_radius_per_region),
    }


def _run(args: argparse.Namespace) -> int:
    if not (math.isfinite(args.ts) and args.ts > 0):
        raise CliError(f"--ts must be a positive number of seconds, got {args.ts}")
    try:
        ms = model_set(args.model, ts=args.ts)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    out = describe_model_set(ms)
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        print(f"model set {ms.name!r}, Ts = {ms.ts * 1e3:g} ms, bounds {ms.region_bounds_m} m")
        for i, r in enumerate(out["regions"]):
            mods = ", ".join(f"{e['modulus']:.4f}@{e['angle']:+.3f}" for e in r["eig_A"])
            print(f"  region {i}: eig(A) = [{mods}], controllable={r['controllable']}, observable={r['observable']}")
        ob = out["observer"]
        print(f"  observer: rho = {ob['rho']:.4f}, certified = {ob['certified']}, L = {ob['L']}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("model", help="print the piecewise-linear plant model set")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.add_argument("--model", choices=["paper", "derived"], default="derived", help="model set (default: derived)")
    p.add_argument("--ts", type=float, default=paper.SAMPLE_TIME_S, help="sample time [s] (default: 0.005)")
    p.set_defaults(func=_run)

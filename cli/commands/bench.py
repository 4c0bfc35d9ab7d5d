"""``sinusim bench [--quick | --floor SECONDS | --store | --load | --population N] [--json]``: controller latency, loop timing and tracking (``sinusim.bench.run``); ``--store``: the store (``sinusim.bench.storage``); ``--load``: the loop under web load (``sinusim.bench.load_test``); ``--population``: the population benchmark (``sinusim.bench.population``), with ``--bound OPS`` the tracking bound (``sinusim.bench.bound``)."""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Callable
from pathlib import Path

from sinusim.bench.population import format_population, run_population
from sinusim.controller.simulation.operators import ARM_SPREAD
from sinusim.bench.run import format_report, run, run_floor
from sinusim.controller.params import CONTROLLER_NAMES


def _run(args: argparse.Namespace) -> int:
    # Progress goes to stderr so that --json output stays one object on stdout.
    def progress(msg: str) -> None:
        print(f"bench: {msg}", file=sys.stderr, flush=True)

    if args.floor is not None and not (math.isfinite(args.floor) and 0.5 <= args.floor <= 600):
        print(f"sinusim bench: --floor must be 0.5-600 s, got {args.floor:g}", file=sys.stderr)
        return 2
    if args.bound is not None:
        return _bound(args, progress)
    if args.population is not None:
        try:
            pop = run_population(args.population, args.seed, controllers=args.controllers.split(",") if args.controllers else
                                 CONTROLLER_NAMES, models=args.models.split(","), plants=args.plants.split(","),
                                 formulation=args.formulation, workers=args.workers,
                                 cache_dir=Path(args.cache) if args.cache else None, arm_spread=args.arm_spread,
                                 progress=progress)
        except ValueError as exc:
            print(f"sinusim bench: {exc}", file=sys.stderr)
            return 2
        print(json.dumps(pop) if args.json else format_population(pop))
        return 0
    if args.store:
        from sinusim.bench.storage import format_store_report, run_store

        res = run_store(quick=args.quick, progress=progress)
        print(json.dumps(res) if args.json else format_store_report(res))
        return 0
    if args.load:
        from sinusim.bench.load_test import format_load, run_load

        seconds = 10.0 if args.quick else 20.0
        res = run_load(seconds=seconds, trial_s=120.0 if args.quick else 600.0, progress=progress)
        print(json.dumps(res) if args.json else format_load(res))
        return 0
    res = run_floor(args.floor, progress=progress) if args.floor is not None else run(quick=args.quick, progress=progress)
    print(json.dumps(res) if args.json else format_report(res))
    return 0


def _bound(args: argparse.Namespace, progress: Callable[[str], None]) -> int:
    from sinusim.bench.bound import format_bounds, run_bounds

    controllers = args.controllers.split(",") if args.controllers else ["qmm-du-ipm"]
    models = args.models.split(",")
    try:
        if args.population is None:
            raise ValueError("--bound needs --population N (and --seed S)")
        if len(controllers) != 1 or len(models) != 1:
            raise ValueError("--bound takes one controller (--controllers) and one model set (--models)")
        if args.arm_spread != ARM_SPREAD:
            raise ValueError("--bound runs the issue's population only: leave out --arm-spread")
        ops = [int(v) for v in args.bound.split(",")]
        res = run_bounds(args.population, args.seed, ops, controller=controllers[0], model=models[0],
                         formulation=args.formulation, progress=progress)
    except ValueError as exc:
        print(f"sinusim bench: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(res) if args.json else format_bounds(res))
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = subparsers.add_parser("bench", help="Benchmark the controllers (latency, loop timing, tracking).")
    p.add_argument("--quick", action="store_true", help="100 states, 10 s loops, the 'fast' profile only.")
    p.add_argument("--floor", type=float, metavar="SECONDS", default=None,
                   help="Only this machine's timing floor: a clock-reading probe thread, then an empty-tick 1 kHz "
                        "loop, SECONDS each (0.5-600), and whether the 1 kHz loop targets are reachable here.")
    p.add_argument("--population", type=int, metavar="N", default=None,
                   help="Population benchmark: every controller on N synthetic operators (seeded), both model sets.")
    p.add_argument("--seed", type=int, default=0, help="Seed of the population (default 0).")
    p.add_argument("--controllers", default=None, help="Comma-separated controllers for --population (default: all).")
    p.add_argument("--models", default="paper,derived", help="Comma-separated model sets for --population.")
    p.add_argument("--plants", default="derived",
                   help="Comma-separated true plants for --population: derived (the operator's arm, eq 3's device; "
                        "default), device (a device drawn per operator, eq 3 +-30 %%), paper (eqs 35-37).")
    p.add_argument("--formulation", choices=["offset-free", "paper"], default="offset-free",
                   help="Controller formulation for --population (docs/CONTROLLER.md section 9).")
    p.add_argument("--arm-spread", type=float, default=ARM_SPREAD, metavar="S",
                   help=f"With --population: each arm parameter is Table 3's times a factor in 1 -/+ S (0-0.9; "
                        f"default {ARM_SPREAD:g}, the issue's population; wider probes operators beyond it).")
    p.add_argument("--workers", type=int, default=1, help="Worker processes for --population (default 1).")
    p.add_argument("--cache", default=None, metavar="DIR", help="Store each --population run here and reuse it.")
    p.add_argument("--bound", default=None, metavar="OPS",
                   help="With --population: for these operators (comma-separated), the clairvoyant tracking bound "
                        "of one controller (--controllers) and model set (--models) and the bound from 0-50 ms before "
                        "the reference turns (docs/BENCHMARKS.md).")
    p.add_argument("--store", action="store_true",
                   help="Only the store: sample write throughput beside a 1 kHz loop, and trial-table and cohort "
                        "listing latency over 10,000 trials, on SQLite and a throwaway PostgreSQL (docs/BENCHMARKS.md).")
    p.add_argument("--load", action="store_true",
                   help="Only the loop under web load: 200 telemetry clients and 500 REST requests in flight against "
                        "`sinusim serve`, against an idle baseline of the same run (--quick: 10 s phases).")
    p.add_argument("--json", action="store_true", help="Print one JSON object.")
    p.set_defaults(func=_run)

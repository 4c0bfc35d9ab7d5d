"""``sinusim reproduce``: the paper's Section 4 experiments as figures and report.md."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from sinusim.cli.commands import CliError, checked_rate
from sinusim.controller.params import CONTROLLER_NAMES
from sinusim.controller.simulation.profiles import SHIPPED_PROFILES


def _csv(value: str) -> list[str]:
    return [v.strip() for v in value.split(",") if v.strip()]


def _run(args: argparse.Namespace) -> int:
    from sinusim.server.report import run_all, write_report

    profiles, controllers, models = _csv(args.profiles), _csv(args.controllers), _csv(args.models)
    for flag, values in (("--profiles", profiles), ("--controllers", controllers), ("--models", models)):
        if not values:
            raise CliError(f"{flag} names nothing: give at least one, comma-separated")
    checked_rate(args.rate)
    if args.jobs is not None and args.jobs < 1:
        raise CliError(f"--jobs must be at least 1, got {args.jobs}")
    for c in controllers:
        name, _, form = c.partition(":")
        if name not in CONTROLLER_NAMES or form not in ("", "paper"):
            raise CliError(f"unknown controller {c!r}: expected NAME[:paper] with NAME one of {', '.join(CONTROLLER_NAMES)}")
    for m in models:
        name, _, plant = m.partition("@")
        if name not in ("paper", "derived") or plant not in ("", "paper", "derived"):
            raise CliError(f"unknown model set {m!r}: expected MODEL[@PLANT] with paper or derived")
    for p in profiles:
        if p not in SHIPPED_PROFILES and not Path(p).exists():
            raise CliError(f"no profile {p!r}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    def progress(done: int, total: int, what: str) -> None:
        sys.stderr.write(f"\rsimulating [{done}/{total}] {what:<40}")
        sys.stderr.flush()

    runs = run_all(out, profiles=profiles, controllers=controllers, models=models, rate_hz=args.rate,
                   reuse=args.reuse, jobs=args.jobs, progress=progress)
    sys.stderr.write("\nwriting figures and report\n")
    extra = [Path(f).read_text() for f in args.append] if args.append else []
    path = write_report(out, runs, profiles=profiles, controllers=controllers, models=models, extra_sections=extra)
    print(path)
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("reproduce", help="run the paper's Section 4 experiments and write figures and report.md")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--profiles", default=",".join(SHIPPED_PROFILES), help="comma-separated profiles")
    p.add_argument("--controllers", default="qmm-du,qmm-u,kothare,pd",
                   help="comma-separated controllers, NAME[:paper] (':paper': the paper's formulation, else ours)")
    p.add_argument("--models", default="derived,paper,paper@paper",
                   help="comma-separated MODEL[@PLANT]: the controller's model set and the true plant (default derived)")
    p.add_argument("--rate", type=float, default=200.0, help="control rate [Hz]")
    p.add_argument("--jobs", type=int, default=None, help="worker processes (default: min(2, cores))")
    p.add_argument("--reuse", action="store_true", help="reuse cached runs in OUT/runs")
    p.add_argument("--append", action="append", help="markdown file appended to the report (repeatable)")
    p.set_defaults(func=_run)

"""``sinusim skill-study``: do the trainee metrics tell simulated novices from experts? (docs/ASSESSMENT.md)"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from sinusim.cli.commands import CliError
from sinusim.cli.commands.simulate import progress_bar
from sinusim.controller.params import CONTROLLER_NAMES
from sinusim.controller.simulation.skill_study import run_skill_study, study_markdown


def _run(args: argparse.Namespace) -> int:
    if args.controller not in CONTROLLER_NAMES:
        raise CliError(f"unknown controller {args.controller!r}: expected one of {', '.join(CONTROLLER_NAMES)}")
    if not 2 <= args.n <= 1000:
        raise CliError(f"--n must be within 2-1000, got {args.n}")
    bar = None if args.json else progress_bar(f"skill study, {args.n} + {args.n} trials")
    try:
        study = run_skill_study(args.n, seed=args.seed, controller=args.controller, model=args.model,
                                whole_trial=not args.pre_indented, progress=bar)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    if args.out is not None:
        args.out.write_text(json.dumps(study.to_dict(), indent=1) + "\n", encoding="utf-8")
    if args.json:
        print(json.dumps(study.to_dict()))
    else:
        print(study_markdown(study))
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("skill-study", help="simulated novices vs experts: which trainee metrics separate them")
    p.add_argument("--n", type=int, default=20, help="trials per skill (default 20)")
    p.add_argument("--seed", type=int, default=0, help="operators are drawn from this seed")
    p.add_argument("--controller", default="qmm-du-rt", help=f"one of {', '.join(CONTROLLER_NAMES)}")
    p.add_argument("--model", choices=["paper", "derived"], default="derived")
    p.add_argument("--pre-indented", action="store_true",
                   help="start each trial pre-indented 1.5-3 s before the fracture (faster) instead of above the tissue")
    p.add_argument("--out", type=Path, help="also write every trial's metrics and the comparison as JSON here")
    p.add_argument("--json", action="store_true", help="print JSON instead of the Markdown table")
    p.set_defaults(func=_run)

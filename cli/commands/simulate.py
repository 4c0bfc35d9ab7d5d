"""``sinusim simulate``: one closed-loop run on a profile, printing its metrics."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable

from sinusim.cli.commands import CliError, checked_rate
from sinusim.controller.params import CONTROLLER_NAMES, ControllerParams
from sinusim.controller.simulation.closed_loop import metrics_of, simulate
from sinusim.controller.simulation.operators import draw_operator, operator_profile
from sinusim.controller.simulation.profiles import ProfileError, load_profile, rig_params_for


def progress_bar(label: str) -> Callable[[float], None]:
    """A one-line progress bar on stderr."""

    def show(frac: float) -> None:
        n = int(frac * 30)
        sys.stderr.write(f"\r{label} [{'#' * n}{'.' * (30 - n)}] {frac * 100:5.1f}%")
        if frac >= 1.0:
            sys.stderr.write("\n")
        sys.stderr.flush()

    return show


def _run(args: argparse.Namespace) -> int:
    if args.controller not in CONTROLLER_NAMES:
        raise CliError(f"unknown controller {args.controller!r}: expected one of {', '.join(CONTROLLER_NAMES)}")
    checked_rate(args.rate)
    if args.operator is not None:
        # A seeded synthetic operator (its arm, start and push shape) instead of a profile.
        try:
            spec = draw_operator(args.operator)
        except ValueError as exc:
            raise CliError(f"--operator: {exc}") from None
        prof = operator_profile(spec)
        params = spec.rig_params(controller=ControllerParams(name=args.controller, model=args.model,  # type: ignore[arg-type]
                                                             formulation=args.formulation))
    else:
        try:
            prof = load_profile(args.profile)
        except ProfileError as exc:
            raise CliError(str(exc)) from None
        params = rig_params_for(args.profile, controller=args.controller, model=args.model, formulation=args.formulation)
    if prof.duration_s < 1.0 / args.rate:
        raise CliError(f"profile {prof.name!r} lasts {prof.duration_s:.3g} s, less than one control tick "
                       f"({1e3 / args.rate:.3g} ms at {args.rate:g} Hz)")
    bar = None if args.json else progress_bar(f"{prof.name} {args.controller}")
    try:
        res = simulate(prof.force_at, prof.duration_s, params=params, rate_hz=args.rate, plant=args.plant, progress=bar)
    except ValueError as exc:
        raise CliError(f"design failed: {exc}") from None
    if bar is not None:
        bar(1.0)
    m = metrics_of(res).to_dict() | {"plant": res.plant}
    if args.json:
        print(json.dumps(m))
    else:
        for k, v in m.items():
            print(f"{k:>22}: {v}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("simulate", help="run one closed-loop simulation and print its metrics")
    p.add_argument("--profile", default="medium",
                   help="shipped profile (slow, medium, fast, default medium) or a t,force CSV; a trial's CSV download "
                        "replays its measured force")
    p.add_argument("--operator", type=int, default=None, metavar="SEED",
                   help="a seeded synthetic operator (sinusim.controller.simulation.operators) instead of --profile")
    p.add_argument("--controller", default="qmm-du-ipm",
                   help=f"one of {', '.join(CONTROLLER_NAMES)} (default qmm-du-ipm: the exact MPC, chosen on the population benchmark)")
    p.add_argument("--formulation", choices=["offset-free", "paper"], default="offset-free",
                   help="offset-free (ours, default) or the paper's formulation (docs/CONTROLLER.md section 9)")
    p.add_argument("--model", choices=["paper", "derived"], default="derived",
                   help="the model set the observer and controller use: derived (ours, from eq 3 + eq 33 with the "
                        "mean arm; default) or the paper's matrices, eqs 35-37")
    p.add_argument("--rate", type=float, default=200.0, help="control rate [Hz] (default 200)")
    p.add_argument("--plant", choices=["derived", "paper"], default="derived",
                   help="true plant: eq 3 + eq 33 with the profile's arm (default), or the paper's eqs 35-37")
    p.add_argument("--json", action="store_true", help="print the metrics as one JSON object, no progress bar")
    p.set_defaults(func=_run)

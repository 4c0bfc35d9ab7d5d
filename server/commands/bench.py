"""``sinusim bench [--quick] [--json]``: controller latency, loop timing and tracking (``bench.run``)."""

from __future__ import annotations

import argparse
import json
import sys

from bench.run import format_report, run


def _run(args: argparse.Namespace) -> int:
    # Progress goes to stderr so that --json output stays one object on stdout.
    res = run(quick=args.quick, progress=lambda msg: print(f"bench: {msg}", file=sys.stderr, flush=True))
    print(json.dumps(res) if args.json else format_report(res))
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = subparsers.add_parser("bench", help="Benchmark the controllers (latency, loop timing, tracking).")
    p.add_argument("--quick", action="store_true", help="100 states, 10 s loops, the 'fast' profile only.")
    p.add_argument("--json", action="store_true", help="Print one JSON object.")
    p.set_defaults(func=_run)

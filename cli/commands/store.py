"""``sinusim store migrate --from URL --to URL``: copy a station's history into another store, and verify it."""

from __future__ import annotations

import argparse
import json
import sys

from sinusim.cli.commands import CliError


def _migrate(args: argparse.Namespace) -> int:
    # Imported here: `sinusim --help` stays fast.
    from sinusim.server.storage import StorageError, default_station_name, open_store
    from sinusim.server.storage.engine import parse_store_url
    from sinusim.server.storage.copy import RunningTrialError, copy_store

    station = args.station or default_station_name()
    try:
        source_file = parse_store_url(args.source).path
    except ValueError as exc:
        raise CliError(str(exc)) from None
    if source_file is not None and not source_file.is_file():  # opening it would make an empty store there
        raise CliError(f"--from {args.source}: no SQLite store at {source_file} (sqlite:///relative/path, "
                       "sqlite:////absolute/path)")
    try:
        src = open_store(args.source, station=station)
        dst = open_store(args.target, station=station)
    except (StorageError, ValueError) as exc:
        raise CliError(str(exc)) from exc

    def progress(done: int, total: int) -> None:
        if not args.json and (done == total or done % 50 == 0):
            print(f"\r  trials {done}/{total}", end="\n" if done == total else "", file=sys.stderr, flush=True)

    try:
        report = copy_store(src, dst, station=station, progress=progress)
    except RunningTrialError as exc:
        raise CliError(str(exc)) from exc
    except StorageError as exc:
        raise CliError(f"storage: {exc.reason}") from exc
    finally:
        src.close()
        dst.close()
    if args.json:
        print(json.dumps({"from": src.url.display, "to": dst.url.display, "copied": report.copied,
                          "present": report.present, "unreadable": report.unreadable,
                          "mismatches": report.mismatches, "verified": report.verified}, indent=2))
    else:
        print(f"{src.url.display} -> {dst.url.display}")
        for kind, n in report.copied.items():
            had = report.present.get(kind)
            print(f"  {kind:<13} {n:>10} copied" + (f", {had} already there" if had is not None else ""))
        for line in report.unreadable:
            print(f"  skipped, unreadable: {line}")
        print("verified: every trial's samples and events counted on both sides" if report.verified
              else "NOT verified:\n  " + "\n  ".join(report.mismatches))
    return 0 if report.verified else 1


def register(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    parser = subparsers.add_parser("store", help="manage the trials store", description="Manage the trials store.")
    sub = parser.add_subparsers(dest="store_command", required=True, metavar="ACTION")
    migrate = sub.add_parser(
        "migrate", help="copy a store's history into another, idempotently",
        description="Copy subjects, calibrations, presets and trials (with events and samples) from one store into "
                    "another, e.g. a station's SQLite file into the lab's PostgreSQL. Rows the target has are left "
                    "alone: running it twice copies nothing twice. Both stores are migrated to this version's "
                    "schema first. Exit code 1 if the counts do not verify.")
    migrate.add_argument("--from", dest="source", required=True, metavar="URL", help="source store URL")
    migrate.add_argument("--to", dest="target", required=True, metavar="URL", help="target store URL")
    migrate.add_argument("--station", default=None, metavar="NAME",
                         help="station of source rows that have none (from before stations; default the host name)")
    migrate.add_argument("--json", action="store_true", help="print the report as JSON")
    migrate.set_defaults(func=_migrate)

"""``sinusim calibrate``: tare and scale the load cell with a known weight.

Walks the user through two steps (remove all load, press Enter; put the known
weight on, press Enter), averages ``--samples`` raw readings for each, shows
the result and saves it to ``<data-dir>/calibration/<port-slug>.json``, where
``make_force_sensor`` finds it. Prompts read lines from stdin, so the command
runs non-interactively when stdin is piped; ``--yes`` saves without asking.
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from pathlib import Path

from sinusim.cli.commands import CliError
from sinusim.controller.paper import LOAD_CELL_CAPACITY_KGF
from sinusim.devices.base import DeviceState
from sinusim.devices.calibration import (
    Calibration,
    calibration_path,
    save_calibration,
    scale_from_known_mass,
    tare,
)
from sinusim.devices.factory import SerialSpec, parse_force_sensor_spec
from sinusim.devices.serial_sensor import SerialForceSensor

#: Poll period while collecting samples [s]; well under the ~7 ms sample period.
_POLL_S: float = 0.002


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "calibrate",
        help="tare and scale the load cell with a known weight",
        description=__doc__.split("\n\n")[0],
    )
    parser.add_argument(
        "--force-sensor", required=True, metavar="serial:PORT[@BAUD][,framed]",
        help="the load cell to calibrate",
    )
    parser.add_argument("--data-dir", type=Path, default=Path("data"), help="default: ./data")
    parser.add_argument("--mass-kg", type=float, default=0.5, help="known weight [kg], default 0.5")
    parser.add_argument("--samples", type=int, default=100, help="readings averaged per step")
    parser.add_argument(
        "--settle-s", type=float, default=0.5,
        help="wait after each Enter before sampling [s], default 0.5",
    )
    parser.add_argument(
        "--timeout-s", type=float, default=5.0,
        help="give up when the port gives no data for this long [s], default 5",
    )
    parser.add_argument("--yes", action="store_true", help="save without asking")
    parser.set_defaults(func=run)


def _prompt(message: str) -> str:
    print(message, end="", flush=True)
    line = sys.stdin.readline()
    if not line:
        raise CliError("stdin closed before the calibration finished")
    return line.strip()


#: Past the timeout, how long to wait for the outcome of an open still in progress, so that the error names it [s].
OPEN_OUTCOME_WAIT_S = 2.0


def _wait_ok(sensor: SerialForceSensor, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while True:
        state = sensor.state
        if state.state is DeviceState.OK:
            return
        now = time.monotonic()
        # On a loaded machine the reader may not have tried the port yet: "opening PORT" says nothing of why.
        opening = state.state is DeviceState.CONNECTING and state.reason.startswith("opening ")
        if now >= deadline and not (opening and now < deadline + OPEN_OUTCOME_WAIT_S):
            raise CliError(f"no data from {sensor.port}: {state.reason or state.state.value}")
        time.sleep(0.01)


def _collect(sensor: SerialForceSensor, n: int, *, timeout_s: float) -> list[float]:
    """``n`` distinct raw readings [counts] that arrive from now on."""
    counts: list[float] = []
    last_seq = sensor.latest_raw().seq
    deadline = time.monotonic() + timeout_s
    while len(counts) < n:
        raw = sensor.latest_raw()
        if raw.seq != last_seq:
            counts.append(raw.counts)
            last_seq = raw.seq
            deadline = time.monotonic() + timeout_s
        elif time.monotonic() > deadline:
            raise CliError(
                f"no data from {sensor.port} for {timeout_s:g} s (got {len(counts)} of {n} samples)"
            )
        else:
            time.sleep(_POLL_S)
    return counts


def run(args: argparse.Namespace) -> int:
    try:
        spec = parse_force_sensor_spec(args.force_sensor)
    except ValueError as exc:
        raise CliError(str(exc)) from exc
    if not isinstance(spec, SerialSpec):
        raise CliError(f"calibrate needs serial:PORT[@BAUD][,framed], got {args.force_sensor!r}")
    if not (math.isfinite(args.mass_kg) and 0 < args.mass_kg <= LOAD_CELL_CAPACITY_KGF):
        raise CliError(f"--mass-kg must be in (0, {LOAD_CELL_CAPACITY_KGF}] kg, got {args.mass_kg}")
    if args.samples < 1:
        raise CliError(f"--samples must be >= 1, got {args.samples}")
    if not (args.timeout_s > 0 and args.settle_s >= 0):
        raise CliError("--timeout-s must be > 0 and --settle-s >= 0")

    # Raw counts are what is being calibrated, so no range check on them.
    sensor = SerialForceSensor(
        spec.port, baud=spec.baud, protocol=spec.protocol, max_abs_force_n=None, max_jump_n=None,
        stale_after_s=args.timeout_s,
    )
    sensor.open()
    try:
        _wait_ok(sensor, args.timeout_s)
        _prompt("Step 1/2: remove all load from the cell, then press Enter. ")
        time.sleep(args.settle_s)
        empty = _collect(sensor, args.samples, timeout_s=args.timeout_s)
        offset = tare(empty)
        _prompt(f"Step 2/2: put the {args.mass_kg:g} kg weight on the cell, then press Enter. ")
        time.sleep(args.settle_s)
        loaded = _collect(sensor, args.samples, timeout_s=args.timeout_s)
        try:
            calibration = scale_from_known_mass(loaded, args.mass_kg, offset, tare_samples=empty)
        except ValueError as exc:
            raise CliError(str(exc)) from exc
    finally:
        sensor.close()

    _report(calibration, empty, loaded, args.mass_kg)
    path = calibration_path(args.data_dir, spec.port)
    if not args.yes and _prompt(f"Save to {path}? [y/N] ").lower() not in ("y", "yes"):
        print("not saved")
        return 1
    print(f"saved {save_calibration(calibration, args.data_dir, spec.port)}")
    return 0


def _report(calibration: Calibration, empty: list[float], loaded: list[float], mass_kg: float) -> None:
    noise_counts = statistics.pstdev(empty)
    print(f"offset:       {calibration.offset_counts:.2f} counts ({len(empty)} samples)")
    print(f"scale:        {calibration.newtons_per_count:.6g} N/count")
    print(
        f"known weight: {mass_kg:g} kg -> {calibration.force_n(statistics.fmean(loaded)):.4f} N "
        f"({len(loaded)} samples)"
    )
    noise_n = noise_counts * abs(calibration.newtons_per_count)
    print(f"noise (tare): {noise_counts:.2f} counts = {noise_n:.4f} N rms")

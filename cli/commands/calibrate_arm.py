"""``sinusim calibrate-arm``: identify a trainee's arm (m, k1, k2, b1, b2) from a multisine calibration.

Four ways to run it:

* default: a simulated trainee whose arm is Table 3 scaled by
  ``--arm-factors`` is calibrated offline; the estimate is printed with its
  quality and its error against the truth;
* ``--csv FILE``: identify from a recorded calibration (columns
  ``t,position_m,force_n[,command_n]``, uniform t, the multisine from t = 0);
* ``--server URL --subject NAME``: calibrate on a running ``sinusim serve``
  through ``POST /api/subjects/{id}/calibrate`` (the subject is created if
  needed; the instructor token comes from ``--token``, the environment
  variable SINUSIM_INSTRUCTOR_TOKEN or ``--data-dir``/instructor_token);
* ``--benefit --out DIR``: the benefit table of the reproduction report
  (arms 30 % away from Table 3; mean-arm vs identified-arm controller).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import sys
import urllib.error
import urllib.parse
import urllib.request
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from sinusim.cli.commands import CliError
from sinusim.cli.commands.simulate import progress_bar
from sinusim.controller.estimation.identification import (
    MAX_EXCITATION_N,
    CalibrationData,
    ExcitationError,
    identify_arm,
    simulate_calibration,
)
from sinusim.controller.models.plant import ARM_FIELDS, ArmParams
from sinusim.controller.params import CONTROLLER_NAMES


def _factors(value: str) -> tuple[float, ...]:
    try:
        f = tuple(float(v) for v in value.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected five comma-separated numbers, got {value!r}") from None
    if len(f) != 5 or not all(math.isfinite(v) and v > 0 for v in f):
        raise argparse.ArgumentTypeError(f"expected five positive factors (m, k1, k2, b1, b2), got {value!r}")
    return f


def _read_csv(path: Path) -> CalibrationData:
    try:
        with path.open(newline="", encoding="utf-8-sig") as fh:  # -sig: a spreadsheet's byte-order mark
            rows = list(csv.DictReader(fh))
    except (OSError, UnicodeDecodeError) as exc:
        raise CliError(f"cannot read {path}: {exc}") from None
    need = ("t", "position_m", "force_n")
    if not rows or any(k not in rows[0] for k in need):
        raise CliError(f"{path}: expected a header with {', '.join(need)}[, command_n]")
    if len(rows) < 2:
        raise CliError(f"{path}: fewer than 2 rows, so no sampling interval")
    keys = [k for k in (*need, "command_n") if k in rows[0]]
    cols_of: dict[str, list[float]] = {k: [] for k in keys}
    for line_no, r in enumerate(rows, start=2):
        try:
            for k in keys:
                cols_of[k].append(float(r[k]))  # r[k] is None on a short row
        except (TypeError, ValueError):
            raise CliError(f"{path}: line {line_no}: expected numbers in {', '.join(keys)}") from None
    cols = {k: np.array(v) for k, v in cols_of.items()}
    dt = np.diff(cols["t"])
    if not (dt[0] > 0 and np.allclose(dt, dt[0], rtol=1e-3)):
        raise CliError(f"{path}: t must increase in uniform steps (the first step is {dt[0]:g} s)")
    return CalibrationData(float(dt[0]), cols["position_m"], cols["force_n"],
                           cols.get("command_n", np.zeros_like(cols["t"])))


def _estimate_dict(est: Any, truth: ArmParams | None) -> dict[str, Any]:
    out: dict[str, Any] = {
        "arm": est.arm.model_dump(), "converged": est.converged, "fit_percent": est.fit_percent,
        "relative_std": dict(zip(ARM_FIELDS, est.relative_std)), "ambiguity": est.ambiguity,
        "alternative": est.alternative.model_dump() if est.alternative is not None else None,
        "rls_relative_change": est.rls_relative_change, "samples": est.samples,
    }
    if truth is not None:
        out["truth"] = truth.model_dump()
        out["error_percent"] = dict(zip(ARM_FIELDS, (100 * (est.arm.values() / truth.values() - 1)).tolist()))
    return out


def _print(result: dict[str, Any], as_json: bool) -> None:
    if as_json:
        print(json.dumps(result))
        return
    arm, std = result["arm"], result["relative_std"]
    err = result.get("error_percent", {})
    for k in ARM_FIELDS:
        extra = f"   error {err[k]:+6.2f} %" if k in err else ""
        print(f"{k:>14}: {arm[k]:10.4g}  (std {100 * std[k]:6.2f} %){extra}")
    print(f"{'converged':>14}: {result['converged']}   fit {result['fit_percent']:.2f} %   "
          f"ambiguity {result['ambiguity']:.2f}")
    if result.get("detail"):
        print(f"{'detail':>14}: {result['detail']}")


def _token(args: argparse.Namespace) -> str:
    token = args.token or os.environ.get("SINUSIM_INSTRUCTOR_TOKEN")
    if token:
        return token
    path = Path(args.data_dir) / "instructor_token"
    try:
        return path.read_text().strip()
    except OSError:
        raise CliError(f"no instructor token: pass --token, set SINUSIM_INSTRUCTOR_TOKEN or check {path}") from None


def _request(method: str, url: str, token: str, body: dict[str, Any] | None = None, *, timeout: float) -> Any:
    req = urllib.request.Request(url, method=method, data=json.dumps(body).encode() if body is not None else None,
                                 headers={"Authorization": f"Bearer {token}", "Content-Type": "application/json"})
    try:
        with urllib.request.urlopen(req, timeout=timeout) as resp:  # noqa: S310 - the user's own server URL
            return json.loads(resp.read() or b"null")
    except urllib.error.HTTPError as exc:
        try:
            detail = json.loads(exc.read()).get("detail", exc.reason)
        except (ValueError, AttributeError):
            detail = exc.reason
        raise CliError(f"{method} {url}: HTTP {exc.code}: {detail}") from None
    except (urllib.error.URLError, TimeoutError, ConnectionError) as exc:
        raise CliError(f"{method} {url}: {exc}") from None


def _on_server(args: argparse.Namespace) -> dict[str, Any]:
    base, token = args.server.rstrip("/"), _token(args)
    subjects = _request("GET", f"{base}/api/subjects", token, timeout=10)["items"]
    match = [s for s in subjects if s["name"] == args.subject]
    subject = match[0] if match else _request("POST", f"{base}/api/subjects", token, {"name": args.subject}, timeout=10)
    body = {"duration_s": args.duration_s, "amplitude_n": args.amplitude_n, "apply": not args.no_apply}
    sys.stderr.write(f"calibrating {args.subject!r} for {args.duration_s:g} s: the trainee holds the tool loosely\n")
    done = _request("POST", f"{base}/api/subjects/{subject['id']}/calibrate", token, body,
                    timeout=4 * args.duration_s + 60)
    return done["calibration"]


def _benefit(args: argparse.Namespace) -> int:
    from sinusim.controller.simulation.reproduction import away_arms, calibration_benefit, identification_sweep
    from sinusim.server.report import benefit_markdown, put_benefit_section

    if args.controller not in CONTROLLER_NAMES:
        raise CliError(f"unknown controller {args.controller!r}: expected one of {', '.join(CONTROLLER_NAMES)}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if not args.json:
        sys.stderr.write(f"identifying Table 3 and {args.sweep_arms} arms 30 % away from it\n")
    # The benefit arms are the first of the sweep's, with the same seeds: one calibration each.
    sweep = identification_sweep([(1.0,) * 5, *away_arms(max(args.sweep_arms, args.arms))],
                                 calibration_s=args.duration_s, seed=args.seed)
    bar = None if args.json else progress_bar(f"benefit, {args.arms} arms")
    rows = calibration_benefit(sweep[1:1 + args.arms], controller=args.controller, seed=args.seed, progress=bar)
    command = (f"sinusim calibrate-arm --benefit --arms {args.arms} --sweep-arms {args.sweep_arms} "
               f"--controller {args.controller} "
               f"--duration-s {args.duration_s:g} --seed {args.seed} --out {args.out}")
    result = {"identification": [asdict(r) | {"estimate": r.estimate.model_dump()} for r in sweep],
              "benefit": [asdict(r) for r in rows]}
    (out / "calibration_benefit.json").write_text(json.dumps(result, indent=1))
    report = put_benefit_section(out, benefit_markdown(rows, sweep, command=command, controller=args.controller,
                                                       calibration_s=args.duration_s))
    print(json.dumps(result) if args.json else report)
    return 0


def _run(args: argparse.Namespace) -> int:
    if not (math.isfinite(args.amplitude_n) and 0 < args.amplitude_n <= MAX_EXCITATION_N):
        raise CliError(f"--amplitude-n must be within (0, {MAX_EXCITATION_N:g}] N, got {args.amplitude_n}")
    if not (math.isfinite(args.duration_s) and 20.0 <= args.duration_s <= 120.0):
        raise CliError(f"--duration-s must be within 20-120 s (two 10 s multisine periods at least), got {args.duration_s}")
    if args.benefit:
        if not (1 <= args.arms <= 32 and 0 <= args.sweep_arms <= 32):
            raise CliError(f"--arms must be 1-32 and --sweep-arms 0-32, got {args.arms} and {args.sweep_arms}")
        return _benefit(args)
    if args.server:
        if not args.subject:
            raise CliError("--server needs --subject NAME")
        _print(_on_server(args), args.json)
        return 0
    truth = None
    if args.csv:
        data = _read_csv(Path(args.csv))
    else:
        if not (math.isfinite(args.rate) and 50 <= args.rate <= 5000):
            raise CliError(f"--rate must be within 50-5000 Hz, got {args.rate}")
        truth = ArmParams().scaled(args.arm_factors)
        data = simulate_calibration(truth, duration_s=args.duration_s, ts=1.0 / args.rate,
                                    amplitude_n=args.amplitude_n, seed=args.seed)
    try:
        est = identify_arm(data)
    except ExcitationError as exc:
        raise CliError(f"calibration rejected: {exc}") from None
    _print(_estimate_dict(est, truth), args.json)
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("calibrate-arm", help="identify a trainee's arm model from a multisine calibration",
                       description=__doc__.split("\n\n")[0])
    where = p.add_mutually_exclusive_group()
    where.add_argument("--csv", help="identify from a recorded t,position_m,force_n[,command_n] CSV")
    where.add_argument("--server", help="calibrate on a running server, e.g. http://127.0.0.1:8000")
    where.add_argument("--benefit", action="store_true", help="write the benefit table into OUT/report.md")
    p.add_argument("--arm-factors", type=_factors, default=(1.3, 0.7, 1.3, 1.3, 0.7),
                   help="simulated trainee: Table 3 times these (m,k1,k2,b1,b2) (default 1.3,0.7,1.3,1.3,0.7)")
    p.add_argument("--duration-s", type=float, default=30.0, help="excitation length [s] (20-120, default 30)")
    p.add_argument("--amplitude-n", type=float, default=1.5, help="peak excitation [N] (<= 2, default 1.5)")
    p.add_argument("--rate", type=float, default=1000.0, help="simulated sample rate [Hz] (default 1000)")
    p.add_argument("--seed", type=int, default=0, help="noise seed (default 0)")
    p.add_argument("--subject", help="subject name (with --server)")
    p.add_argument("--no-apply", action="store_true", help="with --server: store the estimate but keep the controller")
    p.add_argument("--token", help="instructor token (with --server)")
    p.add_argument("--data-dir", type=Path, default=Path("data"), help="where the server keeps its token (default ./data)")
    p.add_argument("--arms", type=int, default=8, help="with --benefit: number of arms (default 8)")
    p.add_argument("--sweep-arms", type=int, default=32, help="with --benefit: arms of the accuracy table (default 32)")
    p.add_argument("--controller", default="qmm-du-rt", help="with --benefit: controller (default qmm-du-rt)")
    p.add_argument("--out", default="docs/reproduction", help="with --benefit: report folder (default docs/reproduction)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_run)

"""``sinusim calibrate-arm``: simulated trainee, recorded CSV, running server, one-line errors."""

import json
import subprocess
import sys

import numpy as np
import pytest

from sinusim.controller.estimation.identification import simulate_calibration
from sinusim.controller.models.plant import ARM_FIELDS, ArmParams


def run(*args, env=None):
    return subprocess.run([sys.executable, "-m", "sinusim.cli", "calibrate-arm", *args], capture_output=True,
                          text=True, env=env)


def test_simulated_trainee_is_identified_within_5_percent():
    proc = run("--arm-factors", "0.7,0.7,1.3,1.3,0.7", "--duration-s", "20", "--json")
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert out["converged"] and out["ambiguity"] == 0.0
    assert max(abs(v) for v in out["error_percent"].values()) < 5.0
    assert set(out["relative_std"]) == set(ARM_FIELDS)


def test_recorded_csv_is_identified(tmp_path):
    truth = ArmParams().scaled((1.3, 0.7, 1.3, 1.3, 0.7))
    d = simulate_calibration(truth, duration_s=20.0, ts=0.005, seed=2)
    path = tmp_path / "cal.csv"
    t = np.arange(d.position_m.size) * d.ts
    rows = ["t,position_m,force_n,command_n"] + [f"{a:.6f},{b:.9f},{c:.6f},{e:.6f}" for a, b, c, e in
                                                 zip(t, d.position_m, d.force_n, d.command_n)]
    path.write_text("\n".join(rows) + "\n")
    proc = run("--csv", str(path), "--json")
    assert proc.returncode == 0, proc.stderr
    est = ArmParams(**json.loads(proc.stdout)["arm"])
    assert np.max(np.abs(est.values() / truth.values() - 1)) < 0.05


@pytest.mark.parametrize(("args", "needle"), [
    (("--amplitude-n", "3"), "--amplitude-n"),
    (("--duration-s", "10"), "--duration-s"),
    (("--arm-factors", "1,2"), "five positive factors"),
    (("--server", "http://127.0.0.1:9"), "--subject"),
])
def test_bad_arguments_are_one_line_errors(args, needle):
    proc = run(*args)
    assert proc.returncode == 2 and needle in proc.stderr


def test_still_csv_is_rejected_with_the_reason(tmp_path):
    path = tmp_path / "still.csv"
    path.write_text("t,position_m,force_n\n" + "".join(f"{k * 0.005:.3f},0.0,0.01\n" for k in range(5000)))
    proc = run("--csv", str(path))
    assert proc.returncode == 2 and "no motion" in proc.stderr and proc.stderr.strip().count("\n") == 0


@pytest.mark.parametrize(("content", "needle"), [
    ("t,position_m,force_n\n0,0,0\n0.005,0\n0.01,0,0\n", "line 3: expected numbers"),  # a short row
    ("t,position_m,force_n\n" + "0,0,0\n" * 5, "uniform steps"),  # every t equal
    ("t,position_m,force_n\n0,0,0\n", "fewer than 2 rows"),
])
def test_malformed_csv_is_a_one_line_error(tmp_path, content, needle):
    path = tmp_path / "bad.csv"
    path.write_text(content)
    proc = run("--csv", str(path))
    assert proc.returncode == 2 and needle in proc.stderr and proc.stderr.strip().count("\n") == 0, proc.stderr


def test_server_mode_reports_a_wrong_token(live_server, tmp_path):
    proc = run("--server", live_server, "--subject", "dave", "--token", "wrong", "--data-dir", str(tmp_path))
    assert proc.returncode == 2 and "HTTP 403: wrong instructor token" in proc.stderr

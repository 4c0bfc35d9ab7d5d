"""``sinusim simulate``: metrics JSON and one-line errors."""

import json
import subprocess
import sys

import pytest


def run(*args):
    return subprocess.run([sys.executable, "-m", "sinusim.cli", "simulate", *args], capture_output=True, text=True)


@pytest.mark.parametrize(
    "content, needle",
    [
        ("", "empty"),
        ("time,f\n0,1\n1,2\n", "header"),
        ("t,force\n0,1\n0,2\n", "is not after"),
        ("t,force\n0,1\n0.1,nan\n", "non-finite"),
        ("t,force\n0,1\n0.1,abc\n", "expected numbers"),
        ("t,force\n0,1\n", "fewer than 2"),
    ],
)
def test_bad_profile_csv_is_a_one_line_error(tmp_path, content, needle):
    f = tmp_path / "p.csv"
    f.write_text(content)
    proc = run("--profile", str(f), "--controller", "pd", "--json")
    assert proc.returncode == 2
    assert needle in proc.stderr and proc.stderr.strip().count("\n") == 0


def test_unknown_controller_and_missing_profile():
    proc = run("--controller", "lqr")
    assert proc.returncode == 2 and "unknown controller 'lqr'" in proc.stderr
    proc = run("--profile", "no-such-profile")
    assert proc.returncode == 2 and "no profile" in proc.stderr


def test_simulate_prints_metrics_json(tmp_path):
    f = tmp_path / "push.csv"
    f.write_text("t,force\n0,0\n0.5,0.6\n2.0,2.0\n")
    proc = run("--profile", str(f), "--controller", "pd", "--json")
    assert proc.returncode == 0, proc.stderr
    m = json.loads(proc.stdout)
    assert m["controller"] == "pd" and m["model"] == "derived" and m["rate_hz"] == 200.0
    assert m["rmsd_percent"] < 2.0 and m["constraint_violations"] == 0
    assert proc.stderr == ""  # no progress bar with --json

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
        ("t,force\n0,1\n0.001,2\n", "less than one control tick"),
        ("t,force\n0,1\n0.5,1e300\n", "beyond +-50 N"),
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


def test_a_negative_operator_seed_names_the_flag():
    proc = run("--operator", "-1", "--controller", "pd")
    assert proc.returncode == 2 and "--operator: " in proc.stderr, proc.stderr


def reproduce(*args):
    return subprocess.run([sys.executable, "-m", "sinusim.cli", "reproduce", *args], capture_output=True, text=True)


@pytest.mark.parametrize("args, needle", [
    (("--controllers", ","), "--controllers names nothing"),
    (("--profiles", ","), "--profiles names nothing"),
    (("--rate", "0"), "--rate must be within"),
    (("--jobs", "-1"), "--jobs must be at least 1"),
])
def test_reproduce_refuses_what_it_cannot_run_in_one_line(tmp_path, args, needle):
    proc = reproduce("--out", str(tmp_path / "out"), "--profiles", "slow", "--controllers", "pd", "--models", "derived",
                     *args)
    assert proc.returncode == 2 and needle in proc.stderr and proc.stderr.strip().count("\n") == 0, proc.stderr


def test_reproduce_keeps_a_csv_profile_inside_out_and_reuse_never_mixes_rates(tmp_path):
    """An absolute profile path once put the run cache beside the CSV and crashed on the figure name; --reuse
    returned the 200 Hz runs when asked for 100 Hz."""
    src = tmp_path / "in" / "my push.csv"
    src.parent.mkdir()
    src.write_text("t,force\n0,0\n0.3,2\n0.6,0\n", encoding="utf-8")
    out = tmp_path / "out"
    common = ("--out", str(out), "--profiles", str(src), "--controllers", "pd", "--models", "derived", "--jobs", "1")
    first = reproduce(*common, "--rate", "200")
    assert first.returncode == 0, first.stderr[-500:]
    assert sorted(p.name for p in src.parent.iterdir()) == ["my push.csv"]  # nothing written beside the input
    assert any(p.name.startswith("fig9_tracking_my_push-") for p in out.iterdir())
    again = reproduce(*common, "--rate", "100", "--reuse")
    assert again.returncode == 0, again.stderr[-500:]
    rates = {m["rate_hz"] for m in json.loads((out / "metrics.json").read_text()).values()}
    assert rates == {100.0}, rates

"""The novice-vs-expert study: its statistics on known answers, and a small run through the CLI."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import pytest

from sinusim.controller.assessment.proficiency import METRIC_KEYS
from sinusim.controller.simulation.skill_study import cliffs_delta, hedges_g, holm


def test_cliffs_delta_hedges_g_and_holm():
    assert cliffs_delta([3, 4, 5], [0, 1, 2]) == 1.0
    assert cliffs_delta([0, 1], [0, 1]) == 0.0
    assert cliffs_delta([1, 3], [2, 2]) == 0.0  # one pair above, one below, per 2
    # Means 2 and 0, both sd 1: d = 2, corrected by 1 - 3 / (4 * 6 - 9) = 0.8.
    assert hedges_g([1, 2, 3], [-1, 0, 1]) == pytest.approx(2.0 * 0.8)
    assert math.isnan(hedges_g([1], [2, 3]))
    assert holm([0.01, 0.04, 0.03, math.nan]) == pytest.approx([0.03, 0.06, 0.06, math.nan], nan_ok=True)


@pytest.mark.slow
def test_the_study_runs_from_the_cli_and_is_seeded():
    """Two pre-indented trials per skill through the closed loop (~30 s)."""
    cmd = [sys.executable, "-m", "sinusim.cli", "skill-study", "--n", "2", "--seed", "3", "--pre-indented", "--json"]
    out = json.loads(subprocess.run(cmd, capture_output=True, text=True, check=True).stdout)
    assert out["n"] == 2 and [c["key"] for c in out["comparisons"]] == list(METRIC_KEYS)
    assert len(out["novice_trials"]) == len(out["expert_trials"]) == 2
    assert all(t["status"] == "complete" for t in out["novice_trials"] + out["expert_trials"])
    novice_reaction = [t["reaction_time_s"] for t in out["novice_trials"]]
    expert_reaction = [t["reaction_time_s"] for t in out["expert_trials"]]
    assert min(novice_reaction) > max(expert_reaction)  # 0.35 s vs 0.10 s delays (x 0.7-1.3)
    bad = subprocess.run([sys.executable, "-m", "sinusim.cli", "skill-study", "--n", "1"], capture_output=True, text=True)
    assert bad.returncode == 2 and "--n must be within 2-1000" in bad.stderr

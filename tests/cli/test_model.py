"""``sinusim model --json``."""

import json
import subprocess
import sys

import numpy as np
import pytest

from sinusim.cli.main import main


@pytest.mark.parametrize("name", ["paper", "derived"])
def test_model_json_has_the_documented_keys(name, capsys):
    assert main(["model", "--json", "--model", name]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["ts"] == 0.005
    assert out["region_bounds_m"] == [-0.01, 0.01]
    assert len(out["regions"]) == 3
    for r in out["regions"]:
        assert set(r) >= {"A", "B", "C", "eig_A", "controllable", "observable"}
        assert np.array(r["A"]).shape == (3, 3) and np.array(r["B"]).shape == (3, 1)
        assert r["controllable"] is True and r["observable"] is True
        for e in r["eig_A"]:
            assert 0 < e["modulus"] < 1


def test_model_json_regions_ordered_most_negative_first(capsys):
    main(["model", "--json", "--model", "derived"])
    out = json.loads(capsys.readouterr().out)
    # eq (3): the real device pole exp(-a_i Ts) has a_i = 16.2, 22, 37.1 from the bottom up.
    for r, a in zip(out["regions"], [16.2, 22.0, 37.1]):
        moduli = np.array([e["modulus"] for e in r["eig_A"]])
        assert np.min(np.abs(moduli - np.exp(-a * 0.005))) < 1e-9


def test_model_ts_one_millisecond(capsys):
    assert main(["model", "--json", "--ts", "0.001"]) == 0
    assert json.loads(capsys.readouterr().out)["ts"] == 0.001


def test_model_bad_ts_is_one_line_error():
    proc = subprocess.run(
        [sys.executable, "-m", "sinusim.cli", "model", "--ts", "-1"], capture_output=True, text=True
    )
    assert proc.returncode == 2
    assert proc.stderr.strip().count("\n") == 0 and "--ts" in proc.stderr


@pytest.mark.parametrize("name", ["paper", "derived"])
def test_model_json_reports_a_certified_observer(name, capsys):
    main(["model", "--json", "--model", name])
    ob = json.loads(capsys.readouterr().out)["observer"]
    assert ob["certified"] is True
    assert ob["rho"] == pytest.approx(np.sqrt(0.7))
    assert len(ob["L"]) == 3
    assert all(r < ob["rho"] + 1e-9 for r in ob["spectral_radius_per_region"])


def test_model_json_observer_at_1ms_keeps_the_decay_per_second(capsys):
    main(["model", "--json", "--ts", "0.001"])
    ob = json.loads(capsys.readouterr().out)["observer"]
    assert ob["rho"] == pytest.approx(np.sqrt(0.7) ** 0.2)
    assert ob["certified"] is True

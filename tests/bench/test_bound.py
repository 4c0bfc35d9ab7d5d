"""``sinusim bench --population N --seed S --bound OPS``: the clairvoyant tracking bound."""

from __future__ import annotations

import pytest

from sinusim.bench.bound import format_bounds, run_bounds, tracking_bound, turn_tick
from sinusim.bench.population import design_of, population_of, profile_of
from sinusim.cli.main import main
from sinusim.controller.assessment.metrics import rmsd_percent
from sinusim.controller.simulation.closed_loop import simulate


def _run(seed: int = 5, i: int = 0):  # type: ignore[no-untyped-def]
    spec, prof = population_of(2, seed)[i], profile_of(2, seed, i)
    design = design_of("qmm-du-rt", "derived", "offset-free", 200.0)
    params = spec.rig_params(controller=design.params.controller)
    res = simulate(prof.force_at, prof.duration_s, params=params, design=design, seed=spec.seed)
    return res, params, prof


def test_the_bound_is_below_the_closed_loop_and_grows_as_the_free_moves_start_later() -> None:
    res, params, prof = _run()
    closed = rmsd_percent(res.position_m, res.reference_m)
    n = res.u_n.size
    # Free only in the last tick: every tick-start position is the closed loop's own, so this checks the tick model
    # against the simulator (same plant, same held forces; the simulator switches regions within a tick).
    assert tracking_bound(res, params, prof.force_at, free_from=n - 1) == pytest.approx(closed, rel=0.02)
    k = turn_tick(res)
    bounds = [tracking_bound(res, params, prof.force_at, free_from=f) for f in (0, k // 2, k, n - 1)]
    assert all(a <= b + 1e-6 for a, b in zip(bounds, bounds[1:])), bounds
    assert bounds[0] < 0.5 * closed  # knowing the operator in advance buys much
    with pytest.raises(ValueError, match="free_from"):
        tracking_bound(res, params, prof.force_at, free_from=n)


def test_run_bounds_table_and_refusals(capsys: pytest.CaptureFixture[str]) -> None:
    res = run_bounds(2, 17, [1], controller="qmm-du-rt", model="derived")  # a 2.3 s run: the bounds are dense solves
    row = res["rows"][0]
    assert row["clairvoyant_percent"] <= min(row["from_before_turn_percent"].values()) + 1e-6
    assert row["from_before_turn_percent"]["50"] <= row["from_before_turn_percent"]["0"] + 1e-6 <= row["rmsd_percent"] * 1.02
    assert "| 1 |" in format_bounds(res)
    with pytest.raises(ValueError, match="not in a population"):
        run_bounds(2, 5, [2], controller="qmm-du-rt", model="derived")
    assert main(["bench", "--bound", "0", "--models", "derived"]) == 2
    assert "--bound needs --population" in capsys.readouterr().err
    assert main(["bench", "--population", "2", "--bound", "0", "--controllers", "pd,qmm-du-rt"]) == 2
    assert "one controller" in capsys.readouterr().err

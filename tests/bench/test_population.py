"""``sinusim bench --population N --seed S``: reproducible for a seed, and its metrics."""

from __future__ import annotations

import json

import pytest

from sinusim.bench.population import format_population, run_population


def test_population_is_reproducible_for_a_seed(tmp_path) -> None:  # type: ignore[no-untyped-def]
    kw = {"controllers": ("pd", "qmm-du-rt"), "models": ("derived",)}
    a = run_population(2, 5, **kw)  # type: ignore[arg-type]
    b = run_population(2, 5, cache_dir=tmp_path, **kw)  # type: ignore[arg-type]
    c = run_population(2, 5, cache_dir=tmp_path, **kw)  # type: ignore[arg-type]  # from the cache
    assert a["table"] == b["table"] == c["table"]
    assert json.loads(json.dumps(a))["table"] == a["table"]
    other = run_population(2, 6, **kw)  # type: ignore[arg-type]
    assert other["table"] != a["table"]
    for row in a["table"].values():
        assert row["operators"] == 2 and row["constraint_violations"] == 0
        assert 0 <= row["saturated_share"] <= 1 and row["rmsd_max_percent"] >= row["rmsd_median_percent"] > 0
    assert "| pd | derived |" in format_population(a)


def test_bad_arguments_are_refused() -> None:
    with pytest.raises(ValueError, match="unknown controller"):
        run_population(2, 1, controllers=("lqg",))
    with pytest.raises(ValueError, match="population"):
        run_population(0, 1)

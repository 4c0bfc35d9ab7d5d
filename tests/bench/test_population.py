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


def test_plants_the_model_does_not_know_are_reported_apart() -> None:
    """Each plant is its own row; the same operators meet a drawn device and the paper's plant, and the rows differ
    from the default plant's."""
    kw = {"controllers": ("qmm-du-rt",), "models": ("derived",)}
    res = run_population(2, 5, plants=("derived", "device", "paper"), **kw)  # type: ignore[arg-type]
    assert set(res["table"]) == {"qmm-du-rt/derived", "qmm-du-rt/derived/device", "qmm-du-rt/derived/paper"}
    assert res["command"].endswith("--plants derived,device,paper")
    by_plant = {r["plant"]: [] for r in res["runs"]}
    for r in res["runs"]:
        by_plant[r["plant"]].append(r)
    assert [r["operator_seed"] for r in by_plant["device"]] == [r["operator_seed"] for r in by_plant["derived"]]
    rmsd = {p: [r["rmsd_percent"] for r in rs] for p, rs in by_plant.items()}
    assert rmsd["device"] != rmsd["derived"] and rmsd["paper"] != rmsd["derived"]
    assert res["table"]["qmm-du-rt/derived"] == run_population(2, 5, **kw)["table"]["qmm-du-rt/derived"]  # type: ignore[arg-type]
    assert "| qmm-du-rt | derived | paper |" in format_population(res)
    with pytest.raises(ValueError, match="unknown plant"):
        run_population(2, 5, plants=("falcon",), **kw)  # type: ignore[arg-type]


def test_a_wider_arm_spread_is_its_own_population_and_its_own_cache_entry(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from sinusim.bench import population

    kw = {"controllers": ("qmm-du-rt",), "models": ("derived",), "cache_dir": tmp_path}
    base, wide = run_population(2, 5, **kw), run_population(2, 5, arm_spread=0.5, **kw)  # type: ignore[arg-type]
    assert wide["arm_spread"] == 0.5 and wide["command"].endswith("--arm-spread 0.5")
    assert wide["table"] != base["table"] and len(list(tmp_path.iterdir())) == 4  # not read from the narrow runs
    assert "arms 1 -/+ 0.5" in format_population(wide)
    assert population._key(5, 0, "qmm-du-rt", "derived", "offset-free", 200.0, "derived", 0.3) == \
        population._key(5, 0, "qmm-du-rt", "derived", "offset-free", 200.0, "derived")  # the issue's keys unchanged
    with pytest.raises(ValueError, match="arm_spread"):
        run_population(2, 5, arm_spread=1.0, **kw)  # type: ignore[arg-type]


def test_bad_arguments_are_refused() -> None:
    with pytest.raises(ValueError, match="unknown controller"):
        run_population(2, 1, controllers=("lqg",))
    with pytest.raises(ValueError, match="population"):
        run_population(0, 1)


def test_the_cache_key_follows_the_disturbance_observers_design_constants(monkeypatch) -> None:  # type: ignore[no-untyped-def]
    """A cached run made with other noise in the H2 objective is not reused (they are module constants, not params)."""
    from sinusim.bench import population

    key = population._key(5, 0, "qmm-du-rt", "derived", "offset-free", 200.0, "derived")
    monkeypatch.setattr(population, "H2_FORCE_NOISE_N", population.H2_FORCE_NOISE_N * 2)
    assert population._key(5, 0, "qmm-du-rt", "derived", "offset-free", 200.0, "derived") != key
    assert population._key(5, 0, "qmm-du-rt", "derived", "offset-free", 200.0, "device") != key

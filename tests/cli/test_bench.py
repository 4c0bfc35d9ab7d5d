"""``sinusim bench --floor``: the machine check, end to end through the CLI."""

import json

import pytest

from sinusim.bench.run import floor_verdict
from sinusim.cli.main import main


def test_floor_json_has_the_probe_the_empty_loop_and_a_verdict(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "--floor", "0.6", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["floor_only"] is True and "latency" not in out and "tracking" not in out
    (host,) = out["host"]
    assert host["spun_s"] == pytest.approx(0.6, abs=0.05)
    assert {r["rate_hz"] for r in host["rates"]} == {200.0, 1000.0}
    (row,) = out["loop"]
    assert row["rate_hz"] == 1000.0 and row["controller"] == "(empty tick)"
    assert 400 <= row["ticks"] <= 620  # 0.6 s at 1 kHz, minus skipped slots
    assert 0.0 <= row["floor_miss_percent"] <= 100.0
    assert out["verdict"] == [floor_verdict(row)]


def test_floor_verdict_follows_the_1khz_targets() -> None:
    good = {"rate_hz": 1000.0, "miss_percent": 0.05, "period_error_p99_ms": 0.1}
    assert floor_verdict(good).endswith("this machine can meet the loop targets")
    for bad in ({"miss_percent": 0.8}, {"period_error_p99_ms": 0.3}):
        assert "cannot meet the loop targets" in floor_verdict({**good, **bad})


@pytest.mark.parametrize("seconds", ["0", "nan", "1000"])
def test_floor_rejects_a_bad_duration(seconds: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "--floor", seconds]) == 2
    assert "--floor must be 0.5-600 s" in capsys.readouterr().err

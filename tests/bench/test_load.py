"""The load test, short: its invariants (no errors, frames keep coming, exports complete), not its timing."""

from __future__ import annotations

import pytest

from sinusim.bench.load_test import format_load, run_load


@pytest.mark.slow
def test_a_short_load_run_keeps_every_client_served() -> None:
    report = run_load(clients=20, requests=20, seconds=2.0, trial_s=20.0, controller="pd", niceness=0)
    for phase in ("idle", "probe", "export", "load"):
        assert report[phase]["errors"] == {}, (phase, report[phase])
        assert report[phase]["watchdog_tripped"] is False
    for phase in ("probe", "export", "load"):
        row = report[phase]
        assert row["telemetry_errors"] == [] and row["telemetry_close_codes"] == []
        assert row["frames_per_client_hz_min"] > 0, (phase, row)  # every client got frames
    assert report["load"]["rest_responses"] > 0
    assert set(report["export"]["export_s"]) == {"csv", "json", "mcap", "zip"}  # each export came back whole
    assert set(report["targets"]) >= {"miss_ratio", "frames_met", "export_stall_ms"}
    assert "targets:" in format_load(report)

"""The store benchmark's invariants on a small run (no timing asserted: that is docs/BENCHMARKS.md's job)."""

from __future__ import annotations

from sinusim.bench.storage import bench_listing, bench_writes, format_store_report
from sinusim.server.storage import open_store


def test_store_bench_writes_every_streamed_sample_and_lists(store_url: str) -> None:
    writes = bench_writes(open_store(store_url, station="bench"), duration_s=0.5, batch=200)
    assert writes["stream_rows_written"] == writes["stream_rows_queued"] > 100  # the 1 kHz stream, all of it
    assert writes["bulk_rows_per_s"] > 0 and writes["loop_baseline"]["ticks"] > 100
    listing = bench_listing(open_store(store_url.replace("store.db", "list.db"), station="bench"),
                            n_trials=300, n_subjects=10, repeats=2)
    assert set(listing["cases"]) >= {"page (created_at desc)", "cohort view (all trials, 10 trainees)"}
    assert listing["plan"]
    report = format_store_report({"load_avg_1min": 0.0, "writes": [writes], "listing": [listing]})
    assert writes["engine"] in report and "cohort view" in report

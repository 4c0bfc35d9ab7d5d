"""Store benchmarks (``sinusim bench --store``): sample write throughput beside a 1 kHz loop, listing latency.

Both engines in one run, on this machine: SQLite in a temporary folder and
a throwaway PostgreSQL cluster (fsync on, as in production).

- **Writes**: a writer thread inserts 1000-sample batches (the samples of
  one second of a 1 kHz station) as fast as the store takes them, while a
  1 kHz ``ControlLoop`` runs a tick that queues one sample to a real
  ``SampleWriter`` (the station's own stream). Rows/s of the bulk writer,
  and the loop's deadline misses against the same loop with no writer,
  measured just before (the baseline of the same run).
- **Listing**: 10,000 trials of 100 trainees on 4 stations, with metrics;
  the latency of the trial-table page (default sort, sort by a metric key,
  one station, one trainee, the last page), of the cohort view as the
  dashboard gets it (every trainee's verdicts, proficiency and metric
  summaries), unchanged and right after a trainee's or an expert's new
  trial, of a trial's score card and of a learning curve; the first cohort
  view and score card after a start apart; the query plan of the default page.
"""

from __future__ import annotations

import os
import random
import tempfile
import threading
import time
from collections.abc import Callable
from datetime import timedelta
from pathlib import Path
from typing import Any

from sqlalchemy import insert, select, text

from sinusim.bench.postgres import PostgresCluster, postgres_bindir
from sinusim.bench.timing import stats_ms
from sinusim.controller.params import RigParams
from sinusim.server.assessment import Assessor
from sinusim.server.schemas import SubjectCreate, TraineeMetricsPublic, TrialCreate, TrialMetrics
from sinusim.server.storage import SampleWriter, Store, open_store, utc_now
from sinusim.server.storage.scores import sync_score
from sinusim.server.storage.tables import metric_values, trials
from sinusim.server.storage.trials import metric_value_rows

SAMPLE = (0.0, -0.01, -0.011, 0.5, 0.2, 0.2, 0, "loading", 0.4, 0.01, "optimal")
STREAM_HZ = 1000.0


def _loop_misses(tick: Callable[[int, float], None], duration_s: float) -> dict[str, Any]:
    from sinusim.server.loop import ControlLoop

    loop = ControlLoop(tick, rate_hz=STREAM_HZ, miss_threshold=10**9, window=int(STREAM_HZ * duration_s) + 16)
    loop.start()
    try:
        time.sleep(duration_s)
    finally:
        loop.stop()
    st = loop.stats()
    return {"ticks": st.ticks, "deadline_misses": st.deadline_misses, "period_error_p99_ms": st.period_error_p99_ms,
            "priority": loop.priority}


def bench_writes(store: Store, *, duration_s: float, batch: int = 1000) -> dict[str, Any]:
    """Bulk sample inserts beside a 1 kHz loop streaming into a SampleWriter; baseline: the loop alone."""
    stream = store.create_trial(TrialCreate(subject="stream"), RigParams())
    bulk = store.create_trial(TrialCreate(subject="bulk"), RigParams())
    writer = SampleWriter(store)
    writer.start()
    baseline = _loop_misses(lambda _i, _t: None, duration_s)
    stream_only = _loop_misses(lambda _i, t: writer.append_sample(stream.id, SAMPLE), duration_s)
    stop = threading.Event()
    written = [0]
    commit_ms: list[float] = []

    def bulk_writer() -> None:
        rows = [SAMPLE] * batch
        while not stop.is_set():
            t0 = time.perf_counter()
            store.add_samples(bulk.id, written[0], rows)
            commit_ms.append((time.perf_counter() - t0) * 1e3)
            written[0] += batch

    thread = threading.Thread(target=bulk_writer, name="bench-bulk-writer", daemon=True)
    t0 = time.perf_counter()
    thread.start()
    loaded = _loop_misses(lambda _i, t: writer.append_sample(stream.id, SAMPLE), duration_s)
    stop.set()
    thread.join()
    elapsed = time.perf_counter() - t0
    writer.stop()
    streamed = store.get_trial(stream.id).sample_count
    rows_per_s = written[0] / elapsed
    return {
        "engine": store.url.engine,
        "duration_s": duration_s,
        "bulk_batch_rows": batch,
        "bulk_rows_per_s": rows_per_s,
        "bulk_commit_ms": stats_ms(commit_ms) if commit_ms else None,
        "x_one_station_1khz": rows_per_s / STREAM_HZ,
        "stream_rows_written": streamed,
        "stream_rows_queued": stream_only["ticks"] + loaded["ticks"],
        "loop_baseline": baseline,
        "loop_with_own_stream": stream_only,
        "loop_while_writing": loaded,
        "miss_ratio": loaded["deadline_misses"] / max(1, baseline["deadline_misses"]),
    }


def _trainee(rng: random.Random) -> TraineeMetricsPublic:
    """Plausible trainee metrics: 90 % complete trials, the rest without contact or without a fracture."""
    status = rng.choices(["complete", "no_contact", "no_fracture"], weights=[90, 5, 5])[0]
    return TraineeMetricsPublic(
        status=status, released=status == "complete", end_reason="released" if status == "complete" else "timeout",
        peak_force_n=rng.uniform(5, 8), fracture_force_n=rng.uniform(5, 7), overshoot_n=rng.uniform(0, 0.3),
        plunge_depth_mm=rng.uniform(0, 40), reaction_time_s=rng.uniform(0.1, 1.5),
        indentation_rate_mm_s=rng.uniform(0.5, 2), indentation_rate_cv=rng.uniform(0.3, 0.7),
        time_in_contact_s=rng.uniform(5, 20), time_to_fracture_s=rng.uniform(5, 18), contact_t_s=1.0,
        fracture_t_s=10.0, release_t_s=11.0, phases=[])


def seed_trials(store: Store, *, n_trials: int, n_subjects: int, n_stations: int, seed: int = 0) -> None:
    """``n_trials`` completed trials with metrics, of ``n_subjects`` subjects (5 experts), on stations, over 200 days."""
    rng = random.Random(seed)
    params = RigParams().model_dump(mode="json")
    start = utc_now() - timedelta(days=200)
    names = [f"trainee-{i:03d}" for i in range(n_subjects)]
    for name in names:
        subject = store.create_subject(SubjectCreate(name=name))
        if subject.id <= 5:
            store.set_expert(subject.id, True)
    rows = []
    for i in range(n_trials):
        created = start + timedelta(seconds=i * 200 * 86400 / n_trials)
        metrics = TrialMetrics(
            rmsd_percent=rng.uniform(0.2, 3.0), max_abs_u=rng.uniform(1, 10), u_max=10.0, constraint_violations=0,
            fracture_detected=rng.random() < 0.8, fracture_time_s=rng.uniform(1, 5), fracture_force_n=rng.uniform(4, 7),
            plunge_depth_mm=rng.uniform(0, 5), peak_force_n=rng.uniform(3, 9), solve_ms_median=0.05,
            solve_ms_p99=0.2, fallbacks=0, controller="qmm-du-rt", model="derived", rate_hz=1000.0,
            trainee=_trainee(rng))
        rows.append({
            "subject": names[rng.randrange(n_subjects)], "condition": "", "notes": "", "state": "completed",
            "created_at": created, "started_at": created, "ended_at": created + timedelta(seconds=20),
            "params": params, "metrics": metrics.model_dump(mode="json"), "station": f"rig-{i % n_stations}",
            "rate_hz": 1000.0, "duration_s": rng.uniform(5, 40), "sample_count": 20000,
        })
    with store._write() as conn:  # noqa: SLF001 - seeding below the repository, for speed
        for k in range(0, len(rows), 1000):
            conn.execute(insert(trials), rows[k:k + 1000])
        values = [v for row in conn.execute(select(trials)) for v in metric_value_rows(row)]
        for k in range(0, len(values), 5000):
            conn.execute(insert(metric_values), values[k:k + 5000])
        for trial_id in conn.execute(select(trials.c.id)).scalars().all():
            sync_score(conn, trial_id)
    # What autovacuum (PostgreSQL) keeps up in a running lab: statistics, and the visibility map that lets a
    # count use an index-only scan.
    with store.engine.connect().execution_options(isolation_level="AUTOCOMMIT") as conn:
        conn.execute(text("VACUUM ANALYZE" if store.url.engine == "postgresql" else "ANALYZE"))


def _timed(fn: Callable[[], object], repeats: int) -> dict[str, float]:
    fn()  # warm the caches and the statement cache
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return stats_ms(times)


def cohort(assessor: Assessor, *, n_trials: int) -> int:
    """``GET /api/assessment/cohort``: every trainee's verdicts, proficiency and metric summaries."""
    view = assessor.cohort()
    if sum(r.trials for r in view.items) > n_trials or not view.items:
        raise RuntimeError(f"cohort: {len(view.items)} trainees with {sum(r.trials for r in view.items)} trials")
    return len(view.items)


def _plan(store: Store) -> list[str]:
    query = select(trials.c.id).order_by(trials.c.created_at.desc(), trials.c.id.desc()).limit(50)
    prefix = "EXPLAIN QUERY PLAN " if store.url.engine == "sqlite" else "EXPLAIN "
    with store.engine.connect() as conn:
        sql = str(query.compile(conn, compile_kwargs={"literal_binds": True}))
        return [" ".join(str(c) for c in row[-1:]) for row in conn.execute(text(prefix + sql))]


def _after_new_trial(store: Store, assessor: Assessor, *, subject: str, metrics: TrialMetrics | None,
                     repeats: int) -> dict[str, float]:
    """The cohort view right after each of ``repeats`` new completed trials of ``subject`` (added untimed)."""
    times = []
    for _ in range(repeats):
        trial = store.create_trial(TrialCreate(subject=subject), RigParams())
        store.set_trial_state(trial.id, "completed", metrics=metrics)
        t0 = time.perf_counter()
        assessor.cohort()
        times.append((time.perf_counter() - t0) * 1e3)
    return stats_ms(times)


def bench_listing(store: Store, *, n_trials: int, n_subjects: int, repeats: int) -> dict[str, Any]:
    seed_trials(store, n_trials=n_trials, n_subjects=n_subjects, n_stations=4)
    # After a server start, each first: a score card or a cohort view reads every trial's score row, once.
    newest = store.list_trials(state="completed", limit=1).items[0].id
    t0 = time.perf_counter()
    Assessor(store, store).trial(newest)
    cold_card_ms = (time.perf_counter() - t0) * 1e3
    t0 = time.perf_counter()
    cohort(Assessor(store, store), n_trials=n_trials)
    cold_ms = (time.perf_counter() - t0) * 1e3
    # What a server does at its start: the warm-up, during which a first view waits; then a first view.
    assessor = Assessor(store, store)
    t0 = time.perf_counter()
    assessor.warm_up().join()
    t1 = time.perf_counter()
    cohort(assessor, n_trials=n_trials)
    warm_up_ms, after_warm_up_ms = (t1 - t0) * 1e3, (time.perf_counter() - t1) * 1e3
    oldest = store.list_trials(state="completed", order="asc", limit=1).items[0]
    some_trial, some_trainee = newest, next(s.id for s in store.list_subjects() if s.name == oldest.subject)
    cases = {
        "page (created_at desc)": lambda: store.list_trials(),
        "page sorted by peak_force_n": lambda: store.list_trials(sort="peak_force_n", order="asc"),
        "page of one station": lambda: store.list_trials(station="rig-2"),
        "page of one trainee": lambda: store.list_trials(subject="trainee-042"),
        f"last page (offset {n_trials - 50})": lambda: store.list_trials(offset=n_trials - 50),
        f"cohort view (all trials, {n_subjects} trainees)": lambda: cohort(assessor, n_trials=n_trials),
        "score card of one trial": lambda: assessor.trial(some_trial),
        "learning curve of one trainee": lambda: assessor.curve(some_trainee),
    }
    timed = {name: _timed(fn, repeats) for name, fn in cases.items()}
    # Unchanged, the cohort's rows are reused; a new trial rebuilds its trainee's row, an expert's all of them.
    metrics = store.get_trial(some_trial).metrics
    for who, subject in (("a trainee", "trainee-042"), ("an expert", "trainee-000")):
        timed[f"cohort view after each new trial of {who}"] = _after_new_trial(
            store, assessor, subject=subject, metrics=metrics, repeats=repeats)
    return {"engine": store.url.engine, "trials": n_trials, "trainees": n_subjects, "cases": timed,
            "score_card_first_view_ms": cold_card_ms, "cohort_first_view_ms": cold_ms, "warm_up_ms": warm_up_ms,
            "cohort_after_warm_up_ms": after_warm_up_ms, "plan": _plan(store)}


def run_store(*, quick: bool, progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Both benchmarks on SQLite and, if installed, PostgreSQL, in one run."""
    say = progress or (lambda _m: None)
    duration_s = 3.0 if quick else 10.0
    repeats = 20 if quick else 100
    out: dict[str, Any] = {"load_avg_1min": os.getloadavg()[0], "writes": [], "listing": []}
    with tempfile.TemporaryDirectory() as tmp:
        urls = [("sqlite", lambda name: f"sqlite:///{Path(tmp) / name}.db")]
        cluster = PostgresCluster(fsync=True) if postgres_bindir() is not None else None
        if cluster is not None:
            urls.append(("postgresql", lambda name: cluster.create_database(name)))
        else:
            out["postgresql"] = "not installed: PostgreSQL rows skipped"
        try:
            for engine, make in urls:
                say(f"{engine}: writes for {duration_s:g} s (loop alone, then beside the writer)")
                store = open_store(make("writes"), station="bench")
                out["writes"].append(bench_writes(store, duration_s=duration_s))
                store.close()
                say(f"{engine}: listing 10,000 trials x {repeats}")
                store = open_store(make("listing"), station="bench")
                out["listing"].append(bench_listing(store, n_trials=10_000, n_subjects=100, repeats=repeats))
                store.close()
        finally:
            if cluster is not None:
                cluster.stop()
    return out


def format_store_report(res: dict[str, Any]) -> str:
    lines = [f"Store benchmarks (load average {res['load_avg_1min']:.1f})", "",
             "| engine | bulk rows/s | x one 1 kHz station | commit of 1000 rows median / p99 ms | stream rows "
             "written / queued | loop misses: empty tick | with its own stream | beside the bulk writer | ratio |",
             "|---|---|---|---|---|---|---|---|---|"]
    for w in res["writes"]:
        commit = w["bulk_commit_ms"] or {"median_ms": float("nan"), "p99_ms": float("nan")}
        lines.append(
            f"| {w['engine']} | {w['bulk_rows_per_s']:,.0f} | {w['x_one_station_1khz']:.0f}x | "
            f"{commit['median_ms']:.1f} / {commit['p99_ms']:.1f} | {w['stream_rows_written']} / "
            f"{w['stream_rows_queued']} | {w['loop_baseline']['deadline_misses']} of "
            f"{w['loop_baseline']['ticks']} | {w['loop_with_own_stream']['deadline_misses']} of "
            f"{w['loop_with_own_stream']['ticks']} | {w['loop_while_writing']['deadline_misses']} of "
            f"{w['loop_while_writing']['ticks']} | {w['miss_ratio']:.1f} |")
    lines += ["", "| engine | listing (10,000 trials, 100 trainees) | median ms | p99 ms | max ms |",
              "|---|---|---|---|---|"]
    for listing in res["listing"]:
        for name, st in listing["cases"].items():
            lines.append(f"| {listing['engine']} | {name} | {st['median_ms']:.1f} | {st['p99_ms']:.1f} | "
                         f"{st['max_ms']:.1f} |")
    for listing in res["listing"]:
        lines.append(f"\n{listing['engine']} after a start: without the warm-up, the first request reads every "
                     f"trial's score row: a score card {listing['score_card_first_view_ms']:.0f} ms, the cohort view "
                     f"{listing['cohort_first_view_ms']:.0f} ms; the server's warm-up takes "
                     f"{listing['warm_up_ms']:.0f} ms (the server accepts requests once it is done), the first cohort view "
                     f"after it {listing['cohort_after_warm_up_ms']:.1f} ms")
    for listing in res["listing"]:
        lines += ["", f"{listing['engine']} plan of the default page:", *(f"    {p}" for p in listing["plan"])]
    if "postgresql" in res:
        lines += ["", f"PostgreSQL: {res['postgresql']}"]
    return "\n".join(lines)


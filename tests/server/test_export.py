"""Streamed exports: every piece boundary, NaN, and the same content whichever way it is read."""

from __future__ import annotations

import csv
import io
import json
import math
import zipfile
from datetime import UTC, datetime

from mcap.reader import make_reader

from sinusim.controller.params import RigParams
from sinusim.controller.simulation.profiles import load_profile
from sinusim.server.export import CHUNK_ROWS, iter_export
from sinusim.server.schemas import SAMPLE_FIELDS, EventPublic, TrialPublic

N = 2 * CHUNK_ROWS + 7  # three pieces, the last one short


def _trial() -> TrialPublic:
    now = datetime(2026, 1, 2, 3, 4, 5, tzinfo=UTC)
    return TrialPublic(id=7, subject="s", condition="c", notes="", state="completed", created_at=now, started_at=now,
                       ended_at=now, params=RigParams(), events=[EventPublic(t=0.0, kind="started", detail="x")],
                       sample_count=N)


def _rows() -> list[tuple]:
    return [(k * 0.005, 0.001 * k, 0.0, math.nan if k == 3 else 1.0, 0.5, 0.5, 0, "loading", 0.1, 0.2, "ok")
            for k in range(N)]


def test_json_export_holds_every_sample_across_pieces() -> None:
    pieces = list(iter_export(_trial(), _rows(), "json"))
    assert len(pieces) >= 4  # head, three pieces of rows, tail
    doc = json.loads(b"".join(pieces))
    assert doc["version"] == 1 and doc["trial"]["id"] == 7
    assert doc["samples"]["fields"] == list(SAMPLE_FIELDS) and len(doc["samples"]["rows"]) == N
    assert doc["samples"]["rows"][3][3] is None and doc["samples"]["rows"][-1][0] == (N - 1) * 0.005


def test_csv_mcap_and_zip_hold_every_sample() -> None:
    trial, rows = _trial(), _rows()
    text = b"".join(iter_export(trial, rows, "csv")).decode()
    assert len(list(csv.reader(io.StringIO(text)))) == N + 2
    data = b"".join(iter_export(trial, rows, "mcap"))
    messages = [m for _, ch, m in make_reader(io.BytesIO(data)).iter_messages() if ch.topic == "/sinusim/samples"]
    assert len(messages) == N and json.loads(messages[3].data)["force_n"] is None
    z = zipfile.ZipFile(io.BytesIO(b"".join(iter_export(trial, rows, "zip"))))
    assert z.read("sinusim_trial_7.csv").decode() == text and z.read("sinusim_trial_7.mcap") == data
    assert len(json.loads(z.read("sinusim_trial_7.json"))["samples"]["rows"]) == N


def test_a_trial_csv_export_replays_as_an_operator_profile(tmp_path) -> None:
    """Downloaded CSV -> `sinusim simulate --profile` / `--force-sensor replay:`: the measured force, as recorded."""
    rows = [r for r in _rows() if not math.isnan(r[3])][:50]
    rows = [(t, y, r, 0.01 * k, *rest) for k, (t, y, r, _f, *rest) in enumerate(rows)]
    path = tmp_path / "sinusim_trial_7.csv"
    path.write_bytes(b"".join(iter_export(_trial(), rows, "csv")))
    profile = load_profile(path)
    assert profile.t.tolist() == [r[0] for r in rows]
    assert profile.force_n.tolist() == [r[3] for r in rows]

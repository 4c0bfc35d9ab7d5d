"""Trial export files: CSV, JSON, MCAP and a zip of all three, produced as a stream of chunks.

CSV
    Line 1 ``# units: s, m, m, N, ...`` (one unit per column, a comment for
    ``pandas.read_csv(..., comment="#")``), line 2 the header
    (``SAMPLE_FIELDS``), then one row per control step.
JSON
    ``{"format": "sinusim-trial", "version": 1, "trial": {...metadata, params,
    events, metrics}, "sample_fields": [...], "sample_units": [...],
    "samples": {"fields": [...], "units": [...], "rows": [[...], ...]}}``;
    ``samples`` has the structure of ``GET /api/trials/{id}/samples``
    (every step, NaN as null).
MCAP
    JSON-encoded messages with JSON-schema channels ``/sinusim/samples`` (one
    per step) and ``/sinusim/events``; ``log_time`` is wall-clock ns (trial
    start + t); metadata record ``trial`` holds the JSON document without
    ``samples``. Foxglove opens it.

``iter_export`` yields the file in pieces of at most ``CHUNK_ROWS`` samples:
each piece is a short burst of work holding the GIL, so a worker thread
can stream a long trial without stalling the control loop or the telemetry
for more than one piece. Call it off the event loop.
"""

from __future__ import annotations

import csv
import io
import json
import math
import zipfile
from collections.abc import Iterator, Sequence
from typing import Any, Literal

from mcap.writer import Writer

from sinusim.server.schemas import SAMPLE_FIELDS, SAMPLE_UNITS, SampleRow, TrialPublic

ExportFormat = Literal["csv", "json", "mcap", "zip"]
MEDIA_TYPES: dict[str, str] = {
    "csv": "text/csv",
    "json": "application/json",
    "mcap": "application/octet-stream",
    "zip": "application/zip",
}
_JSON_TYPES = {"s": "number", "m": "number", "N": "number", "ms": "number"}


def clean_row(row: Sequence[Any]) -> list[Any]:
    """``row`` with NaN and infinities as ``None`` (JSON has no such numbers)."""
    return [None if isinstance(v, float) and not math.isfinite(v) else v for v in row]


def export_name(trial: TrialPublic, fmt: str) -> str:
    return f"sinusim_trial_{trial.id}.{fmt}"


#: Samples encoded per piece of a streamed export (a few ms of work each).
CHUNK_ROWS = 2000


def _pieces(rows: Sequence[SampleRow]) -> Iterator[Sequence[SampleRow]]:
    for i in range(0, len(rows), CHUNK_ROWS):
        yield rows[i:i + CHUNK_ROWS]


class _Sink:
    """A write-only, unseekable stream whose bytes are taken out piece by piece (MCAP and zip write into it)."""

    def __init__(self) -> None:
        self._parts: list[bytes] = []
        self._position = 0

    def write(self, data: bytes) -> int:
        self._parts.append(bytes(data))
        self._position += len(data)
        return len(data)

    def tell(self) -> int:
        return self._position

    def flush(self) -> None:
        pass

    def take(self) -> bytes:
        data = b"".join(self._parts)
        self._parts.clear()
        return data


def iter_csv(rows: Sequence[SampleRow]) -> Iterator[bytes]:
    yield ("# units: " + ", ".join(SAMPLE_UNITS) + "\n" + ",".join(SAMPLE_FIELDS) + "\n").encode()
    for piece in _pieces(rows):
        buf = io.StringIO()
        writer = csv.writer(buf, lineterminator="\n")
        for row in piece:  # row by row: writerows is one C call that holds the GIL for the whole piece
            writer.writerow(row)
        yield buf.getvalue().encode()


def trial_document(trial: TrialPublic) -> dict[str, Any]:
    """The JSON export without its samples (also the MCAP ``trial`` metadata)."""
    return {
        "format": "sinusim-trial",
        "version": 1,
        "trial": trial.model_dump(mode="json"),
        "sample_fields": list(SAMPLE_FIELDS),
        "sample_units": list(SAMPLE_UNITS),
    }


def _dumps(value: Any) -> str:
    return json.dumps(value, allow_nan=False, separators=(",", ":"))


def iter_json(trial: TrialPublic, rows: Sequence[SampleRow]) -> Iterator[bytes]:
    head = _dumps(trial_document(trial))[:-1]  # the document, still open for "samples"
    yield (f'{head},"samples":{{"fields":{_dumps(list(SAMPLE_FIELDS))},"units":{_dumps(list(SAMPLE_UNITS))},'
           '"rows":[').encode()
    for i, piece in enumerate(_pieces(rows)):
        body = ",".join(_dumps(clean_row(r)) for r in piece)
        yield ((", " if i else "") + body).encode()
    yield b"]}}"


def _sample_schema() -> dict[str, Any]:
    props: dict[str, Any] = {}
    for name, unit in zip(SAMPLE_FIELDS, SAMPLE_UNITS):
        kind = "integer" if name == "region" else _JSON_TYPES.get(unit, "string")
        # Only the time is always there; force_n is null while the sensor had no fresh reading.
        props[name] = {"type": kind if name == "t" else [kind, "null"], "description": f"[{unit}]" if unit != "-" else name}
    return {"type": "object", "title": "sinusim.Sample", "properties": props}


_EVENT_SCHEMA = {
    "type": "object",
    "title": "sinusim.Event",
    "properties": {
        "t": {"type": "number", "description": "time since trial start [s]"},
        "kind": {"type": "string"},
        "detail": {"type": "string"},
    },
}


def iter_mcap(trial: TrialPublic, rows: Sequence[SampleRow]) -> Iterator[bytes]:
    sink = _Sink()
    writer = Writer(sink)  # type: ignore[arg-type] - it needs write, tell and flush only
    writer.start(profile="", library="sinusim")
    sample_schema = writer.register_schema("sinusim.Sample", "jsonschema", json.dumps(_sample_schema()).encode())
    event_schema = writer.register_schema("sinusim.Event", "jsonschema", json.dumps(_EVENT_SCHEMA).encode())
    samples_ch = writer.register_channel("/sinusim/samples", "json", sample_schema)
    events_ch = writer.register_channel("/sinusim/events", "json", event_schema)
    start = trial.started_at or trial.created_at
    t0_ns = int(start.timestamp() * 1e9)
    seq = 0
    for piece in _pieces(rows):
        for row in piece:
            log_ns = t0_ns + int(row[0] * 1e9)
            writer.add_message(samples_ch, log_time=log_ns, data=json.dumps(dict(zip(SAMPLE_FIELDS, clean_row(row))))
                               .encode(), publish_time=log_ns, sequence=seq)
            seq += 1
        yield sink.take()
    for n, event in enumerate(trial.events):
        log_ns = t0_ns + int(event.t * 1e9)
        writer.add_message(events_ch, log_time=log_ns, data=event.model_dump_json().encode(), publish_time=log_ns,
                           sequence=n)
    writer.add_metadata("trial", {"json": json.dumps(trial_document(trial))})
    writer.finish()
    yield sink.take()


def iter_zip(trial: TrialPublic, rows: Sequence[SampleRow]) -> Iterator[bytes]:
    sink = _Sink()
    with zipfile.ZipFile(sink, "w", compression=zipfile.ZIP_DEFLATED) as zf:  # type: ignore[arg-type]
        for fmt, pieces in (("csv", iter_csv(rows)), ("json", iter_json(trial, rows)), ("mcap", iter_mcap(trial, rows))):
            with zf.open(export_name(trial, fmt), "w", force_zip64=True) as member:
                for piece in pieces:
                    member.write(piece)
                    yield sink.take()
    yield sink.take()


def iter_export(trial: TrialPublic, rows: Sequence[SampleRow], fmt: ExportFormat) -> Iterator[bytes]:
    """The export file of ``trial`` with its ``rows`` in ``fmt``, piece by piece."""
    if fmt == "csv":
        return iter_csv(rows)
    if fmt == "json":
        return iter_json(trial, rows)
    if fmt == "mcap":
        return iter_mcap(trial, rows)
    return iter_zip(trial, rows)


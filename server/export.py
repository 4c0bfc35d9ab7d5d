"""Trial export files: CSV, JSON, MCAP and a zip of all three.

CSV
    Line 1 ``# units: s, m, m, N, ...`` (one unit per column, a comment for
    ``pandas.read_csv(..., comment="#")``), line 2 the header
    (``SAMPLE_FIELDS``), then one row per control step.
JSON
    ``{"format": "sinusim-trial", "version": 1, "trial": {...metadata, params,
    events, metrics}, "sample_fields": [...], "sample_units": [...]}``; no samples.
MCAP
    JSON-encoded messages with JSON-schema channels ``/sinusim/samples`` (one
    per step) and ``/sinusim/events``; ``log_time`` is wall-clock ns (trial
    start + t); metadata record ``trial`` holds the trial JSON. Foxglove opens it.

The builders are synchronous and CPU-bound: call them off the event loop.
"""

from __future__ import annotations

import csv
import io
import json
import math
import zipfile
from collections.abc import Sequence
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


def build_csv(rows: Sequence[SampleRow]) -> bytes:
    buf = io.StringIO()
    buf.write("# units: " + ", ".join(SAMPLE_UNITS) + "\n")
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(SAMPLE_FIELDS)
    writer.writerows(rows)
    return buf.getvalue().encode()


def trial_document(trial: TrialPublic) -> dict[str, Any]:
    return {
        "format": "sinusim-trial",
        "version": 1,
        "trial": trial.model_dump(mode="json"),
        "sample_fields": list(SAMPLE_FIELDS),
        "sample_units": list(SAMPLE_UNITS),
    }


def build_json(trial: TrialPublic) -> bytes:
    return json.dumps(trial_document(trial), indent=2, allow_nan=False).encode()


def _sample_schema() -> dict[str, Any]:
    props: dict[str, Any] = {}
    for name, unit in zip(SAMPLE_FIELDS, SAMPLE_UNITS):
        kind = "integer" if name == "region" else _JSON_TYPES.get(unit, "string")
        props[name] = {"type": kind, "description": f"[{unit}]" if unit != "-" else name}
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


def build_mcap(trial: TrialPublic, rows: Sequence[SampleRow]) -> bytes:
    buf = io.BytesIO()
    writer = Writer(buf)
    writer.start(profile="", library="sinusim")
    sample_schema = writer.register_schema("sinusim.Sample", "jsonschema", json.dumps(_sample_schema()).encode())
    event_schema = writer.register_schema("sinusim.Event", "jsonschema", json.dumps(_EVENT_SCHEMA).encode())
    samples_ch = writer.register_channel("/sinusim/samples", "json", sample_schema)
    events_ch = writer.register_channel("/sinusim/events", "json", event_schema)
    start = trial.started_at or trial.created_at
    t0_ns = int(start.timestamp() * 1e9)
    for seq, row in enumerate(rows):
        msg = dict(zip(SAMPLE_FIELDS, clean_row(row)))
        log_ns = t0_ns + int(row[0] * 1e9)
        writer.add_message(samples_ch, log_time=log_ns, data=json.dumps(msg).encode(), publish_time=log_ns,
                           sequence=seq)
    for seq, event in enumerate(trial.events):
        log_ns = t0_ns + int(event.t * 1e9)
        writer.add_message(events_ch, log_time=log_ns, data=event.model_dump_json().encode(), publish_time=log_ns,
                           sequence=seq)
    writer.add_metadata("trial", {"json": json.dumps(trial_document(trial))})
    writer.finish()
    return buf.getvalue()


def build_zip(trial: TrialPublic, rows: Sequence[SampleRow]) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        zf.writestr(export_name(trial, "csv"), build_csv(rows))
        zf.writestr(export_name(trial, "json"), build_json(trial))
        zf.writestr(export_name(trial, "mcap"), build_mcap(trial, rows))
    return buf.getvalue()


def build_export(trial: TrialPublic, rows: Sequence[SampleRow], fmt: ExportFormat) -> bytes:
    """The export file of ``trial`` with its ``rows`` in ``fmt``."""
    if fmt == "csv":
        return build_csv(rows)
    if fmt == "json":
        return build_json(trial)
    if fmt == "mcap":
        return build_mcap(trial, rows)
    return build_zip(trial, rows)

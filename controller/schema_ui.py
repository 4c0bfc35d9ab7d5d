"""How a parameter field is presented to an instructor: extra JSON-schema keys, in one place.

The parameter models keep their units in the field names and descriptions
(OpenAPI documents itself); ``ui(...)`` adds the keys the dashboard reads to
lay the field out for people (``x-`` keys, ignored by every other client):

- ``x-level``: ``basic`` (shown) or ``expert`` (folded away);
- ``x-section``: the heading it appears under inside its group (``feel``, ``fracture``, ...);
- ``x-order``: its place in the group (the models' field order is the code's, not the instructor's);
- ``x-unit``: the stored unit; ``x-display-unit`` and ``x-display-factor``: the unit and the factor
  the value is shown in (gram-force to newtons, metres to millimetres), converted back on apply;
- ``x-source``: where the paper states the default (e.g. ``Table 1``), so the page can show the
  paper's own value next to the converted one;
- ``x-terms``: labels of the entries of an array (polynomial powers);
- ``x-preview``: for a polynomial in ``var``, the points ``at`` which the page evaluates it;
- ``x-read-only``: set by the server, shown but not editable.
"""

from __future__ import annotations

from typing import Any, Literal

Level = Literal["basic", "expert"]


def ui(
    *,
    order: int,
    level: Level = "basic",
    section: str | None = None,
    unit: str | None = None,
    display_unit: str | None = None,
    display_factor: float | None = None,
    source: str | None = None,
    terms: tuple[str, ...] | None = None,
    preview: tuple[str, str, tuple[float, ...]] | None = None,
    read_only: bool = False,
) -> dict[str, Any]:
    """The ``json_schema_extra`` of one field (see the module docstring); ``preview`` is (var, unit, points)."""
    if (display_unit is None) != (display_factor is None):
        raise ValueError("display_unit and display_factor go together")
    extra: dict[str, Any] = {"x-order": order, "x-level": level}
    optional = {
        "x-section": section, "x-unit": unit, "x-display-unit": display_unit, "x-display-factor": display_factor,
        "x-source": source, "x-terms": list(terms) if terms is not None else None,
        "x-preview": {"var": preview[0], "unit": preview[1], "at": list(preview[2])} if preview is not None else None,
    }
    extra.update({k: v for k, v in optional.items() if v is not None})
    if read_only:
        extra["x-read-only"] = True
    return extra

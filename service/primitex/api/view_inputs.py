"""Where a session's views keep their inputs in the session doc: plain dict helpers, no I/O.

The session's own camera, plates and mask are the view `main`'s (doc["camera"], doc["plates"], doc["mask"],
its weight doc["weight"]); every other view keeps the same keys under doc["views"][NAME], in the order the
views were added (the order their costs are summed in, as `primitex track`'s --camera order).
"""

from __future__ import annotations

import math
import re
from typing import Any

from .security import ApiError

MAIN = "main"  # solve.views.MAIN (not imported: no solver in the API's lookups)
VIEW_NAME = re.compile(r"^[A-Za-z0-9_-]{1,64}$")


def check_view_name(name: str) -> str:
    """A view's name; 400 unless it is 1-64 of A-Z a-z 0-9 _ -."""
    if not isinstance(name, str) or not VIEW_NAME.match(name):
        shown = name if len(str(name)) <= 70 else str(name)[:67] + "..."
        raise ApiError(400, f"view name {shown!r} is not allowed: use 1 to 64 of A-Z a-z 0-9 _ -")
    return name


def check_weight(weight: Any, view: str) -> float:
    """A view's weight: a finite number >= 0 (above 0 for main, the first view); 400 otherwise."""
    if isinstance(weight, bool) or not isinstance(weight, int | float) or not math.isfinite(float(weight)):
        raise ApiError(400, f"view {view!r}: weight must be a finite number >= 0, got {weight!r}")
    if weight < 0:
        raise ApiError(400, f"view {view!r}: weight must be >= 0 (0 leaves the view out of the solve), got {weight!r}")
    if view == MAIN and weight == 0:
        raise ApiError(400, "view 'main': its weight must be above 0 (it is the first view: its keys and levels)")
    return float(weight)


def views_of(doc: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """The session's other views by name, in the order they were added (main not included)."""
    return dict(doc.get("views") or {})


def inputs_of(doc: dict[str, Any], view: str | None) -> dict[str, Any] | None:
    """The dict that holds a view's camera, plates and mask (the doc itself for main); None for an unknown view."""
    if view is None or view == MAIN:
        return doc
    return views_of(doc).get(view)


def need_inputs(doc: dict[str, Any], view: str | None) -> dict[str, Any]:
    """inputs_of, or 404 naming the unknown view."""
    got = inputs_of(doc, view)
    if got is None:
        raise ApiError(404, f"no view {view!r} in this session (add it with PUT /v1/sessions/{{sid}}/views/{view})")
    return got


def with_inputs(doc: dict[str, Any], view: str | None, **changes: Any) -> dict[str, Any]:
    """A copy of the doc with a view's fields changed (a new view is added after the others)."""
    if view is None or view == MAIN:
        return {**doc, **changes}
    views = views_of(doc)
    views[view] = {**(views.get(view) or {"camera": None, "plates": None, "mask": None, "weight": 1.0}), **changes}
    return {**doc, "views": views}


def without_view(doc: dict[str, Any], view: str) -> dict[str, Any]:
    """A copy of the doc without the view `view`."""
    views = views_of(doc)
    views.pop(view, None)
    return {**doc, "views": views}


def what(view: str | None, thing: str) -> str:
    """`thing` for an error message, with the view named when it is not main (`view 'left': plate 1001`)."""
    return thing if view is None or view == MAIN else f"view {view!r}: {thing}"

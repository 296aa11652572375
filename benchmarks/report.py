"""The benchmarks' report: every case as a markdown table row, and the rows as JSON with the renderer named."""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from primitex.gl.context import renderer_name


def print_table(columns: Sequence[tuple[str, Callable[[dict[str, Any]], str]]], rows: Sequence[dict[str, Any]]
                ) -> None:
    """A markdown table after a blank line: one column per (header, cell of a row), one line per row."""
    print("\n| " + " | ".join(h for h, _ in columns) + " |")
    print("|" + "---|" * len(columns))
    for r in rows:
        print("| " + " | ".join(cell(r) for _, cell in columns) + " |")


def write_rows(path: Path | None, rows: Sequence[dict[str, Any]]) -> None:
    """The rows as JSON (with the renderer that measured them) into `path`, when one is given."""
    if path is not None:
        path.write_text(json.dumps({"renderer": renderer_name(), "rows": list(rows)}, indent=1) + "\n")

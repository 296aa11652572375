"""Where a previews folder keeps each view's preview PNGs (shared by the writer, `primitex track` and the API).

The main view's `pyramid.png` and `overlay.png` sit in the folder itself (as before several views existed);
every other view's sit in `views/NAME/`. `preview.json` (the frame shown) stays in the folder itself and is
written after all views' PNGs. No numpy, no GL: the API imports this.
"""

from __future__ import annotations

import re
from pathlib import Path

from .errors import TrackError

MAIN = "main"  # solve.views.MAIN, the first view (that module loads GL; tests check the two agree)

VIEWS_FOLDER = "views"  # the other views' previews: <previews>/views/<name>/
KINDS = ("pyramid", "overlay")
# a view name that is also a safe folder name (no separators, no dot-dot, not hidden)
VIEW_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")


def is_folder_name(view: str) -> bool:
    """Whether `view` can name a preview folder (letters, digits, `_`, `.`, `-`; at most 64; not hidden)."""
    return bool(VIEW_NAME.match(view)) and ".." not in view


def view_folder(root: str | Path, view: str) -> Path:
    """The folder of `view`'s previews under the previews folder `root` (`root` itself for the main view)."""
    root = Path(root)
    if view == MAIN:
        return root
    if not is_folder_name(view):
        raise TrackError(f"view name {view!r} cannot name a preview folder: use letters, digits, '_', '.' and '-'")
    return root / VIEWS_FOLDER / view


def preview_views(root: str | Path) -> list[str]:
    """The views that have a preview PNG under `root`: the main view first (when it has one), the others by name."""
    root = Path(root)
    found = [MAIN] if any((root / f"{k}.png").is_file() for k in KINDS) else []
    try:
        others = sorted(p for p in (root / VIEWS_FOLDER).iterdir() if p.is_dir() and is_folder_name(p.name))
    except OSError:
        others = []
    found += [p.name for p in others if p.name != MAIN and any((p / f"{k}.png").is_file() for k in KINDS)]
    return found

"""`primitex track --preview-dir DIR`: every solved view's previews as the status page shows them, written
while the shot is solved (at most every PREVIEW_EVERY_S) and of the shot's last frame at the end.

The folder has the service's previews layout (solve/preview_layout.py): the main view's `pyramid.png` and
`overlay.png` in DIR, every other view's in DIR/views/NAME/, and `preview.json` naming the frame, written last.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import TYPE_CHECKING, TextIO

import numpy as np

from .common import CLIError, err

if TYPE_CHECKING:
    from ..solve.track import ShotTracker

PREVIEW_EVERY_S = 3.0  # seconds between previews written while frames are solved (the service's interval)


def check_preview_dir(path: str | Path) -> Path:
    """The --preview-dir folder, made when missing; CLIError when it names a file or cannot be made."""
    folder = Path(path)
    if folder.exists() and not folder.is_dir():
        raise CLIError(f"--preview-dir {folder} is a file: give a folder (made when missing)")
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CLIError(f"--preview-dir {folder}: cannot make the folder ({exc.strerror or exc})") from None
    return folder


class TrackPreviews:
    """Writes a track run's previews into one folder; a failed preview is a warning, never a failed solve."""

    def __init__(self, folder: Path, tracker: ShotTracker, err_s: TextIO, every_s: float = PREVIEW_EVERY_S):
        self.folder, self.tracker, self.err_s, self.every_s = folder, tracker, err_s, every_s
        self._last = time.monotonic()  # the first preview comes one interval into the solve
        self.written: int | None = None  # the frame of the latest preview written
        self._warned = False

    def frame_solved(self, frame: int, theta: np.ndarray | None) -> None:
        """A frame was solved (the tracker is between frames): write its previews when the interval is over."""
        if theta is not None and time.monotonic() - self._last >= self.every_s:
            self.write(frame, theta)

    def write(self, frame: int, theta: np.ndarray) -> None:
        """Write every solved view's previews of `frame` at `theta`, then preview.json naming the frame."""
        from ..export import write_text_atomic
        from ..solve.previews import write_previews

        self._last = time.monotonic()
        try:
            write_previews(self.tracker, int(frame), np.asarray(theta, dtype=np.float64), self.folder)
            write_text_atomic(self.folder / "preview.json", json.dumps({"frame": int(frame)}) + "\n")
        except Exception as exc:  # noqa: BLE001 - a preview is a convenience: never lose a solve to one
            if not self._warned:
                err(f"warning: --preview-dir: the preview of frame {frame} failed ({exc}); solving goes on", self.err_s)
                self._warned = True
            return
        self.written = int(frame)

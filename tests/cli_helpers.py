"""The `primitex` command run in-process for tests: exit status, stdout and stderr."""

from __future__ import annotations

import contextlib
import io
import json
from pathlib import Path

from primitex.cli import main


def run(argv: list) -> tuple[int, str, str]:
    """main(argv) in-process with stdout and stderr captured (arguments may be paths or numbers)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main([str(a) for a in argv])
    return rc, out.getvalue(), err.getvalue()


def track_result(argv: list, out) -> dict:
    """`primitex track` (argv, writing `out`) run quietly; its result JSON. Fails the test when it exits non-zero."""
    rc, _, err = run(argv)
    assert rc == 0, err
    return json.loads(Path(out).read_text())


def assert_same_frames(got: dict, want: dict) -> None:
    """Two result JSONs have the same frames with bit-for-bit the same params (in `want`'s params order)."""
    names = want["params"]
    assert sorted(got["frames"]) == sorted(want["frames"])
    for f, params in want["frames"].items():
        assert [got["frames"][f][n] for n in names] == [params[n] for n in names], f"frame {f}"


def shot_track_argv(shot, levels, out, *extra) -> list:
    """`primitex track` of a synthetic shot from its first frame's key at `levels`, writing `out`; `extra`
    arguments (more views, masks, --refine-keys) after the shot's own camera and plates."""
    return ["track", "--rig", shot.rig_path, "--camera", shot.camera_path, "--plates", shot.plate_pattern, *extra,
            "--frames", shot.frame_range, "--levels", ",".join(map(str, levels)), "--out", out,
            "--key", f"{shot.first_frame}={shot.key_path}"]

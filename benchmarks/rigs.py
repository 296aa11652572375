"""The benchmarks' rigs: the ICT face from ../shared when it is there, else the procedural head."""

from __future__ import annotations

import sys
from pathlib import Path

ICT = Path(__file__).resolve().parents[1].parent / "shared" / "assets" / "ict-face" / "ict_face.glb"


def pick_rig(choice: str) -> tuple[Path | None, str] | None:
    """`--rig auto|head|ict` as (the rig argument for make_shot, its name); None (after saying why on stderr)
    when the ICT face is asked for and not there. auto: the ICT face if present, else the procedural head."""
    if choice in ("auto", "ict") and ICT.exists():
        return ICT, "ict"
    if choice == "ict":
        print(f"no ICT rig at {ICT}", file=sys.stderr)
        return None
    return None, "head"

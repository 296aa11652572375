"""A between-keys segment's backward run in a second process, while this one solves the forward run.

The two runs of such a segment share nothing but its keys (solve/segments.py), and each is deterministic from
the tracker's inputs: a fresh process with its own GL context and tracker, given the same inputs and the
cameras the keys refined, solves exactly the frames this one would (tests). On a machine with a core to spare a
between-keys frame then costs one solve of wall time instead of two.

The child is `python -m primitex.solve.backward_process`: pickled messages on its stdin and stdout, so nothing of
the caller's main module is imported again there. It dies with its parent (PR_SET_PDEATHSIG) and when its
stdin closes. Any failure of the child (it died, it raised) is the caller's cue to solve the run itself.
"""

from __future__ import annotations

import logging
import os
import pickle
import queue
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, BinaryIO

import numpy as np

from ..camera import CameraFile
from ..gl.projector import ProjectorSettings
from ..plates import PlateSequence
from ..processes import BACKWARD_PROCESS_ENV
from ..rig.model import Rig
from .settings import SolveSettings

log = logging.getLogger("primitex.solve")

ENV = BACKWARD_PROCESS_ENV
MIN_FRAMES = 4  # a segment with fewer frames between its keys is not worth a second process's start
POLL_S = 0.1  # how often a wait polls the caller's stop check


@dataclass(frozen=True)
class LevelMasks:
    """A mask resolved to its per-level texel weights (the tracker's mask callables may not pickle)."""

    weights: dict[int, np.ndarray]

    def __call__(self, size: int) -> np.ndarray:
        return self.weights[size]


@dataclass(frozen=True)
class ViewRecipe:
    name: str
    cameras: CameraFile
    plates: PlateSequence
    weight: float
    mask: np.ndarray | LevelMasks | None


@dataclass(frozen=True)
class TrackerRecipe:
    """What a fresh process needs to build a tracker that solves as this one does (ShotTracker.recipe)."""

    rig: Rig
    cameras: CameraFile
    plates: PlateSequence
    settings: SolveSettings
    mask: np.ndarray | LevelMasks | None
    locked: tuple[str, ...]
    projector_settings: ProjectorSettings | None
    views: tuple[ViewRecipe, ...]
    weight: float

    def build(self) -> Any:
        """The tracker (a ShotTracker; imported here so that this module loads without GL)."""
        from .track import ShotTracker
        from .views import View

        views = [View(v.name, v.cameras, v.plates, v.weight, v.mask) for v in self.views]
        return ShotTracker(self.rig, self.cameras, self.plates, self.settings, self.mask, self.locked,
                           self.projector_settings, extra_views=views, weight=self.weight)


def wanted() -> bool:
    """Whether a tracker solves backward runs in a second process: PRIMITEX_BACKWARD_PROCESS, else where this
    process may use two or more cores."""
    setting = os.environ.get(ENV, "").strip()
    if setting in ("0", "1"):
        return setting == "1"
    if setting:
        log.warning("%s=%r: use 0 or 1; solving backward runs in a second process where there are 2+ cores",
                    ENV, setting)
    cores = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else range(os.cpu_count() or 1)
    return len(cores) >= 2


def _packed(message: object) -> bytes:
    return pickle.dumps(message, protocol=pickle.HIGHEST_PROTOCOL)


def _send(stream: BinaryIO, message: object) -> None:
    stream.write(_packed(message))
    stream.flush()


class BackwardProcess:
    """The child process: it builds the tracker from a recipe once, then solves the runs it is sent."""

    def __init__(self, recipe: TrackerRecipe):
        payload = _packed(("recipe", recipe))  # raises (an input that does not pickle) before any start
        env = {**os.environ, ENV: "0"}  # the child solves its runs itself
        self._proc = subprocess.Popen([sys.executable, "-m", __name__], stdin=subprocess.PIPE,
                                      stdout=subprocess.PIPE, env=env)
        assert self._proc.stdin is not None and self._proc.stdout is not None
        self._messages: queue.Queue[tuple[Any, ...]] = queue.Queue()
        self._reader = threading.Thread(target=self._read, args=(self._proc.stdout,), daemon=True,
                                        name="primitex-backward-reader")
        self._reader.start()
        self._frames: dict[int, Any] = {}
        self._done = False
        self.failure: str | None = None  # why the child could not give the last run (None: it gave it)
        self.cpu_s = 0.0  # the child's CPU time so far, as of its last finished run
        self._write(payload)

    def _read(self, stream: BinaryIO) -> None:
        try:
            while True:
                self._messages.put(pickle.load(stream))
        except Exception as exc:  # noqa: BLE001 - EOF (the child ended) or a broken message: the run fails
            self._messages.put(("died", f"{type(exc).__name__}: {exc}" if not isinstance(exc, EOFError) else ""))

    def _write(self, payload: bytes) -> None:
        try:
            assert self._proc.stdin is not None
            self._proc.stdin.write(payload)
            self._proc.stdin.flush()
        except (OSError, ValueError) as exc:
            self.failure = f"could not reach the backward process ({exc})"

    @property
    def alive(self) -> bool:
        return self._proc.poll() is None and self.failure is None

    def start(self, cameras: Sequence[CameraFile], key_frame: int, key_theta: np.ndarray, frames: list[int],
              other_key: tuple[int, np.ndarray]) -> None:
        """Start the run `ShotTracker.iter_run(key_frame, key_theta, frames, other_key=other_key)` in the child,
        through `cameras` (every solved view's, the main one first: the ones the keys refined)."""
        self._frames, self._done, self.failure = {}, False, None
        self._write(_packed(("run", list(cameras), int(key_frame), np.asarray(key_theta, dtype=np.float64),
                             list(frames), (int(other_key[0]), np.asarray(other_key[1], dtype=np.float64)))))

    def warm(self, key_frame: int, key_theta: np.ndarray) -> None:
        """Have the child make ready what a run from this key needs first (the key's levels' texel sets), while
        the caller does other work; the run itself does the same where this was not done or guessed wrong."""
        self._write(_packed(("warm", int(key_frame), np.asarray(key_theta, dtype=np.float64))))

    def report(self, progress: Callable[[int, dict[str, Any]], None] | None) -> None:
        """Take in what the child has sent so far (each solved frame goes to `progress`)."""
        while True:
            try:
                self._handle(self._messages.get_nowait(), progress)
            except queue.Empty:
                return

    def _handle(self, message: tuple[Any, ...], progress: Callable[[int, dict[str, Any]], None] | None) -> None:
        from .track import FrameOutcome

        kind = message[0]
        if kind == "frame":
            _, frame, theta, stats = message
            self._frames[frame] = FrameOutcome(theta, stats)
            if progress is not None:
                progress(frame, stats)
        elif kind == "done":
            self._done, self.cpu_s = True, float(message[1])
        elif kind == "error":
            self.failure = f"the backward run failed there: {message[1]}"
        elif kind == "died":
            code = self._proc.poll()
            self.failure = f"the backward process ended (exit code {code}){': ' + message[1] if message[1] else ''}"

    def wait(self, check: Callable[[], None], progress: Callable[[int, dict[str, Any]], None] | None
             ) -> dict[int, Any] | None:
        """The run's outcomes {frame: FrameOutcome} once the child has solved every frame; None when it failed
        (`failure` says why). `check()` is called while waiting (it may raise to stop)."""
        while not self._done and self.failure is None:
            try:
                self._handle(self._messages.get(timeout=POLL_S), progress)
            except queue.Empty:
                check()
        return None if self.failure is not None else dict(self._frames)

    def close(self) -> None:
        """Stop the child now (a run it is solving is dropped)."""
        if self._proc.poll() is None:
            self._proc.kill()
        self._proc.wait()
        for stream in (self._proc.stdin, self._proc.stdout):
            if stream is not None:
                try:
                    stream.close()
                except OSError:
                    pass


def _serve(inbox: BinaryIO, outbox: BinaryIO) -> None:
    """The child's loop: the recipe first, then a run per message, until stdin closes."""
    from ..processes import die_with_parent
    from .threads import single_blas_thread

    die_with_parent()
    tracker, broken = None, "no recipe came before the run"
    while True:
        try:
            message = pickle.load(inbox)
        except EOFError:
            return
        if message[0] == "recipe":  # built at once: the imports and the GL context overlap the caller's work
            try:
                tracker, broken = message[1].build(), ""
            except Exception as exc:  # noqa: BLE001 - told to the caller at its first run
                tracker, broken = None, f"{type(exc).__name__}: {exc}"
            continue
        if message[0] == "warm":
            try:
                if tracker is not None:
                    with single_blas_thread():
                        tracker.warm(message[1], message[2])
            except Exception as exc:  # noqa: BLE001 - only a head start: the run does it again and reports
                log.info("warming the backward run's levels failed (%s)", exc)
            continue
        _, cameras, key_frame, key_theta, frames, other_key = message
        try:
            if tracker is None:
                raise RuntimeError(broken)
            for (_, view), cams in zip(tracker.named_views, cameras, strict=True):
                view.cameras = cams
            with single_blas_thread():
                for frame, outcome in tracker.iter_run(key_frame, key_theta, frames, other_key=other_key):
                    _send(outbox, ("frame", frame, outcome.theta, outcome.stats))
            _send(outbox, ("done", time.process_time()))
        except Exception as exc:  # noqa: BLE001 - the caller solves the run itself and reports a real error
            _send(outbox, ("error", f"{type(exc).__name__}: {exc}"))


def main() -> None:
    """Entry point of the child: messages on stdin and stdout; anything else printed goes to stderr."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the whole group: the caller stops this process
    inbox, outbox = sys.stdin.buffer, os.fdopen(os.dup(sys.stdout.fileno()), "wb")
    os.dup2(sys.stderr.fileno(), sys.stdout.fileno())  # a stray print must not corrupt the message stream
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    _serve(inbox, outbox)


if __name__ == "__main__":
    main()

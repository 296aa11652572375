"""Solves: plan a frame range into segment tasks, queue them, run them on the backend, record every frame.

A solve is planned once (segments, the keys they use, a `basis` fingerprint per segment of the keys it is
solved from) and the plan is stored with it, so a restart can resume it. Frames already solved from the
same basis are passed to the worker as `known` and kept; frames solved from other keys are solved again.
At most `backend.capacity` tasks run at once; solves wait in FIFO order. Each solved frame is committed
(frame row, solve progress and `frame` event in one transaction) before anything streams it.
"""

from __future__ import annotations

import logging
import threading
from collections import deque
from dataclasses import dataclass, field
from typing import Any

from ..plates import PlateError, format_frames, parse_frames
from .backends.base import CANCELLED, WORKER_DIED, Backend, SegmentTask
from .files import sha256_text
from .security import ApiError
from .sessions import Sessions, canonical, check_settings
from .store import Store, iso_of, now_iso
from .views import solve_views

log = logging.getLogger("primitex.api.scheduler")
MAX_RETRIES = 2  # a segment whose worker dies (kill -9, OOM) is sent again this often, from its committed frames
PUBLIC_SOLVE = ("id", "session", "state", "frames", "total", "solved", "kept", "segments", "created", "started",
                "finished", "error")


def public_solve(doc: dict[str, Any]) -> dict[str, Any]:
    """The Solve object of docs/api.md (internal plan fields left out)."""
    return {k: doc.get(k) for k in PUBLIC_SOLVE}


def segment_basis(seg: dict[str, Any], keys: dict[int, dict[str, float]],
                  views: dict[str, Any] | None = None) -> str:
    """Fingerprint of what a segment's frames are solved from: its kind and its keys' frames and values, and
    with several views their cameras, plates and weights (frames solved from other views are solved again)."""
    what = {"left": seg.get("left"), "right": seg.get("right"),
            "keys": {str(k): keys[k] for k in (seg.get("left"), seg.get("right")) if k is not None}}
    if views:
        what["views"] = views
    return sha256_text([canonical(what)])[:16]


def kept_frames(seg: dict[str, Any], known: dict[int, Any]) -> list[int]:
    """Frames of a segment (as plain data) the worker will keep from `known`: `Segment.kept`, the one rule."""
    from ..solve.segments import Segment

    return Segment.from_dict(seg).kept(known)


@dataclass
class _Run:
    sid: str
    solve_id: int
    pending: deque[SegmentTask]
    in_flight: set[str] = field(default_factory=set)
    bases: dict[str, str] = field(default_factory=dict)  # task id -> basis
    counted: set[int] = field(default_factory=set)
    error: str | None = None
    cancel: bool = False
    deleted: bool = False
    started: bool = False
    tasks: dict[str, SegmentTask] = field(default_factory=dict)  # task id -> the task as last submitted
    retries: dict[str, int] = field(default_factory=dict)  # task id -> times sent again after its worker died
    emitted: dict[int, dict[str, float]] = field(default_factory=dict)  # frames this run committed (and streamed)


class Scheduler:
    """The solve queue of the service."""

    def __init__(self, store: Store, sessions: Sessions, backend: Backend, capacity: int) -> None:
        self.store = store
        self.sessions = sessions
        self.backend = backend
        self.capacity = max(1, int(capacity))
        self._lock = threading.RLock()
        self._queue: deque[_Run] = deque()
        self._runs: dict[tuple[str, int], _Run] = {}
        self._in_flight = 0
        self._closed = False

    # ---- planning -------------------------------------------------------------------------------------
    def start(self, row: dict[str, Any], frames_spec: str | None, levels: list[int] | None, resolve: bool,
              lock: list[str], settings: dict[str, Any]) -> dict[str, Any]:
        """Plan and queue a solve; 400 for bad frames/keys/settings, 409 while another solve is active."""
        from ..sizes import check_increasing, check_size
        from ..solve.errors import TrackError
        from ..solve.jobs import ShotSpec
        from ..solve.segments import split_shot

        sid, doc = row["id"], row["doc"]
        plates = doc.get("plates")
        if not plates or not plates.get("frames"):
            raise ApiError(400, "the session has no plates: upload or reference them before solving")
        plate_frames = list(plates["frames"])
        if frames_spec is None:
            frames = plate_frames
        else:
            try:
                frames = parse_frames(frames_spec)
            except PlateError as exc:
                raise ApiError(400, f"frames: {exc}") from None
            missing = sorted(set(frames) - set(plate_frames))
            if missing:
                raise ApiError(400, f"frames {format_frames(missing)} have no plate")
        if not frames:
            raise ApiError(400, "frames: no frame to solve")
        keys_all = self.store.keys(sid)
        keys = {f: p for f, p in keys_all.items() if f in set(frames)}
        if not keys:
            where = f" within {format_frames(frames)}" if keys_all else ""
            raise ApiError(400, f"no key{where}: set one with PUT /v1/sessions/{{sid}}/keys/{{frame}}")
        rig = self.sessions.rig(sid, doc)
        bad_lock = [n for n in lock if n not in rig.param_names]
        if bad_lock:
            raise ApiError(400, f"lock: unknown control(s) {', '.join(map(repr, bad_lock))}")
        merged = {**(doc.get("settings") or {}), **check_settings(settings)}
        if levels is not None:
            try:
                lv = [check_size(int(s)) for s in levels]
            except ValueError as exc:  # SizeError is one too
                raise ApiError(400, f"levels: {exc}") from None
            try:
                check_increasing(lv)
            except ValueError as exc:
                raise ApiError(400, f"levels {lv}: {exc}") from None
            merged["levels"] = lv
            # levels asked for by name are solved as given (as `primitex track --levels`), unless the settings
            # set the level rule themselves
            merged.setdefault("min_texel_px", 0.0)
        check_settings(merged)
        main_weight, views = solve_views(doc)  # every view's plates have main's frames (400 naming one that differs)
        spec = ShotSpec.from_dict({"rig": doc["rig"]["path"], "camera": doc["camera"]["path"],
                                   "plates": plates["pattern"], "frames": plate_frames,
                                   "colorspace": plates.get("colorspace"), "layer": plates.get("layer"),
                                   "mask": doc.get("mask"), "weight": main_weight, "views": views,
                                   "lock": list(lock), "settings": merged})
        # a single-view session's basis is what it always was (its frames stay kept)
        views_basis = {"weight": main_weight, "views": views} if views or main_weight != 1.0 else None
        try:
            segments = [s.to_dict() for s in split_shot(frames, list(keys))]
        except TrackError as exc:
            raise ApiError(400, str(exc)) from None
        plan = [{"segment": s, "keys": {str(k): keys[k] for k in (s["left"], s["right"]) if k is not None},
                 "basis": segment_basis(s, keys, views_basis)} for s in segments]
        total = sum(len(s["frames"]) for s in segments)
        with self.sessions.locked(sid), self._lock:
            active = [s for s in self.store.solves(sid) if s["state"] in ("queued", "running")]
            if active:
                raise ApiError(409, f"solve {active[0]['id']} of this session is {active[0]['state']}: cancel it or "
                               "wait for it to finish")
            solve = {"id": 0, "session": sid, "state": "queued", "frames": format_frames(frames), "total": total,
                     "solved": 0, "kept": 0, "segments": len(segments), "created": now_iso(), "started": None,
                     "finished": None, "error": None, "resolve": bool(resolve), "spec": spec.to_dict(), "plan": plan}
            with self.store.transaction() as tx:
                solve["id"] = tx.next_solve_id(sid)
                run = self._prepare(tx, sid, solve, fresh=True)
            self._enqueue(run)
            self._pump()
        return public_solve(self.store.solve(sid, solve["id"]) or solve)

    def _prepare(self, tx: Any, sid: str, solve: dict[str, Any], fresh: bool) -> _Run:
        """Work out known/kept frames, store the solve as queued with a solve.queued event, build its tasks."""
        stored = self.store.frames(sid)
        pending: deque[SegmentTask] = deque()
        kept_total = 0
        run = _Run(sid, int(solve["id"]), pending)
        preview_dir = str(self.store.session_dir(sid) / "previews")
        # the worker opens every input confined under today's roots (also when resuming an older solve)
        spec = {**solve["spec"], "roots": self.sessions.read_roots(sid)}
        # every task gets all the solve's keys: each worker checks them all (and refines the camera from all)
        all_keys = {k: v for item in solve["plan"] for k, v in item["keys"].items()}
        # and the solve's frames: refine_frames tracks the frames next to each key among them, as primitex track does
        solve_frames = sorted({int(f) for item in solve["plan"] for f in item["segment"]["frames"]}
                              | {int(k) for k in all_keys})
        for item in solve["plan"]:
            seg, basis = item["segment"], item["basis"]
            # a re-solve keeps only what it solved itself before an interruption
            known = {f: stored[f][0] for f in seg["frames"] if f in stored and stored[f][2] == basis
                     and not (solve.get("resolve") and (fresh or stored[f][3] != int(solve["id"])))}
            kept = kept_frames(seg, known)
            kept_total += len(kept)
            run.counted.update(kept)
            if len(kept) == len(seg["frames"]):
                continue
            tid = f"{sid}:{solve['id']}:{seg['index']}"
            task = SegmentTask(tid, spec, seg, all_keys, {str(f): p for f, p in known.items()}, preview_dir,
                               solve_frames)
            pending.append(task)
            run.tasks[tid] = task
            run.bases[tid] = basis
        solve.update(state="queued", kept=kept_total, solved=kept_total, error=None, finished=None)
        tx.put_solve(sid, solve)
        tx.event(sid, "solve.queued", {"solve": solve["id"], "frames": solve["frames"], "total": solve["total"],
                                       "kept": kept_total})
        return run

    # ---- queue ----------------------------------------------------------------------------------------
    def _enqueue(self, run: _Run) -> None:
        with self._lock:
            self._runs[(run.sid, run.solve_id)] = run
            self._queue.append(run)

    def _pump(self) -> None:
        """Submit tasks while there is capacity; finish solves that have nothing left."""
        with self._lock:
            while self._queue and not self._closed:
                run = self._queue[0]
                if not run.pending:
                    self._queue.popleft()
                    if not run.in_flight:
                        self._finish(run)
                    continue
                if self._in_flight >= self.capacity:
                    return
                task = run.pending.popleft()
                if not run.started:
                    run.started = True
                    self._mark_started(run)
                run.in_flight.add(task.id)
                self._in_flight += 1
                try:
                    self.backend.submit(task, self._on_frame, self._on_done)
                except Exception as exc:  # noqa: BLE001 - a backend that cannot take tasks fails the solve
                    run.in_flight.discard(task.id)
                    self._in_flight -= 1
                    run.error = run.error or f"the backend refused the task: {exc}"
                    run.pending.clear()

    def _mark_started(self, run: _Run) -> None:
        with self.store.transaction() as tx:
            doc = tx.get_solve(run.sid, run.solve_id)
            if doc is None:
                return
            doc.update(state="running", started=doc.get("started") or now_iso())
            tx.put_solve(run.sid, doc)
            tx.event(run.sid, "solve.started", {"solve": run.solve_id})

    def _run_of(self, task_id: str) -> _Run | None:
        sid, solve_id, _ = task_id.rsplit(":", 2)
        return self._runs.get((sid, int(solve_id)))

    def _on_frame(self, task_id: str, frame: int, params: dict, stats: dict) -> None:
        from ..solve.jobs import KEY_REPORT

        if KEY_REPORT in stats:
            self._on_key_report(task_id, stats[KEY_REPORT])
            return
        stats = dict(stats)
        solved_at = stats.pop("_solved_at", None)
        with self._lock:
            run = self._run_of(task_id)
            if run is None or run.deleted:
                return
            basis = run.bases.get(task_id, "")
            if frame in run.emitted:  # a retried segment solving again what its dead worker had sent: said already
                return
            with self.store.transaction() as tx:
                doc = tx.get_solve(run.sid, run.solve_id)
                if doc is None:
                    return
                if frame not in run.counted:
                    run.counted.add(frame)
                    doc["solved"] = min(doc["total"], int(doc["solved"]) + 1)
                    tx.put_solve(run.sid, doc)
                tx.put_frame(run.sid, frame, params, stats, run.solve_id, basis)
                tx.event(run.sid, "frame", {"solve": run.solve_id, "frame": frame, "params": params, "stats": stats,
                                            "solved": doc["solved"], "total": doc["total"]},
                         time=iso_of(solved_at) if isinstance(solved_at, float) else None)
            run.emitted[frame] = dict(params)

    def _on_key_report(self, task_id: str, report: dict) -> None:
        """A worker's key checks (and refined camera): kept with the solve, streamed once as a `keys` event."""
        with self._lock:
            run = self._run_of(task_id)
            if run is None or run.deleted:
                return
            with self.store.transaction() as tx:
                doc = tx.get_solve(run.sid, run.solve_id)
                if doc is None or doc.get("key_check") is not None:
                    return  # every worker reports the same: the first one counts
                doc["key_check"] = {"keys": report.get("keys") or {}, "camera": report.get("camera"),
                                    "view_cameras": report.get("view_cameras") or {}}
                tx.put_solve(run.sid, doc)
                tx.event(run.sid, "keys", {"solve": run.solve_id, "keys": report.get("keys") or {},
                                           "refined_camera": report.get("camera") is not None,
                                           "warnings": list(report.get("warnings") or [])})
            for w in report.get("warnings") or []:
                log.warning("session %s: %s", run.sid, w)

    def _on_done(self, task_id: str, error: str | None) -> None:
        with self._lock:
            run = self._run_of(task_id)
            if run is None:
                return
            if task_id in run.in_flight:
                run.in_flight.discard(task_id)
                self._in_flight -= 1
            if self._retry(run, task_id, error):
                self._pump()
                return
            if error is not None and error != CANCELLED and run.error is None:
                run.error = error
                self._stop(run)
            if not run.pending and not run.in_flight:
                if run in self._queue:
                    self._queue.remove(run)
                self._finish(run)
            self._pump()

    def _retry(self, run: _Run, task_id: str, error: str | None) -> bool:
        """Queue a segment again when its worker died (not when it failed or was stopped): the frames it had
        committed go as `known`, so it goes on from there and no frame is lost or streamed twice."""
        task = run.tasks.get(task_id)
        if (error is None or not error.startswith(WORKER_DIED) or task is None or run.cancel or run.deleted
                or run.error is not None or run.retries.get(task_id, 0) >= MAX_RETRIES):
            return False
        run.retries[task_id] = run.retries.get(task_id, 0) + 1
        seg_frames = {int(f) for f in task.segment["frames"]}
        known = {**task.known, **{str(f): p for f, p in run.emitted.items() if f in seg_frames}}
        again = SegmentTask(task.id, task.spec, task.segment, task.keys, known, task.preview_dir, task.frames)
        run.tasks[task_id] = again
        run.pending.appendleft(again)
        if run not in self._queue:
            self._queue.appendleft(run)
        log.warning("solve %s of %s: %s; segment %s sent again (%d of %d), from %d solved frame(s)", run.solve_id,
                    run.sid, error, task.segment.get("index"), run.retries[task_id], MAX_RETRIES, len(known))
        return True

    def _stop(self, run: _Run) -> None:
        run.pending.clear()
        for tid in list(run.in_flight):
            self.backend.cancel(tid)

    def _finish(self, run: _Run) -> None:
        self._runs.pop((run.sid, run.solve_id), None)
        if run.deleted:
            # its workers have stopped: remove whatever they wrote after the DELETE (a last preview)
            if self.store.session_row(run.sid) is None:
                self.sessions.delete_files(run.sid)
            return
        state = "failed" if run.error else ("cancelled" if run.cancel else "done")
        with self.store.transaction() as tx:
            doc = tx.get_solve(run.sid, run.solve_id)
            if doc is None:
                return
            doc.update(state=state, finished=now_iso(), error=run.error)
            tx.put_solve(run.sid, doc)
            tx.event(run.sid, "solve.finished", {"solve": run.solve_id, "state": state, "error": run.error,
                                                 "solved": doc["solved"]})

    # ---- control --------------------------------------------------------------------------------------
    def cancel(self, sid: str, solve_id: int) -> dict[str, Any]:
        """Cancel a queued or running solve (frames solved so far stay); a finished one is returned as is."""
        with self._lock:
            doc = self.store.solve(sid, solve_id)
            if doc is None:
                raise ApiError(404, f"no solve {solve_id} in this session")
            run = self._runs.get((sid, solve_id))
            if run is not None:
                run.cancel = True
                self._stop(run)
                if not run.in_flight:
                    if run in self._queue:
                        self._queue.remove(run)
                    self._finish(run)
            elif doc["state"] == "interrupted":
                with self.store.transaction() as tx:
                    doc.update(state="cancelled", finished=now_iso())
                    tx.put_solve(sid, doc)
                    tx.event(sid, "solve.finished", {"solve": solve_id, "state": "cancelled", "error": None,
                                                     "solved": doc["solved"]})
            self._pump()
        return public_solve(self.store.solve(sid, solve_id) or doc)

    def forget_session(self, sid: str) -> None:
        """Stop a deleted session's solve without writing anything more for it."""
        with self._lock:
            for key, run in list(self._runs.items()):
                if key[0] == sid:
                    run.deleted = True
                    run.cancel = True
                    self._stop(run)
                    if run in self._queue:
                        self._queue.remove(run)
                    if not run.in_flight:
                        self._runs.pop(key, None)
            self._pump()

    def active(self, sid: str) -> bool:
        """Whether the session has a solve queued or running."""
        return any(s["state"] in ("queued", "running") for s in self.store.solves(sid)[:3])

    def recover(self, resume: bool = True) -> int:
        """At startup: solves left running become interrupted (event), then all of them are queued again."""
        count = 0
        for sid, doc in self.store.active_solves():
            with self.store.transaction() as tx:
                if doc["state"] == "running":
                    doc["state"] = "interrupted"
                    tx.put_solve(sid, doc)
                    tx.event(sid, "solve.interrupted", {"solve": doc["id"]})
            if resume:
                self.resume(sid, doc["id"])
                count += 1
        return count

    def resume(self, sid: str, solve_id: int) -> None:
        """Queue an interrupted (or queued) solve again from its stored plan."""
        with self._lock:
            doc = self.store.solve(sid, solve_id)
            if doc is None or (sid, solve_id) in self._runs:
                return
            with self.store.transaction() as tx:
                run = self._prepare(tx, sid, doc, fresh=False)
            self._enqueue(run)
            self._pump()

    def close(self) -> None:
        """Stop taking tasks (the backend is closed by its owner)."""
        with self._lock:
            self._closed = True

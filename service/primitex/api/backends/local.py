"""The embedded backend: a pool of worker processes ('spawn'), each with its own SegmentWorker and GL context.

The server process never creates GL. A dispatcher hands one task at a time to an idle worker through that
worker's queue; workers send every solved frame back at once (not at the segment's end) through a shared
result queue, which a reader thread turns into callbacks. Cancel sets the worker's flag, polled between
frames. Workers die with the server (PR_SET_PDEATHSIG, and a parent check while idle); a worker that dies
fails its task and is replaced.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import queue
import threading
import time
import traceback
from collections import deque
from dataclasses import dataclass, field
from typing import Any

from ...egl_device import egl_device_env
from ...processes import die_with_parent
from .base import CANCELLED, WORKER_DIED, OnDone, OnFrame, SegmentTask

log = logging.getLogger("primitex.api.backends.local")


def nvidia_gpus() -> int:
    """How many NVIDIA GPUs the driver lists (0 without the driver)."""
    gpus = "/proc/driver/nvidia/gpus"
    return len(os.listdir(gpus)) if os.path.isdir(gpus) else 0


def default_workers() -> int:
    """One worker per NVIDIA GPU; on llvmpipe one per two CPU cores (at least one)."""
    return nvidia_gpus() or max(1, (os.cpu_count() or 2) // 2)


def _worker_main(wid: int, tasks: Any, results: Any, cancel: Any, parent: int, env: dict[str, str]) -> None:
    """A worker process: solve the tasks it is sent, one at a time, until told to stop or the parent dies."""
    die_with_parent()
    os.environ.update(env)
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    from ...solve.jobs import SegmentWorker
    from ...solve.segments import SegmentCancelled
    from .task import run_segment_task

    worker = SegmentWorker()
    results.put(("ready", wid))

    def orphaned() -> bool:
        return os.getppid() != parent

    while True:
        try:
            msg = tasks.get(timeout=1.0)
        except queue.Empty:
            if orphaned():
                return
            continue
        if msg is None:
            break
        cancel.clear()
        task = SegmentTask.from_dict(msg)

        def on_frame(frame: int, params: dict, stats: dict, _tid: str = task.id) -> None:
            results.put(("frame", _tid, int(frame), params, {**stats, "_solved_at": time.time()}))

        def stop() -> bool:
            return cancel.is_set() or orphaned()

        try:
            run_segment_task(worker, task, on_frame, stop)
            err = None
        except SegmentCancelled:
            err = CANCELLED
        except Exception as exc:  # noqa: BLE001 - reported to the server as the task's error
            err = f"{type(exc).__name__}: {exc}" if not isinstance(exc, ValueError) else str(exc)
            if os.environ.get("PRIMITEX_DEBUG"):
                traceback.print_exc()
        results.put(("done", task.id, err))
    worker.close()


@dataclass
class _Worker:
    wid: int
    proc: Any
    tasks: Any
    cancel: Any
    ready: bool = False
    task: str | None = None


@dataclass
class _Job:
    task: SegmentTask
    on_frame: OnFrame
    on_done: OnDone
    cancelled: bool = False
    started: float = field(default_factory=time.monotonic)


class LocalBackend:
    """N worker processes on this machine, fed one segment task at a time."""

    name = "local"

    def __init__(self, workers: int | None = None, gpu_devices: list[int] | None = None, **_: Any) -> None:
        self.n = int(workers or default_workers())
        self._ctx = mp.get_context("spawn")
        self._results = self._ctx.Queue()
        self._lock = threading.RLock()
        self._pending: deque[_Job] = deque()
        self._jobs: dict[str, _Job] = {}
        self._workers: list[_Worker] = []
        self._closed = False
        self._gpu_devices = gpu_devices
        for wid in range(self.n):
            self._workers.append(self._spawn(wid))
        self._reader = threading.Thread(target=self._read_loop, name="primitex-local-results", daemon=True)
        self._reader.start()

    @property
    def capacity(self) -> int:
        """How many tasks run at once."""
        return self.n

    def _spawn(self, wid: int) -> _Worker:
        env = {}
        if self._gpu_devices is not None and wid < len(self._gpu_devices):
            env.update(egl_device_env(self._gpu_devices[wid]))
        tasks = self._ctx.Queue()
        cancel = self._ctx.Event()
        proc = self._ctx.Process(target=_worker_main, args=(wid, tasks, self._results, cancel, os.getpid(), env),
                                 name=f"primitex-worker-{wid}", daemon=True)
        proc.start()
        return _Worker(wid, proc, tasks, cancel)

    # ---- Backend --------------------------------------------------------------------------------------
    def submit(self, task: SegmentTask, on_frame: OnFrame, on_done: OnDone) -> None:
        """Queue a task; it starts when a worker is free."""
        with self._lock:
            if self._closed:
                raise RuntimeError("the local backend is closed")
            job = _Job(task, on_frame, on_done)
            self._jobs[task.id] = job
            self._pending.append(job)
            self._dispatch()

    def cancel(self, task_id: str) -> None:
        """Drop a waiting task, or flag its worker to stop before the next frame."""
        done_now = None
        with self._lock:
            job = self._jobs.get(task_id)
            if job is None:
                return
            job.cancelled = True
            if job in self._pending:
                self._pending.remove(job)
                self._jobs.pop(task_id, None)
                done_now = job
            else:
                for w in self._workers:
                    if w.task == task_id:
                        w.cancel.set()
        if done_now is not None:
            done_now.on_done(task_id, CANCELLED)

    def close(self) -> None:
        """Stop every worker (running tasks are abandoned)."""
        with self._lock:
            self._closed = True
            workers = list(self._workers)
            self._pending.clear()
        for w in workers:
            w.cancel.set()
            try:
                w.tasks.put(None)
            except (OSError, ValueError):
                pass
        deadline = time.monotonic() + 5.0
        for w in workers:
            w.proc.join(max(0.1, deadline - time.monotonic()))
            if w.proc.is_alive():
                w.proc.kill()
                w.proc.join(2.0)

    def busy(self) -> int:
        """Tasks running or waiting."""
        with self._lock:
            return len(self._jobs)

    # ---- internals ------------------------------------------------------------------------------------
    def _dispatch(self) -> None:
        with self._lock:
            for w in self._workers:
                if not self._pending:
                    return
                if w.task is None and w.proc.is_alive():
                    job = self._pending.popleft()
                    w.task = job.task.id
                    job.started = time.monotonic()
                    w.tasks.put(job.task.to_dict())

    def _finish(self, task_id: str, err: str | None) -> None:
        with self._lock:
            job = self._jobs.pop(task_id, None)
            for w in self._workers:
                if w.task == task_id:
                    w.task = None
            self._dispatch()
        if job is not None:
            if job.cancelled and err is None:
                err = CANCELLED
            try:
                job.on_done(task_id, err)
            except Exception:  # noqa: BLE001 - a callback's failure must not stop the reader
                log.exception("on_done of %s failed", task_id)

    def _check_workers(self) -> None:
        dead: list[tuple[str, int]] = []
        with self._lock:
            if self._closed:
                return
            for i, w in enumerate(self._workers):
                if not w.proc.is_alive():
                    log.warning("worker %d exited (code %s); starting a new one", w.wid, w.proc.exitcode)
                    if w.task is not None:
                        dead.append((w.task, w.proc.exitcode))
                    self._workers[i] = self._spawn(w.wid)
        if dead:
            self._drain()  # the frames it sent before it died are committed before its task is given up
        for task_id, code in dead:
            self._finish(task_id, f"{WORKER_DIED} (exit code {code})")
        with self._lock:
            self._dispatch()

    def _read_loop(self) -> None:
        last_check = time.monotonic()
        while True:
            with self._lock:
                if self._closed:
                    return
            try:
                msg = self._results.get(timeout=0.5)
            except queue.Empty:
                msg = None
            except (OSError, EOFError, ValueError):
                return
            if msg is not None:
                self._handle(msg)
            if time.monotonic() - last_check > 1.0:
                last_check = time.monotonic()
                self._check_workers()

    def _drain(self) -> None:
        """Handle every message already in the result queue (a dead worker's last frames come before its end)."""
        while True:
            try:
                msg = self._results.get(timeout=0.05)
            except queue.Empty:
                return
            except (OSError, EOFError, ValueError):
                return
            self._handle(msg)

    def _handle(self, msg: tuple) -> None:
        kind = msg[0]
        if kind == "frame":
            _, task_id, frame, params, stats = msg
            with self._lock:
                job = self._jobs.get(task_id)
            if job is not None:
                try:
                    job.on_frame(task_id, frame, params, stats)
                except Exception:  # noqa: BLE001
                    log.exception("on_frame of %s failed", task_id)
        elif kind == "done":
            self._finish(msg[1], msg[2])
        elif kind == "ready":
            with self._lock:
                for w in self._workers:
                    if w.wid == msg[1]:
                        w.ready = True

"""Segments on a Ray cluster: one actor per GPU (or a CPU share), each with a warm SegmentWorker.

Each actor owns one GL thread that runs every segment it is given (the process's EGL context and the warm rig
stay on that thread) and streams solved frames back through a Ray generator method, one object per frame, as
they are solved. On the driver, one dispatcher thread per actor takes tasks from a shared queue, reads the
stream and calls `on_frame` / `on_done` exactly as the local pool does.

Failures: actors are created with `max_restarts` (Ray restarts a dead actor process) and `max_task_retries=0`
(Ray never replays a segment on its own). When an actor dies mid-segment, the segment goes back to the front
of the queue with the frames already delivered added to its `known` frames, so the next attempt goes on after
them, and frames delivered once are never delivered again. An actor that cannot be restarted is replaced.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import os
import queue
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import ray
from ray.exceptions import ActorUnavailableError, GetTimeoutError, RayActorError

from ...egl_device import egl_device_env, egl_device_setting
from ...processes import BACKWARD_PROCESS_ENV as BACKWARD_ENV
from .base import CANCELLED, OnDone, OnFrame, SegmentTask
from .task import run_segment_task

log = logging.getLogger("primitex.api.backends.ray")

EGL_MAP_ENV = "PRIMITEX_EGL_DEVICE_FOR_GPU"  # "3,2,1,0": the EGL device of GPU id 0, 1, ... (overrides the lookup)
EGL_CUDA_DEVICE_NV = 0x323A
PING_TIMEOUT_S = 120.0  # an actor (re)starting: process, imports, EGL
Item = tuple[Any, ...]  # ("frame", frame, params, stats) | ("done",) | ("cancelled",) | ("error", message)


def _egl_cuda_ordinals() -> list[int | None]:
    """For each EGL device (eglQueryDevicesEXT order), its CUDA ordinal in this process, None when it has none."""
    name = ctypes.util.find_library("EGL")
    if name is None:
        return []
    try:
        egl = ctypes.CDLL(name)
        egl.eglGetProcAddress.restype = ctypes.c_void_p
        egl.eglGetProcAddress.argtypes = [ctypes.c_char_p]
        q_devices = egl.eglGetProcAddress(b"eglQueryDevicesEXT")
        q_attrib = egl.eglGetProcAddress(b"eglQueryDeviceAttribEXT")
        if not q_devices or not q_attrib:
            return []
        query_devices = ctypes.CFUNCTYPE(ctypes.c_uint, ctypes.c_int, ctypes.POINTER(ctypes.c_void_p),
                                         ctypes.POINTER(ctypes.c_int))(q_devices)
        query_attrib = ctypes.CFUNCTYPE(ctypes.c_uint, ctypes.c_void_p, ctypes.c_int,
                                        ctypes.POINTER(ctypes.c_ssize_t))(q_attrib)
        devices = (ctypes.c_void_p * 32)()
        count = ctypes.c_int(0)
        if not query_devices(32, devices, ctypes.byref(count)):
            return []
        out: list[int | None] = []
        for i in range(count.value):
            value = ctypes.c_ssize_t(-1)
            ok = query_attrib(devices[i], EGL_CUDA_DEVICE_NV, ctypes.byref(value))
            out.append(int(value.value) if ok and value.value >= 0 else None)
        return out
    except (OSError, AttributeError, ValueError):
        return []


def egl_device_for_gpu(gpu_id: int) -> int:
    """The EGL device index of the GPU Ray gave this process (`gpu_id`, as the node numbers its GPUs).

    `PRIMITEX_EGL_DEVICE_FOR_GPU` (a comma list indexed by GPU id) wins. Otherwise the EGL devices' CUDA
    ordinals decide: Ray sets CUDA_VISIBLE_DEVICES to the actor's GPU, so when exactly one EGL device has one,
    that is the GPU; when several have one (the driver numbers them all), the one numbered `gpu_id`. Failing
    both, `gpu_id` itself (NVIDIA's devices come first in EGL's list, in the driver's order).
    """
    raw = os.environ.get(EGL_MAP_ENV, "").strip()
    if raw:
        table = [int(x) for x in raw.split(",") if x.strip()]
        if 0 <= gpu_id < len(table):
            return table[gpu_id]
        raise ValueError(f"{EGL_MAP_ENV}={raw!r} names no EGL device for GPU {gpu_id}")
    ordinals = _egl_cuda_ordinals()
    with_cuda = [i for i, o in enumerate(ordinals) if o is not None]
    if len(with_cuda) == 1:
        return with_cuda[0]
    if gpu_id in ordinals:
        return ordinals.index(gpu_id)
    return gpu_id


def _one_line(exc: BaseException) -> str:
    """An exception as one line: its message, or its type when it has none."""
    text = " ".join(str(exc).split())
    return text or type(exc).__name__


class SegmentActor:
    """A Ray actor holding one SegmentWorker on one GL thread; segments stream back frame by frame."""

    def __init__(self) -> None:
        self.gpu_ids = [str(g) for g in ray.get_gpu_ids()]
        if self.gpu_ids:  # before anything starts GL: the EGL device of this actor's GPU
            os.environ.update(egl_device_env(egl_device_for_gpu(int(self.gpu_ids[0]))))
        self._calls: queue.Queue[Callable[[], None] | None] = queue.Queue()
        self._stop: set[str] = set()
        self._lock = threading.Lock()
        self._worker: Any = None
        self._renderer: str | None = None
        self._gl_ready = threading.Event()
        self._thread = threading.Thread(target=self._gl_loop, name="primitex-gl", daemon=True)
        self._thread.start()

    def _gl_loop(self) -> None:
        from ...gl.context import get_context, renderer_name
        from ...solve.jobs import SegmentWorker

        try:  # the GL context starts with the actor, on this thread, and stays warm
            self._renderer = renderer_name(get_context())
        except Exception as exc:  # noqa: BLE001 - reported by info(); every segment then fails with the reason
            self._renderer = f"no GL: {_one_line(exc)}"
        self._worker = SegmentWorker()
        self._gl_ready.set()
        while True:
            call = self._calls.get()
            if call is None:
                break
            call()
        self._worker.close()

    @ray.method(concurrency_group="control")
    def info(self) -> dict[str, Any]:
        """Process id, node, GPU ids, the EGL device chosen and the GL renderer."""
        self._gl_ready.wait(PING_TIMEOUT_S)
        return {"pid": os.getpid(), "node": ray.util.get_node_ip_address(), "gpu_ids": self.gpu_ids,
                "egl_device": egl_device_setting() or None, "renderer": self._renderer}

    @ray.method(concurrency_group="control")
    def ping(self) -> int:
        """The actor's process id, once its GL context is up (answers while a segment solves)."""
        self._gl_ready.wait(PING_TIMEOUT_S)
        return os.getpid()

    @ray.method(concurrency_group="control")
    def cancel(self, task_id: str) -> None:
        """Ask the segment `task_id` (running or about to run here) to stop before its next frame."""
        with self._lock:
            self._stop.add(task_id)

    def solve(self, task: dict[str, Any]) -> Iterator[Item]:
        """Solve one SegmentTask (as a dict), yielding each frame as it is final, then one closing item."""
        t = SegmentTask.from_dict(task)
        out: queue.Queue[Item] = queue.Queue()

        def should_stop() -> bool:
            with self._lock:
                return t.id in self._stop

        def job() -> None:
            from ...solve.segments import SegmentCancelled

            def on_frame(frame: int, params: dict, stats: dict) -> None:
                out.put(("frame", int(frame), params, {**stats, "_solved_at": time.time()}))  # as local.py

            try:
                run_segment_task(self._worker, t, on_frame, should_stop)
                out.put(("done",))
            except SegmentCancelled:
                out.put(("cancelled",))
            except Exception as exc:  # noqa: BLE001 - reported to the driver as the task's error (as local.py)
                log.exception("segment task %s failed", t.id)
                out.put(("error", str(exc) if isinstance(exc, ValueError) else f"{type(exc).__name__}: {exc}"))
            finally:
                with self._lock:
                    self._stop.discard(t.id)

        self._calls.put(job)
        finished = False
        try:
            while True:
                item = out.get()
                finished = item[0] != "frame"
                yield item
                if finished:
                    return
        finally:
            if not finished:  # the caller went away: stop the solve at its next frame
                self.cancel(t.id)


# info, ping and cancel run in the "control" group, so they answer while a segment solves (the default group
# runs one call at a time: the segment).
RemoteSegmentActor = ray.remote(max_restarts=3, max_task_retries=0, concurrency_groups={"control": 1})(SegmentActor)


@dataclass
class _Job:
    task: SegmentTask
    on_frame: OnFrame
    on_done: OnDone
    delivered: dict[int, dict[str, float]] = field(default_factory=dict)
    failures: int = 0
    cancelled: bool = False
    running_on: Any = None  # the actor handle while it runs


@dataclass
class _Slot:
    index: int
    actor: Any
    thread: threading.Thread | None = None


# A Ray instance this process starts on its own machine stays on the loopback interface: Ray otherwise
# picks the machine's outward IP for its node address, and reports usage statistics to the internet.
LOCAL_RAY_ENV = {"RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0", "RAY_USAGE_STATS_ENABLED": "0"}


def init_local_ray(**kwargs: Any) -> None:
    """ray.init for a single-machine instance bound to 127.0.0.1 (no outside address, no usage reports)."""
    os.environ.update(LOCAL_RAY_ENV)  # inherited by the raylet, GCS and workers Ray spawns
    ray.init(_node_ip_address="127.0.0.1", **kwargs)


class RayBackend:
    """Runs segment tasks on `workers` Ray actors, streaming frames back; the local pool's drop-in on a cluster."""

    name = "ray"

    def __init__(self, workers: int | None = None, address: str | None = None, num_gpus_per_actor: float | None = None,
                 num_cpus_per_actor: float | None = None, max_restarts: int = 3, max_retries: int = 3,
                 ray_init: dict[str, Any] | None = None, **opts: Any) -> None:
        for name in opts:  # the local pool's options (gpu_devices): on Ray, each actor's GPU is Ray's choice
            log.warning("the ray backend ignores the option %s", name)
        self._owns_ray = False
        if not ray.is_initialized():
            kwargs: dict[str, Any] = {"include_dashboard": False, "ignore_reinit_error": True}
            kwargs.update(ray_init or {})
            if address:
                ray.init(address=address, **kwargs)
            else:
                init_local_ray(**kwargs)
            self._owns_ray = True
        elif address:
            log.info("ray is already initialised in this process; --ray-address %s is not used", address)
        resources = ray.cluster_resources()
        cluster_gpus = float(resources.get("GPU", 0.0))
        if num_gpus_per_actor is None:
            num_gpus_per_actor = 1.0 if cluster_gpus >= 1 else 0.0
        if num_cpus_per_actor is None:
            num_cpus_per_actor = 1.0
        if not workers or workers <= 0:  # as many as the cluster has room for: one per GPU, or per CPU share
            if num_gpus_per_actor > 0:
                workers = int(cluster_gpus // num_gpus_per_actor)
            else:
                workers = int(float(resources.get("CPU", 1.0)) // max(num_cpus_per_actor, 1e-6))
            workers = max(1, workers)
        self.workers = workers
        self.num_gpus_per_actor = float(num_gpus_per_actor)
        self.num_cpus_per_actor = float(num_cpus_per_actor)
        self.max_restarts = max_restarts
        self.max_retries = max_retries
        self._cond = threading.Condition()
        self._queue: deque[_Job] = deque()
        self._jobs: dict[str, _Job] = {}
        self._closing = False
        self.retries = 0  # segments sent again after their actor died
        self._slots = [_Slot(i, self._new_actor()) for i in range(workers)]
        for slot in self._slots:
            slot.thread = threading.Thread(target=self._dispatch, args=(slot,), name=f"primitex-ray-{slot.index}",
                                           daemon=True)
            slot.thread.start()

    # public interface (base.Backend)

    def submit(self, task: SegmentTask, on_frame: OnFrame, on_done: OnDone) -> None:
        """Queue `task`; frames and the end come back through the callbacks, from a dispatcher thread."""
        with self._cond:
            if self._closing:
                raise RuntimeError("the ray backend is closed")
            if task.id in self._jobs:  # as the local pool: the newer one is the one cancel() and callbacks know
                log.warning("task %s submitted again while the earlier one has not ended", task.id)
            job = _Job(task, on_frame, on_done)
            self._jobs[task.id] = job
            self._queue.append(job)
            self._cond.notify()

    def cancel(self, task_id: str) -> None:
        """Drop `task_id` from the queue or stop it before its next frame; its on_done gets "cancelled"."""
        with self._cond:
            job = self._jobs.get(task_id)
            if job is None or job.cancelled:
                return
            job.cancelled = True
            queued = job in self._queue
            if queued:
                self._queue.remove(job)
                del self._jobs[task_id]
            actor = job.running_on
        if queued:
            self._call_done(job, CANCELLED)
        elif actor is not None:
            try:
                actor.cancel.remote(task_id)
            except RayActorError:  # it died; the dispatcher sees that and ends the job as cancelled
                pass

    def close(self) -> None:
        """Stop the dispatchers and the actors (running tasks are abandoned); shut Ray down if we started it."""
        with self._cond:
            if self._closing:
                return
            self._closing = True
            self._queue.clear()
            self._cond.notify_all()
        for slot in self._slots:
            try:
                ray.kill(slot.actor, no_restart=True)
            except Exception:  # noqa: BLE001 - already gone
                pass
        for slot in self._slots:
            if slot.thread is not None:
                slot.thread.join(timeout=10)
        if self._owns_ray:
            ray.shutdown()

    @property
    def capacity(self) -> int:
        """How many tasks run at once (one per actor)."""
        return self.workers

    def busy(self) -> int:
        """Tasks running or waiting."""
        with self._cond:
            return len(self._jobs)

    # introspection (tests, benchmarks, /health)

    def actors(self) -> list[Any]:
        """The actor handles, one per worker."""
        return [s.actor for s in self._slots]

    def actor_of(self, task_id: str) -> Any:
        """The actor running `task_id` now, or None."""
        with self._cond:
            job = self._jobs.get(task_id)
            return None if job is None else job.running_on

    def info(self) -> list[dict[str, Any]]:
        """Each actor's pid, node, GPU ids, EGL device and GL renderer."""
        return ray.get([s.actor.info.remote() for s in self._slots], timeout=PING_TIMEOUT_S)

    # internals

    def _new_actor(self) -> Any:
        opts: dict[str, Any] = {"num_cpus": self.num_cpus_per_actor, "num_gpus": self.num_gpus_per_actor,
                                "max_restarts": self.max_restarts, "max_task_retries": 0}
        if self.num_gpus_per_actor == 0:
            opts["scheduling_strategy"] = "SPREAD"  # CPU actors: one node's cores each, where there are nodes
        if self.num_cpus_per_actor < 2 and os.environ.get(BACKWARD_ENV) is None:
            # an actor holds one core: it solves a segment's backward run itself, not in a second process
            opts["runtime_env"] = {"env_vars": {BACKWARD_ENV: "0"}}
        return RemoteSegmentActor.options(**opts).remote()

    def _next_job(self) -> _Job | None:
        with self._cond:
            while not self._queue and not self._closing:
                self._cond.wait()
            if self._closing:
                return None
            return self._queue.popleft()

    def _wait_ready(self, slot: _Slot) -> bool:
        """Block until the slot's actor answers (it may wait for room on the cluster); False when closing."""
        ref = slot.actor.ping.remote()
        while not self._closing:
            try:
                ray.get(ref, timeout=5.0)
                return True
            except GetTimeoutError:
                continue  # not placed yet: the cluster has no room for it (yet)
            except RayActorError:
                self._recover(slot)
                ref = slot.actor.ping.remote()
        return False

    def _dispatch(self, slot: _Slot) -> None:
        if not self._wait_ready(slot):  # an actor that never starts takes no task
            return
        while True:
            job = self._next_job()
            if job is None:
                return
            try:
                self._run(slot, job)
            except Exception as exc:  # noqa: BLE001 - a dispatcher never dies with a job unanswered
                log.exception("ray dispatcher %d", slot.index)
                self._finish(job, f"ray backend: {_one_line(exc)}")

    def _run(self, slot: _Slot, job: _Job) -> None:
        task = job.task
        with self._cond:
            if job.cancelled:
                if self._jobs.get(task.id) is job:
                    del self._jobs[task.id]
                cancelled = True
            else:
                job.running_on = slot.actor
                cancelled = False
        if cancelled:
            self._call_done(job, CANCELLED)
            return
        payload = task.to_dict()
        payload["known"] = {**task.known, **{str(f): p for f, p in job.delivered.items()}}
        try:
            for ref in slot.actor.solve.remote(payload):
                item = ray.get(ref)
                if item[0] == "frame":
                    _, frame, params, stats = item
                    if frame in job.delivered:  # a between-keys segment solved again after a failure
                        continue
                    job.delivered[frame] = params
                    self._call_frame(job, frame, params, stats)
                    continue
                self._finish(job, None if item[0] == "done" else CANCELLED if item[0] == "cancelled" else item[1])
                return
            self._finish(job, "ray backend: the segment's stream ended without a result")
        except RayActorError as exc:
            if self._closing:
                return
            job.failures += 1
            with self._cond:
                job.running_on = None
            log.warning("actor %d died during task %s (failure %d): %s", slot.index, task.id, job.failures,
                        _one_line(exc))
            if job.cancelled:
                self._finish(job, CANCELLED)
            elif job.failures > self.max_retries:
                self._finish(job, f"segment {task.segment.get('index')}: its worker died {job.failures} times "
                                  f"({_one_line(exc)})")
            else:
                with self._cond:
                    self.retries += 1
                    self._queue.appendleft(job)  # the next free actor goes on after the delivered frames
                    self._cond.notify()
            self._recover(slot)

    def _recover(self, slot: _Slot) -> None:
        """Wait for the slot's actor to come back (Ray restarts it); replace it when it cannot be restarted."""
        deadline = time.monotonic() + PING_TIMEOUT_S
        while not self._closing and time.monotonic() < deadline:
            try:
                ray.get(slot.actor.ping.remote(), timeout=max(1.0, deadline - time.monotonic()))
                return
            except GetTimeoutError:
                break
            except ActorUnavailableError:
                time.sleep(0.2)  # being restarted
            except RayActorError:
                break
        if self._closing:
            return
        log.warning("actor %d could not be restarted; starting a new one", slot.index)
        try:
            ray.kill(slot.actor, no_restart=True)
        except Exception:  # noqa: BLE001 - already gone
            pass
        slot.actor = self._new_actor()

    def _finish(self, job: _Job, error: str | None) -> None:
        if job.cancelled and error is None:
            error = CANCELLED
        with self._cond:
            job.running_on = None
            if self._jobs.get(job.task.id) is job:
                del self._jobs[job.task.id]
        self._call_done(job, error)

    def _call_frame(self, job: _Job, frame: int, params: dict, stats: dict) -> None:
        try:
            job.on_frame(job.task.id, frame, params, stats)
        except Exception:  # noqa: BLE001 - a callback's failure is the caller's, not the segment's
            log.exception("on_frame of task %s", job.task.id)

    def _call_done(self, job: _Job, error: str | None) -> None:
        try:
            job.on_done(job.task.id, error)
        except Exception:  # noqa: BLE001
            log.exception("on_done of task %s", job.task.id)

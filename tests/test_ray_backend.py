"""The Ray backend on a local CPU-only Ray cluster started here: 2 actors, same frames as in-process, retries."""

from __future__ import annotations

import os
import threading

import numpy as np
import pytest

os.environ.update({"RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0", "RAY_USAGE_STATS_ENABLED": "0"})  # loopback only
ray = pytest.importorskip("ray", reason="ray is not installed: pip install -e '.[ray]' (or '.[test]')")

from primitex.api.backends.base import CANCELLED, SegmentTask  # noqa: E402
from primitex.solve.jobs import KEY_REPORT, SegmentWorker, ShotSpec  # noqa: E402
from primitex.solve.segments import split_shot  # noqa: E402

SETTINGS = (("levels", (64, 128)), ("max_nfev", 6), ("max_texels", 8000))
TIMEOUT_S = 150
# Same result: equal up to float32 reduction order in the GL solver (about 1e-6 here), far below its accuracy
# (about 1e-2); a resumed segment differs by 1e-3 and more, so this still tells which frames were resumed.
ATOL = 1e-4


@pytest.fixture(scope="module")
def shot(tmp_path_factory, gl_ctx):
    from primitex.synth.shot import make_shot

    return make_shot(tmp_path_factory.mktemp("ray"), n_frames=7, resolution=(320, 180), albedo_size=256,
                     noise_sigma=0.005, light_drift=0.1, seed=3)


@pytest.fixture(scope="module")
def spec(shot) -> ShotSpec:
    return ShotSpec(str(shot.rig_path), str(shot.camera_true_path), shot.plate_pattern, tuple(shot.frames),
                    settings=SETTINGS)


def key_params(shot, frame: int) -> dict[str, float]:
    return dict(zip(shot.rig.param_names, map(float, shot.truth[frame]), strict=True))


def tasks_for(shot, spec: ShotSpec, key_frames: list[int], tag: str) -> list[SegmentTask]:
    keys = {k: key_params(shot, k) for k in key_frames}
    return [SegmentTask(f"{tag}:{s.index}", spec.to_dict(), s.to_dict(), {str(k): keys[k] for k in s.keys}, {})
            for s in split_shot(shot.frames, key_frames)]


@pytest.fixture(scope="module")
def reference(shot, spec):
    """Every segment of the two-key shot solved in this process by a plain SegmentWorker."""
    kf = [shot.frames[1], shot.frames[4]]
    worker = SegmentWorker()
    out: dict[int, dict[str, float]] = {}
    for t in tasks_for(shot, spec, kf, "ref"):
        out.update({f: p for f, (p, _) in worker.solve(t.spec, t.segment, t.keys).items()})
    worker.close()
    return kf, out


@pytest.fixture(scope="module")
def cluster():
    """A local Ray instance with 2 CPUs (no GPU, no dashboard), shut down after the module."""
    from primitex.api.backends.ray import init_local_ray

    init_local_ray(num_cpus=2, num_gpus=0, include_dashboard=False, object_store_memory=200 * 2**20,
                   log_to_driver=False, configure_logging=False)
    yield
    ray.shutdown()


@pytest.fixture(scope="module")
def backend(cluster):
    from primitex.api.backends import make_backend

    b = make_backend("ray", 2)
    yield b
    b.close()


class Collector:
    """on_frame/on_done callbacks recording every frame delivered, each task's key reports (the key check a
    worker sends over the frame channel, marked KEY_REPORT, before its frames) and each task's end."""

    def __init__(self, hook=None) -> None:
        self.frames: dict[str, list[tuple[int, dict]]] = {}
        self.key_reports: dict[str, list[dict]] = {}
        self.done: dict[str, str | None] = {}
        self.hook = hook
        self._cv = threading.Condition()

    def on_frame(self, task_id: str, frame: int, params: dict, stats: dict) -> None:
        with self._cv:
            if KEY_REPORT in stats:
                assert task_id not in self.frames, "a key report after the task's frames"
                self.key_reports.setdefault(task_id, []).append(stats[KEY_REPORT])
                return
            self.frames.setdefault(task_id, []).append((frame, params))
            n = len(self.frames[task_id])
        if self.hook is not None:
            self.hook(task_id, frame, n)

    def on_done(self, task_id: str, error: str | None) -> None:
        with self._cv:
            self.done[task_id] = error
            self._cv.notify_all()

    def wait(self, ids: list[str]) -> None:
        with self._cv:
            assert self._cv.wait_for(lambda: all(i in self.done for i in ids), timeout=TIMEOUT_S), self.done


def assert_same(got: dict[int, dict], want: dict[int, dict], names) -> None:
    assert sorted(got) == sorted(want)
    for f in want:
        np.testing.assert_allclose([got[f][n] for n in names], [want[f][n] for n in names], atol=ATOL,
                                   err_msg=f"frame {f}")


def test_two_actors_solve_a_multi_key_shot_as_in_process(shot, spec, reference, backend):
    kf, want = reference
    assert backend.name == "ray" and backend.workers == 2 and backend.num_gpus_per_actor == 0
    info = backend.info()
    assert len({i["pid"] for i in info}) == 2 and all(i["renderer"] for i in info)
    tasks = tasks_for(shot, spec, kf, "multi")
    assert len(tasks) == 3  # before, between, after
    c = Collector()
    for t in tasks:
        backend.submit(t, c.on_frame, c.on_done)
    c.wait([t.id for t in tasks])
    assert c.done == {t.id: None for t in tasks}
    delivered = [f for fr in c.frames.values() for f, _ in fr]
    assert sorted(delivered) == sorted(set(shot.frames) - set(kf))  # every frame once
    for t in tasks:  # each task checked its keys once, before its frames
        assert [set(r["keys"]) for r in c.key_reports[t.id]] == [set(t.keys)]
    assert_same({f: p for fr in c.frames.values() for f, p in fr}, want, shot.rig.param_names)


def test_an_actor_killed_mid_segment_is_restarted_and_the_segment_goes_on(shot, spec, backend):
    (after,) = tasks_for(shot, spec, [shot.frames[1]], "kill")[1:]  # forward from the key: frames final one by one
    frames = list(after.segment["frames"])
    assert len(frames) == 5
    names = shot.rig.param_names
    worker = SegmentWorker()
    want = {f: p for f, (p, _) in worker.solve(after.spec, after.segment, after.keys).items()}
    pids: list[int] = []
    retries = backend.retries

    def kill_after_first_frame(task_id: str, frame: int, n: int) -> None:
        if n == 1:
            actor = backend.actor_of(task_id)
            pids.append(ray.get(actor.ping.remote()))
            ray.kill(actor, no_restart=False)  # Ray restarts it (max_restarts); the backend retries

    c = Collector(kill_after_first_frame)
    backend.submit(after, c.on_frame, c.on_done)
    c.wait([after.id])
    assert c.done[after.id] is None and backend.retries == retries + 1
    assert [f for f, _ in c.frames[after.id]] == frames  # in order, each once
    assert len(pids) == 1 and pids[0] not in {i["pid"] for i in backend.info()}  # restarted: a new process
    got = dict(c.frames[after.id])
    # The retry went on after the k frames delivered before the kill (k >= 1, usually 1) with them as known
    # frames: the first k are the uninterrupted solve's, the rest what an in-process solve resumed there gives
    # (a resumed run restarts the motion prediction, so those differ slightly from the uninterrupted run).
    matches = []
    for k in range(1, len(frames) + 1):
        resumed = worker.solve(after.spec, after.segment, after.keys, known={str(f): got[f] for f in frames[:k]})
        expect = {**{f: want[f] for f in frames[:k]}, **{f: p for f, (p, _) in resumed.items()}}
        if all(np.allclose([got[f][n] for n in names], [expect[f][n] for n in names], atol=ATOL) for f in frames):
            matches.append(k)
    worker.close()
    assert matches, "the frames after the kill are not those of a solve resumed after the delivered frames"


def test_cancel_stops_a_running_segment_between_frames_and_drops_a_queued_one(shot, spec, reference, backend):
    kf, _ = reference
    tasks = tasks_for(shot, spec, [shot.frames[0]], "cancel")  # one segment of 6 frames
    queued = SegmentTask("cancel:queued", tasks[0].spec, tasks[0].segment, tasks[0].keys, {})

    def cancel_on_first(task_id: str, frame: int, n: int) -> None:
        if n == 1:
            backend.cancel(task_id)

    c = Collector(cancel_on_first)
    for t in tasks:
        backend.submit(t, c.on_frame, c.on_done)
    backend.cancel("no-such-task")  # unknown ids are ignored
    c.wait([tasks[0].id])
    assert c.done[tasks[0].id] == CANCELLED
    assert 1 <= len(c.frames[tasks[0].id]) < len(tasks[0].segment["frames"])
    # a task cancelled before any actor takes it ends at once, without frames
    blocker = [SegmentTask(f"cancel:busy{i}", t.spec, t.segment, t.keys, {}) for i, t in enumerate(tasks * 2)]
    c2 = Collector()
    for t in [*blocker, queued]:
        backend.submit(t, c2.on_frame, c2.on_done)
    backend.cancel(queued.id)
    for t in blocker:
        backend.cancel(t.id)
    c2.wait([queued.id, *(t.id for t in blocker)])
    assert c2.done[queued.id] == CANCELLED and queued.id not in c2.frames


def test_the_local_pool_gives_the_same_frames(shot, spec, reference):
    """The embedded default (a process pool) and the Ray actors agree: both equal the in-process solve."""
    from primitex.api.backends import make_backend

    kf, want = reference
    local = make_backend("local", 2)
    try:
        tasks = tasks_for(shot, spec, kf, "local")
        c = Collector()
        for t in tasks:
            local.submit(t, c.on_frame, c.on_done)
        c.wait([t.id for t in tasks])
    finally:
        local.close()
    assert c.done == {t.id: None for t in tasks}
    assert_same({f: p for fr in c.frames.values() for f, p in fr}, want, shot.rig.param_names)


def test_the_egl_device_of_a_gpu(monkeypatch):
    """Per actor: the EGL device of the actor's GPU by its CUDA ordinal, or the env table, or the GPU id."""
    from primitex.api.backends import ray as rb

    monkeypatch.delenv(rb.EGL_MAP_ENV, raising=False)
    monkeypatch.setattr(rb, "_egl_cuda_ordinals", lambda: [None, None, 0, None])  # only the actor's GPU visible
    assert rb.egl_device_for_gpu(3) == 2
    monkeypatch.setattr(rb, "_egl_cuda_ordinals", lambda: [1, 0, None])  # the driver numbers every GPU
    assert rb.egl_device_for_gpu(0) == 1 and rb.egl_device_for_gpu(1) == 0
    monkeypatch.setattr(rb, "_egl_cuda_ordinals", lambda: [])  # no NVIDIA EGL: the GPU id as the index
    assert rb.egl_device_for_gpu(2) == 2
    monkeypatch.setenv(rb.EGL_MAP_ENV, "3,2,1,0")
    assert rb.egl_device_for_gpu(1) == 2
    with pytest.raises(ValueError, match="GPU 4"):
        rb.egl_device_for_gpu(4)
    monkeypatch.undo()
    assert all(o is None for o in rb._egl_cuda_ordinals())  # this machine: Mesa's devices, no CUDA ordinal

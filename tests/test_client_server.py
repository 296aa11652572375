"""primitex_client and primitex-client against a real `primitex serve` on 127.0.0.1 (a tiny synthetic shot)."""

from __future__ import annotations

import importlib.util
import json
import os
import re
import shutil
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import primitex_client as pc
import pytest

from service_helpers import Server, free_port

ROOT = Path(__file__).resolve().parents[1]
PYTHON = sys.executable
LEVELS = [64, 128]
PROGRESS = re.compile(r"^primitex: frame (\d+) solved \((\d+)/(\d+), (\d+)%\) cost=\S+ valid=[\d.]+ t=[\d.]+s")


def _server_module_exists() -> bool:
    """Whether primitex.api.server is there at all (only its absence skips: an error importing it must fail)."""
    try:
        return importlib.util.find_spec("primitex.api.server") is not None
    except ModuleNotFoundError as exc:  # primitex.api itself is missing
        if exc.name not in ("primitex", "primitex.api"):
            raise
        return False


if not _server_module_exists():
    pytest.skip("primitex serve is not built yet (no primitex.api.server)", allow_module_level=True)
from primitex.api import server as _server  # noqa: E402, F401 - an ImportError inside primitex fails this module


def serve(data_dir: Path, *args: str, token: str | None = None) -> Server:
    """A `primitex serve` with one worker (not started)."""
    return Server(data_dir, "--workers", "1", *args, token=token)


@pytest.fixture(scope="module")
def shot(tmp_path_factory: pytest.TempPathFactory) -> Any:
    from primitex.synth.shot import make_shot

    return make_shot(tmp_path_factory.mktemp("shot"), n_frames=4, resolution=(320, 180), albedo_size=256)


@pytest.fixture(scope="module")
def shared(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The server's only allowed root (farm shared storage)."""
    return tmp_path_factory.mktemp("shared")


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory, shared: Path) -> Iterator[Server]:
    root = tmp_path_factory.mktemp("srv")
    srv = serve(root / "data", "--allow-root", str(shared)).start()
    try:
        yield srv
    finally:
        srv.stop()


@pytest.fixture()
def client(server: Server) -> Iterator[pc.Client]:
    with pc.Client(server.url, retry=pc.Retry(total_s=20, stream_total_s=90)) as c:
        yield c


def _key(shot: Any) -> dict[str, float]:
    return json.loads(Path(shot.key_path).read_text())


def _setup(c: pc.Client, shot: Any, name: str) -> pc.Session:
    s = c.create_session(name=name, rig=shot.rig_path, camera=shot.camera_path)
    s.add_plates(shot.plate_pattern, frames=shot.frame_range)
    s.set_key(shot.first_frame, _key(shot))
    return s


def test_life_cycle(client: pc.Client, shot: Any, tmp_path: Path) -> None:
    s = client.create_session(name="life", rig=shot.rig_path, camera=shot.camera_path)
    assert s.created and s.state == "idle" and "jawOpen" in s.info.params
    assert not client.create_session(name="life", rig=shot.rig_path, camera=shot.camera_path).created
    info = s.add_plates(shot.plate_pattern, frames="1001-1004")
    assert info.plates["count"] == 4 and s.plates()["resolution"] == [320, 180]
    assert sorted(s.plates()["sha256"]) == ["1001", "1002", "1003", "1004"]
    seen: list[tuple[int, str]] = []  # the server lists each frame's SHA-256: unchanged plates are not sent
    s.add_plates(shot.plate_pattern, frames="1001-1004", on_upload=lambda f, p, what: seen.append((f, what)))
    assert seen == [(f, "skipped") for f in (1001, 1002, 1003, 1004)]
    s.set_key(1001, _key(shot))
    assert set(s.keys()) == {1001}
    run = s.solve(frames="1001-1004", levels=LEVELS)
    got = list(run)
    assert [r.frame for r in got] == [1002, 1003, 1004]
    assert all(r.params and r.cost is not None and 0 < (r.valid_fraction or 0) <= 1 for r in got)
    assert run.solve is not None and run.solve.state == "done" and run.done == run.total == 3
    res = s.result()
    assert res["params"] == s.info.params and sorted(res["frames"]) == ["1001", "1002", "1003", "1004"]
    assert res["stats"]["1001"] == {"key": True}
    assert s.frame(1003).params == got[1].params
    again = s.solve(frames="1001-1004", levels=LEVELS)
    assert list(again) == [] and again.kept == 3  # nothing solved twice
    for fmt in ("csv", "anim", "gltf", "usd"):
        assert len(s.result(fmt)) > 100
    assert s.result("usd")[:8] == b"PXR-USDC"
    out = s.save_result(tmp_path / "r.json", frames="1003-1004")
    assert sorted(json.loads(out.read_text())["frames"]) == ["1003", "1004"]
    assert s.refresh().state == "done" and s.info.keys == [1001]
    s.delete()
    with pytest.raises(pc.NotFoundError):
        client.session("life")


def test_upload_rig_with_files_in_subfolders(client: pc.Client, server: Server, shot: Any, tmp_path: Path) -> None:
    """A rig JSON whose OBJ mesh is in meshes/ and whose targets are in a custom targets_dir uploads and loads:
    each file goes under its path relative to the rig's folder, where the server stores it."""
    from primitex.rig import load_rig, rig_json_dict, save_obj_set

    rig = load_rig(shot.rig_path)
    src = tmp_path / "rig"
    save_obj_set(rig, src / "meshes" / "face.obj", src / "shapes" / "face")
    (src / "rig.json").write_text(json.dumps(rig_json_dict(rig, "meshes/face.obj", "shapes/face")))
    targets = sorted((src / "shapes" / "face").glob("*.obj"))
    assert targets
    s = client.create_session(name="subfolders", rig=src / "rig.json", camera=shot.camera_path)
    assert s.created and s.info.params == list(rig.param_names)
    kept = server.data_dir / "sessions" / s.id / "rig"
    assert (kept / "meshes" / "face.obj").read_bytes() == (src / "meshes" / "face.obj").read_bytes()
    assert sorted(p.name for p in (kept / "shapes" / "face").glob("*.obj")) == [t.name for t in targets]
    assert not client.create_session(name="subfolders", rig=src / "rig.json", camera=shot.camera_path).created
    # a dependency outside the rig's folder cannot be stored beside it: refused before anything is sent
    shutil.copy(src / "meshes" / "face.obj", tmp_path / "face.obj")
    (src / "outside.json").write_text(json.dumps(rig_json_dict(rig, "../face.obj", "shapes/face")))
    with pytest.raises(pc.InputError, match="outside the rig's folder"):
        client.create_session(name="subfolders-out", rig=src / "outside.json", camera=shot.camera_path)
    s.delete()


def test_reattach_by_name_and_id(client: pc.Client, server: Server, shot: Any) -> None:
    s = _setup(client, shot, "reattach")
    run = s.solve(frames="1001-1003", levels=LEVELS)
    first = next(run)
    run.close()  # the farm task dies; the solve goes on on the server
    with pc.Client(server.url) as other:
        by_name, by_id = other.session("reattach"), other.session(s.id)
        assert by_name.id == by_id.id == s.id
        by_name.wait_idle()
        assert by_name.refresh().state == "done"
        frames = [e.data["frame"] for e in by_name.events(until="idle") if e.type == "frame"]
        assert frames == [1002, 1003] and first.frame == 1002
        assert [x.name for x in other.sessions()][:1] == ["reattach"]


def test_error_statuses(client: pc.Client, server: Server, shot: Any, tmp_path: Path) -> None:
    s = _setup(client, shot, "errors")
    with pytest.raises(pc.BadRequestError, match="nope") as e400:
        s.set_key(1002, {"nope": 0.5})
    assert e400.value.status == 400
    with pytest.raises(pc.NotFoundError) as e404:
        client.session("no-such-shot")
    assert e404.value.status == 404
    other_cam = tmp_path / "camera.json"
    cam = json.loads(Path(shot.camera_path).read_text())
    cam["focal_length_mm"] = cam["focal_length_mm"] * 1.1
    other_cam.write_text(json.dumps(cam))
    with pytest.raises(pc.NameTakenError) as e409:
        client.create_session(name="errors", rig=shot.rig_path, camera=other_cam)
    assert e409.value.status == 409 and "taken" in e409.value.message
    with pytest.raises(pc.BadRequestError) as e400b:
        s.solve(frames="1001-1009", levels=LEVELS)  # no plates there
    assert e400b.value.status == 400
    with pytest.raises(pc.ValidationError) as e422:
        client.request("POST", f"/v1/sessions/{s.id}/solves", json={"levels": "many"})
    assert e422.value.status == 422
    bad_cam = tmp_path / "bad.json"
    bad_cam.write_text("{}")
    with pytest.raises(pc.BadRequestError):
        client.create_session(name="badcam", rig=shot.rig_path, camera=bad_cam)
    outside = tmp_path / "outside"
    outside.mkdir()
    shutil.copy(shot.camera_path, outside / "camera.json")
    shutil.copy(shot.rig_path, outside / "rig.json")
    shutil.copy(shot.root / "head.glb", outside / "head.glb")
    with pytest.raises(pc.PermissionDeniedError) as e403:
        client.create_session(name="outside", rig=outside / "rig.json", camera=outside / "camera.json",
                              reference=True)
    assert e403.value.status == 403
    run = s.solve(frames="1001-1004", levels=LEVELS)
    with pytest.raises(pc.ConflictError) as busy:
        s.solve(frames="1001-1004", levels=LEVELS, wait_if_busy=False)
    assert busy.value.status == 409
    assert [r.frame for r in run] == [1002, 1003, 1004]


def test_token(tmp_path: Path, shot: Any) -> None:
    srv = serve(tmp_path / "data", token="sekrit").start()
    try:
        with pc.Client(srv.url, token="") as anon:
            assert anon.health().status == "ok"
            with pytest.raises(pc.AuthenticationError) as e401:
                anon.sessions()
            assert e401.value.status == 401
        with pc.Client(srv.url, token="sekrit") as c:
            assert c.sessions() == []
    finally:
        srv.stop()


def test_stream_resumes_across_server_restart(tmp_path: Path, shot: Any) -> None:
    srv = serve(tmp_path / "data").start()
    try:
        c = pc.Client(srv.url, retry=pc.Retry(total_s=30, stream_total_s=90))
        s = _setup(c, shot, "restart")
        got: list[int] = []
        for r in s.solve(frames="1001-1004", levels=[64, 128, 256]):
            got.append(r.frame)
            if len(got) == 1:
                srv.kill9(group=True)  # kill -9 mid-solve, workers too
                srv.start()  # same port, same data dir
        assert got == [1002, 1003, 1004]  # every frame once, none missed
        assert sorted(s.result()["frames"]) == ["1001", "1002", "1003", "1004"]
        states = [x.state for x in s.solves()]
        assert states and states[0] == "done"
        kinds = [e.type for e in s.events(until="idle")]
        assert "solve.interrupted" in kinds
    finally:
        srv.stop()


# ---- the command line ----------------------------------------------------------------------------------------
def cli(*args: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    return subprocess.run([PYTHON, "-m", "primitex_client", *args], capture_output=True, text=True, timeout=timeout,
                          cwd=ROOT, env={**os.environ, "PRIMITEX_TOKEN": ""})


def solve_args(server: Server, shot: Any, name: str, out: Path, *extra: str, frames: str = "1001-1004") -> list[str]:
    return ["solve", "--server", server.url, "--name", name, "--rig", str(shot.rig_path), "--camera",
            str(shot.camera_path), "--plates", shot.plate_pattern, "--frames", frames, "--key",
            f"1001={shot.key_path}", "--levels", "64,128", "--out", str(out), *extra]


def test_cli_solve_idempotent_rerun(server: Server, shot: Any, tmp_path: Path) -> None:
    out = tmp_path / "result.json"
    p = cli(*solve_args(server, shot, "cli", out))
    assert p.returncode == 0, p.stderr
    frames = [int(m.group(1)) for line in p.stdout.splitlines() if (m := PROGRESS.match(line))]
    assert frames == [1002, 1003, 1004]
    assert sorted(json.loads(out.read_text())["frames"]) == ["1001", "1002", "1003", "1004"]
    out.unlink()
    p = cli(*solve_args(server, shot, "cli", out))  # a farm retry
    assert p.returncode == 0, p.stderr
    assert not [line for line in p.stdout.splitlines() if PROGRESS.match(line)]
    assert "reused" in p.stdout and "0 solved while this ran, 3 kept from before" in p.stdout
    assert sorted(json.loads(out.read_text())["frames"]) == ["1001", "1002", "1003", "1004"]
    st = cli("status", "cli", "--server", server.url)
    assert st.returncode == 0 and re.match(r"^primitex: cli id=s_\S+ state=done solved=3/3 ", st.stdout)
    p = cli("result", "cli", "--server", server.url, "--format", "csv", "--out", str(tmp_path / "r.csv"))
    assert p.returncode == 0 and (tmp_path / "r.csv").read_text().count("\n") >= 4


def test_cli_parallel_chunks(server: Server, shot: Any, tmp_path: Path) -> None:
    """Two farm chunks of one shot at once: each solves what it needs, neither repeats the other's frames."""
    procs = [subprocess.Popen([PYTHON, "-m", "primitex_client",
                               *solve_args(server, shot, "chunks", tmp_path / f"r{i}.json", frames=fr)],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
             for i, fr in enumerate(["1001-1002", "1003-1004"])]
    outs = [p.communicate(timeout=120) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], [o[1] for o in outs]
    solved = [int(m.group(1)) for o in outs for line in o[0].splitlines() if (m := PROGRESS.match(line))]
    assert sorted(set(solved)) == [1002, 1003, 1004]
    assert sorted(json.loads((tmp_path / "r0.json").read_text())["frames"]) == ["1001", "1002"]
    assert sorted(json.loads((tmp_path / "r1.json").read_text())["frames"]) == ["1003", "1004"]


def test_cli_exit_codes(server: Server, shot: Any, tmp_path: Path) -> None:
    out = tmp_path / "r.json"
    p = cli(*solve_args(server, shot, "codes", out, frames="1004-1001"))
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and "reversed" in p.stderr
    bad_key = tmp_path / "bad_key.json"
    bad_key.write_text(json.dumps({"noSuchControl": 0.5}))
    args = solve_args(server, shot, "codes", out)
    args[args.index("--key") + 1] = f"1001={bad_key}"
    p = cli(*args)
    assert p.returncode == 2 and "noSuchControl" in p.stderr and p.stderr.count("\n") == 1
    args = solve_args(server, shot, "codes", out, "--retry-time", "1")
    args[args.index("--server") + 1] = f"http://127.0.0.1:{free_port()}"
    p = cli(*args)
    assert p.returncode == 3 and "cannot reach" in p.stderr
    p = cli("status", "no-such-shot", "--server", server.url)
    assert p.returncode == 2 and "no-such-shot" in p.stderr


def test_cli_checks_levels_and_keys_before_uploading(server: Server, shot: Any, tmp_path: Path) -> None:
    """--levels 300 fails before the session is created; a key out of its range fails before any plate is sent,
    and says "key 1001:" once; the result file honours the umask (as the primitex CLI's files do)."""
    out = tmp_path / "r.json"
    p = cli(*solve_args(server, shot, "early", out)[:-2], "--levels", "64,300", "--out", str(out))
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and "--levels" in p.stderr and "300" in p.stderr
    with pc.Client(server.url) as c:
        assert "early" not in {x.name for x in c.sessions()}
    bad_key = tmp_path / "far.json"
    bad_key.write_text(json.dumps({"jawOpen": 7.0}))
    args = solve_args(server, shot, "early", out)
    args[args.index("--key") + 1] = f"1001={bad_key}"
    p = cli(*args)
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and "jawOpen" in p.stderr, p.stderr
    assert p.stderr.count("key 1001") == 1, p.stderr
    with pc.Client(server.url) as c:
        assert c.session("early").info.plates["count"] == 0  # nothing uploaded
    umask = os.umask(0o022)
    try:
        p = cli(*solve_args(server, shot, "early", out))
    finally:
        os.umask(umask)
    assert p.returncode == 0, p.stderr
    assert out.stat().st_mode & 0o777 == 0o644


def test_cli_failed_solve_exit_code(server: Server, shot: Any, shared: Path, tmp_path: Path) -> None:
    """A referenced plate broken after the server checked it makes the worker fail: exit 4 with the reason."""
    ref = shared / "ref_shot"
    shutil.copytree(shot.root, ref)
    pattern = str(ref / "plates" / "plate.####.exr")
    with pc.Client(server.url) as c:  # an earlier task referenced the shot...
        s = c.create_session(name="broken", rig=ref / "rig.json", camera=ref / "camera.json", reference=True)
        s.add_plates(pattern, frames="1001-1004", reference=True)
    (ref / "plates" / "plate.1003.exr").write_bytes(b"not an exr any more")  # ...then a plate was overwritten
    p = cli("solve", "--server", server.url, "--name", "broken", "--rig", str(ref / "rig.json"), "--camera",
            str(ref / "camera.json"), "--plates", pattern, "--frames", "1001-1004", "--key", f"1001={ref / 'key.json'}",
            "--levels", "64,128", "--reference", "--out", str(tmp_path / "r.json"))
    assert p.returncode == 4, (p.stdout, p.stderr)
    assert "solve failed" in p.stderr and p.stderr.count("\n") == 1
    assert "plates: 4 referenced already" in p.stdout and not (tmp_path / "r.json").exists()


def _write_layered_plates(folder: Path, shot: Any) -> str:
    """The shot's plates as multi-layer EXRs written by OpenImageIO: diffuse.* = the plate, albedo.* = its negative."""
    import numpy as np
    import OpenImageIO as oiio

    from primitex.plates import PlateSequence

    folder.mkdir(parents=True, exist_ok=True)
    plain = PlateSequence(shot.plate_pattern, shot.frames)
    for f in shot.frames:
        rgb = plain.read_rgb(f)
        planes = [1 - rgb[..., 0], 1 - rgb[..., 1], 1 - rgb[..., 2], rgb[..., 0], rgb[..., 1], rgb[..., 2]]
        spec = oiio.ImageSpec(rgb.shape[1], rgb.shape[0], 6, "float")
        spec.channelnames = ("albedo.R", "albedo.G", "albedo.B", "diffuse.R", "diffuse.G", "diffuse.B")
        out = oiio.ImageOutput.create(str(folder / f"plate.{f:04d}.exr"))
        assert out.open(str(folder / f"plate.{f:04d}.exr"), spec)
        assert out.write_image(np.ascontiguousarray(np.stack(planes, -1), dtype=np.float32)) and out.close()
    return str(folder / "plate.####.exr")


def test_plate_layer_uploaded_and_referenced(client: pc.Client, shot: Any, shared: Path) -> None:
    """`add_plates(layer=...)` names the layer of multi-layer EXRs for uploads and references alike; without it
    the server's 400 lists the layers."""
    pattern = _write_layered_plates(shared / "layered", shot)
    s = client.create_session(name="layers", rig=shot.rig_path, camera=shot.camera_path)
    with pytest.raises(pc.BadRequestError, match="'albedo', 'diffuse'"):
        s.add_plates(pattern, frames=shot.frame_range)
    info = s.add_plates(pattern, frames=shot.frame_range, layer="diffuse")
    assert info.plates["count"] == len(shot.frames) and info.plates["layer"] == "diffuse"
    assert s.plates()["layer"] == "diffuse" and len(s.plates()["sha256"]) == len(shot.frames)
    seen: list[str] = []
    s.add_plates(pattern, frames=shot.frame_range, layer="diffuse", on_upload=lambda f, p, what: seen.append(what))
    assert seen == ["skipped"] * len(shot.frames)  # same bytes, same layer: nothing sent again
    r = client.create_session(name="layers-ref", rig=shot.rig_path, camera=shot.camera_path)
    with pytest.raises(pc.BadRequestError, match="no layer 'beauty'"):
        r.add_plates(pattern, frames=shot.frame_range, reference=True, layer="beauty")
    info = r.add_plates(pattern, frames=shot.frame_range, reference=True, layer="albedo")
    assert info.plates["layer"] == "albedo" and r.plates()["source"] == "reference"
    s.delete()
    r.delete()


# ---- views (several cameras) ---------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def views_shot(shared: Path) -> Any:
    """A 3-frame shot seen by two cameras, on the server's shared storage (so it can be referenced too)."""
    from primitex.synth.shot import make_shot

    return make_shot(shared / "views", n_frames=3, resolution=(320, 180), albedo_size=256, noise_sigma=0.005,
                     light_drift=0.1, seed=3, progress=False, views=[("main", 0.0), ("left", 40.0)])


def test_cli_solve_with_two_cameras_equals_primitex_track(server: Server, views_shot: Any, tmp_path: Path) -> None:
    """`primitex-client solve` with two --camera/--plates pairs and --view-weight gives `primitex track`'s answer on
    the same views, bit for bit; the session then lists main and view2."""
    import contextlib
    import io

    from primitex.cli import main as primitex_main

    shot, left = views_shot, views_shot.views["left"]
    views = ["--camera", str(shot.camera_path), "--plates", shot.plate_pattern, "--camera", str(left.camera_path),
             "--plates", left.plate_pattern, "--view-weight", "1", "--view-weight", "0.6"]
    by_track = tmp_path / "track.json"
    argv = ["track", "--rig", str(shot.rig_path), *views, "--frames", shot.frame_range, "--levels", "64,128",
            "--key", f"{shot.first_frame}={shot.key_path}", "--out", str(by_track)]
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        assert primitex_main(argv) == 0
    out = tmp_path / "client.json"
    p = cli("solve", "--server", server.url, "--name", "two-cams", "--rig", str(shot.rig_path), *views,
            "--frames", shot.frame_range, "--key", f"{shot.first_frame}={shot.key_path}", "--levels", "64,128",
            "--out", str(out))
    assert p.returncode == 0, p.stderr
    assert "primitex: view view2:" in p.stdout
    want, got = json.loads(by_track.read_text()), json.loads(out.read_text())
    assert sorted(got["frames"]) == sorted(want["frames"])
    for f, params in want["frames"].items():
        assert [got["frames"][f][n] for n in want["params"]] == [params[n] for n in want["params"]], f"frame {f}"
    with pc.Client(server.url) as c:
        views_now = c.session("two-cams").views()
    assert [(v.name, v.weight, v.plates["count"]) for v in views_now] == [("main", 1.0, 3), ("view2", 0.6, 3)]


def test_add_view_by_reference_and_its_errors(client: pc.Client, views_shot: Any, tmp_path: Path) -> None:
    """A view referenced on shared storage is listed; a camera whose size is not its plates' is a 400 naming the
    view, an unknown view a 404."""
    shot, left = views_shot, views_shot.views["left"]
    s = client.create_session(name="ref-views", rig=shot.rig_path, camera=shot.camera_path, reference=True)
    s.add_plates(shot.plate_pattern, frames=shot.frame_range, reference=True)
    info = s.add_view("left", camera=left.camera_path, plates=left.plate_pattern, frames=shot.frame_range,
                      reference=True, weight=0.25)
    assert info.plates["source"] == "reference" and info.weight == 0.25 and info.plates["count"] == 3
    assert [v.name for v in s.views()] == ["main", "left"]
    cam = json.loads(Path(left.camera_path).read_text())
    cam["resolution"] = [160, 90]
    small = tmp_path / "small.json"
    small.write_text(json.dumps(cam))
    with pytest.raises(pc.BadRequestError, match="'left'.*160x90"):
        s.add_view("left", camera=small)
    with pytest.raises(pc.NotFoundError, match="nope"):
        s.upload_plate(1001, left.plates[1001], view="nope")

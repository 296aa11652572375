"""Bad input to the live server: every case is a 4xx whose detail names what is wrong."""

from __future__ import annotations

import json
import os

import pytest

from service_helpers import Server, make_session


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    """A shot under an allowed root, a folder outside it, and a server with a 4 MiB upload limit."""
    from primitex.synth.shot import make_shot

    root = tmp_path_factory.mktemp("allowed")
    outside = tmp_path_factory.mktemp("outside")
    shot = make_shot(root / "shot", n_frames=3, resolution=(320, 180), albedo_size=256, progress=False)
    (outside / "camera.json").write_text(shot.camera_path.read_text())
    os.symlink(outside / "camera.json", root / "escape.json")
    srv = Server(tmp_path_factory.mktemp("inputs") / "data", "--workers", "1", "--allow-root", str(root),
                 "--max-upload-mb", "4").start()
    yield srv, shot, root, outside
    srv.stop()


def _detail(r, status, *words):
    assert r.status_code == status, (r.status_code, r.text)
    detail = r.json()["detail"]
    text = json.dumps(detail) if not isinstance(detail, str) else detail
    for w in words:
        assert w in text, (w, text)
    return detail


def test_session_create_errors(env):
    srv, shot, root, outside = env
    rig, cam = str(shot.rig_path), str(shot.camera_path)
    with srv.client() as c:
        _detail(c.post("/v1/sessions", json={"name": "bad/name", "rig_path": rig, "camera_path": cam}), 422, "name")
        _detail(c.post("/v1/sessions", json={"name": "x", "rig_path": rig, "camera_path": cam, "extra": 1}), 422,
                "extra")
        _detail(c.post("/v1/sessions", json={"name": "x", "rig_path": f"{root}/../{outside.name}/camera.json",
                                             "camera_path": cam}), 403, "outside the allowed roots")
        _detail(c.post("/v1/sessions", json={"name": "x", "rig_path": rig, "camera_path": str(root / "escape.json")}),
                403, "escape.json", "outside")
        _detail(c.post("/v1/sessions", json={"name": "x", "rig_path": "relative/rig.json", "camera_path": cam}), 400,
                "absolute")
        _detail(c.post("/v1/sessions", json={"name": "x", "rig_path": str(root / "nope.glb"), "camera_path": cam}),
                400, "does not exist")
        _detail(c.post("/v1/sessions", json={"name": "x", "rig_path": rig, "camera_path": rig}), 400, "camera")
        _detail(c.post("/v1/sessions", json={"name": "x", "rig_path": rig, "camera_path": cam,
                                             "settings": {"bogus": 1}}), 400, "bogus")
        _detail(c.post("/v1/sessions", content=b"{", headers={"content-type": "application/json"}), 400, "JSON")
        _detail(c.post("/v1/sessions", content=b"x", headers={"content-type": "text/plain"}), 400, "multipart")

        glb = (shot.rig_path.parent / "head.glb").read_bytes()
        camb = shot.camera_path.read_bytes()
        _detail(c.post("/v1/sessions", data={"name": "u"}, files=[("rig", ("rig.json", b"{bad")),
                                                                  ("camera", ("camera.json", camb))]), 400, "rig")
        _detail(c.post("/v1/sessions", data={"name": "u"}, files=[("rig", ("head.glb", glb)),
                                                                  ("camera", ("camera.json", b"[]"))]), 400, "camera")
        _detail(c.post("/v1/sessions", data={"name": "u"}, files=[("rig", ("../head.glb", glb)),
                                                                  ("camera", ("camera.json", camb))]), 400, "file name")
        _detail(c.post("/v1/sessions", data={"name": "u"}, files=[("camera", ("camera.json", camb))]), 400, "rig")
        evil = json.dumps({"mesh": "../../../../etc/passwd", "params": []}).encode()
        _detail(c.post("/v1/sessions", data={"name": "u"}, files=[("rig", ("rig.json", evil)),
                                                                  ("camera", ("camera.json", camb))]), 403, "outside")
        big = os.urandom((4 << 20) + 10)
        _detail(c.post("/v1/sessions", data={"name": "u"}, files=[("rig", ("head.glb", big)),
                                                                  ("camera", ("camera.json", camb))]), 413, "limit")
        _detail(c.post("/v1/sessions", data={"name": "u", "settings": "{nope"},
                       files=[("rig", ("head.glb", glb)), ("camera", ("camera.json", camb))]), 400, "settings")
        # rig_files keep relative paths, but nothing may leave the session's rig folder (400 naming the file)
        rig_json = shot.rig_path.read_bytes()
        for bad in ("/etc/passwd", "../head.glb", "meshes/../../head.glb", "C:/rigs/head.glb", ".git/head.glb",
                    "meshes/he ad.glb", "a/b/c/d/e/f/g/h/i/head.glb"):
            _detail(c.post("/v1/sessions", data={"name": "u"}, files=[("rig", ("rig.json", rig_json)),
                                                                      ("rig_files", (bad, glb)),
                                                                      ("camera", ("camera.json", camb))]),
                    400, "rig_files", repr(bad))
        _detail(c.post("/v1/sessions", data={"name": "u"}, files=[("rig", ("rig.json", rig_json)),
                                                                  ("rig_files", ("head.glb", glb)),
                                                                  ("rig_files", ("./head.glb", glb)),
                                                                  ("camera", ("camera.json", camb))]), 400, "twice")
        _detail(c.post("/v1/sessions", data={"name": "u"}, files=[("rig", ("rig.json", rig_json)),
                                                                  ("rig_files", ("rig.json/head.glb", glb)),
                                                                  ("camera", ("camera.json", camb))]), 400, "folder")
        assert c.get("/v1/sessions").json()["sessions"] == []


def test_session_route_errors(env):
    srv, shot, root, outside = env
    with srv.client() as c:
        _detail(c.get("/v1/sessions/nope"), 404, "nope")
        _detail(c.post("/v1/sessions/nope/solves", json={}), 404, "nope")
        r = c.post("/v1/sessions", json={"name": "e1", "rig_path": str(shot.rig_path),
                                         "camera_path": str(shot.camera_path)})
        sid = r.json()["id"]
        _detail(c.post(f"/v1/sessions/{sid}/solves", json={}), 400, "no plates")
        _detail(c.post(f"/v1/sessions/{sid}/plates", json={"pattern": f"{outside}/plate.####.exr",
                                                          "frames": "1001-1003"}), 403, "outside")
        _detail(c.post(f"/v1/sessions/{sid}/plates", json={"pattern": shot.plate_pattern, "frames": "1001-1009"}),
                400, "1009")
        _detail(c.post(f"/v1/sessions/{sid}/plates", json={"pattern": shot.plate_pattern, "frames": "10-x"}), 400,
                "frames")
        _detail(c.put(f"/v1/sessions/{sid}/plates/1001", content=b"not an image"), 400, "plate 1001")
        _detail(c.put(f"/v1/sessions/{sid}/plates/1001", content=os.urandom((4 << 20) + 1)), 413, "limit")
        _detail(c.put(f"/v1/sessions/{sid}/plates/1001", params={"ext": "../x"}, content=b"x"), 422, "ext")
        _detail(c.put(f"/v1/sessions/{sid}/plates/-5", content=b"x"), 422, "frame")

        _detail(c.put(f"/v1/sessions/{sid}/keys/1001", json={"notAControl": 0.1}), 400, "notAControl")
        _detail(c.put(f"/v1/sessions/{sid}/keys/1001", json={"jawOpen": 7.0}), 400, "jawOpen", "range")
        _detail(c.put(f"/v1/sessions/{sid}/keys/1001", json={"jawOpen": "0.5"}), 422, "jawOpen")
        _detail(c.delete(f"/v1/sessions/{sid}/keys/1001"), 404, "1001")
        _detail(c.put(f"/v1/sessions/{sid}/mask", params={"ext": "json"}, content=b"{oops"), 400, "mask")
        _detail(c.put(f"/v1/sessions/{sid}/mask", params={"ext": "json"},
                      content=json.dumps({"regions": [{"image": "/etc/passwd"}]}).encode()), 400, "image")
        _detail(c.delete(f"/v1/sessions/{sid}/mask"), 404, "mask")
        _detail(c.get(f"/v1/sessions/{sid}/result"), 404, "solved")
        _detail(c.get(f"/v1/sessions/{sid}/frames/1002"), 404, "1002")
        _detail(c.get(f"/v1/sessions/{sid}/preview/pyramid.png"), 404, "preview")
        _detail(c.get(f"/v1/sessions/{sid}/solves/3"), 404, "3")

        sid = make_session(c, shot, "e2")
        assert c.delete(f"/v1/sessions/{sid}/keys/{shot.first_frame}").status_code == 204
        _detail(c.post(f"/v1/sessions/{sid}/solves", json={}), 400, "no key")
        c.put(f"/v1/sessions/{sid}/keys/{shot.frames[1]}", json={})
        _detail(c.post(f"/v1/sessions/{sid}/solves", json={"frames": "1001"}), 400, "no key within 1001")
        _detail(c.post(f"/v1/sessions/{sid}/solves", json={"frames": "1001-1010"}), 400, "1004-1010", "no plate")
        _detail(c.post(f"/v1/sessions/{sid}/solves", json={"frames": "a-b"}), 400, "frames")
        _detail(c.post(f"/v1/sessions/{sid}/solves", json={"settings": {"nope": 1}}), 400, "nope")
        _detail(c.post(f"/v1/sessions/{sid}/solves", json={"levels": [100]}), 400, "levels")
        _detail(c.post(f"/v1/sessions/{sid}/solves", json={"levels": [128, 64]}), 400, "increase")
        _detail(c.post(f"/v1/sessions/{sid}/solves", json={"lock": ["ghost"]}), 400, "ghost")
        _detail(c.post(f"/v1/sessions/{sid}/solves", json={"frames": 1001}), 422, "frames")
        _detail(c.post(f"/v1/sessions/{sid}/solves", json={"resolve": True, "extra": 1}), 422, "extra")


def test_plate_swapped_for_a_symlink_outside_the_root_fails_the_solve(env):
    """Plates referenced under --allow-root, then one frame swapped for a symlink to a file outside: every open
    is checked again, so the solve fails naming that frame instead of reading the outside file."""
    import shutil
    from pathlib import Path

    from primitex.plates import PlateSequence
    from service_helpers import wait_idle

    srv, shot, root, outside = env
    folder = root / "swap"
    folder.mkdir()
    src = PlateSequence(shot.plate_pattern, shot.frame_range)
    for p in src.paths():
        shutil.copy(p, folder / p.name)
    pattern = str(folder / Path(shot.plate_pattern).name)
    victim_frame = shot.frames[1]
    with srv.client() as c:
        r = c.post("/v1/sessions", json={"name": "swap", "rig_path": str(shot.rig_path),
                                         "camera_path": str(shot.camera_path)})
        assert r.status_code == 201, r.text
        sid = r.json()["id"]
        assert c.post(f"/v1/sessions/{sid}/plates", json={"pattern": pattern, "frames": shot.frame_range}
                      ).status_code == 200
        assert c.put(f"/v1/sessions/{sid}/keys/{shot.first_frame}",
                     json=shot.truth_dict(shot.first_frame)).status_code == 200
        victim = PlateSequence(pattern, shot.frame_range).path(victim_frame)
        stolen = outside / "stolen.exr"
        shutil.copy(victim, stolen)
        victim.unlink()
        os.symlink(stolen, victim)
        r = c.post(f"/v1/sessions/{sid}/solves", json={"levels": [64]})
        assert r.status_code == 202, r.text
        events = wait_idle(c, sid)
        finished = [e for e in events if e["type"] == "solve.finished"]
        assert len(finished) == 1 and finished[0]["data"]["state"] == "failed", finished
        error = finished[0]["data"]["error"]
        assert f"frame {victim_frame}" in error and "outside the allowed roots" in error, error
        assert not [e for e in events if e["type"] == "frame" and e["data"]["frame"] >= victim_frame]
        assert c.get(f"/v1/sessions/{sid}").json()["state"] == "failed"


def test_names_ids_settings_and_event_ids(env):
    """Names of the form of an id, '.' and '..' are refused; every setting's type and range is checked on create
    and on POST solves (400 naming it, nothing queued); event ids past SQLite's range are a 400, not a cut stream."""
    srv, shot, root, outside = env
    rig, cam = str(shot.rig_path), str(shot.camera_path)
    camb = shot.camera_path.read_bytes()
    glb = (shot.rig_path.parent / "head.glb").read_bytes()
    with srv.client() as c:
        sid = make_session(c, shot, "named")
        for bad in (sid, "s_0123abcd", ".", ".."):
            _detail(c.post("/v1/sessions", json={"name": bad, "rig_path": rig, "camera_path": cam}), 400, repr(bad))
            _detail(c.post("/v1/sessions", data={"name": bad}, files=[("rig", ("head.glb", glb)),
                                                                      ("camera", ("camera.json", camb))]),
                    400, repr(bad))
        assert c.get(f"/v1/sessions/{sid}").json()["name"] == "named"
        assert c.post("/v1/sessions", json={"name": "S_0123ABCD", "rig_path": rig, "camera_path": cam}
                      ).status_code == 201  # ids are lower case: this is a name
        bad_settings = [({"max_nfev": "abc"}, "max_nfev"), ({"max_nfev": -5}, "max_nfev"),
                        ({"max_nfev": 2.5}, "max_nfev"), ({"gpu_lm": 1}, "gpu_lm"), ({"levels": [100]}, "levels"),
                        ({"levels": "64"}, "levels"), ({"ftol": 0}, "ftol"), ({"temporal_weight": -1}, "temporal"),
                        ({"seed": True}, "seed"), ({"solver": 3}, "solver"), ({"max_texels": [1, 2]}, "max_texels"),
                        ({"hidden_cost": 10 ** 400}, "hidden_cost"), ({"pose_first": "always"}, "pose_first"),
                        ({"smooth_weight": -1}, "smooth_weight"), ({"first_frame_nfev": 0}, "first_frame_nfev"),
                        ({"shading_normals": 5}, "shading_normals"), ({"smooth_scale": "mean"}, "smooth_scale"),
                        ({"refine_views": "yes"}, "refine_views"), ({"refine_views_as": "both"}, "refine_views_as"),
                        ({"refine_views_as": 1}, "refine_views_as")]
        for settings, word in bad_settings:
            _detail(c.post("/v1/sessions", json={"name": "set1", "rig_path": rig, "camera_path": cam,
                                                 "settings": settings}), 400, "settings", word)
            _detail(c.post("/v1/sessions", data={"name": "set2", "settings": json.dumps(settings)},
                           files=[("rig", ("head.glb", glb)), ("camera", ("camera.json", camb))]), 400, word)
            _detail(c.post(f"/v1/sessions/{sid}/solves", json={"levels": [64], "settings": settings}), 400, word)
        assert c.get(f"/v1/sessions/{sid}/solves").json()["solves"] == []
        names = {s["name"] for s in c.get("/v1/sessions").json()["sessions"]}
        assert "set1" not in names and "set2" not in names
        for params, headers in (({"after": 2 ** 63}, {}), ({"after": 10 ** 30}, {}),
                                ({}, {"Last-Event-ID": str(2 ** 63)}), ({}, {"Last-Event-ID": "9" * 400})):
            for route in ("events", "events.jsonl"):
                d = _detail(c.get(f"/v1/sessions/{sid}/{route}", params=params, headers=headers), 400, "event id")
                assert len(d) < 200
        r = c.get(f"/v1/sessions/{sid}/events.jsonl", params={"after": 2 ** 63 - 1})
        assert r.status_code == 200 and r.text == ""


def test_uploads_are_checked_as_the_solve_reads_them(env):
    """A plate with NaN pixels is refused on upload (not at solve time); a corrupt rig's error names the uploaded
    file, not the service's staging folder."""
    import numpy as np

    from primitex.plates import write_image

    srv, shot, root, outside = env
    camb = shot.camera_path.read_bytes()
    with srv.client() as c:
        r = c.post("/v1/sessions", data={"name": "corrupt"}, files=[("rig", ("corrupt.glb", b"glTF\x02" + b"\0" * 40)),
                                                                   ("camera", ("camera.json", camb))])
        d = _detail(r, 400, "corrupt.glb")
        assert ".staging" not in d and "/sessions/" not in d, d
        r = c.post("/v1/sessions", json={"name": "nan", "rig_path": str(shot.rig_path),
                                         "camera_path": str(shot.camera_path)})
        sid = r.json()["id"]
        img = np.full((180, 320, 3), 0.5, np.float32)
        img[10, 20] = np.nan
        path = write_image(root / "nan.exr", img)
        d = _detail(c.put(f"/v1/sessions/{sid}/plates/1001", content=path.read_bytes()), 400, "plate 1001", "NaN")
        assert ".part" not in d, d
        _detail(c.put(f"/v1/sessions/{sid}/plates/1001", content=b"not an image"), 400, "plate 1001")
        assert c.get(f"/v1/sessions/{sid}").json()["plates"]["count"] == 0
        img[10, 20] = 0.5
        assert c.put(f"/v1/sessions/{sid}/plates/1001", content=write_image(root / "ok.exr", img).read_bytes()
                     ).status_code == 200


def test_json_bodies_are_limited_and_never_echoed(env):
    """A JSON body over the JSON limit is a 413 before it is parsed (whatever its content type); a 422 quotes no
    large input back."""
    from primitex.api.security import JSON_LIMIT

    srv, shot, root, outside = env
    with srv.client() as c:
        sid = make_session(c, shot, "bodies")
        big = b'{"jawOpen": "' + b"x" * (JSON_LIMIT + 10) + b'"}'
        for ctype in ("application/json", "text/plain"):
            _detail(c.put(f"/v1/sessions/{sid}/keys/1001", content=big, headers={"content-type": ctype}), 413, "limit")
        _detail(c.post("/v1/sessions", content=big, headers={"content-type": "application/json"}), 413, "limit")
        _detail(c.post(f"/v1/sessions/{sid}/solves", content=big, headers={"content-type": "application/json"}),
                413, "limit")

        def chunks():
            yield big[: JSON_LIMIT // 2]
            yield big[JSON_LIMIT // 2:]

        _detail(c.put(f"/v1/sessions/{sid}/keys/1001", content=chunks(), headers={"content-type": "application/json"}),
                413, "limit")  # no Content-Length: counted as it comes
        medium = {"jawOpen": "x" * 100_000}
        r = c.put(f"/v1/sessions/{sid}/keys/1001", json=medium)
        assert r.status_code == 422 and len(r.content) < 2000, len(r.content)
        assert "jawOpen" in r.text and "not echoed" in r.text
        r = c.post("/v1/sessions", json={"name": "n" * 50_000, "rig_path": "/x", "camera_path": "/y"})
        assert r.status_code == 422 and len(r.content) < 2000, len(r.content)
        assert c.put(f"/v1/sessions/{sid}/keys/1001", json={"jawOpen": 0.25}).status_code == 200


def test_schema_conformance_details(env):
    """OPTIONS names every method of a path; POST /v1/sessions documents its 422; the SSE route's errors are
    documented (and sent) as JSON; rig_path says it is absolute."""
    srv, shot, root, outside = env
    with srv.client() as c:
        r = c.options("/v1/sessions")
        assert r.status_code == 405
        allowed = {m.strip() for m in r.headers["allow"].split(",")}
        assert {"GET", "POST"} <= allowed, r.headers["allow"]
        sid = make_session(c, shot, "schema")
        r = c.request("OPTIONS", f"/v1/sessions/{sid}")
        assert r.status_code == 405 and {"GET", "DELETE"} <= {m.strip() for m in r.headers["allow"].split(",")}
        schema = c.get("/openapi.json").json()
        assert "422" in schema["paths"]["/v1/sessions"]["post"]["responses"]
        sse = schema["paths"]["/v1/sessions/{sid}/events"]["get"]["responses"]
        assert "application/json" in sse["404"]["content"], sse["404"]
        r = c.get("/v1/sessions/nope/events")
        assert r.status_code == 404 and r.headers["content-type"].startswith("application/json")
        ref = schema["paths"]["/v1/sessions"]["post"]["requestBody"]["content"]["application/json"]["schema"]
        ref = ref["properties"]
        assert "absolute" in ref["rig_path"]["description"] and "absolute" in ref["camera_path"]["description"]

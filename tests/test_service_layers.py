"""Plates with layers through the service: referenced and uploaded multi-layer EXRs name their layer, a plate
without plain R, G, B and no layer named is a 400 listing its layers, and the solve's spec carries the layer."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import OpenImageIO as oiio
import pytest

from service_helpers import inprocess_client


def _write_layered(path: Path, rgb: np.ndarray) -> Path:
    """An EXR written by OpenImageIO whose colour is only in layers: diffuse = the plate, albedo = something else."""
    h, w, _ = rgb.shape
    planes = {"albedo.R": 1 - rgb[..., 0], "albedo.G": 1 - rgb[..., 1], "albedo.B": 1 - rgb[..., 2],
              "diffuse.R": rgb[..., 0], "diffuse.G": rgb[..., 1], "diffuse.B": rgb[..., 2]}
    spec = oiio.ImageSpec(w, h, len(planes), "float")
    spec.channelnames = tuple(planes)
    out = oiio.ImageOutput.create(str(path))
    assert out is not None and out.open(str(path), spec), oiio.geterror()
    assert out.write_image(np.ascontiguousarray(np.stack(list(planes.values()), -1), dtype=np.float32))
    assert out.close()
    return path


@pytest.fixture(scope="module")
def layered(tmp_path_factory):
    from primitex.plates import PlateSequence
    from primitex.synth.shot import make_shot

    root = tmp_path_factory.mktemp("layers")
    shot = make_shot(root / "shot", n_frames=3, resolution=(160, 90), albedo_size=128, progress=False)
    plain = PlateSequence(shot.plate_pattern, shot.frames)
    folder = root / "layered"
    folder.mkdir()
    rgb = {f: plain.read_rgb(f) for f in shot.frames}
    paths = {f: _write_layered(folder / f"plate.{f:04d}.exr", rgb[f]) for f in shot.frames}
    return root, shot, str(folder / "plate.####.exr"), paths, rgb


def _session(c, shot, name):
    r = c.post("/v1/sessions", json={"name": name, "rig_path": str(shot.rig_path),
                                     "camera_path": str(shot.camera_path)})
    assert r.status_code in (200, 201), r.text
    return r.json()["id"]


def test_referenced_layered_plates(tmp_path, layered, monkeypatch):
    from primitex.plates import PlateSequence
    from primitex.solve.jobs import ShotSpec

    root, shot, pattern, _, rgb = layered
    with inprocess_client(monkeypatch, tmp_path / "d", allow_roots=[root]) as c:
        sid = _session(c, shot, "ref")
        r = c.post(f"/v1/sessions/{sid}/plates", json={"pattern": pattern, "frames": shot.frame_range})
        assert r.status_code == 400, r.text
        assert "no plain R, G, B" in r.json()["detail"] and "'albedo', 'diffuse'" in r.json()["detail"]
        r = c.post(f"/v1/sessions/{sid}/plates", json={"pattern": pattern, "frames": shot.frame_range,
                                                       "layer": "specular"})
        assert r.status_code == 400 and "no layer 'specular'" in r.json()["detail"], r.text
        r = c.post(f"/v1/sessions/{sid}/plates", json={"pattern": pattern, "frames": shot.frame_range,
                                                       "layer": "diffuse"})
        assert r.status_code == 200, r.text
        assert r.json()["plates"]["layer"] == "diffuse"
        assert c.get(f"/v1/sessions/{sid}/plates").json()["layer"] == "diffuse"
        assert c.put(f"/v1/sessions/{sid}/keys/{shot.first_frame}",
                     json=shot.truth_dict(shot.first_frame)).status_code == 200
        assert c.post(f"/v1/sessions/{sid}/solves", json={"levels": [64]}).status_code == 202
        spec = ShotSpec.from_dict(c.app.state.service.backend.tasks[0][0].spec)
        assert spec.layer == "diffuse" and ShotSpec.from_dict(spec.to_dict()) == spec
        # the plates the worker reads from that spec are the diffuse layer, i.e. the original plates
        seq = PlateSequence(spec.plates, list(spec.frames), spec.colorspace, layer=spec.layer)
        for f in shot.frames:
            assert np.array_equal(seq.read_rgb(f), rgb[f])


def test_uploaded_layered_plates(tmp_path, layered, monkeypatch):
    root, shot, _, paths, _ = layered
    f0, f1 = shot.frames[:2]
    with inprocess_client(monkeypatch, tmp_path / "d", allow_roots=[root]) as c:
        sid = _session(c, shot, "up")
        r = c.put(f"/v1/sessions/{sid}/plates/{f0}", params={"ext": "exr"}, content=paths[f0].read_bytes())
        assert r.status_code == 400 and "'albedo', 'diffuse'" in r.json()["detail"], r.text
        r = c.put(f"/v1/sessions/{sid}/plates/{f0}", params={"ext": "exr", "layer": "diffuse"},
                  content=paths[f0].read_bytes())
        assert r.status_code == 200 and r.json()["plates"]["layer"] == "diffuse", r.text
        r = c.put(f"/v1/sessions/{sid}/plates/{f1}", params={"ext": "exr", "layer": "albedo"},
                  content=paths[f1].read_bytes())
        assert r.status_code == 400 and "differs" in r.json()["detail"], r.text
        r = c.put(f"/v1/sessions/{sid}/plates/{f1}", params={"ext": "exr", "layer": "diffuse"},
                  content=paths[f1].read_bytes())
        assert r.status_code == 200 and r.json()["plates"]["count"] == 2, r.text
        r = c.put(f"/v1/sessions/{sid}/plates/{f1}", params={"ext": "exr", "layer": ".bad"},
                  content=paths[f1].read_bytes())
        assert r.status_code == 422, r.text

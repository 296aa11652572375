"""Synthetic shots: plates of a rig in smooth motion rendered by pyrender, with the truth beside them.

A shot folder holds::

    plates/plate.####.exr   float RGB plates (linear), one per frame
    camera.json             the camera the tracker gets: deliberately off (focal length, position, rotation)
    camera_true.json        the camera the plates were rendered with
    truth.json              every control at every frame, in the result-JSON format of DESIGN.md
    key.json                the true controls of the first frame (params JSON)
    key_camera.json         the first frame keyed through camera.json, as an artist keys: the true expression
                            controls, with the head's rigid controls set so the mesh lines up with the plate
                            through the tracker's (wrong) camera (see `key_through_camera`)
    head.glb + rig.json     the generated head (rig.json adds the rigid controls and the pivot), or for a
                            given rig file, rig.json only when rigid controls were added to it (else the
                            manifest names the file)
    albedo.exr              the texture the plates were rendered with (glTF UV layout)
    shot.json               manifest: files, frames, moving controls, lights, calibration error, settings
    views/NAME/             with `views`: another camera's view of the same performance under the same lights
                            (plates/, camera.json, camera_true.json as above)
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from primitex.camera import Camera, CameraFile, Distortion, camera_to_dict, look_at
from primitex.plates import PlateSequence, read_image, write_image
from primitex.rig import load_rig, save_gltf, save_rig_json
from primitex.rig.model import Param, Rig
from primitex.synth.albedo import skin_albedo
from primitex.synth.head import RIGID_CONTROLS, make_head

FPS = 24.0
LIGHTINGS = ("drift", "world-key", "side-moving")
PLATE_PATTERN = "plates/plate.####.{ext}"
MAIN_VIEW = "main"  # the shot's own camera (the root folder's files)
Progress = Callable[[int, int], None]


@dataclass
class ShotView:
    """Another camera's view of a shot: its plates and cameras (true and perturbed), `yaw_deg` around the head."""

    name: str
    yaw_deg: float
    plate_pattern: str
    plates: dict[int, Path]
    camera: CameraFile
    camera_true: CameraFile
    camera_path: Path
    camera_true_path: Path


@dataclass
class Shot:
    """A synthetic shot on disk: its files, rig, per-frame truth and cameras (true and perturbed)."""

    root: Path
    frames: list[int]
    rig: Rig
    rig_path: Path  # the rig file to track with
    plate_pattern: str  # e.g. "<root>/plates/plate.####.exr"
    plates: dict[int, Path]
    camera: CameraFile  # perturbed: what a tracker is given
    camera_true: CameraFile
    camera_path: Path
    camera_true_path: Path
    truth_path: Path
    key_path: Path
    albedo_path: Path
    manifest_path: Path
    truth: dict[int, np.ndarray]  # frame -> control vector in rig.param_names order
    moving: list[str] = field(default_factory=list)
    lights: dict[int, Any] = field(default_factory=dict)  # frame -> render.Light
    calibration_error: dict[str, Any] = field(default_factory=dict)
    key_camera_path: Path | None = None  # the first frame keyed through `camera` (key_through_camera)
    key_camera: np.ndarray | None = None
    views: dict[str, ShotView] = field(default_factory=dict)  # the other cameras' views (make_shot's `views`)

    @property
    def first_frame(self) -> int:
        """The first frame number (the key frame)."""
        return self.frames[0]

    @property
    def last_frame(self) -> int:
        """The last frame number."""
        return self.frames[-1]

    @property
    def frame_range(self) -> str:
        """The frames as a range string, e.g. '1001-1024'."""
        return f"{self.frames[0]}-{self.frames[-1]}"

    def truth_dict(self, frame: int) -> dict[str, float]:
        """The true controls of `frame` as a params dict."""
        return self.rig.params_to_dict(self.truth[frame])


def make_shot(out_dir: str | Path, rig: Rig | str | Path | None = None, n_frames: int = 24, first_frame: int = 1001,
              resolution: tuple[int, int] = (1280, 720), n_moving: int = 12, rigid_motion: bool = True,
              focal_error: float = 0.03, position_error_m: float = 0.005, rotation_error_deg: float = 0.5,
              light_drift: float = 0.2, noise_sigma: float = 0.01, seed: int = 0, plate_ext: str = "exr",
              albedo_size: int = 2048, progress: bool | Progress | None = None,
              flat: bool = False, plate_dtype: str | None = None, head_speed_deg: float | None = None,
              lighting: str = "drift", plate_bits: int | None = None, jaw_open: float | None = None,
              distortion: Distortion | dict[str, Any] | None = None, lens_supersample: int = 2,
              views: Sequence[tuple[str, float]] | None = None, animate: Sequence[str] = (), bursts: Sequence[str] = (),
              view_calibration: str = "rig") -> Shot:
    """Render a synthetic shot into `out_dir` (see the module docstring for the files) and return it.

    `progress`: a callable (frames done, total), or True for a tqdm bar. `flat`: unlit plates (the albedo
    as seen, no lighting). `plate_dtype`: e.g. "half" for half-float EXR plates (default float32).

    Natural shots (the tracking benchmark): `head_speed_deg` turns the head at up to that many degrees a
    frame in yaw (with pitch, roll and a few millimetres of translation; 0 keeps it still) instead of the
    gentle default sway; `lighting` is "drift" (a key light whose intensity and direction drift),
    "world-key" (one key light fixed in the world: the shading moves over a turning face) or "side-moving"
    (a side light fixed in the world plus a second light that travels around the face); `plate_bits` 8
    quantises the plates as an 8-bit sRGB file would; `jaw_open` makes a `jawOpen` control (when the rig
    has one) open to that value during the shot.

    `distortion` (a camera.Distortion or a camera JSON "distortion" object, e.g. {"k1": -0.2}) renders
    distorted plates through that lens (synth/lens.py: a pinhole render `lens_supersample` times finer,
    warped) and writes it into both camera files; the random draws do not depend on it, so a shot with and
    one without are the same shot through two lenses.

    `views`: more cameras of the same performance under the same lights, as (name, yaw in degrees): each is
    the shot's true camera turned that far about the vertical through the face and goes into views/NAME/
    (an entry ("main", 0) stands for the shot's own camera). `view_calibration` "rig": the views' camera
    files are off together, as a calibrated rig's are (the main camera's error moves the whole rig, the
    focal error is the same); "independent": each view's file has its own error. The main view's files and
    random draws do not depend on either.

    `animate`: expression controls that move in any case, besides the `n_moving` drawn ones (their curves
    drawn apart, so the rest of the shot is the one without them). `bursts`: expression controls that rest
    at their lower bound at both ends of the shot and rise once in between (a blink, a passing smile: what
    keys at rest do not show), their bumps drawn apart too; a drawn control named here gets the bump instead.
    """
    extra = _extra_views(views)
    if lighting not in LIGHTINGS:
        raise ValueError(f"lighting must be one of {', '.join(LIGHTINGS)}, got {lighting!r}")
    t_start = time.perf_counter()
    if n_frames < 1:
        raise ValueError(f"n_frames must be at least 1, got {n_frames}")
    root = Path(out_dir)
    root.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    frames = list(range(first_frame, first_frame + n_frames))
    ext = plate_ext.lstrip(".").lower()

    # ---- rig -------------------------------------------------------------------------------------
    rig_obj, rig_path = _prepare_rig(root, rig, rigid_motion)

    # ---- albedo, camera, motion, lights -------------------------------------------------------------
    albedo = skin_albedo(albedo_size, seed=seed)
    albedo_path = write_image(root / "albedo.exr", albedo)
    cam_true = _shot_camera(rig_obj, resolution, rng)
    if distortion is not None:
        lens = distortion if isinstance(distortion, Distortion) else Distortion.from_dict(distortion, "distortion")
        cam_true = replace(cam_true, distortion=lens)
    true_file = CameraFile(camera_to_dict(cam_true, (36.0, 36.0 * resolution[1] / resolution[0])))
    cam_file, calib = _perturb_camera(true_file, focal_error, position_error_m, rotation_error_deg, rng)
    moving, truth = _motion(rig_obj, n_frames, n_moving, rigid_motion, rng, head_speed_deg, jaw_open,
                            _animate_index(rig_obj, animate), seed, _animate_index(rig_obj, bursts))
    lights = _lights(cam_true, n_frames, light_drift, rng, lighting)
    if view_calibration not in ("rig", "independent"):
        raise ValueError(f"view_calibration must be 'rig' or 'independent', got {view_calibration!r}")
    shot_views, view_cams, view_calib = _make_views(root, rig_obj, cam_true, true_file, extra, ext, frames,
                                                    focal_error, position_error_m, rotation_error_deg, seed,
                                                    (cam_file, calib) if view_calibration == "rig" else None)

    camera_path, camera_true_path = root / "camera.json", root / "camera_true.json"
    cam_file.save(camera_path)
    true_file.save(camera_true_path)
    truth_by_frame = {f: truth[i] for i, f in enumerate(frames)}
    truth_path = root / "truth.json"
    _write_json(truth_path, {"params": rig_obj.param_names,
                             "frames": {str(f): rig_obj.params_to_dict(th) for f, th in truth_by_frame.items()}})
    key_path = root / "key.json"
    _write_json(key_path, rig_obj.params_to_dict(truth[0]))
    key_camera = key_through_camera(rig_obj, truth[0], cam_file, true_file, frames[0])
    _write_json(root / "key_camera.json", rig_obj.params_to_dict(key_camera))

    # ---- plates ----------------------------------------------------------------------------------
    from primitex.synth.render import PlateRenderer  # pyrender is imported only when plates are made

    pattern = str(root / PLATE_PATTERN.format(ext=ext))
    seq = PlateSequence(pattern, frames)
    plates = {f: seq.path(f) for f in frames}
    renderer = PlateRenderer(rig_obj, albedo, resolution, supersample=lens_supersample)
    noise_rng = np.random.default_rng(rng.integers(2**63))
    view_noise = [np.random.default_rng([seed, 1000 + i]) for i in range(len(extra))]
    report = _progress(progress, n_frames)
    t_render = 0.0
    # EXR encoding (OpenImageIO, outside the GIL) overlaps the next render; at most two plates wait
    with ThreadPoolExecutor(max_workers=2) as pool:
        pending: list[Future[Path]] = []
        done = 0

        def finish_one() -> None:
            nonlocal done
            pending.pop(0).result()
            done += 1
            report(done)

        try:
            for i, f in enumerate(frames):
                t0 = time.perf_counter()
                img = renderer.render(truth[i], cam_true, light=lights[i], flat=flat, noise=noise_sigma,
                                      rng=noise_rng)
                if plate_bits:
                    img = quantise_srgb(img, plate_bits)
                t_render += time.perf_counter() - t0
                pending.append(pool.submit(write_image, plates[f], img, plate_dtype))
                for j, view in enumerate(shot_views.values()):
                    vimg = renderer.render(truth[i], view_cams[j], light=lights[i], flat=flat, noise=noise_sigma,
                                           rng=view_noise[j])
                    if plate_bits:
                        vimg = quantise_srgb(vimg, plate_bits)
                    write_image(view.plates[f], vimg, plate_dtype)
                while len(pending) > 2 or (pending and pending[0].done()):
                    finish_one()
            while pending:
                finish_one()
        finally:
            renderer.close()
            report(-1)

    manifest = {
        "format": "primitex-synthetic-shot", "version": 1,
        "frames": [frames[0], frames[-1]], "fps": FPS, "resolution": list(resolution),
        "rig": _rel(rig_path, root), "plates": _rel(Path(pattern), root),
        "camera": "camera.json", "camera_true": "camera_true.json", "truth": "truth.json", "key": "key.json",
        "key_camera": "key_camera.json",
        "albedo": "albedo.exr", "moving": moving, "rigid_motion": bool(rigid_motion),
        "lights": {str(f): lights[i].to_dict() for i, f in enumerate(frames)},
        "calibration_error": calib,
        "settings": {"n_moving": n_moving, "focal_error": focal_error, "position_error_m": position_error_m,
                     "rotation_error_deg": rotation_error_deg, "light_drift": light_drift,
                     "noise_sigma": noise_sigma, "seed": seed, "albedo_size": albedo_size, "flat": bool(flat),
                     "plate_dtype": plate_dtype or "float32", "head_speed_deg": head_speed_deg,
                     "lighting": lighting, "plate_bits": plate_bits, "jaw_open": jaw_open,
                     "distortion": cam_true.distortion.to_dict() if cam_true.distortion is not None else None,
                     "lens_supersample": lens_supersample, "animate": list(animate),
                     "view_calibration": view_calibration},
        "timing_s": {"total": time.perf_counter() - t_start, "render": t_render},
    }
    if shot_views:
        manifest["views"] = [{"name": v.name, "yaw_deg": v.yaw_deg, "plates": _rel(Path(v.plate_pattern), root),
                              "camera": _rel(v.camera_path, root), "camera_true": _rel(v.camera_true_path, root),
                              "calibration_error": view_calib[v.name]} for v in shot_views.values()]
    manifest_path = root / "shot.json"
    _write_json(manifest_path, manifest)
    return Shot(root, frames, rig_obj, rig_path, pattern, plates, cam_file, true_file, camera_path, camera_true_path,
                truth_path, key_path, albedo_path, manifest_path, truth_by_frame, moving,
                {f: lights[i] for i, f in enumerate(frames)}, calib, root / "key_camera.json", key_camera,
                shot_views)


def _extra_views(views: Sequence[tuple[str, float]] | None) -> list[tuple[str, float]]:
    """make_shot's `views` less the main one, checked: names usable as folder names, once each."""
    out: list[tuple[str, float]] = []
    for entry in views or ():
        name, yaw = entry
        if name == MAIN_VIEW:
            if float(yaw) != 0.0:
                raise ValueError(f"the view {MAIN_VIEW!r} is the shot's own camera (yaw 0), got yaw {yaw}")
            continue
        if not isinstance(name, str) or not name or not all(c.isalnum() or c in "-_" for c in name):
            raise ValueError(f"view names are letters, digits, '-' and '_', got {name!r}")
        if any(name == n for n, _ in out):
            raise ValueError(f"view {name!r} given twice")
        out.append((name, float(yaw)))
    return out


def _make_views(root: Path, rig: Rig, cam_true: Camera, true_file: CameraFile, extra: list[tuple[str, float]],
                ext: str, frames: list[int], focal_error: float, position_error_m: float,
                rotation_error_deg: float, seed: int, rig_error: tuple[CameraFile, dict[str, Any]] | None = None
                ) -> tuple[dict[str, ShotView], list[Camera], dict[str, dict[str, Any]]]:
    """The other views' cameras (true and perturbed, saved under views/NAME/) and plate paths; `rig_error`
    (the main camera's file and error): the views' files are off as the main one is, moved with it."""
    out: dict[str, ShotView] = {}
    cams: list[Camera] = []
    calibs: dict[str, dict[str, Any]] = {}
    pivot = _face_pivot(rig, cam_true)
    for i, (name, yaw) in enumerate(extra):
        folder = root / "views" / name
        folder.mkdir(parents=True, exist_ok=True)
        turn = np.eye(4)
        turn[:3, :3] = _axis_angle(np.array([0.0, 1.0, 0.0]), np.radians(yaw))
        turn[:3, 3] = pivot - turn[:3, :3] @ pivot
        m = turn @ np.asarray(cam_true.world_from_camera, dtype=np.float64)
        d = dict(true_file.base)
        d["world_from_camera"] = m.tolist()
        vtrue = CameraFile(d)
        if rig_error is not None:  # the main camera's error moves the whole rig: D = perturbed @ true^-1
            main_file, main_calib = rig_error
            moved = np.asarray(main_file.base["world_from_camera"], dtype=np.float64)
            delta = moved @ np.linalg.inv(np.asarray(true_file.base["world_from_camera"], dtype=np.float64))
            dv = dict(main_file.base)
            dv["world_from_camera"] = (delta @ m).tolist()
            vcam, calib = CameraFile(dv), {**main_calib, "with_rig": True}
        else:
            vcam, calib = _perturb_camera(vtrue, focal_error, position_error_m, rotation_error_deg,
                                          np.random.default_rng([seed, i + 1]))
        cam_path, true_path = folder / "camera.json", folder / "camera_true.json"
        vcam.save(cam_path)
        vtrue.save(true_path)
        pattern = str(folder / PLATE_PATTERN.format(ext=ext))
        seq = PlateSequence(pattern, frames)
        out[name] = ShotView(name, yaw, pattern, {f: seq.path(f) for f in frames}, vcam, vtrue, cam_path, true_path)
        cams.append(vtrue.camera())
        calibs[name] = calib
        (folder / "plates").mkdir(exist_ok=True)
    return out, cams, calibs


def _face_pivot(rig: Rig, cam: Camera) -> np.ndarray:
    """The point on the camera's axis at the depth of the face's centre: the other views turn about it."""
    v = rig.deform(rig.defaults())
    lo, hi = v.min(0), v.max(0)
    face = v[v[:, 2] >= lo[2] + 0.5 * (hi[2] - lo[2])]
    m = np.asarray(cam.world_from_camera, dtype=np.float64)
    pos, fwd = m[:3, 3], -m[:3, 2]
    return pos + fwd * float(np.dot(face.mean(0) - pos, fwd))


def load_shot(out_dir: str | Path) -> Shot:
    """Open a shot folder written by make_shot."""
    from primitex.synth.render import Light

    root = Path(out_dir)
    manifest_path = root / "shot.json"
    if not manifest_path.exists():
        raise FileNotFoundError(f"{root}: not a synthetic shot (no shot.json)")
    m = json.loads(manifest_path.read_text())
    rig_path = (root / m["rig"]).resolve() if not Path(m["rig"]).is_absolute() else Path(m["rig"])
    rig = load_rig(rig_path)
    first, last = m["frames"]
    frames = list(range(int(first), int(last) + 1))
    pattern = str(root / m["plates"])
    truth_doc = json.loads((root / m["truth"]).read_text())
    truth = {int(f): rig.params_from_dict(v) for f, v in truth_doc["frames"].items()}
    plates = dict(zip(frames, PlateSequence(pattern, frames).paths(), strict=True))
    return Shot(root, frames, rig, rig_path, pattern, plates,
                CameraFile.load(root / m["camera"]), CameraFile.load(root / m["camera_true"]), root / m["camera"],
                root / m["camera_true"], root / m["truth"], root / m["key"], root / m["albedo"], manifest_path, truth,
                list(m.get("moving", [])), {int(f): Light.from_dict(d) for f, d in m.get("lights", {}).items()},
                dict(m.get("calibration_error", {})), *_key_camera(root, m, rig), _load_views(root, m, frames))


def _load_views(root: Path, manifest: dict[str, Any], frames: list[int]) -> dict[str, ShotView]:
    """The other views a shot's manifest lists (none for a single-view shot)."""
    out = {}
    for v in manifest.get("views", []):
        pattern = str(root / v["plates"])
        plates = dict(zip(frames, PlateSequence(pattern, frames).paths(), strict=True))
        out[v["name"]] = ShotView(v["name"], float(v["yaw_deg"]), pattern, plates, CameraFile.load(root / v["camera"]),
                                  CameraFile.load(root / v["camera_true"]), root / v["camera"],
                                  root / v["camera_true"])
    return out


def _key_camera(root: Path, manifest: dict[str, Any], rig: Rig) -> tuple[Path | None, np.ndarray | None]:
    """The camera-consistent key of a shot folder, when it has one (shots made before it did not)."""
    name = manifest.get("key_camera")
    if not name or not (root / name).exists():
        return None, None
    return root / name, rig.params_from_dict(json.loads((root / name).read_text()))


def key_through_camera(rig: Rig, theta: np.ndarray, camera: CameraFile, camera_true: CameraFile,
                       frame: int | None = None) -> np.ndarray:
    """`theta` with its rigid controls re-fitted so the mesh, seen through `camera`, lands where the true
    pose lands through `camera_true`: the key an artist sets by lining the rig up with the plate.

    The expression controls stay as they are. With an exact camera it returns theta; with one a few
    millimetres or a few percent off, it moves (and for the focal length, brings nearer or further) the
    head so that it lines up with the plate anyway.
    """
    from scipy.optimize import least_squares

    rigid = np.flatnonzero(rig.is_rigid())
    if rigid.size == 0:
        return np.asarray(theta, dtype=np.float64).copy()
    target, _ = camera_true.camera(frame).project(rig.deform(theta))
    cam = camera.camera(frame)

    def residual(x: np.ndarray) -> np.ndarray:
        th = np.array(theta, dtype=np.float64)
        th[rigid] = x
        p, _ = cam.project(rig.deform(th))
        return (p - target).ravel()

    sol = least_squares(residual, np.asarray(theta, dtype=np.float64)[rigid], method="lm", x_scale="jac")
    out = np.array(theta, dtype=np.float64)
    out[rigid] = sol.x
    return out


def key_through_cameras(rig: Rig, theta: np.ndarray, pairs: Sequence[tuple[CameraFile, CameraFile]],
                        frame: int | None = None) -> np.ndarray:
    """`key_through_camera` for several views at once: the rigid controls that line the mesh up best (least
    squares over every view's pixels) through each (camera, camera_true) pair, as an artist keys with all
    the views in sight."""
    from scipy.optimize import least_squares

    rigid = np.flatnonzero(rig.is_rigid())
    if rigid.size == 0:
        return np.asarray(theta, dtype=np.float64).copy()
    mesh = rig.deform(theta)
    targets = [true.camera(frame).project(mesh)[0] for _, true in pairs]
    cams = [cam.camera(frame) for cam, _ in pairs]

    def residual(x: np.ndarray) -> np.ndarray:
        th = np.array(theta, dtype=np.float64)
        th[rigid] = x
        v = rig.deform(th)
        return np.concatenate([(cam.project(v)[0] - t).ravel() for cam, t in zip(cams, targets, strict=True)])

    sol = least_squares(residual, np.asarray(theta, dtype=np.float64)[rigid], method="lm", x_scale="jac")
    out = np.array(theta, dtype=np.float64)
    out[rigid] = sol.x
    return out


def load_albedo(shot: Shot) -> np.ndarray:
    """The albedo a shot was rendered with, (H, W, 3) float32."""
    return read_image(shot.albedo_path)[..., :3]


# ---- pieces -----------------------------------------------------------------------------------------
def _prepare_rig(root: Path, rig: Rig | str | Path | None, rigid_motion: bool) -> tuple[Rig, Path]:
    """The rig to render and the file that describes it (written here when it is not a file already)."""
    if rig is None:
        head = make_head()  # with its rigid controls even without rigid motion (they stay at 0)
        save_gltf(head, root / "head.glb")
        return head, save_rig_json(head, root / "rig.json", "head.glb")
    if isinstance(rig, Rig):
        r = _with_rigid(rig) if rigid_motion else rig
        save_gltf(r, root / "rig.glb")
        return r, save_rig_json(r, root / "rig.json", "rig.glb")
    src = Path(rig).resolve()
    r = load_rig(src)
    if not rigid_motion or r.rigid_index():
        return r, src
    r = _with_rigid(r)
    mesh, targets_dir = src, None
    if src.suffix.lower() == ".json":  # keep referring to the mesh that rig JSON names
        doc = json.loads(src.read_text())
        mesh = (src.parent / doc["mesh"]).resolve()
        if doc.get("targets_dir"):
            targets_dir = (src.parent / doc["targets_dir"]).resolve()
    return r, save_rig_json(r, root / "rig.json", mesh, targets_dir=targets_dir)


def _with_rigid(rig: Rig) -> Rig:
    """The rig with head_r*/head_t* controls added (those it lacks), pivot at a neck-ish point if it has none."""
    have = set(rig.rigid_index())
    names = set(rig.param_names)
    extra = [Param(n, -r, r, 0.0, rigid=k) for n, k, r in RIGID_CONTROLS if k not in have and n not in names]
    pivot = rig.pivot
    if not np.any(pivot):
        lo, hi = rig.vertices.min(0), rig.vertices.max(0)
        pivot = np.array([(lo[0] + hi[0]) / 2, lo[1] + 0.1 * (hi[1] - lo[1]), lo[2] + 0.25 * (hi[2] - lo[2])])
    return Rig(rig.vertices, rig.uvs, rig.faces, list(rig.target_names), rig.deltas, list(rig.params) + extra,
               pivot, dict(rig.face_groups), rig.name, rig.occluders)


def _shot_camera(rig: Rig, resolution: tuple[int, int], rng: np.random.Generator) -> Camera:
    """A 35-50 mm camera a little off-axis, the face (front half of the mesh) 60-70% of the frame height."""
    w, h = (int(v) for v in resolution)
    v = rig.deform(rig.defaults())
    lo, hi = v.min(0), v.max(0)
    v = v[v[:, 2] >= lo[2] + 0.5 * (hi[2] - lo[2])]  # the face: the front half in depth (no neck or skull)
    lo, hi = v.min(0), v.max(0)
    height = hi[1] - lo[1]
    focal_mm = float(rng.uniform(35.0, 50.0))
    fx = focal_mm / 36.0 * w
    frac = float(rng.uniform(0.6, 0.7))
    target = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, hi[2] - 0.35 * (hi[2] - lo[2])])
    dist = fx * height / (frac * h)
    yaw, pitch = np.radians(rng.uniform(-10.0, 10.0)), np.radians(rng.uniform(-4.0, 8.0))
    direction = np.array([np.sin(yaw) * np.cos(pitch), np.sin(pitch), np.cos(yaw) * np.cos(pitch)])
    for _ in range(4):  # set the distance so that the projected face is `frac` of the frame height
        cam = Camera(w, h, fx, fx, w / 2.0, h / 2.0, look_at(target + dist * direction, target))
        px, _ = cam.project(v)
        dist *= (px[:, 1].max() - px[:, 1].min()) / (frac * h)
    return Camera(w, h, fx, fx, w / 2.0, h / 2.0, look_at(target + dist * direction, target))


def _perturb_camera(true_file: CameraFile, focal_error: float, position_error_m: float, rotation_error_deg: float,
                    rng: np.random.Generator) -> tuple[CameraFile, dict[str, Any]]:
    """The camera file with its focal length off by focal_error (either sign), and position and rotation off."""
    d = dict(true_file.base)
    sign = float(rng.choice([-1.0, 1.0]))
    scale = 1.0 + sign * focal_error
    d["focal_length_mm"] = float(d["focal_length_mm"]) * scale
    m = np.array(d["world_from_camera"], dtype=np.float64)
    offset = _unit(rng.normal(size=3)) * position_error_m
    axis = _unit(rng.normal(size=3))
    rot = _axis_angle(axis, np.radians(rotation_error_deg))
    m[:3, :3] = rot @ m[:3, :3]  # rotate the camera about its own centre
    m[:3, 3] += offset
    d["world_from_camera"] = m.tolist()
    calib = {"focal_scale": scale, "position_offset_m": offset.tolist(), "rotation_axis": axis.tolist(),
             "rotation_deg": float(rotation_error_deg)}
    return CameraFile(d), calib


def quantise_srgb(img: np.ndarray, bits: int = 8) -> np.ndarray:
    """A linear image as an integer sRGB file of `bits` bits would give it back (quantised, clipped to 0..1)."""
    levels = float(2 ** int(bits) - 1)
    x = np.clip(np.asarray(img, dtype=np.float64), 0.0, 1.0)
    srgb = np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)
    q = np.round(srgb * levels) / levels
    lin = np.where(q <= 0.04045, q / 12.92, np.power((q + 0.055) / 1.055, 2.4))
    return lin.astype(np.float32)


def _head_turn(rig: Rig, theta: np.ndarray, n_frames: int, speed_deg: float, rng: np.random.Generator) -> None:
    """Rigid controls of a head turning at up to `speed_deg` a frame in yaw (in place): a sinusoidal turn
    of 15-20 degrees whose fastest point is near the first frame, pitch and roll at a third and a sixth of
    the yaw's speed, and 2-5 mm of translation."""
    if speed_deg <= 0:
        return
    k = np.arange(n_frames, dtype=np.float64)
    idx = rig.rigid_index()
    amp = float(rng.uniform(15.0, 20.0))
    omega = np.radians(speed_deg) / np.radians(amp)  # rad a frame: peak speed amp * omega
    phase = float(rng.uniform(-0.3, 0.3))
    sign = float(rng.choice([-1.0, 1.0]))
    parts = {"rotate_y": (amp, omega, phase, sign),
             "rotate_x": (amp / 3.0, omega, phase + rng.uniform(0.5, 1.5), float(rng.choice([-1.0, 1.0]))),
             "rotate_z": (amp / 6.0, omega * 0.7, phase + rng.uniform(0.5, 2.5), float(rng.choice([-1.0, 1.0])))}
    for kind, (a, w, ph, sg) in parts.items():
        if kind in idx:
            p = rig.params[idx[kind]]
            theta[:, idx[kind]] = np.clip(p.default + sg * a * np.sin(w * k + ph), p.min, p.max)
    for kind in ("translate_x", "translate_y", "translate_z"):
        if kind in idx:
            p = rig.params[idx[kind]]
            a = rng.uniform(0.002, 0.005)
            w = omega * rng.uniform(0.5, 1.0)
            theta[:, idx[kind]] = np.clip(p.default + a * np.sin(w * k + rng.uniform(0, 2 * np.pi)), p.min, p.max)


def _animate_index(rig: Rig, names: Sequence[str]) -> list[int]:
    """make_shot's `animate` as control indices (expression controls of the rig only)."""
    out = []
    for name in names:
        if name not in rig.param_names:
            raise ValueError(f"animate: the rig has no control {name!r}")
        j = rig.param_names.index(name)
        if rig.params[j].rigid is not None:
            raise ValueError(f"animate: {name!r} is a head control (rigid_motion moves those)")
        out.append(j)
    return out


def _motion(rig: Rig, n_frames: int, n_moving: int, rigid_motion: bool, rng: np.random.Generator,
            head_speed_deg: float | None = None, jaw_open: float | None = None, animate: Sequence[int] = (),
            seed: int = 0, bursts: Sequence[int] = ()) -> tuple[list[str], np.ndarray]:
    """Smooth control curves (T, P): n_moving expression controls as sums of low-frequency sinusoids; the
    head sways gently, or turns at `head_speed_deg` (see `_head_turn`); `jawOpen` opens to `jaw_open`;
    the controls `animate` (indices) move too, drawn from their own generator."""
    t = np.arange(n_frames) / FPS
    theta = np.tile(rig.defaults(), (n_frames, 1))
    expr = [j for j, p in enumerate(rig.params) if p.rigid is None]
    pick = sorted(rng.choice(expr, size=min(n_moving, len(expr)), replace=False).tolist()) if expr else []
    for j in pick:
        _curve(rig, theta, j, t, rng)
    extra = [j for j in dict.fromkeys(animate) if j not in pick]
    for j in extra:
        _curve(rig, theta, j, t, np.random.default_rng([seed, 77, j]))
    for j in dict.fromkeys(bursts):
        _burst(rig, theta, j, np.random.default_rng([seed, 91, j]))
    pick = sorted(set(pick + extra + list(bursts)))
    if jaw_open is not None and "jawOpen" in rig.param_names:
        j = rig.param_names.index("jawOpen")
        if j not in pick:
            pick = sorted(pick + [j])
        p = rig.params[j]
        f1, ph = rng.uniform(0.4, 0.8), rng.uniform(0, 2 * np.pi)
        opening = 0.5 * (1.0 - np.cos(2 * np.pi * f1 * t + ph))  # 0..1
        theta[:, j] = np.clip(p.min + float(jaw_open) * p.span * opening, p.min, p.max)
    if rigid_motion and head_speed_deg is not None:
        _head_turn(rig, theta, n_frames, float(head_speed_deg), rng)
    elif rigid_motion:
        amp_deg = {"rotate_x": (1.0, 3.0), "rotate_y": (2.0, 5.0), "rotate_z": (0.5, 2.0)}
        for kind, j in rig.rigid_index().items():
            p = rig.params[j]
            lo_a, hi_a = amp_deg.get(kind, (0.001, 0.004))  # translations: 1-4 mm
            amp = rng.uniform(lo_a, hi_a)
            f = rng.uniform(0.2, 0.6)
            ph = rng.uniform(0, 2 * np.pi)
            theta[:, j] = np.clip(p.default + amp * np.sin(2 * np.pi * f * t + ph), p.min, p.max)
    names = [rig.params[j].name for j in pick]
    if rigid_motion:
        names += [rig.params[j].name for j in sorted(rig.rigid_index().values())]
    return names, theta


def _burst(rig: Rig, theta: np.ndarray, j: int, rng: np.random.Generator) -> None:
    """Control j at its lower bound at both ends of the shot, rising once to 0.3-0.7 of its range in between."""
    p = rig.params[j]
    u = np.linspace(0.0, 1.0, len(theta))
    u0, u1, peak = rng.uniform(0.15, 0.35), rng.uniform(0.65, 0.85), rng.uniform(0.3, 0.7)
    inside = (u > u0) & (u < u1)
    theta[:, j] = p.min + p.span * peak * np.where(inside, np.sin(np.pi * (u - u0) / (u1 - u0)) ** 2, 0.0)


def _curve(rig: Rig, theta: np.ndarray, j: int, t: np.ndarray, rng: np.random.Generator) -> None:
    """Control j's curve over the times t: a sum of two low-frequency sinusoids inside its range."""
    p = rig.params[j]
    lo, span = p.min, p.span
    centre = rng.uniform(0.2, 0.5)
    amp = min(rng.uniform(0.15, 0.35), centre - 0.03, 0.85 - centre)
    f1, f2 = rng.uniform(0.3, 1.0), rng.uniform(0.8, 2.0)  # Hz
    w2 = rng.uniform(0.2, 0.5)
    ph1, ph2 = rng.uniform(0, 2 * np.pi, 2)
    g = (np.sin(2 * np.pi * f1 * t + ph1) + w2 * np.sin(2 * np.pi * f2 * t + ph2)) / (1 + w2)
    theta[:, j] = np.clip(lo + span * (centre + amp * g), p.min, p.max)


def _lights(cam: Camera, n_frames: int, drift: float, rng: np.random.Generator, lighting: str = "drift"
            ) -> list[Any]:
    """Per-frame lights: intensity (and ambient) drifting by `drift` over the shot, direction turning a few
    degrees ("drift"); or one key light fixed in the world ("world-key"); or a side light fixed in the world
    with a second light travelling 60-90 degrees around the face over the shot ("side-moving")."""
    from primitex.synth.render import Light

    if lighting != "drift":
        return _world_lights(cam, n_frames, rng, lighting)

    fwd = -np.asarray(cam.world_from_camera)[:3, 2]  # camera viewing direction
    right = np.asarray(cam.world_from_camera)[:3, 0]
    up = np.asarray(cam.world_from_camera)[:3, 1]
    d0 = _unit(fwd + rng.uniform(0.2, 0.5) * rng.choice([-1, 1]) * right - rng.uniform(0.3, 0.6) * up)
    axis = _unit(rng.normal(size=3))
    turn = np.radians(rng.uniform(2.0, 6.0))
    sign = float(rng.choice([-1.0, 1.0]))
    s = np.linspace(0.0, 1.0, n_frames) if n_frames > 1 else np.zeros(1)
    s = s * s * (3 - 2 * s)
    out = []
    for k in range(n_frames):
        gain = 1.0 + sign * drift * s[k]
        d = _axis_angle(axis, turn * s[k]) @ d0
        out.append(Light(tuple(d.tolist()), 1.8 * gain, 0.2 * gain))
    return out


def _world_lights(cam: Camera, n_frames: int, rng: np.random.Generator, lighting: str) -> list[Any]:
    """The "world-key" and "side-moving" set-ups of `_lights`."""
    from primitex.synth.render import Light

    m = np.asarray(cam.world_from_camera)
    fwd, right, up = -m[:3, 2], m[:3, 0], m[:3, 1]
    side = float(rng.choice([-1.0, 1.0]))
    if lighting == "world-key":
        d = _unit(fwd + side * rng.uniform(0.3, 0.6) * right - rng.uniform(0.3, 0.6) * up)
        return [Light(tuple(d.tolist()), 1.8, 0.2) for _ in range(n_frames)]
    key = _unit(fwd + side * rng.uniform(1.2, 2.0) * right - rng.uniform(0.1, 0.4) * up)  # from the side
    sweep = np.radians(rng.uniform(60.0, 90.0))
    start = _unit(fwd - side * 0.8 * right - 0.3 * up)
    s = np.linspace(0.0, 1.0, n_frames) if n_frames > 1 else np.zeros(1)
    out = []
    for k in range(n_frames):
        d = _axis_angle(up, side * sweep * s[k]) @ start  # travels around the face, towards the side light
        out.append(Light(tuple(key.tolist()), 1.4, 0.15, fill_direction=tuple(d.tolist()), fill_intensity=0.9))
    return out


def _progress(progress: bool | Progress | None, total: int) -> Callable[[int], None]:
    """A reporter called with frames done (and -1 at the end), from a callable, True (tqdm) or None."""
    if progress is None or progress is False:
        return lambda done: None
    if callable(progress):
        def call(done: int) -> None:
            if done >= 0:
                progress(done, total)
        return call
    from tqdm import tqdm

    bar = tqdm(total=total, desc="plates", unit="frame")

    def tick(done: int) -> None:
        if done < 0:
            bar.close()
        else:
            bar.update(done - bar.n)
    return tick


def _rel(path: Path, root: Path) -> str:
    try:
        return Path(path).resolve().relative_to(root.resolve()).as_posix()
    except ValueError:
        return str(Path(path).resolve())


def _unit(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


def _axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation matrix of `angle` radians about the unit `axis`."""
    return Rotation.from_rotvec(np.asarray(axis, dtype=np.float64) * angle).as_matrix()


def _write_json(path: Path, doc: Any) -> None:
    path.write_text(json.dumps(doc, indent=1) + "\n")

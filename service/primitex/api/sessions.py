"""Sessions: create (upload or reference), look up, delete; plates, keys, mask. Every check names what is wrong.

A session's files live in `DATA/sessions/ID/` (rig/, camera/, plates/, mask.*, previews/); referenced
inputs stay where they are and only their paths are kept. The rig of each session is loaded once and cached
(no GL here: the server process never renders).
"""

from __future__ import annotations

import json
import os
import re
import secrets
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import Any, BinaryIO

from .. import confine
from ..rig.model import Rig
from .files import UploadTooLarge, commit_temp, copy_stream_atomic, fsync_dir, remove_tree, sha256_file, sha256_text
from .security import ApiError, Roots, check_rig_refs
from .store import Store, now_iso
from .view_inputs import MAIN, need_inputs, views_of, with_inputs
from .view_inputs import what as in_view

RIG_EXTS = (".glb", ".gltf", ".json", ".obj")
FILE_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,199}$")
PLATE_EXT = re.compile(r"^[A-Za-z0-9]{1,10}$")
MASK_EXTS = ("png", "exr", "json", "tif", "tiff", "jpg", "jpeg")
MAX_FRAME = 10_000_000
MAX_REL_DEPTH = 8
SOLVE_TO_SESSION = {"queued": "queued", "running": "solving", "done": "done", "failed": "failed",
                    "cancelled": "cancelled", "interrupted": "interrupted"}


def canonical(o: Any) -> str:
    """Canonical JSON (sorted keys) for fingerprints."""
    return json.dumps(o, sort_keys=True, separators=(",", ":"))


def check_settings(settings: Any, what: str = "settings") -> dict[str, Any]:
    """Solve settings as a dict, checked against SolveSettings (400 naming unknown fields or bad values)."""
    from ..solve.jobs import settings_from_dict

    if settings is None:
        return {}
    if not isinstance(settings, dict):
        raise ApiError(400, f"{what} must be a JSON object of solve settings, e.g. {{\"max_nfev\": 6}}")
    try:
        settings_from_dict(settings)
    except (ValueError, TypeError) as exc:
        raise ApiError(400, f"{what}: {exc}") from None
    return dict(settings)


ID_FORM = re.compile(r"^s_[0-9a-f]{8}$")  # what _new_id makes


def check_name(name: str) -> str:
    """A new session's name; 400 for '.' and '..' (no URL can reach them) and for names of the form of an id
    (`s_` and 8 hex digits), so a name never shadows or aliases another session's id."""
    if name in (".", ".."):
        raise ApiError(400, f"name {name!r} is not allowed: clients normalise it out of URLs, so the session could "
                       "never be reached")
    if ID_FORM.match(name):
        raise ApiError(400, f"name {name!r} is not allowed: it has the form of a session id (s_ and 8 hex digits); "
                       "pick another name")
    return name


def _no_tmp(exc: BaseException, tmp: Path) -> str:
    """An error's text without the service's temporary file names (the caller names the upload)."""
    return str(exc).replace(f"cannot read {tmp}: ", "").replace(str(tmp), "the upload").replace(tmp.name, "the upload")


def _status_of(exc: BaseException) -> int:
    """403 when a read was refused for leaving the allowed roots (directly or as the cause), else 400."""
    return 403 if isinstance(exc, confine.OutsideRoots) or isinstance(exc.__cause__, confine.OutsideRoots) else 400


def safe_file_name(name: str | None, what: str) -> str:
    """A base file name for an upload; 400 for folders, '..' or odd characters."""
    raw = (name or "").replace("\\", "/")
    if "/" in raw or not FILE_NAME.match(raw) or raw in (".", ".."):
        raise ApiError(400, f"{what} file name {name!r} is not allowed: use a plain name of letters, digits, '.', "
                       "'_' and '-'")
    return raw


def safe_relative_path(name: str | None, what: str) -> str:
    """A relative upload path kept under the session's rig folder (e.g. `meshes/face.glb`, `targets/smile.obj`).

    Backslashes count as '/', and '.' or empty parts are dropped; 400 naming the file for an absolute path, a
    drive letter, a '..' part, a part that is not a plain name (letters, digits, '.', '_', '-', not starting
    with '.'), or more than MAX_REL_DEPTH parts.
    """
    raw = name or ""
    text = raw.replace("\\", "/")
    parts = [x for x in text.split("/") if x not in ("", ".")]

    def bad(why: str) -> ApiError:
        return ApiError(400, f"{what} file {raw!r} is not allowed: {why}")

    if text.startswith("/") or re.match(r"^[A-Za-z]:", text):
        raise bad("give a path relative to the rig file, not an absolute one")
    if ".." in parts:
        raise bad("'..' would leave the session's folder")
    if not parts:
        raise bad("the file name is empty")
    if len(parts) > MAX_REL_DEPTH:
        raise bad(f"at most {MAX_REL_DEPTH} folder levels")
    odd = [x for x in parts if not FILE_NAME.match(x)]
    if odd:
        raise bad(f"{odd[0]!r} is not a plain name of letters, digits, '.', '_' and '-' (not starting with '.')")
    return "/".join(parts)


def check_upload_layout(paths: Sequence[str], what: str = "rig_files") -> None:
    """400 when two uploads share a path, or one's path is a folder of another's (a file cannot be both)."""
    seen: set[str] = set()
    for p in paths:
        if p in seen:
            raise ApiError(400, f"{what}: file {p!r} is uploaded twice")
        seen.add(p)
    for p in paths:
        parts = p.split("/")
        for i in range(1, len(parts)):
            folder = "/".join(parts[:i])
            if folder in seen:
                raise ApiError(400, f"{what}: file {p!r} needs {folder!r} to be a folder, but {folder!r} is uploaded "
                               "as a file")


class Sessions:
    """Session records and their inputs."""

    def __init__(self, store: Store, roots: Roots, max_upload: int) -> None:
        self.store = store
        self.roots = roots
        self.max_upload = max_upload
        self._create_lock = threading.Lock()
        self._rigs: dict[str, Rig] = {}
        self._rig_lock = threading.Lock()
        self._doc_locks: dict[str, threading.RLock] = {}

    def locked(self, sid: str) -> threading.RLock:
        """The lock that serialises read-modify-writes of one session's doc (plates, mask, solves)."""
        with self._rig_lock:
            return self._doc_locks.setdefault(sid, threading.RLock())

    def read_roots(self, sid: str) -> list[str]:
        """The folders a session's inputs may be opened from: the allowed roots and the session's own folder."""
        return [*(str(r) for r in self.roots.roots), str(self.store.session_dir(sid).resolve())]

    # ---- lookup ---------------------------------------------------------------------------------------
    def get_row(self, ref: str) -> dict[str, Any]:
        """The session row for an id or a name; 404 when there is none."""
        row = self.store.session_row(ref)
        if row is None:
            raise ApiError(404, f"no session {ref!r}")
        return row

    def rig(self, sid: str, doc: dict[str, Any] | None = None) -> Rig:
        """The session's rig (loaded once)."""
        with self._rig_lock:
            rig = self._rigs.get(sid)
        if rig is None:
            from ..rig import load_rig
            from ..rig.model import RigError

            doc = doc or self.get_row(sid)["doc"]
            try:
                with confine.confined(self.read_roots(sid)):
                    rig = load_rig(doc["rig"]["path"])
            except (RigError, ValueError, OSError, KeyError) as exc:
                raise ApiError(_status_of(exc), f"the session's rig cannot be loaded: {exc}") from None
            with self._rig_lock:
                self._rigs[sid] = rig
        return rig

    def camera(self, sid: str, doc: dict[str, Any] | None = None) -> Any:
        """The session's camera file (a CameraFile), read under the session's roots."""
        from ..camera import CameraError, CameraFile

        doc = doc or self.get_row(sid)["doc"]
        try:
            with confine.confined(self.read_roots(sid)):
                return CameraFile.load(doc["camera"]["path"])
        except (CameraError, ValueError, OSError, KeyError) as exc:
            raise ApiError(_status_of(exc), f"the session's camera cannot be loaded: {exc}") from None

    def forget(self, sid: str) -> None:
        """Drop the cached rig of a deleted session."""
        with self._rig_lock:
            self._rigs.pop(sid, None)
            self._doc_locks.pop(sid, None)

    def view(self, row: dict[str, Any]) -> dict[str, Any]:
        """The Session object of docs/api.md."""
        sid, doc = row["id"], row["doc"]
        solves = self.store.solves(sid)
        latest = solves[0] if solves else None
        plates = doc.get("plates") or {}
        from ..plates import format_frames

        frames = plates.get("frames") or []
        return {
            "id": sid, "name": row["name"], "created": row["created"],
            "state": SOLVE_TO_SESSION.get(latest["state"], "idle") if latest else "idle",
            "rig": {k: doc["rig"][k] for k in ("source", "path", "params")},
            "camera": {k: doc["camera"][k] for k in ("source", "path", "resolution")},
            "plates": {"source": plates.get("source"), "pattern": plates.get("pattern"), "layer": plates.get("layer"),
                       "frames": format_frames(frames) if frames else None, "count": len(frames)},
            "keys": sorted(self.store.keys(sid)),
            "mask": bool(doc.get("mask")),
            "views": [MAIN, *views_of(doc)],
            "settings": doc.get("settings") or {},
            "progress": {"solved": latest["solved"] if latest else 0, "total": latest["total"] if latest else 0,
                         "solve_id": latest["id"] if latest else None},
            "last_event_id": self.store.last_event_id(sid),
            "error": latest.get("error") if latest else None,
        }

    # ---- create ---------------------------------------------------------------------------------------
    def _staging(self) -> Path:
        folder = self.store.root / "sessions" / f".staging-{secrets.token_hex(6)}"
        folder.mkdir(parents=True)
        return folder

    def create_upload(self, name: str, rig: tuple[str | None, BinaryIO],
                      rig_files: Sequence[tuple[str | None, BinaryIO]], camera: tuple[str | None, BinaryIO],
                      settings_text: str | None) -> tuple[dict[str, Any], bool]:
        """Create a session from uploaded files; (row, created). Same name + same inputs returns the old one."""
        check_name(name)
        settings = self._parse_settings_text(settings_text)
        rig_name = safe_file_name(rig[0], "rig")
        if Path(rig_name).suffix.lower() not in RIG_EXTS:
            raise ApiError(400, f"rig file {rig_name!r}: expected one of {', '.join(RIG_EXTS)}")
        cam_name = safe_file_name(camera[0] or "camera.json", "camera")
        extra = [(safe_relative_path(n, "rig_files"), f) for n, f in rig_files]
        check_upload_layout([rig_name, *(n for n, _ in extra)])
        staging = self._staging()
        try:
            sums = {}
            rig_root = (staging / "rig").resolve()
            for fname, fobj, sub in [(rig_name, rig[1], "rig"), *((n, f, "rig") for n, f in extra),
                                     (cam_name, camera[1], "camera")]:
                key = f"{sub}/{fname}"
                if key in sums:
                    raise ApiError(400, f"file {fname!r} is uploaded twice")
                dest = staging / sub / fname
                if sub == "rig" and not dest.resolve().is_relative_to(rig_root):
                    raise ApiError(400, f"rig_files file {fname!r} is not allowed: it would leave the session's folder")
                try:
                    sums[key] = copy_stream_atomic(fobj, dest, self.max_upload)
                except UploadTooLarge as exc:
                    raise ApiError(413, str(exc)) from None
            fingerprint = sha256_text(["upload", *(f"{k}={v}" for k, v in sorted(sums.items())), canonical(settings)])
            with self._create_lock:
                existing = self._existing(name, fingerprint)
                if existing is not None:
                    return existing, False
                rig_path = staging / "rig" / rig_name
                check_rig_refs(rig_path, staging / "rig")
                params, resolution = self._validate_inputs(rig_path, staging / "camera" / cam_name, [staging],
                                                           staging)
                sid = self._new_id()
                final = self.store.session_dir(sid)
                os.replace(staging, final)
                fsync_dir(final.parent)
                doc = {"rig": {"source": "upload", "path": str(final / "rig" / rig_name), "params": params},
                       "camera": {"source": "upload", "path": str(final / "camera" / cam_name),
                                  "resolution": resolution},
                       "plates": None, "mask": None, "settings": settings}
                return self._insert(sid, name, fingerprint, doc), True
        finally:
            if staging.exists():
                remove_tree(staging)

    def create_reference(self, name: str, rig_path: str, camera_path: str, settings: dict[str, Any] | None
                         ) -> tuple[dict[str, Any], bool]:
        """Create a session from files under an allowed root (paths kept, contents checked and fingerprinted)."""
        check_name(name)
        settings = check_settings(settings)
        rig = self.roots.check(rig_path, "rig_path")
        cam = self.roots.check(camera_path, "camera_path")
        for p, what in ((rig, "rig_path"), (cam, "camera_path")):
            if not p.is_file():
                raise ApiError(400, f"{what} {str(p)!r} is not a file")
        if rig.suffix.lower() not in RIG_EXTS:
            raise ApiError(400, f"rig_path {str(rig)!r}: expected one of {', '.join(RIG_EXTS)}")
        check_rig_refs(rig, self.roots)
        fingerprint = sha256_text(["reference", str(rig), sha256_file(rig), str(cam), sha256_file(cam),
                                   canonical(settings)])
        with self._create_lock:
            existing = self._existing(name, fingerprint)
            if existing is not None:
                return existing, False
            params, resolution = self._validate_inputs(rig, cam, self.roots.roots)
            sid = self._new_id()
            self.store.session_dir(sid).mkdir(parents=True, exist_ok=True)
            doc = {"rig": {"source": "reference", "path": str(rig), "params": params},
                   "camera": {"source": "reference", "path": str(cam), "resolution": resolution},
                   "plates": None, "mask": None, "settings": settings}
            return self._insert(sid, name, fingerprint, doc), True

    def _parse_settings_text(self, text: str | None) -> dict[str, Any]:
        if text is None or not text.strip():
            return {}
        try:
            doc = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ApiError(400, f"settings is not valid JSON ({exc})") from None
        return check_settings(doc)

    def _existing(self, name: str, fingerprint: str) -> dict[str, Any] | None:
        row = self.store.session_row(name)
        if row is None or row["name"] != name:
            return None
        if row["fingerprint"] != fingerprint:
            raise ApiError(409, f"session name {name!r} is taken by a session with other inputs (rig, camera or "
                           "settings); pick another name or delete that session")
        return row

    def _validate_inputs(self, rig_path: Path, cam_path: Path, roots: Sequence[Path], staging: Path | None = None
                         ) -> tuple[list[str], list[int]]:
        from ..camera import CameraError, CameraFile
        from ..rig import load_rig
        from ..rig.model import RigError

        def text(exc: BaseException) -> str:  # an upload's errors name the uploaded files, not the staging folder
            msg = str(exc)
            if staging is not None:
                for sub in ("rig", "camera"):
                    msg = msg.replace(f"{staging / sub}{os.sep}", "")
                msg = msg.replace(str(staging), "the upload")
            return msg

        with confine.confined(roots):
            try:
                rig = load_rig(rig_path)
            except (RigError, ValueError, OSError, KeyError) as exc:
                raise ApiError(_status_of(exc), f"rig {rig_path.name}: {text(exc)}") from None
            try:
                cams = CameraFile.load(cam_path)
            except (CameraError, ValueError, OSError, KeyError) as exc:
                raise ApiError(_status_of(exc), f"camera {cam_path.name}: {text(exc)}") from None
        cam = cams.camera(None)
        return list(rig.param_names), [int(cam.width), int(cam.height)]

    def _new_id(self) -> str:
        while True:
            sid = f"s_{secrets.token_hex(4)}"  # of ID_FORM, which no name may have
            if self.store.session_row(sid) is None:
                return sid

    def _insert(self, sid: str, name: str, fingerprint: str, doc: dict[str, Any]) -> dict[str, Any]:
        with self.store.transaction() as tx:
            tx.insert_session(sid, name, now_iso(), fingerprint, doc)
            tx.event(sid, "session.created", {"name": name})
        return self.get_row(sid)

    def cleanup_orphans(self) -> None:
        """Remove session folders with no row (a crash between the rename and the insert) and staging leftovers."""
        known = set(self.store.session_ids())
        folder = self.store.root / "sessions"
        for entry in folder.iterdir():
            if entry.is_dir() and (entry.name.startswith(".staging-") or entry.name not in known):
                remove_tree(entry)

    def delete_files(self, sid: str) -> None:
        """Remove the session's own folder (referenced files are never touched)."""
        remove_tree(self.store.session_dir(sid))
        self.forget(sid)

    # ---- plates ---------------------------------------------------------------------------------------
    def view_dir(self, sid: str, view: str | None = None) -> Path:
        """The folder of a view's uploaded files: the session's own for main, `views/NAME/` for the others."""
        folder = self.store.session_dir(sid)
        return folder if view is None or view == MAIN else folder / "views" / view

    def plate_path(self, sid: str, frame: int, ext: str, view: str | None = None) -> Path:
        """Where an uploaded plate of `frame` is kept (of the view `view`; None: main)."""
        return self.view_dir(sid, view) / "plates" / f"plate.{frame:04d}.{ext.lower()}"

    def plate_unchanged(self, row: dict[str, Any], frame: int, ext: str, sha: str, layer: str | None = None,
                        view: str | None = None) -> bool:
        """Whether the session (its view `view`) already holds exactly these bytes (same SHA-256, extension and
        layer) as `frame`'s plate."""
        plates = (need_inputs(row["doc"], view).get("plates")) or {}
        return (plates.get("source") == "upload" and plates.get("ext") == ext.lower()
                and plates.get("layer") == layer
                and (plates.get("sha") or {}).get(str(frame)) == sha and frame in (plates.get("frames") or [])
                and self.plate_path(row["id"], frame, ext, view).is_file())

    def put_plate(self, row: dict[str, Any], frame: int, ext: str, tmp: Path, sha: str,
                  layer: str | None = None, view: str | None = None) -> bool:
        """Commit one uploaded plate (a fsynced temp file) of the view `view` (None: main); True when it changed.
        Checks format, resolution and that it holds the colour channels of `layer` (multi-layer EXRs) or plain
        R, G, B."""
        from ..plates import PlateError, PlateLayerError, check_plate

        sid, doc = row["id"], row["doc"]
        inputs = need_inputs(doc, view)
        if not inputs.get("camera"):
            raise ApiError(400, in_view(view, f"plate {frame}: the view has no camera yet: give it one first"))
        ext = ext.lower()
        plates = inputs.get("plates") or None
        if plates is not None and plates.get("source") == "reference":
            raise ApiError(409, in_view(view, "this session's plates are referenced from shared storage; uploads "
                                        "cannot be mixed in"))
        if plates is not None and plates.get("ext") not in (None, ext):
            raise ApiError(400, in_view(view, f"plate {frame}: extension .{ext} differs from the session's "
                                              f".{plates['ext']} plates"))
        others = [f for f in (plates or {}).get("frames") or [] if f != frame]
        if others and (plates or {}).get("layer") != layer:
            raise ApiError(400, in_view(view, f"plate {frame}: layer {layer!r} differs from the session's other "
                                        f"plates' ({plates.get('layer')!r}): upload them all with one layer"))
        try:
            # every pixel, as the solve reads it: a NaN (or a layer that is not there) is refused now, not at solve time
            w, h = check_plate(tmp, layer)
        except PlateError as exc:
            if "NaN or infinite" in str(exc) or isinstance(exc, PlateLayerError):
                raise ApiError(400, in_view(view, f"plate {frame}: {exc}")) from None
            raise ApiError(400, in_view(view, f"plate {frame}: not an image OpenImageIO can read "
                                     f"({_no_tmp(exc, tmp)})")) from None
        except (OSError, RuntimeError, ValueError) as exc:
            raise ApiError(400, in_view(view, f"plate {frame}: not an image OpenImageIO can read "
                                     f"({_no_tmp(exc, tmp)})")) from None
        res = [int(w), int(h)]
        want = (plates or {}).get("resolution") or inputs["camera"]["resolution"]
        if res != list(want):
            where = "the session's other plates" if plates and plates.get("resolution") else "the camera"
            raise ApiError(400, in_view(view, f"plate {frame} is {w}x{h} but {where} "
                                     f"say{'s' if where == 'the camera' else ''} {want[0]}x{want[1]}"))
        folder = self.view_dir(sid, view) / "plates"
        path = self.plate_path(sid, frame, ext, view)
        if self.plate_unchanged(row, frame, ext, sha, layer, view):
            tmp.unlink(missing_ok=True)
            return False
        plates = dict(plates or {"source": "upload", "pattern": str(folder / f"plate.####.{ext}"), "frames": [],
                                 "ext": ext, "sha": {}, "colorspace": None})
        plates["layer"] = layer
        plates["frames"] = sorted(set(plates["frames"]) | {frame})
        plates["sha"] = {**plates.get("sha", {}), str(frame): sha}
        plates["resolution"] = res
        doc = with_inputs(doc, view, plates=plates)
        # the file and its row change together: if the row cannot be written (a full disk), the old file comes back
        backup = path.with_name(f".{path.name}.old{os.getpid()}") if path.exists() else None
        if backup is not None:
            os.link(path, backup)
        try:
            commit_temp(tmp, path)
            with self.store.transaction() as tx:
                tx.update_session_doc(sid, doc)
                tx.event(sid, "session.updated", {"what": "plates", "frame": frame, **_view_field(view)})
        except BaseException:
            if backup is not None:
                os.replace(backup, path)
                backup = None
            else:
                path.unlink(missing_ok=True)
            raise
        finally:
            if backup is not None:
                backup.unlink(missing_ok=True)
        return True

    def reference_plates(self, row: dict[str, Any], pattern: str, frames_spec: str, colorspace: str | None,
                         layer: str | None = None, view: str | None = None) -> None:
        """Point the session (its view `view`; None: main) at a plate pattern on shared storage; every frame must
        exist and be readable."""
        sid, doc = row["id"], row["doc"]
        inputs = need_inputs(doc, view)
        if not inputs.get("camera"):
            raise ApiError(400, in_view(view, "plates: the view has no camera yet: give it one first"))
        plates = self.check_plate_reference(pattern, frames_spec, colorspace, layer, inputs["camera"]["resolution"],
                                            view)
        with self.store.transaction() as tx:
            tx.update_session_doc(sid, with_inputs(doc, view, plates=plates))
            tx.event(sid, "session.updated", {"what": "plates", **_view_field(view)})

    def check_plate_reference(self, pattern: str, frames_spec: str, colorspace: str | None, layer: str | None,
                              resolution: Sequence[int], view: str | None = None) -> dict[str, Any]:
        """The plates doc of a referenced pattern, every frame checked (under the allowed roots, readable, of
        the camera's `resolution`); 400/403 naming the problem."""
        from ..plates import PlateError, PlateSequence, parse_frames

        def bad(text: str) -> ApiError:
            return ApiError(400, in_view(view, text))

        try:
            frames = parse_frames(frames_spec)
        except PlateError as exc:
            raise bad(f"frames: {exc}") from None
        if not frames:
            raise bad(f"frames {frames_spec!r} names no frame")
        pat = Path(pattern)
        folder = self.roots.check(pat.parent, in_view(view, "pattern folder"))
        if not folder.is_dir():
            raise bad(f"pattern folder {str(pat.parent)!r} is not a folder")
        try:
            seq = PlateSequence(folder / pat.name, frames, colorspace, roots=self.roots.roots, layer=layer)
        except PlateError as exc:
            raise bad(f"pattern: {exc}") from None
        if seq.literal:
            raise bad(f"pattern {pattern!r} has no frame token (####, %04d or @)")
        for f in frames:
            p = seq.path(f)
            if p.exists() and not p.resolve().is_relative_to(folder):
                self.roots.check(p, in_view(view, f"plate of frame {f}"))
        try:
            seq.check()
            w, h = seq.resolution
        except PlateError as exc:
            raise bad(f"plates: {exc}") from None
        if [w, h] != list(resolution):
            raise bad(f"plates are {w}x{h} but the camera says {resolution[0]}x{resolution[1]}")
        return {"source": "reference", "pattern": str(folder / pat.name), "frames": frames,
                "ext": pat.suffix.lstrip(".").lower(), "resolution": [w, h], "colorspace": colorspace, "sha": {},
                "layer": layer}

    # ---- keys and mask --------------------------------------------------------------------------------
    def put_key(self, row: dict[str, Any], frame: int, params: dict[str, float]) -> dict[str, float]:
        """Set a key after checking every control name and range against the rig."""
        import math

        sid = row["id"]
        rig = self.rig(sid, row["doc"])
        by_name = {p.name: p for p in rig.params}
        unknown = [k for k in params if k not in by_name]
        if unknown:
            raise ApiError(400, f"key {frame}: unknown control(s) {', '.join(map(repr, unknown))}; the rig has "
                           f"{len(by_name)} controls")
        for k, v in params.items():
            p = by_name[k]
            if not math.isfinite(float(v)):
                raise ApiError(400, f"key {frame}: control {k!r} is not finite")
            if not (p.min <= float(v) <= p.max):
                raise ApiError(400, f"key {frame}: control {k!r} = {v} is outside its range [{p.min}, {p.max}]")
        clean = {k: float(v) for k, v in params.items()}
        with self.store.transaction() as tx:
            tx.put_key(sid, frame, clean)
            tx.event(sid, "session.updated", {"what": "key", "frame": frame})
        return clean

    def delete_key(self, row: dict[str, Any], frame: int) -> None:
        """Remove a key; 404 when the frame has none."""
        with self.store.transaction() as tx:
            if not tx.delete_key(row["id"], frame):
                raise ApiError(404, f"frame {frame} has no key")
            tx.event(row["id"], "session.updated", {"what": "key", "frame": frame})

    def mask_unchanged(self, row: dict[str, Any], ext: str, sha: str, view: str | None = None) -> bool:
        """Whether the session's (its view's) mask is already exactly these bytes (same SHA-256) with this
        extension."""
        current = need_inputs(row["doc"], view).get("mask")
        if not current:
            return False
        path = Path(current)
        try:
            return path.suffix.lower() == f".{ext.lower()}" and path.is_file() and sha256_file(path) == sha
        except OSError:
            return False

    def put_mask(self, row: dict[str, Any], ext: str, tmp: Path, view: str | None = None) -> None:
        """Check a mask (image or mask JSON without image files) against the rig, then keep it (as the view
        `view`'s; None: the session's)."""
        from ..masks import MaskError, TextureMask

        sid, doc = row["id"], row["doc"]
        need_inputs(doc, view)
        ext = ext.lower()
        staged = tmp.with_name(f"{tmp.name}.{ext}")
        os.replace(tmp, staged)
        try:
            if ext == "json":
                try:
                    mdoc = json.loads(staged.read_text())
                except (UnicodeDecodeError, json.JSONDecodeError) as exc:
                    raise ApiError(400, in_view(view, f"mask JSON is not valid JSON ({exc})")) from None
                regions = mdoc.get("regions") if isinstance(mdoc, dict) else None
                if isinstance(regions, list) and any(isinstance(r, dict) and "image" in r for r in regions):
                    raise ApiError(400, in_view(view, "mask JSON: 'image' regions cannot be uploaded (they name "
                                                "files); upload the image itself as the mask"))
            try:
                TextureMask.load(staged, self.rig(sid, doc))
            except (MaskError, ValueError, OSError, RuntimeError) as exc:
                raise ApiError(400, in_view(view, f"mask: {exc}")) from None
            folder = self.view_dir(sid, view)
            folder.mkdir(parents=True, exist_ok=True)
            path = folder / f"mask.{ext}"
            for old in folder.glob("mask.*"):
                if old != path:
                    old.unlink(missing_ok=True)
            commit_temp(staged, path)
        finally:
            staged.unlink(missing_ok=True)
        with self.store.transaction() as tx:
            tx.update_session_doc(sid, with_inputs(doc, view, mask=str(path)))
            tx.event(sid, "session.updated", {"what": "mask", **_view_field(view)})

    def delete_mask(self, row: dict[str, Any], view: str | None = None) -> None:
        """Remove the mask (of the view `view`; None: the session's); 404 when there is none."""
        sid, doc = row["id"], row["doc"]
        inputs = need_inputs(doc, view)
        if not inputs.get("mask"):
            raise ApiError(404, in_view(view, "no mask") if view not in (None, MAIN) else "the session has no mask")
        Path(inputs["mask"]).unlink(missing_ok=True)
        with self.store.transaction() as tx:
            tx.update_session_doc(sid, with_inputs(doc, view, mask=None))
            tx.event(sid, "session.updated", {"what": "mask", **_view_field(view)})


def _view_field(view: str | None) -> dict[str, str]:
    """The `view` field of a session.updated event (none for main, so single-view events stay as they were)."""
    return {} if view is None or view == MAIN else {"view": view}

"""What a second camera can tell of the depth-weak controls at best: the geometric bound behind issue 17's targets.

For a solve limited by the plates' noise, the controls' covariance is (J^T J)^-1, J the image motion of the
face's points per control. This takes J as every vertex facing the camera moving on the image (2 rows each,
equal weight: no texture, no occlusion by the lips), for the benchmark's framing of the natural shot (its
true main camera, the key's controls), and reports for each placement of a second camera (or a third) the
standard deviation of each depth-weak control and of head_tz, and the RMSE over the depth-weak controls,
as a ratio to the main camera alone. A second camera like the first halves nothing by itself: doubling the
data gives 1/sqrt(2) = 0.71; what the placement adds beyond that is its geometry.

    python benchmarks/bench_views_bound.py [--seeds 0 1 2] [--rig auto|head|ict] [--json out.json]
"""

from __future__ import annotations

import argparse
import tempfile
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from bench_views import DEPTH_WEAK, weak_of
from report import print_table, write_rows
from rigs import pick_rig
from scipy.spatial.transform import Rotation

from primitex.camera import Camera
from primitex.rig.model import Rig
from primitex.synth.shot import make_shot

# the second cameras' placements: (name, [(yaw, pitch) in degrees about the face, one per extra camera])
PLACEMENTS: tuple[tuple[str, list[tuple[float, float]]], ...] = (
    ("the same camera again", [(0, 0)]), ("yaw 20", [(20, 0)]), ("yaw 40 (the benchmark's)", [(40, 0)]),
    ("yaw 60", [(60, 0)]), ("yaw 90", [(90, 0)]),
    ("below 40", [(0, -40)]), ("above 40", [(0, 40)]), ("yaw -40 and +40 (three cameras)", [(-40, 0), (40, 0)]),
)


def turned(cam: Camera, pivot: np.ndarray, yaw: float, pitch: float) -> Camera:
    """`cam` turned about `pivot`: yaw about the world's vertical, then pitch about the camera's own x axis."""
    m = np.asarray(cam.world_from_camera, dtype=np.float64)
    rot = Rotation.from_rotvec(np.radians(yaw) * np.array([0.0, 1.0, 0.0])) * \
        Rotation.from_rotvec(np.radians(pitch) * m[:3, 0])
    turn = np.eye(4)
    turn[:3, :3] = rot.as_matrix()
    turn[:3, 3] = pivot - turn[:3, :3] @ pivot
    return replace(cam, world_from_camera=turn @ m)


def image_jacobian(rig: Rig, theta: np.ndarray, cam: Camera, cols: list[int], step: float = 1e-3) -> np.ndarray:
    """d(image position)/d(control) of every vertex that faces `cam` at theta, (2 x vertices, controls)."""
    mesh = rig.deform(theta)
    facing = np.einsum("ij,ij->i", rig.vertex_normals(mesh), cam.position - mesh) > 0
    out = []
    for j in cols:
        hi, lo = theta.copy(), theta.copy()
        hi[j] += step
        lo[j] -= step
        d = (cam.project(rig.deform(hi))[0] - cam.project(rig.deform(lo))[0]) / (2 * step)
        out.append(d[facing].ravel())
    return np.array(out).T


def spreads(info: np.ndarray, idx: list[int]) -> np.ndarray:
    """The standard deviations of the controls `idx` under the information `info` (a tiny ridge for the
    directions no vertex sees)."""
    cov = np.linalg.pinv(info + 1e-9 * np.trace(info) / len(info) * np.eye(len(info)))
    return np.sqrt(np.diag(cov)[idx])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--rig", choices=("auto", "head", "ict"), default="auto")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    picked = pick_rig(args.rig)
    if picked is None:
        return 2
    rig_arg, rig_name = picked
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as tmp:
        for seed in args.seeds:
            shot = make_shot(Path(tmp) / f"seed{seed}", rig=rig_arg, n_frames=1, resolution=(640, 360), n_moving=12,
                             head_speed_deg=3.0, lighting="world-key", light_drift=0.0, jaw_open=0.8, seed=seed,
                             animate=weak_of(rig_arg))
            rig, names = shot.rig, shot.rig.param_names
            theta = shot.truth[shot.frames[0]]
            cols = list(range(len(names)))
            weak = [names.index(n) for n in DEPTH_WEAK if n in names]
            watch = weak + ([names.index("head_tz")] if "head_tz" in names else [])
            main_cam = shot.camera_true.camera(shot.frames[0])
            centre = rig.deform(theta).mean(axis=0)
            axis = np.asarray(main_cam.world_from_camera)[:3, 2]
            pivot = main_cam.position + axis * float(np.dot(centre - main_cam.position, axis))
            j_main = image_jacobian(rig, theta, main_cam, cols)
            info_main = j_main.T @ j_main
            alone = spreads(info_main, watch)
            weak_alone = float(np.sqrt(np.mean(alone[: len(weak)] ** 2)))
            for name, extra in PLACEMENTS:
                info = info_main.copy()
                for yaw, pitch in extra:
                    j = image_jacobian(rig, theta, turned(main_cam, pivot, yaw, pitch), cols)
                    info += j.T @ j
                sd = spreads(info, watch)
                row = {"seed": seed, "rig": rig_name, "placement": name,
                       "weak_ratio": float(np.sqrt(np.mean(sd[: len(weak)] ** 2))) / weak_alone}
                row.update({names[c]: float(s / a) for c, s, a in zip(watch, sd, alone, strict=True)})
                rows.append(row)
            print(f"seed {seed}: done", flush=True)
    watch_names = [n for n in (*DEPTH_WEAK, "head_tz") if rows and n in rows[0]]
    print_table([("seed", lambda r: str(r["seed"])), ("second camera", lambda r: r["placement"]),
                 ("depth-weak RMSE ratio", lambda r: f"{r['weak_ratio']:.2f}")]
                + [(n, lambda r, n=n: f"{r[n]:.2f}") for n in watch_names], rows)
    write_rows(args.json, rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Camera refinement: estimate a small correction of a roughly calibrated camera from the shot itself.

The paper tolerates calibration error because it compares textures, not images, but a camera off by a
few percent still biases the solve once the head moves: the key texture is sampled through the wrong
camera and that misregistration changes with pose. The error is observable, though: with the true
camera the key's texture and a later frame's texture agree far better than with the wrong one.

We solve jointly, with Levenberg-Marquardt on the compressed normal equations, for a camera correction
c = (omega, tau, kappa) — a rotation and translation in the camera's own frame and a log focal scale,
shared by all frames — and the controls of a few frames spread over the shot, against the key:

    world_from_camera' = world_from_camera @ [R(omega) | tau],   f' = f exp(kappa).

The texture Jacobian w.r.t. c comes from the same GPU samples as the control Jacobian: the plate
gradient in pixels times the derivative of the projection under a perturbation of the camera.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from ..camera import Camera, CameraFile
from .level import LevelData, texel_jacobian
from .metric import NormalEquations, Reference, accumulate, compress, texture_sigmas

N_CAM = 7
# typical sizes of the correction's parts (rad, m, log focal), for the prior and the report
CAM_SCALE = np.array([0.01, 0.01, 0.01, 0.005, 0.005, 0.005, 0.03])


@dataclass(frozen=True)
class CameraCorrection:
    """A camera correction: rotation vector (rad), translation (m) in the camera frame, log focal scale."""

    omega: tuple[float, float, float] = (0.0, 0.0, 0.0)
    tau: tuple[float, float, float] = (0.0, 0.0, 0.0)
    kappa: float = 0.0

    @classmethod
    def from_vector(cls, c: np.ndarray) -> CameraCorrection:
        return cls(tuple(map(float, c[:3])), tuple(map(float, c[3:6])), float(c[6]))

    def vector(self) -> np.ndarray:
        return np.array([*self.omega, *self.tau, self.kappa])

    def apply(self, cam: Camera) -> Camera:
        m = np.eye(4)
        m[:3, :3] = Rotation.from_rotvec(self.omega).as_matrix()
        m[:3, 3] = self.tau
        k = float(np.exp(self.kappa))
        return Camera(cam.width, cam.height, cam.fx * k, cam.fy * k, cam.cx, cam.cy,
                      np.asarray(cam.world_from_camera) @ m)

    def describe(self) -> dict[str, Any]:
        return {"rotation_deg": float(np.degrees(np.linalg.norm(self.omega))),
                "rotation_vector_rad": list(self.omega), "translation_m": list(self.tau),
                "focal_scale": float(np.exp(self.kappa))}


class CorrectedCameras:
    """A camera file seen through a correction (same interface as CameraFile.camera)."""

    def __init__(self, base: CameraFile, correction: CameraCorrection):
        self.base, self.correction = base, correction

    def camera(self, frame: int | None = None) -> Camera:
        return self.correction.apply(self.base.camera(frame))

    def to_dict(self) -> dict[str, Any]:
        from ..camera import camera_to_dict

        out = dict(self.base.to_dict())
        cam = self.camera()
        fixed = camera_to_dict(cam, tuple(self.base.base["filmback_mm"]))
        out.update({k: fixed[k] for k in ("focal_length_mm", "world_from_camera")})
        if self.base.frames:
            out["frames"] = {str(f): {**ov, **({"world_from_camera": (np.asarray(self.camera(f).world_from_camera)
                                                                        ).tolist()} if "world_from_camera" in ov
                                                 else {})}
                             for f, ov in self.base.frames.items()}
        return out


def camera_jacobian(cam: Camera, samples: np.ndarray, points: np.ndarray) -> np.ndarray:
    """dI/dc (N, 3, 7) at texel samples of world points `points` seen by `cam` (c at the current value)."""
    n = len(points)
    g = samples[:, 4:13].reshape(n, 3, 3).astype(np.float64)  # dI_c/dX (world)
    r_cw = cam.camera_from_world[:3, :3]
    g_cam = g @ r_cw.T  # dI/dp, p = camera coordinates
    p = cam.to_camera(points)
    d = -p[:, 2]
    out = np.empty((n, 3, N_CAM))
    out[:, :, 0:3] = np.cross(g_cam, p[:, None, :])  # dI/domega = g x p
    out[:, :, 3:6] = -g_cam  # dI/dtau
    a = g_cam[:, :, 0] * (d / cam.fx)[:, None]  # dI/dpx
    b = -g_cam[:, :, 1] * (d / cam.fy)[:, None]  # dI/dpy
    px = samples[:, 13].astype(np.float64)
    py = samples[:, 14].astype(np.float64)
    out[:, :, 6] = a * (px - cam.cx)[:, None] + b * (py - cam.cy)[:, None]
    return out


class CameraRefiner:
    """Joint LM over a camera correction and the controls of a few frames, against a key."""

    def __init__(self, tracker: Any, key_frame: int, key_theta: np.ndarray, frames: list[int], size: int,
                 prior_weight: float = 1e-3):
        self.t = tracker
        self.key_frame, self.key_theta = key_frame, np.asarray(key_theta, dtype=np.float64)
        self.frames = list(frames)
        self.size = size
        self.prior_weight = prior_weight
        self.data: LevelData = tracker._level(size)
        self.free = tracker.free
        self.plates: dict[int, np.ndarray] = {}
        self.sigma: dict[int, np.ndarray] = {}
        self.nfev = 0
        self._cache: tuple[bytes, np.ndarray, np.ndarray] | None = None

    def _pass(self, frame: int, theta: np.ndarray, cam: Camera) -> tuple[np.ndarray, np.ndarray]:
        proj = self.t.projector
        proj.set_plate(self.plates[frame], cam)
        proj.update(theta)
        s = proj.sample(self.data.texels, gradient=True).copy()
        pts = np.einsum("nc,ncd->nd", self.data.bary, proj.vertices[self.data.corners])
        return s, pts

    def normal_equations(self, c: np.ndarray, thetas: list[np.ndarray]) -> NormalEquations:
        """Joint normal equations over [c (7), theta_1[free], theta_2[free], ...]."""
        self.nfev += 1
        corr = CameraCorrection.from_vector(c)
        nf = len(self.free)
        total_n = N_CAM + nf * len(self.frames)
        ne = NormalEquations.zeros(total_n)
        cam_k = corr.apply(self.t.cameras.camera(self.key_frame))
        sk, pk = self._pass(self.key_frame, self.key_theta, cam_k)
        ref = Reference(sk[:, :3].astype(np.float64), sk[:, 3] > 0.5)
        dadc = camera_jacobian(cam_k, sk, pk)
        w = self.data.weights
        for i, (f, th) in enumerate(zip(self.frames, thetas, strict=True)):
            cam_f = corr.apply(self.t.cameras.camera(f))
            sf, pf = self._pass(f, th, cam_f)
            rgb, valid = sf[:, :3].astype(np.float64), sf[:, 3] > 0.5
            if f not in self.sigma:
                self.sigma[f] = texture_sigmas(ref.rgb, rgb, ref.valid & valid & (w > 0))
            jac = np.concatenate([camera_jacobian(cam_f, sf, pf) - dadc,
                                  texel_jacobian(self.t.rig, self.data, sf, th, self.free).astype(np.float64)], axis=2)
            part = accumulate(ref, rgb, valid, w, self.sigma[f], jac, self.t.settings.hidden_cost)
            idx = np.r_[np.arange(N_CAM), N_CAM + i * nf + np.arange(nf)]
            ne.jtj[np.ix_(idx, idx)] += part.jtj
            ne.jtr[idx] += part.jtr
            ne.cost += part.cost
            ne.n_valid += part.n_valid
            ne.n_seen += part.n_seen
        # a weak prior keeps directions the shot cannot see (e.g. focal vs depth) at the given camera
        lam = self.prior_weight * len(self.frames)
        inv2 = 1.0 / CAM_SCALE**2
        ne.jtj[np.arange(N_CAM), np.arange(N_CAM)] += lam * inv2
        ne.jtr[:N_CAM] += lam * c * inv2
        ne.cost += float(lam * np.sum(c * c * inv2))
        return ne

    def refine(self, thetas: dict[int, np.ndarray], max_nfev: int = 15
               ) -> tuple[CameraCorrection, dict[int, np.ndarray],
                                                                                 dict[str, Any]]:
        """Estimate the correction starting from controls `thetas` of self.frames; returns it and new controls."""
        from .track import ShotTracker  # noqa: F401  (type of self.t)

        for f in [self.key_frame, *self.frames]:
            theta = self.key_theta if f == self.key_frame else thetas[f]
            self.plates[f] = self.t.filtered_plate(f, theta)
        nf = len(self.free)
        span = np.maximum(self.t.rig.upper - self.t.rig.lower, 1e-9)[self.free]
        scale = np.r_[CAM_SCALE, np.tile(span, len(self.frames))]
        base = [np.asarray(thetas[f], dtype=np.float64) for f in self.frames]

        def unpack(x: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
            v = x * scale
            out = []
            for i, b in enumerate(base):
                th = b.copy()
                th[self.free] += v[N_CAM + i * nf: N_CAM + (i + 1) * nf]
                out.append(th)
            return v[:N_CAM], out

        def evaluate(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            key = x.tobytes()
            if self._cache is None or self._cache[0] != key:
                c, ths = unpack(x)
                ne = self.normal_equations(c, ths)
                ne.jtj = ne.jtj * np.outer(scale, scale)
                ne.jtr = ne.jtr * scale
                rt, jt = compress(ne)
                self._cache = (key, rt, jt)
            return self._cache[1], self._cache[2]

        x0 = np.zeros(N_CAM + nf * len(self.frames))
        r0 = evaluate(x0)[0]
        res = least_squares(lambda x: evaluate(x)[0], x0, jac=lambda x: evaluate(x)[1], method="lm",
                            x_scale="jac", ftol=1e-6, xtol=1e-6, max_nfev=max_nfev)
        c, ths = unpack(res.x)
        corr = CameraCorrection.from_vector(c)
        stats = {"frames": self.frames, "level": self.size, "evaluations": self.nfev,
                 "cost_before": float(r0 @ r0), "cost_after": float(2 * res.cost), **corr.describe()}
        return corr, dict(zip(self.frames, ths, strict=True)), stats

"""Small test meshes with known visibility: a cylinder-section face with a pyramid nose."""

from __future__ import annotations

import numpy as np

from primitex.camera import Camera, camera_from_dict, look_at
from primitex.rig.model import Param, Rig


def nosed_cylinder(n: int = 48, radius: float = 0.08, half_angle_deg: float = 110.0) -> Rig:
    """A cylinder section around +Y (faces outward, some of it facing away from a frontal camera)
    plus a 4-sided pyramid "nose" that hides part of the surface from oblique cameras.
    UVs: cylinder in u 0..0.6, the nose's four faces in separate cells of u 0.65..1."""
    a = np.radians(np.linspace(-half_angle_deg, half_angle_deg, n))
    y = np.linspace(0.1, -0.1, n)
    aa, yy = np.meshgrid(a, y)
    verts = np.stack([radius * np.sin(aa), yy, radius * np.cos(aa)], -1).reshape(-1, 3)
    u, v = np.meshgrid(np.linspace(0.01, 0.59, n), np.linspace(0.01, 0.99, n))
    uvs = np.stack([u, v], -1).reshape(-1, 2)
    faces = []
    for j in range(n - 1):
        for i in range(n - 1):
            p = j * n + i
            faces += [[p, p + n, p + 1], [p + 1, p + n, p + n + 1]]
    # pyramid nose: apex in front of the surface, base slightly inside it
    base_z, s = radius - 0.004, 0.025
    apex = np.array([0.0, 0.0, radius + 0.035])
    corners = np.array([[-s, s, base_z], [s, s, base_z], [s, -s, base_z], [-s, -s, base_z]])
    nv, nuv, nf = [], [], []
    cells = [(0.65, 0.02), (0.83, 0.02), (0.65, 0.3), (0.83, 0.3)]
    for k in range(4):
        c0, c1 = corners[k], corners[(k + 1) % 4]
        base = len(verts) + len(nv)
        nv += [c0, c1, apex]
        cu, cv = cells[k]
        nuv += [[cu, cv + 0.25], [cu + 0.15, cv + 0.25], [cu + 0.075, cv]]
        nf.append([base, base + 1, base + 2])
    verts = np.vstack([verts, nv])
    uvs = np.vstack([uvs, nuv])
    faces = np.array(faces + nf)
    # orient every face outward (away from the cylinder axis / the pyramid's base centre)
    fv = verts[faces]
    fn = np.cross(fv[:, 1] - fv[:, 0], fv[:, 2] - fv[:, 0])
    centre = fv.mean(1)
    out = centre.copy()
    out[:, 1] = 0
    nose = np.arange(len(faces)) >= len(faces) - 4
    out[nose] = centre[nose] - np.array([0.0, 0.0, base_z])
    flip = np.einsum("fk,fk->f", fn, out) < 0
    faces[flip] = faces[flip][:, ::-1]
    # one expression: the nose grows
    delta = np.zeros((1, len(verts), 3))
    delta[0, -4:] = 0.0
    delta[0, [len(verts) - 10, len(verts) - 7, len(verts) - 4, len(verts) - 1]] = [0, 0, 0.01]
    return Rig(verts, uvs, faces, ["noseLong"], delta, [Param("noseLong", targets={"noseLong": 1.0})],
               name="nosed_cylinder")


def oblique_camera(yaw_deg: float = 35.0, dist: float = 0.45, size: tuple[int, int] = (640, 480)) -> Camera:
    """A camera on a circle around +Y looking at the origin."""
    a = np.radians(yaw_deg)
    eye = np.array([dist * np.sin(a), 0.02, dist * np.cos(a)])
    return camera_from_dict({"resolution": list(size), "focal_length_mm": 50.0, "filmback_mm": [36.0, 27.0],
                             "world_from_camera": look_at(eye, np.zeros(3)).tolist()})


def assert_projection_jacobian_matches_differences(cam: Camera, pts: np.ndarray, rtol: float) -> None:
    """cam.projection_jacobian at `pts` equals central differences of cam.project (steps of 1e-6 m)."""
    jac = cam.projection_jacobian(pts)
    for k in range(3):
        e = np.zeros(3)
        e[k] = 1e-6
        fd = (cam.project(pts + e)[0] - cam.project(pts - e)[0]) / 2e-6
        np.testing.assert_allclose(jac[:, :, k], fd, rtol=rtol, atol=1e-3)

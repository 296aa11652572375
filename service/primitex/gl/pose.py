"""The pose buffer's layout (shaders/pose.glsl): one buffer per projector holding what a solver step changes.

The host writes it for steps it solves (Projector.update_on_gpu, the shadow pass, GramReducer.reduce);
lm.comp writes the same fields for the steps solved on the GPU (gl/lm.py). Offsets are in floats.
"""

from __future__ import annotations

import numpy as np

CLIP = 0  # mat4 clip_from_world
ROT = 16  # mat3 world from rest
TRANS = 25  # vec3
ORIGIN = 28  # vec3 pivot + trans
RIGID_Q = 32  # 8 x mat3
RIGID_V = 104  # 8 x vec3
WEIGHTS = 128  # the target weights
MAX_RIGID = 8


def n_floats(n_targets: int) -> int:
    """Floats in the pose buffer of a rig with `n_targets` morph targets."""
    return WEIGHTS + max(n_targets, 1)


def motion(rot: np.ndarray, trans: np.ndarray, pivot: np.ndarray) -> bytes:
    """The ROT..ORIGIN block (16 floats: rot column-major, trans, origin, a pad); X = rot (B - pivot) + pivot + t."""
    block = np.zeros(16, np.float32)
    block[0:9] = np.asarray(rot, np.float64).T.ravel()
    block[9:12] = trans
    block[12:15] = np.asarray(pivot) + np.asarray(trans)
    return block.tobytes()


def rigid_columns(rigid_q: np.ndarray, rigid_v: np.ndarray) -> bytes:
    """The RIGID_Q..WEIGHTS block (96 floats) for up to MAX_RIGID rigid columns."""
    nr = len(rigid_v)
    block = np.zeros(96, np.float32)
    if nr:
        block[: 9 * nr] = np.asarray(rigid_q, np.float64).transpose(0, 2, 1).ravel()  # column-major
        block[72: 72 + 3 * nr] = np.asarray(rigid_v).ravel()
    return block.tobytes()

"""primitex.rig: the rig model (controls -> vertices, dV/dparam), its loaders and validation.

`load_rig(path)` opens any rig file (.glb/.gltf, rig .json, .obj + targets folder); every loader
validates what it loads and raises `RigError` with a message naming the problem.
"""

from .gltf import load_gltf, load_gltf_animation, read_gltf, save_gltf
from .model import RIGID_KINDS, Param, Rig, RigError
from .obj import load_obj_set, read_obj_positions, save_obj, save_obj_set
from .rigjson import load_rig, load_rig_json, rig_json_dict, save_rig_json
from .validate import OverlapReport, uv_coverage, uv_islands, uv_overlap, uv_signed_area2, validate_rig

__all__ = [
    "RIGID_KINDS",
    "OverlapReport",
    "Param",
    "Rig",
    "RigError",
    "load_gltf",
    "load_gltf_animation",
    "load_obj_set",
    "load_rig",
    "load_rig_json",
    "read_gltf",
    "read_obj_positions",
    "rig_json_dict",
    "save_gltf",
    "save_obj",
    "save_obj_set",
    "save_rig_json",
    "uv_coverage",
    "uv_islands",
    "uv_overlap",
    "uv_signed_area2",
    "validate_rig",
]

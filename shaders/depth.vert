#version 430
// Shadow-map pass: the deformed mesh seen from the plate camera, through its lens (lens.glsl).
#include "mesh_common.glsl"
#include "pose.glsl"
#include "lens.glsl"
uniform mat4 camera_from_world;
uniform vec4 intrinsics;        // fx, fy, cx, cy
uniform vec2 plate_size;
out float view_depth;
void main() {
    uint tri = uint(gl_VertexID) / 3u;
    uint corner = uint(gl_VertexID) % 3u;
    vec3 p = vertex_position(corner_vertex(tri, corner));
    vec3 pc = (camera_from_world * vec4(p, 1.0)).xyz;
    view_depth = -pc.z;
    vec4 clip = pose_mat4(POSE_CLIP) * vec4(p, 1.0);
    if (lens_on) {
        // the plate's (distorted) pixel of the vertex, at the clip depth the matrix gives (clip.w is the
        // depth); row 0 on top as the matrix's flipped y has it
        clip.xy = (2.0 * camera_to_pixel(pc, intrinsics) / plate_size - 1.0) * clip.w;
    }
    gl_Position = clip;
}

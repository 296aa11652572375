#version 430
// The rig on the GPU: every vertex blended from its rest position and the weighted target deltas, then
// moved rigidly (X = rot (B - pivot) + pivot + trans). Only the pose (target weights and rigid motion,
// pose.glsl) changes per solver step; the positions land where the other passes pull them from.
layout(local_size_x = 64) in;

#include "pose.glsl"

layout(std430, binding = 0) writeonly buffer Positions { float positions[]; };
layout(std430, binding = 9) readonly buffer Rest { float rest[]; };        // [vertex][xyz]
layout(std430, binding = 10) readonly buffer Deltas { float deltas[]; };   // [target][vertex][xyz]

uniform uint n_vertices;
uniform uint n_targets;
uniform vec3 pivot;

void main() {
    uint v = gl_GlobalInvocationID.x;
    if (v >= n_vertices) return;
    uint o = 3u * v;
    vec3 b = vec3(rest[o], rest[o + 1u], rest[o + 2u]);
    for (uint k = 0u; k < n_targets; ++k) {
        float w = pose[POSE_WEIGHTS + k];
        if (w == 0.0) continue;
        uint d = (k * n_vertices + v) * 3u;
        b += w * vec3(deltas[d], deltas[d + 1u], deltas[d + 2u]);
    }
    vec3 x = pose_mat3(POSE_ROT) * (b - pivot) + pivot + pose_vec3(POSE_TRANS);
    positions[o] = x.x;
    positions[o + 1u] = x.y;
    positions[o + 2u] = x.z;
}

#version 430
// The shadow map rasterised in a compute shader (datacenter GPUs run little of the graphics pipeline):
// one thread per triangle tests the pixel centres of its bounding box and keeps, per pixel, the nearest
// linear camera depth with an atomic minimum on the depth's bits (positive floats order as their bits).
// The depth at a pixel centre is interpolated perspective-correctly (1/d is linear on the image), as the
// raster pass's `view_depth` varying is; edges are inclusive. shadow_resolve.comp turns the bits into the
// shadow map and resets them.
layout(local_size_x = 64) in;

#include "mesh_common.glsl"
#include "lens.glsl"

layout(r32ui, binding = 0) uniform coherent uimage2D nearest;   // float bits of the depth, 0xFFFFFFFF: none

uniform uint n_triangles;
uniform mat4 camera_from_world;
uniform vec4 intrinsics;        // fx, fy, cx, cy
uniform ivec2 plate_size;
uniform float near;             // points closer than this (metres) drop their triangle

void main() {
    uint tri = gl_GlobalInvocationID.x;
    if (tri >= n_triangles) return;
    vec2 p[3];
    float inv_d[3];
    for (uint k = 0u; k < 3u; ++k) {
        vec3 c = (camera_from_world * vec4(vertex_position(corner_vertex(tri, k)), 1.0)).xyz;
        float d = -c.z;
        if (d <= near) return;
        p[k] = camera_to_pixel(c, intrinsics);  // the plate's (distorted) pixels: a lens bends long edges,
                                                 // a mesh's short ones stay straight to well under a pixel
        inv_d[k] = 1.0 / d;
    }
    vec2 e1 = p[1] - p[0], e2 = p[2] - p[0];
    float area = e1.x * e2.y - e1.y * e2.x;
    if (area == 0.0) return;
    vec2 lo = min(p[0], min(p[1], p[2])), hi = max(p[0], max(p[1], p[2]));
    ivec2 a = max(ivec2(ceil(lo - 0.5)), ivec2(0));
    ivec2 b = min(ivec2(floor(hi - 0.5)), plate_size - 1);
    float inv_area = 1.0 / area;
    for (int y = a.y; y <= b.y; ++y) {
        for (int x = a.x; x <= b.x; ++x) {
            vec2 s = vec2(float(x) + 0.5, float(y) + 0.5);
            vec2 r = s - p[0];
            float l1 = (r.x * e2.y - r.y * e2.x) * inv_area;
            float l2 = (e1.x * r.y - e1.y * r.x) * inv_area;
            float l0 = 1.0 - l1 - l2;
            if (l0 < 0.0 || l1 < 0.0 || l2 < 0.0) continue;
            float depth = 1.0 / (l0 * inv_d[0] + l1 * inv_d[1] + l2 * inv_d[2]);
            imageAtomicMin(nearest, ivec2(x, y), floatBitsToUint(depth));
        }
    }
}

#version 430
// Primitex on a list of texels (the fixed UV raster of one pyramid level, or a subset of it): for each
// texel, rebuild its surface point from (triangle, barycentrics), project it into the plate, test frame,
// facing and shadow map, sample the plate with the texel's exact mip footprint, and write the colour,
// validity and the plate gradient pulled back to world space (dI_c/dX), all that the solver needs.
layout(local_size_x = 64) in;

#include "mesh_common.glsl"

struct Texel { uint tri; float b1; float b2; float pad; };
layout(std430, binding = 3) readonly buffer TexelList { Texel texels[]; };
// 16 floats per texel: rgb, valid, dI_r/dX (3), dI_g/dX (3), dI_b/dX (3), pixel x, pixel y, depth
layout(std430, binding = 4) writeonly buffer Samples { float samples[]; };

uniform sampler2D plate;
#include "visibility.glsl"
#include "lens.glsl"
uniform float plate_scale;
uniform float tex_size;         // T of the pyramid level the texels belong to
uniform uint n_texels;
uniform bool with_gradient;
uniform float grad_step;        // central-difference half step, in texels of the sampled mip level

void main() {
    uint i = gl_GlobalInvocationID.x;
    if (i >= n_texels) return;
    Texel t = texels[i];
    uint v0 = corner_vertex(t.tri, 0u), v1 = corner_vertex(t.tri, 1u), v2 = corner_vertex(t.tri, 2u);
    vec3 p0 = vertex_position(v0), p1 = vertex_position(v1), p2 = vertex_position(v2);
    vec2 q0 = vertex_uv(v0), q1 = vertex_uv(v1), q2 = vertex_uv(v2);
    float b0 = 1.0 - t.b1 - t.b2;
    vec3 x = b0 * p0 + t.b1 * p1 + t.b2 * p2;
    vec3 face_normal = cross(p1 - p0, p2 - p0);

    // the triangle's affine map uv -> world gives the texel footprint in the plate
    vec2 e1 = q1 - q0, e2 = q2 - q0;
    float det = e1.x * e2.y - e1.y * e2.x;
    vec3 dxdu = ((p1 - p0) * e2.y - (p2 - p0) * e1.y) / det;
    vec3 dxdv = ((p2 - p0) * e1.x - (p1 - p0) * e2.x) / det;
    mat3 r = mat3(camera_from_world);
    vec3 pc = (camera_from_world * vec4(x, 1.0)).xyz;
    float d = -pc.z;
    vec2 px = camera_to_pixel(pc, intrinsics);
    // d(pixel)/d(world) through the lens: rows jx, jy
    vec3 jcx, jcy;
    pixel_jacobian(pc, intrinsics, jcx, jcy);
    vec3 jx = transpose(r) * jcx;
    vec3 jy = transpose(r) * jcy;
    vec2 du = vec2(dot(jx, dxdu), dot(jy, dxdu)) / tex_size;  // plate pixels per texel step in u
    vec2 dv = vec2(dot(jx, dxdv), dot(jy, dxdv)) / tex_size;
    vec2 st = px / plate_size;
    vec3 rgb = textureGrad(plate, st, du / plate_size, dv / plate_size).rgb * plate_scale;

    bool valid = point_visible(x, face_normal, px, d, max(length(du), length(dv)));
    uint o = 16u * i;
    samples[o] = rgb.r; samples[o + 1u] = rgb.g; samples[o + 2u] = rgb.b;
    samples[o + 3u] = valid ? 1.0 : 0.0;
    samples[o + 13u] = px.x; samples[o + 14u] = px.y; samples[o + 15u] = d;
    if (with_gradient) {
        // central differences of the filtered plate over the texel's footprint (at least one pixel)
        vec2 h = grad_step * max(vec2(max(abs(du.x), abs(dv.x)), max(abs(du.y), abs(dv.y))), vec2(1.0));
        vec2 gdx = du / plate_size, gdy = dv / plate_size;
        vec2 hx = vec2(h.x / plate_size.x, 0.0), hy = vec2(0.0, h.y / plate_size.y);
        vec3 gx = (textureGrad(plate, st + hx, gdx, gdy).rgb - textureGrad(plate, st - hx, gdx, gdy).rgb)
                  * (plate_scale / (2.0 * h.x));
        vec3 gy = (textureGrad(plate, st + hy, gdx, gdy).rgb - textureGrad(plate, st - hy, gdx, gdy).rgb)
                  * (plate_scale / (2.0 * h.y));
        vec3 g_r = gx.r * jx + gy.r * jy, g_g = gx.g * jx + gy.g * jy, g_b = gx.b * jx + gy.b * jy;
        samples[o + 4u] = g_r.x; samples[o + 5u] = g_r.y; samples[o + 6u] = g_r.z;
        samples[o + 7u] = g_g.x; samples[o + 8u] = g_g.y; samples[o + 9u] = g_g.z;
        samples[o + 10u] = g_b.x; samples[o + 11u] = g_b.y; samples[o + 12u] = g_b.z;
    }
}

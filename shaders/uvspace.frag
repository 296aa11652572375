#version 430
// Project the plate into texture space: sample it (trilinear, footprint from the texel's own
// derivatives) where the surface point is inside the frame, faces the camera and is not behind the
// shadow map; alpha = validity. In jacobian mode also write the plate's gradient pulled back to world
// space (dI/dX per channel) and the texel's triangle and barycentrics (the fixed UV raster).
in vec3 world_pos;
in vec3 bary;
flat in vec3 face_normal;
flat in uint tri_id;

uniform sampler2D plate;        // RGB, mipmapped, row 0 = top of the image
#include "visibility.glsl"
#include "lens.glsl"
uniform bool jacobian_mode;
uniform float plate_scale;      // the plate texture holds values / plate_scale

layout(location = 0) out vec4 color_out;
layout(location = 1) out vec4 grad_r;
layout(location = 2) out vec4 grad_g;
layout(location = 3) out vec4 grad_b;
layout(location = 4) out vec4 raster_out;

void main() {
    vec3 pc = (camera_from_world * vec4(world_pos, 1.0)).xyz;
    float d = -pc.z;
    vec2 px = camera_to_pixel(pc, intrinsics);
    vec2 st = px / plate_size;
    // sample before any branch so the implicit derivatives (mip footprint) are defined everywhere
    vec3 rgb = texture(plate, st).rgb * plate_scale;
    vec2 dx = dFdx(st), dy = dFdy(st);

    float footprint = max(length(dx * plate_size), length(dy * plate_size));
    bool valid = point_visible(world_pos, face_normal, px, d, footprint);
    color_out = vec4(rgb, valid ? 1.0 : 0.0);
    if (jacobian_mode) {
        // central differences of the filtered plate at the texel's own footprint (>= 1 pixel)
        vec2 h = max(max(abs(dx), abs(dy)) * plate_size, vec2(1.0));
        vec2 hs = h / plate_size;
        float lod = textureQueryLod(plate, st).x;
        float k = plate_scale;
        vec3 gx = (textureLod(plate, st + vec2(hs.x, 0.0), lod).rgb
                   - textureLod(plate, st - vec2(hs.x, 0.0), lod).rgb) * (k / (2.0 * h.x));
        vec3 gy = (textureLod(plate, st + vec2(0.0, hs.y), lod).rgb
                   - textureLod(plate, st - vec2(0.0, hs.y), lod).rgb) * (k / (2.0 * h.y));
        // d(pixel)/d(camera point) (through the lens), then to world: J = Jc * R
        mat3 r = mat3(camera_from_world);
        vec3 jx, jy;
        pixel_jacobian(pc, intrinsics, jx, jy);
        vec3 wx = transpose(r) * jx;
        vec3 wy = transpose(r) * jy;
        grad_r = vec4(gx.r * wx + gy.r * wy, 0.0);
        grad_g = vec4(gx.g * wx + gy.g * wy, 0.0);
        grad_b = vec4(gx.b * wx + gy.b * wy, 0.0);
        raster_out = vec4(float(tri_id), bary.y, bary.z, 1.0);
    }
}

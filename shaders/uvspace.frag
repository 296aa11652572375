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
uniform sampler2D shadow_map;   // linear depth at plate resolution
uniform mat4 camera_from_world;
uniform vec4 intrinsics;        // fx, fy, cx, cy
uniform vec2 plate_size;        // width, height in pixels
uniform vec3 camera_pos;
uniform float min_cos;          // faces seen at a grazing angle below this cosine are invalid
uniform float bias_const;       // shadow bias in pixels' worth of metres
uniform float bias_slope;
uniform float edge_margin;      // pixels kept clear of the frame edge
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
    vec2 px = vec2(intrinsics.z + intrinsics.x * pc.x / d, intrinsics.w - intrinsics.y * pc.y / d);
    vec2 st = px / plate_size;
    // sample before any branch so the implicit derivatives (mip footprint) are defined everywhere
    vec3 rgb = texture(plate, st).rgb * plate_scale;
    vec2 dx = dFdx(st), dy = dFdy(st);

    vec3 n = normalize(face_normal);
    vec3 to_cam = camera_pos - world_pos;
    float cos_view = dot(n, to_cam) / max(length(to_cam), 1e-12);
    bool inside = d > 0.0 && all(greaterThanEqual(px, vec2(edge_margin)))
                  && all(lessThanEqual(px, plate_size - edge_margin));
    bool valid = inside && cos_view > min_cos;
    if (valid) {
        ivec2 pix = clamp(ivec2(floor(px)), ivec2(0), ivec2(plate_size) - 1);
        float occluder = texelFetch(shadow_map, pix, 0).r;
        float pixel_m = d / intrinsics.x;  // one pixel's width in metres at this depth
        float tan_a = sqrt(max(1.0 - cos_view * cos_view, 0.0)) / max(cos_view, 0.05);
        float bias = pixel_m * (bias_const + bias_slope * tan_a);
        valid = d <= occluder + bias;
    }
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
        // d(pixel)/d(camera point), then to world: J = Jc * R
        mat3 r = mat3(camera_from_world);
        vec3 jx = vec3(intrinsics.x / d, 0.0, intrinsics.x * pc.x / (d * d));
        vec3 jy = vec3(0.0, -intrinsics.y / d, -intrinsics.y * pc.y / (d * d));
        vec3 wx = transpose(r) * jx;
        vec3 wy = transpose(r) * jy;
        grad_r = vec4(gx.r * wx + gy.r * wy, 0.0);
        grad_g = vec4(gx.g * wx + gy.g * wy, 0.0);
        grad_b = vec4(gx.b * wx + gy.b * wy, 0.0);
        raster_out = vec4(float(tri_id), bary.y, bary.z, 1.0);
    }
}

// Visibility of a surface point in the plate, shared by the UV pass and the texel-list pass.
// A point is seen when it projects inside the frame, faces the camera, is not behind the shadow map
// (slope-scaled bias) and, with a guard band, has no depth discontinuity (silhouette or occluder edge)
// within `edge_guard` pixels: plate pixels there mix two surfaces, or surface and background, in
// proportions that change with every small motion, which biases the solve.
uniform sampler2D shadow_map;   // linear depth at plate resolution, row 0 = top
uniform mat4 camera_from_world;
uniform vec4 intrinsics;        // fx, fy, cx, cy
uniform vec2 plate_size;        // width, height in pixels
uniform vec3 camera_pos;
uniform float min_cos;          // faces seen at a grazing angle below this cosine are invalid
uniform float bias_const;       // shadow bias in pixel widths at the point's depth
uniform float bias_slope;       // extra bias per unit tan(view angle)
uniform float edge_margin;      // pixels kept clear of the frame edge
uniform float edge_guard;       // guard band around depth discontinuities, in pixels (0 = off)

float shadow_depth_at(vec2 px) {
    ivec2 pix = clamp(ivec2(floor(px)), ivec2(0), ivec2(plate_size) - 1);
    return texelFetch(shadow_map, pix, 0).r;
}

bool point_visible(vec3 x, vec3 face_normal, vec2 px, float d, float footprint_px) {
    vec3 n = normalize(face_normal);
    vec3 to_cam = camera_pos - x;
    float cos_view = dot(n, to_cam) / max(length(to_cam), 1e-12);
    bool inside = d > 0.0 && all(greaterThanEqual(px, vec2(edge_margin)))
                  && all(lessThanEqual(px, plate_size - edge_margin));
    if (!inside || cos_view <= min_cos) return false;
    float pixel_m = d / intrinsics.x;  // one pixel's width in metres at this depth
    float tan_a = sqrt(max(1.0 - cos_view * cos_view, 0.0)) / max(cos_view, 0.05);
    if (d > shadow_depth_at(px) + pixel_m * (bias_const + bias_slope * tan_a)) return false;
    if (edge_guard > 0.0) {
        float r = edge_guard + 0.5 * footprint_px;
        // on this surface the depth changes by about r pixels' width times tan(view angle)
        float tol = r * pixel_m * (2.0 + 2.0 * tan_a) + pixel_m * bias_const;
        const vec2 ring[8] = vec2[8](vec2(1.0, 0.0), vec2(0.7071068, 0.7071068), vec2(0.0, 1.0),
                                     vec2(-0.7071068, 0.7071068), vec2(-1.0, 0.0), vec2(-0.7071068, -0.7071068),
                                     vec2(0.0, -1.0), vec2(0.7071068, -0.7071068));
        for (int k = 0; k < 8; ++k) {
            if (abs(shadow_depth_at(px + r * ring[k]) - d) > tol) return false;
        }
    }
    return true;
}

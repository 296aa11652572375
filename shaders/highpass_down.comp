#version 430
// Plate high-pass, step 1 of 3 (solve/prefilter.py's log_highpass on the GPU): box-average log(plate) times
// the face mask, and the mask, over step x step blocks of the plate. Blocks are aligned to pixel (0, 0), and a
// block reaching past the plate's edge averages zeros there, as the numpy version's padding does.
layout(local_size_x = 8, local_size_y = 8) in;

uniform sampler2D plate;        // raw linear plate, row 0 = top
uniform sampler2D shadow_map;   // linear depth, FAR_AWAY where no surface: the face mask
layout(rgba32f, binding = 0) writeonly uniform image2D coarse;  // (sum log(I) m, sum m) / step^2
uniform int step;
uniform float eps;              // log floor of the plate

void main() {
    ivec2 cell = ivec2(gl_GlobalInvocationID.xy);
    ivec2 size = imageSize(coarse);
    if (cell.x >= size.x || cell.y >= size.y) return;
    ivec2 plate_size = textureSize(plate, 0);
    vec4 acc = vec4(0.0);
    for (int dy = 0; dy < step; ++dy) {
        for (int dx = 0; dx < step; ++dx) {
            ivec2 p = cell * step + ivec2(dx, dy);
            if (p.x >= plate_size.x || p.y >= plate_size.y) continue;
            float m = texelFetch(shadow_map, p, 0).r < 1.0e29 ? 1.0 : 0.0;
            vec3 l = log(max(texelFetch(plate, p, 0).rgb, vec3(eps)));
            acc += vec4(l * m, m);
        }
    }
    imageStore(coarse, cell, acc / float(step * step));
}

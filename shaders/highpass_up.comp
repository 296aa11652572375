#version 430
// Plate high-pass, step 3 of 3: the local mean log(plate) (blurred sum / blurred mask, per coarse cell) read
// back at full resolution by bilinear interpolation between cell centres, and subtracted from log(plate) on
// the face mask; 0 elsewhere. The result is the plate the solve samples.
layout(local_size_x = 8, local_size_y = 8) in;

uniform sampler2D plate;
uniform sampler2D shadow_map;
layout(rgba32f, binding = 0) readonly uniform image2D blurred;   // (blurred sum, blurred mask)
layout(rgba32f, binding = 1) writeonly uniform image2D filtered;
uniform int step;
uniform float eps;

vec3 local_mean(ivec2 cell) {
    vec4 b = imageLoad(blurred, cell);
    return b.rgb / max(b.a, 1.0e-3);
}

void main() {
    ivec2 p = ivec2(gl_GlobalInvocationID.xy);
    ivec2 size = imageSize(filtered);
    if (p.x >= size.x || p.y >= size.y) return;
    if (!(texelFetch(shadow_map, p, 0).r < 1.0e29)) {
        imageStore(filtered, p, vec4(0.0, 0.0, 0.0, 1.0));
        return;
    }
    ivec2 cells = imageSize(blurred);
    vec2 at = clamp((vec2(p) + 0.5) / float(step) - 0.5, vec2(0.0), vec2(cells - 1));
    ivec2 c0 = ivec2(floor(at));
    ivec2 c1 = min(c0 + 1, cells - 1);
    vec2 f = at - vec2(c0);
    vec3 top = mix(local_mean(c0), local_mean(ivec2(c1.x, c0.y)), f.x);
    vec3 bottom = mix(local_mean(ivec2(c0.x, c1.y)), local_mean(c1), f.x);
    vec3 low = mix(top, bottom, f.y);
    vec3 l = log(max(texelFetch(plate, p, 0).rgb, vec3(eps)));
    imageStore(filtered, p, vec4(l - low, 1.0));
}

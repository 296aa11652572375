#version 430
// The compute shadow pass's second half: the nearest depths' bits (shadow_raster.comp) into the shadow map
// (linear depth, far_away where no surface), and the bits reset for the next pass.
layout(local_size_x = 16, local_size_y = 16) in;

layout(r32ui, binding = 0) uniform coherent uimage2D nearest;
layout(r32f, binding = 1) uniform writeonly image2D shadow;

uniform ivec2 plate_size;
uniform float far_away;

void main() {
    ivec2 px = ivec2(gl_GlobalInvocationID.xy);
    if (any(greaterThanEqual(px, plate_size))) return;
    uint bits = imageLoad(nearest, px).r;
    imageStore(shadow, px, vec4(bits == 0xFFFFFFFFu ? far_away : uintBitsToFloat(bits)));
    imageStore(nearest, px, uvec4(0xFFFFFFFFu));
}

#version 430
// Plate high-pass, step 2 of 3: one axis of a separable Gaussian over the coarse grid, with the border
// reflected about the edge (the grid's last cell repeated, as scipy.ndimage's mode "reflect").
layout(local_size_x = 8, local_size_y = 8) in;

layout(rgba32f, binding = 0) readonly uniform image2D src;
layout(rgba32f, binding = 1) writeonly uniform image2D dst;
uniform int axis;               // 0: along x, 1: along y
uniform int radius;
uniform float weights[65];      // weights[radius + k] for offsets -radius..radius (sum 1)

int reflect_index(int i, int n) {
    int period = 2 * n;
    i = ((i % period) + period) % period;
    return i < n ? i : period - 1 - i;
}

void main() {
    ivec2 c = ivec2(gl_GlobalInvocationID.xy);
    ivec2 size = imageSize(src);
    if (c.x >= size.x || c.y >= size.y) return;
    vec4 acc = vec4(0.0);
    for (int k = -radius; k <= radius; ++k) {
        ivec2 q = c;
        if (axis == 0) q.x = reflect_index(c.x + k, size.x); else q.y = reflect_index(c.y + k, size.y);
        acc += weights[radius + k] * imageLoad(src, q);
    }
    imageStore(dst, c, acc);
}

#version 430
// The texture statistics the metric needs at a level's first evaluation, per reference q, over the texels
// both frames see (weights w squared): sum w^2, and per channel sum w^2 a, w^2 a^2, w^2 b, w^2 b^2.
// From them the solver takes each texture's sigma and the offset of the residual, with no read-back of
// the samples. Workgroup sums in shared memory; gram_sum.comp adds the workgroups.
layout(local_size_x = 256) in;

// MAX_REFS and N_STATS (w2, then (a, a2, b, b2) x 3 channels) come from gl/gram.py (STATS_DEFINES)

layout(std430, binding = 4) readonly buffer Samples { float samples[]; };      // texels.comp's 16 floats
layout(std430, binding = 6) readonly buffer Refs { vec4 refs[]; };             // [ref][texel]: a.rgb, weight
layout(std430, binding = 7) writeonly buffer Partials { float partials[]; };   // [group][ref][stat]

uniform uint n_texels;
uniform uint n_refs;

shared float sums[256];

void main() {
    uint tid = gl_LocalInvocationID.x;
    float acc[MAX_REFS][N_STATS];
    for (uint q = 0u; q < MAX_REFS; ++q)
        for (uint k = 0u; k < N_STATS; ++k) acc[q][k] = 0.0;
    for (uint i = gl_GlobalInvocationID.x; i < n_texels; i += gl_NumWorkGroups.x * 256u) {
        uint o = 16u * i;
        if (samples[o + 3u] <= 0.5) continue;
        vec3 b = vec3(samples[o], samples[o + 1u], samples[o + 2u]);
        for (uint q = 0u; q < MAX_REFS; ++q) {
            if (q >= n_refs) continue;
            vec4 ref = refs[q * n_texels + i];
            float w2 = ref.w * ref.w;
            if (w2 <= 0.0) continue;
            acc[q][0] += w2;
            for (uint c = 0u; c < 3u; ++c) {
                acc[q][1u + 4u * c] += w2 * ref[c];
                acc[q][2u + 4u * c] += w2 * ref[c] * ref[c];
                acc[q][3u + 4u * c] += w2 * b[c];
                acc[q][4u + 4u * c] += w2 * b[c] * b[c];
            }
        }
    }
    // tree-sum each statistic over the workgroup
    for (uint q = 0u; q < MAX_REFS; ++q) {
        for (uint k = 0u; k < N_STATS; ++k) {
            sums[tid] = acc[q][k];
            memoryBarrierShared();
            barrier();
            for (uint stride = 128u; stride > 0u; stride >>= 1u) {
                if (tid < stride) sums[tid] += sums[tid + stride];
                memoryBarrierShared();
                barrier();
            }
            if (tid == 0u) partials[(gl_WorkGroupID.x * MAX_REFS + q) * N_STATS + k] = sums[0];
            barrier();
        }
    }
}

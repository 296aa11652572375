#version 430
// The solver's normal equations on the GPU, as Gram matrices (solve/metric.py's gram_rows makes the
// same rows in numpy).
// For every texel, colour channel c and reference q, one row of
//   z = [ w dB_c/dtheta / sb_c  (P) | w e_c (3) | w d_c (1) | w hidden_cost if hidden (1) | counted (1) ]
// with w the texel's weight in q (0 where q does not see it), d_c = a_c / sa_c - b_c / sb_c - shift_c and
// dB_c/dtheta = (dI_c/dX . R) . dX_rest/dtheta from the plate gradient that texels.comp wrote. Each
// workgroup stages CHUNK texels' rows in shared memory and accumulates Z^T Z (upper triangle) over its
// chunks; gram_sum.comp adds the workgroups' partial sums. Only the (P+6)^2 sums leave the GPU.
layout(local_size_x = 256) in;

#include "mesh_common.glsl"
#include "pose.glsl"

// CHUNK (texels per workgroup step), MAX_COLS (P + 6) and MAX_REFS come from gl/gram.py (GRAM_DEFINES)
#define LANES 16u                 // threads per texel while building rows
#define ENTRIES_PER_THREAD ((MAX_COLS * (MAX_COLS + 1u) / 2u + 255u) / 256u)  // 256 threads cover the triangle

struct Texel { uint tri; float b1; float b2; float pad; };
layout(std430, binding = 3) readonly buffer TexelList { Texel texels[]; };
layout(std430, binding = 4) readonly buffer Samples { float samples[]; };      // texels.comp's 16 floats
layout(std430, binding = 5) readonly buffer BlendDx { float blend_dx[]; };     // [slot][texel][xyz]
layout(std430, binding = 6) readonly buffer Refs { vec4 refs[]; };             // [ref][texel]: a.rgb, weight
layout(std430, binding = 7) writeonly buffer Partials { float partials[]; };   // [group][ref][entry]

uniform uint n_texels;
uniform uint n_params;
uniform uint n_refs;
uniform int col_kind[MAX_COLS];   // >= 0: slot in BlendDx; < 0: rigid column -(kind + 1)
// the rigid motion and the rigid columns' dX_rest/dtheta come from the pose (pose.glsl)
// per reference: 1 / sigma_A, 1 / sigma_B and the residual offset (the host writes them, or sigmas.comp does
// from texstats.comp's sums)
layout(std430, binding = 16) readonly buffer Scales { float scales[]; };     // [ref][inv_sa, inv_sb, shift]
uniform float hidden_cost;

vec3 scale_vec(uint q, uint k) { uint o = 9u * q + 3u * k; return vec3(scales[o], scales[o + 1u], scales[o + 2u]); }

shared float rows[MAX_REFS][3u * CHUNK][MAX_COLS];
shared vec3 s_grad[CHUNK][3];     // dI_c/dX_rest
shared vec3 s_local[CHUNK];       // X_rest - pivot

void main() {
    uint tid = gl_LocalInvocationID.x;
    uint P = n_params, C = n_params + 6u;
    uint n_entries = C * (C + 1u) / 2u;

    // this thread's entries (a, b), a <= b, of the row-major upper triangle
    uint ea[ENTRIES_PER_THREAD], eb[ENTRIES_PER_THREAD];
    float acc[MAX_REFS][ENTRIES_PER_THREAD];
    for (uint m = 0u; m < ENTRIES_PER_THREAD; ++m) {
        uint e = tid + 256u * m, a = 0u, start = 0u;
        while (a < C && start + (C - a) <= e) { start += C - a; ++a; }
        ea[m] = a;
        eb[m] = a + (e - start);
        for (uint q = 0u; q < MAX_REFS; ++q) acc[q][m] = 0.0;
    }

    vec3 inv_sa[MAX_REFS], inv_sb[MAX_REFS], shift[MAX_REFS];
    for (uint q = 0u; q < MAX_REFS; ++q) {
        inv_sa[q] = scale_vec(q, 0u);
        inv_sb[q] = scale_vec(q, 1u);
        shift[q] = scale_vec(q, 2u);
    }
    uint t = tid / LANES, lane = tid % LANES;
    uint n_chunks = (n_texels + CHUNK - 1u) / CHUNK;
    mat3 rot_t = transpose(pose_mat3(POSE_ROT));
    vec3 origin = pose_vec3(POSE_ORIGIN);
    for (uint chunk = gl_WorkGroupID.x; chunk < n_chunks; chunk += gl_NumWorkGroups.x) {
        uint i = chunk * CHUNK + t;
        bool live = i < n_texels;
        uint o = 16u * i;
        if (lane == 0u) {
            vec3 local = vec3(0.0);
            vec3 g0 = vec3(0.0), g1 = vec3(0.0), g2 = vec3(0.0);
            if (live) {
                Texel tx = texels[i];
                vec3 p0 = vertex_position(corner_vertex(tx.tri, 0u));
                vec3 p1 = vertex_position(corner_vertex(tx.tri, 1u));
                vec3 p2 = vertex_position(corner_vertex(tx.tri, 2u));
                vec3 x = (1.0 - tx.b1 - tx.b2) * p0 + tx.b1 * p1 + tx.b2 * p2;
                local = rot_t * (x - origin);
                // (dI_c/dX) . R as a column vector: R^T dI_c/dX
                g0 = rot_t * vec3(samples[o + 4u], samples[o + 5u], samples[o + 6u]);
                g1 = rot_t * vec3(samples[o + 7u], samples[o + 8u], samples[o + 9u]);
                g2 = rot_t * vec3(samples[o + 10u], samples[o + 11u], samples[o + 12u]);
            }
            s_local[t] = local;
            s_grad[t][0] = g0;
            s_grad[t][1] = g1;
            s_grad[t][2] = g2;
        }
        memoryBarrierShared();
        barrier();

        vec3 b = live ? vec3(samples[o], samples[o + 1u], samples[o + 2u]) : vec3(0.0);
        bool seen_b = live && samples[o + 3u] > 0.5;
        float wb[MAX_REFS];
        for (uint q = 0u; q < MAX_REFS; ++q) {
            float w = (live && q < n_refs) ? refs[q * n_texels + i].w : 0.0;
            wb[q] = (seen_b && w > 0.0) ? w : 0.0;
        }
        for (uint k = lane; k < P; k += LANES) {
            int kind = col_kind[k];
            vec3 dx;
            if (!live) {
                dx = vec3(0.0);
            } else if (kind >= 0) {
                uint s = (uint(kind) * n_texels + i) * 3u;
                dx = vec3(blend_dx[s], blend_dx[s + 1u], blend_dx[s + 2u]);
            } else {
                int r = -kind - 1;
                dx = pose_mat3(POSE_RIGID_Q + 9u * uint(r)) * s_local[t] + pose_vec3(POSE_RIGID_V + 3u * uint(r));
            }
            vec3 j = vec3(dot(s_grad[t][0], dx), dot(s_grad[t][1], dx), dot(s_grad[t][2], dx));
            for (uint q = 0u; q < MAX_REFS; ++q) {
                vec3 z = wb[q] * inv_sb[q] * j;
                rows[q][3u * t][k] = z.x;
                rows[q][3u * t + 1u][k] = z.y;
                rows[q][3u * t + 2u][k] = z.z;
            }
        }
        if (lane == 1u) {
            for (uint q = 0u; q < MAX_REFS; ++q) {
                vec4 ref = (live && q < n_refs) ? refs[q * n_texels + i] : vec4(0.0);
                vec3 d = ref.rgb * inv_sa[q] - b * inv_sb[q] - shift[q];
                float h = (!seen_b && ref.w > 0.0) ? ref.w * hidden_cost : 0.0;
                for (uint c = 0u; c < 3u; ++c) {
                    uint row = 3u * t + c;
                    rows[q][row][P] = c == 0u ? wb[q] : 0.0;
                    rows[q][row][P + 1u] = c == 1u ? wb[q] : 0.0;
                    rows[q][row][P + 2u] = c == 2u ? wb[q] : 0.0;
                    rows[q][row][P + 3u] = wb[q] * d[c];
                    rows[q][row][P + 4u] = h;
                    rows[q][row][P + 5u] = (c == 0u && wb[q] > 0.0) ? 1.0 : 0.0;
                }
            }
        }
        memoryBarrierShared();
        barrier();

        for (uint m = 0u; m < ENTRIES_PER_THREAD; ++m) {
            if (tid + 256u * m < n_entries) {
                uint a = ea[m], c = eb[m];
                for (uint q = 0u; q < MAX_REFS; ++q) {
                    if (q < n_refs) {
                        float s = 0.0;
                        for (uint r = 0u; r < 3u * CHUNK; ++r) s += rows[q][r][a] * rows[q][r][c];
                        acc[q][m] += s;
                    }
                }
            }
        }
        barrier();
    }

    uint base = gl_WorkGroupID.x * MAX_REFS * n_entries;
    for (uint m = 0u; m < ENTRIES_PER_THREAD; ++m) {
        uint e = tid + 256u * m;
        if (e < n_entries) {
            for (uint q = 0u; q < MAX_REFS; ++q) partials[base + q * n_entries + e] = acc[q][m];
        }
    }
}

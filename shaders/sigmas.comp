#version 430
// Each reference's sigmas and residual offset from texstats.comp's sums (after gram_sum.comp), on the GPU,
// for the level's first evaluation when the whole level is queued: solve.metric.sigmas_from_stats in
// double precision. The result is what gram.comp reads (binding 16).
layout(local_size_x = 1) in;

// MAX_REFS and N_STATS (w2, then (a, a2, b, b2) x 3 channels) come from gl/gram.py (STATS_DEFINES)

layout(std430, binding = 8) readonly buffer Stats { float stats[]; };   // [ref][stat]
layout(std430, binding = 16) writeonly buffer Scales { float scales[]; };  // [ref][inv_sa, inv_sb, shift]

uniform uint n_refs;

void main() {
    for (uint q = 0u; q < MAX_REFS; ++q) {
        double sa[3], sb[3], sh[3];
        double w = double(stats[q * N_STATS]);
        for (uint c = 0u; c < 3u; ++c) {
            sa[c] = 1.0lf;
            sb[c] = 1.0lf;
            sh[c] = 0.0lf;
            if (q >= n_refs || w <= 0.0lf) continue;
            uint o = q * N_STATS + 1u + 4u * c;
            double ma = double(stats[o]) / w, ma2 = double(stats[o + 1u]) / w;
            double mb = double(stats[o + 2u]) / w, mb2 = double(stats[o + 3u]) / w;
            sa[c] = max(sqrt(max(ma2 - ma * ma, 0.0lf)), 1e-6lf);
            sb[c] = max(sqrt(max(mb2 - mb * mb, 0.0lf)), 1e-6lf);
            sh[c] = ma / sa[c] - mb / sb[c];
        }
        for (uint c = 0u; c < 3u; ++c) {
            scales[9u * q + c] = float(1.0lf / sa[c]);
            scales[9u * q + 3u + c] = float(1.0lf / sb[c]);
            scales[9u * q + 6u + c] = float(sh[c]);
        }
    }
}

#version 430
// One Levenberg-Marquardt step of a level's solve, on the GPU (gl/lm.py drives it; solve/level.py's
// _lm_normal is the same algorithm on the host, and the tests hold the two together).
//
// mode 1 first takes the evaluation just made (gram_sum.comp's Gram matrices, binding 8): its normal
// equations (the centring of solve.metric.from_gram, plus the pull towards the prior and the defaults),
// then accepts or rejects the step as Nielsen's damping update says. Mode 2 takes the level's first
// evaluation the same way as its start (and skips the level when too few texels are valid). Every mode
// then proposes the next step: controls at a bound whose gradient points out are held, the damped system
// is solved by Cholesky for the others (more damping while it is not positive definite) and the step
// clipped to the box; the trial's pose goes to the pose buffer for deform.comp and gram.comp. When LM
// stops (the evaluation budget, xtol, ftol, a skipped level) the passes' indirect workgroup counts are set
// to zero, so the rest of the queued loop does nothing and the host reads the state once at the end.
//
// All the LM arithmetic is in double precision; the Gram sums arrive in float.
layout(local_size_x = 64) in;

#define POSE_WRITER
#include "pose.glsl"

// gl/lm.py owns the constants (LM_DEFINES, written in after the #version line) and says what each holds:
// MAX_P (free controls), MAX_THETA (all the rig's controls), N_ARGS (indirect arguments) and the state
// buffer's layout in doubles, S_COST ... S_SKIPPED, then the vectors S_X ... S_UPPER, S_BASE and the
// matrices S_JTJ, S_TJTJ, S_A.

layout(std430, binding = 8) readonly buffer Total { float total[]; };   // [ref][packed upper triangle]
layout(std430, binding = 13) coherent buffer State { double st[]; };
layout(std430, binding = 14) readonly buffer Mix { float mix_m[]; };    // [target][control]
layout(std430, binding = 15) buffer Args { uint args[]; };             // [0, 23) used, [23, 46) when on
layout(std430, binding = 17) readonly buffer Previous { double prev[]; }; // mode 3: the level before's state

uniform uint mode;            // 0: propose only (the host made the start's equations), 1: update, then
                              // propose, 2: the start's equations from the Gram sums, then propose,
                              // 3: the start where the level before ended (its state at binding 17): the
                              // base controls, the bounds in x units and the start's pose, nothing else
uniform uint n_params;        // P, free controls
uniform uint n_theta;         // all controls
uniform uint n_targets;
uniform uint n_refs;
uniform uint max_nfev;
uniform uint project;         // 1: keep the controls in their ranges (projected bounds)
uniform int cols[MAX_P];      // the control of each free column
uniform int rigid_theta[6];   // the control driving rotate x, y, z, translate x, y, z (-1: none)
uniform int rigid_kind[8];    // gram columns' rigid entries: 0-2 rotate about x/y/z, 3-5 translate
uniform uint n_rigid;
uniform vec3 pivot;

shared uint s_flag;
shared double s_sum[64];

uint tri_index(uint a, uint b, uint c) { return a * c - (a * (a - 1u)) / 2u + (b - a); }  // a <= b < c

double gram_at(uint q, uint a, uint b, uint c) {
    uint lo = min(a, b), hi = max(a, b);
    return double(total[q * (c * (c + 1u) / 2u) + tri_index(lo, hi, c)]);
}

// the sum of one value per thread over the workgroup (every thread gets it)
double workgroup_sum(double v) {
    uint tid = gl_LocalInvocationID.x;
    s_sum[tid] = v;
    memoryBarrierShared();
    barrier();
    for (uint w = 32u; w > 0u; w >>= 1u) {
        if (tid < w) s_sum[tid] += s_sum[tid + w];
        memoryBarrierShared();
        barrier();
    }
    double out_v = s_sum[0];
    barrier();
    return out_v;
}

void sync_state() { memoryBarrierBuffer(); memoryBarrierShared(); barrier(); }

bool finite(double v) { return !isnan(v) && !isinf(v); }

// the trial's normal equations (x units) into S_TJTJ / S_TJTR and its cost into S_TRIAL_COST
void trial_equations() {
    uint tid = gl_LocalInvocationID.x, P = n_params, C = P + 6u;
    double cost = 0.0, valid = 0.0, seen = 0.0;
    for (uint i = tid; i < P * P; i += 64u) st[S_TJTJ + i] = 0.0;
    for (uint i = tid; i < P; i += 64u) st[S_TJTR + i] = 0.0;
    sync_state();
    for (uint q = 0u; q < n_refs; ++q) {
        double n_seen = st[S_N_SEEN + q];
        double nv = floor(gram_at(q, P + 5u, P + 5u, C) + 0.5);
        valid += nv;
        seen += n_seen;
        if (n_seen <= 0.0 || nv <= 0.0) continue;
        double s2 = st[S_REF_W + q] / (3.0 * n_seen);
        double w[3];
        for (uint c = 0u; c < 3u; ++c) w[c] = gram_at(q, P + c, P + c, C);
        for (uint e = tid; e < P * P; e += 64u) {
            uint i = e / P, j = e % P;
            double v = gram_at(q, i, j, C);
            for (uint c = 0u; c < 3u; ++c)
                if (w[c] > 0.0) v -= gram_at(q, i, P + c, C) * gram_at(q, j, P + c, C) / w[c];
            st[S_TJTJ + e] += s2 * v;
        }
        for (uint i = tid; i < P; i += 64u) {
            double v = gram_at(q, i, P + 3u, C);
            for (uint c = 0u; c < 3u; ++c)
                if (w[c] > 0.0) v -= gram_at(q, i, P + c, C) * gram_at(q, P + c, P + 3u, C) / w[c];
            st[S_TJTR + i] += -s2 * v;
        }
        double dtd = gram_at(q, P + 3u, P + 3u, C);
        for (uint c = 0u; c < 3u; ++c)
            if (w[c] > 0.0) dtd -= gram_at(q, P + c, P + 3u, C) * gram_at(q, P + c, P + 3u, C) / w[c];
        cost += s2 * (max(dtd, 0.0) + gram_at(q, P + 4u, P + 4u, C));
    }
    sync_state();
    // the pulls towards the prior and the defaults (theta units: 1/span^2 = 1/scale^2), then x units
    double reg = 0.0;
    for (uint i = tid; i < P; i += 64u) {
        double scale = st[S_SCALE + i], inv2 = 1.0 / (scale * scale);
        double theta = st[S_BASE + uint(cols[i])] + (st[S_X + i] + st[S_H + i]) * scale;
        double jj = st[S_TJTJ + i * P + i], jr = st[S_TJTR + i];
        for (uint k = 0u; k < 2u; ++k) {
            double wt = st[k == 0u ? S_W_PRIOR : S_W_DEFAULT];
            if (wt <= 0.0) continue;
            double d = theta - st[(k == 0u ? S_PRIOR : S_DEFAULT) + i];
            jj += wt * inv2;
            jr += wt * d * inv2;
            reg += wt * d * d * inv2;
        }
        st[S_TJTJ + i * P + i] = jj;
        st[S_TJTR + i] = jr * scale;
    }
    sync_state();
    for (uint e = tid; e < P * P; e += 64u) {
        uint i = e / P, j = e % P;
        st[S_TJTJ + e] *= st[S_SCALE + i] * st[S_SCALE + j];
    }
    reg = workgroup_sum(reg);
    if (tid == 0u) {
        st[S_TRIAL_COST] = cost + reg;
        st[S_LAST_VALID] = valid;
        st[S_LAST_SEEN] = seen;
    }
    sync_state();
}

// accept or reject the step just evaluated (Nielsen); sets S_DONE when LM stops here
void update() {
    uint tid = gl_LocalInvocationID.x, P = n_params;
    trial_equations();
    // predicted reduction -(2 h.jtr + h.jtj.h) of the accepted point's equations
    double part = 0.0;
    for (uint i = tid; i < P; i += 64u) {
        double hi = st[S_H + i], row = 0.0;
        for (uint j = 0u; j < P; ++j) row += st[S_JTJ + i * P + j] * st[S_H + j];
        part += 2.0 * hi * st[S_JTR + i] + hi * row;
    }
    double predicted = -workgroup_sum(part);
    double cost = st[S_COST], trial = st[S_TRIAL_COST];
    double actual = cost - trial;
    double rho = predicted > 0.0 ? actual / predicted : -1.0;
    double nfev = st[S_NFEV] + 1.0;
    bool accept = rho > 0.0;
    bool stop = false;
    if (accept) {
        bool converged = actual <= st[S_FTOL] * cost && predicted <= st[S_FTOL] * cost;
        stop = converged || nfev >= double(max_nfev);
        for (uint i = tid; i < P; i += 64u) st[S_X + i] += st[S_H + i];
        if (!stop) {
            for (uint e = tid; e < P * P; e += 64u) st[S_JTJ + e] = st[S_TJTJ + e];
            for (uint i = tid; i < P; i += 64u) {
                st[S_JTR + i] = st[S_TJTR + i];
                st[S_D2 + i] = max(st[S_D2 + i], st[S_TJTJ + i * P + i]);
            }
        }
        sync_state();
        if (tid == 0u) {
            st[S_COST] = trial;
            if (!stop) {
                double t = 2.0 * rho - 1.0;
                st[S_MU] *= max(1.0lf / 3.0lf, 1.0lf - t * t * t);
                st[S_NU] = 2.0;
            } else {
                st[S_WHY] = converged ? 3.0 : 1.0;
            }
        }
    } else if (tid == 0u) {
        st[S_MU] *= st[S_NU];
        st[S_NU] *= 2.0;
    }
    // MINPACK's ftol test holds for a rejected step too: the model promises little and the plate gives less
    bool no_gain = !accept && abs(actual) <= st[S_FTOL] * cost && predicted <= st[S_FTOL] * cost;
    if (!accept && (no_gain || nfev >= double(max_nfev))) {
        stop = true;
        if (tid == 0u) st[S_WHY] = no_gain ? 3.0 : 1.0;
    }
    if (tid == 0u) {
        st[S_NFEV] = nfev;
        if (stop) st[S_DONE] = 1.0;
    }
    sync_state();
}

// the largest value of one per thread over the workgroup
double workgroup_max(double v) {
    uint tid = gl_LocalInvocationID.x;
    s_sum[tid] = v;
    memoryBarrierShared();
    barrier();
    for (uint w = 32u; w > 0u; w >>= 1u) {
        if (tid < w) s_sum[tid] = max(s_sum[tid], s_sum[tid + w]);
        memoryBarrierShared();
        barrier();
    }
    double out_v = s_sum[0];
    barrier();
    return out_v;
}

// mode 2: the level's start (x = h = 0) from the evaluation just made: cost, equations, Marquardt's diagonal
// with its floor, the damping, and the skip test of too few valid texels
void start() {
    uint tid = gl_LocalInvocationID.x, P = n_params;
    trial_equations();
    double top = 0.0;
    for (uint e = tid; e < P * P; e += 64u) st[S_JTJ + e] = st[S_TJTJ + e];
    for (uint i = tid; i < P; i += 64u) {
        st[S_JTR + i] = st[S_TJTR + i];
        top = max(top, st[S_TJTJ + i * P + i]);
    }
    double floor_d = 1e-12lf * max(workgroup_max(top), 1e-300lf);
    for (uint i = tid; i < P; i += 64u) st[S_D2 + i] = max(st[S_TJTJ + i * P + i], floor_d);
    if (tid == 0u) {
        double cost = st[S_TRIAL_COST], valid = st[S_LAST_VALID], seen = st[S_LAST_SEEN];
        st[S_COST] = cost;
        st[S_INITIAL_COST] = cost;
        st[S_START_VALID] = valid;
        st[S_START_SEEN] = seen;
        st[S_MU] = 1e-3lf;
        st[S_NU] = 2.0lf;
        st[S_NFEV] = 0.0lf;
        if (valid / max(seen, 1.0lf) < st[S_MIN_VALID] || valid < st[S_MIN_TEXELS]) {
            st[S_DONE] = 1.0lf;
            st[S_SKIPPED] = 1.0lf;
            st[S_WHY] = 6.0lf;
        }
    }
    sync_state();
}

// Cholesky of S_A (P x P, in place, lower) and the solve of S_A h = rhs (rhs in S_H on entry); false when
// a pivot is not positive and finite
bool cholesky_solve() {
    uint tid = gl_LocalInvocationID.x, P = n_params;
    for (uint j = 0u; j < P; ++j) {
        if (tid == 0u) {
            double d = st[S_A + j * P + j];
            s_flag = (d > 0.0 && finite(d)) ? 0u : 1u;
            st[S_A + j * P + j] = s_flag == 0u ? sqrt(d) : 1.0;
        }
        sync_state();
        if (s_flag != 0u) return false;
        double piv = st[S_A + j * P + j];
        for (uint i = j + 1u + tid; i < P; i += 64u) st[S_A + i * P + j] /= piv;
        sync_state();
        for (uint i = j + 1u + tid; i < P; i += 64u) {
            double lij = st[S_A + i * P + j];
            for (uint k = j + 1u; k <= i; ++k) st[S_A + i * P + k] -= lij * st[S_A + k * P + j];
        }
        sync_state();
    }
    if (tid == 0u) {
        for (uint i = 0u; i < P; ++i) {  // L y = b
            double v = st[S_H + i];
            for (uint k = 0u; k < i; ++k) v -= st[S_A + i * P + k] * st[S_H + k];
            st[S_H + i] = v / st[S_A + i * P + i];
        }
        for (uint ii = P; ii > 0u; --ii) {  // L^T h = y
            uint i = ii - 1u;
            double v = st[S_H + i];
            for (uint k = i + 1u; k < P; ++k) v -= st[S_A + k * P + i] * st[S_H + k];
            st[S_H + i] = v / st[S_A + i * P + i];
        }
        bool ok = true;
        for (uint i = 0u; i < P; ++i) ok = ok && finite(st[S_H + i]);
        s_flag = ok ? 0u : 1u;
    }
    sync_state();
    return s_flag == 0u;
}

// the next step into S_H; sets S_DONE when LM stops instead
void propose() {
    uint tid = gl_LocalInvocationID.x, P = n_params;
    const double eps = 1e-12lf;
    for (uint attempt = 0u; attempt < 200u; ++attempt) {
        // held: at a bound with the descent direction (-J^T r) pointing out of the range
        double n_step = 0.0;
        for (uint i = tid; i < P; i += 64u) {
            double x = st[S_X + i], g = st[S_JTR + i];
            bool held = project != 0u && ((x <= st[S_LO + i] + eps && g > 0.0) || (x >= st[S_HI + i] - eps && g < 0.0));
            st[S_HELD + i] = held ? 1.0 : 0.0;
            n_step += held ? 0.0 : 1.0;
        }
        if (workgroup_sum(n_step) == 0.0) {
            if (tid == 0u) { st[S_DONE] = 1.0; st[S_WHY] = 4.0; }
            sync_state();
            return;
        }
        sync_state();
        double mu = st[S_MU];
        for (uint e = tid; e < P * P; e += 64u) {
            uint i = e / P, j = e % P;
            bool hi_ = st[S_HELD + i] != 0.0, hj = st[S_HELD + j] != 0.0;
            double v = (hi_ || hj) ? (i == j ? 1.0 : 0.0) : st[S_JTJ + e];
            if (i == j && !hi_) v += mu * st[S_D2 + i];
            st[S_A + e] = v;
        }
        for (uint i = tid; i < P; i += 64u) st[S_H + i] = st[S_HELD + i] != 0.0 ? 0.0 : -st[S_JTR + i];
        sync_state();
        if (cholesky_solve()) break;
        if (tid == 0u) {
            double nu = st[S_NU];
            if (!finite(mu * nu) || mu > 1e16lf) { st[S_DONE] = 1.0; st[S_WHY] = 5.0; }
            else { st[S_MU] = mu * nu; st[S_NU] = nu * 2.0; }
        }
        sync_state();
        if (st[S_DONE] != 0.0) return;
    }
    // clip to the box, then MINPACK's xtol test on the scaled step
    double hh = 0.0, xx = 0.0;
    for (uint i = tid; i < P; i += 64u) {
        double x = st[S_X + i], h = st[S_H + i];
        if (project != 0u) h = clamp(x + h, st[S_LO + i], st[S_HI + i]) - x;
        st[S_H + i] = h;
        double dn = sqrt(st[S_D2 + i]);
        hh += (dn * h) * (dn * h);
        xx += (dn * x) * (dn * x);
    }
    hh = workgroup_sum(hh);
    xx = workgroup_sum(xx);
    double xtol = st[S_XTOL];
    if (sqrt(hh) <= xtol * (sqrt(xx) + xtol)) {
        if (tid == 0u) { st[S_DONE] = 1.0; st[S_WHY] = 2.0; }
    }
    sync_state();
}

// the trial controls' pose: target weights, rigid motion and the rigid columns' derivatives
void write_pose() {
    uint tid = gl_LocalInvocationID.x, P = n_params;
    for (uint i = tid; i < P; i += 64u) {
        uint c = uint(cols[i]);
        st[S_A + c] = st[S_BASE + c] + (st[S_X + i] + st[S_H + i]) * st[S_SCALE + i];  // S_A: scratch theta
    }
    for (uint c = tid; c < n_theta; c += 64u) {
        bool free_c = false;
        for (uint i = 0u; i < P; ++i) free_c = free_c || uint(cols[i]) == c;
        if (!free_c) st[S_A + c] = st[S_BASE + c];
    }
    sync_state();
    for (uint k = tid; k < n_targets; k += 64u) {
        double w = 0.0;
        for (uint c = 0u; c < n_theta; ++c) w += double(mix_m[k * n_theta + c]) * st[S_A + c];
        pose[POSE_WEIGHTS + k] = float(w);
    }
    if (tid == 0u) {
        float ang[3], tr[3];
        for (uint a = 0u; a < 3u; ++a) {
            ang[a] = rigid_theta[a] >= 0 ? radians(float(st[S_A + uint(rigid_theta[a])])) : 0.0;
            tr[a] = rigid_theta[3u + a] >= 0 ? float(st[S_A + uint(rigid_theta[3u + a])]) : 0.0;
        }
        float cx = cos(ang[0]), sx = sin(ang[0]), cy = cos(ang[1]), sy = sin(ang[1]);
        float cz = cos(ang[2]), sz = sin(ang[2]);
        // row-major as in rig/model.py, then stored column-major
        mat3 rx = transpose(mat3(1, 0, 0, 0, cx, -sx, 0, sx, cx));
        mat3 ry = transpose(mat3(cy, 0, sy, 0, 1, 0, -sy, 0, cy));
        mat3 rz = transpose(mat3(cz, -sz, 0, sz, cz, 0, 0, 0, 1));
        mat3 drx = transpose(mat3(0, 0, 0, 0, -sx, -cx, 0, cx, -sx));
        mat3 dry = transpose(mat3(-sy, 0, cy, 0, 0, 0, -cy, 0, -sy));
        mat3 drz = transpose(mat3(-sz, -cz, 0, cz, -sz, 0, 0, 0, 0));
        mat3 r = rz * ry * rx;
        vec3 t = vec3(tr[0], tr[1], tr[2]);
        for (uint a = 0u; a < 3u; ++a) {
            for (uint b = 0u; b < 3u; ++b) pose[POSE_ROT + 3u * a + b] = r[a][b];
            pose[POSE_TRANS + a] = t[a];
            pose[POSE_ORIGIN + a] = pivot[a] + t[a];
        }
        const float deg = 3.14159265358979 / 180.0;
        for (uint e = 0u; e < n_rigid; ++e) {
            int kind = rigid_kind[e];
            mat3 q = mat3(0.0);
            vec3 v = vec3(0.0);
            if (kind < 3) {
                mat3 d = kind == 0 ? rz * ry * drx : (kind == 1 ? rz * dry * rx : drz * ry * rx);
                q = transpose(r) * d * deg;
            } else {
                uint axis = uint(kind - 3);
                v = vec3(r[0][axis], r[1][axis], r[2][axis]);  // R^T e_axis: row `axis` of R
            }
            for (uint a = 0u; a < 3u; ++a) {
                for (uint b = 0u; b < 3u; ++b) pose[POSE_RIGID_Q + 9u * e + 3u * a + b] = q[a][b];
                pose[POSE_RIGID_V + 3u * e + a] = v[a];
            }
        }
    }
}

// mode 3: this level starts where the previous one (same free controls) ended
void chain() {
    uint tid = gl_LocalInvocationID.x, P = n_params;
    for (uint c = tid; c < n_theta; c += 64u) st[S_BASE + c] = prev[S_BASE + c];
    sync_state();
    for (uint i = tid; i < P; i += 64u) {
        uint c = uint(cols[i]);
        double base = prev[S_BASE + c] + prev[S_X + i] * prev[S_SCALE + i];
        st[S_BASE + c] = base;
        st[S_LO + i] = (st[S_LOWER + i] - base) / st[S_SCALE + i];
        st[S_HI + i] = (st[S_UPPER + i] - base) / st[S_SCALE + i];
        st[S_X + i] = 0.0;
        st[S_H + i] = 0.0;
    }
    sync_state();
    write_pose();
}

void main() {
    uint tid = gl_LocalInvocationID.x;
    if (mode == 3u) {
        chain();
        return;
    }
    if (st[S_DONE] == 0.0 && mode == 2u) start();
    if (st[S_DONE] == 0.0 && mode == 1u) update();
    if (st[S_DONE] == 0.0) propose();
    bool on = st[S_DONE] == 0.0;
    if (on) write_pose();
    for (uint i = tid; i < N_ARGS; i += 64u) args[i] = on ? args[N_ARGS + i] : 0u;
}

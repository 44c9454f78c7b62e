/* The sequential part of an MPPI iteration on the CPU, fused: for samples [k0, k1), every step's mu
 * lookup (bilinear, as grid_sample with align_corners and zero padding), the near-field fill, the
 * position update, and the cost of every critic, in one pass with no intermediate [T, K] planes
 * besides those motion.Rollouts keeps. The torch reference is motion.rollout followed by critics.build_critics' critics;
 * tests/controller/test_rollout_cost.py checks they agree.
 *
 * Layout: planes [rows, K] (sample index fastest), walked step by step with samples innermost, so
 * every access but the texture's is sequential; the texture is channels-last [H, W, 5].
 */
#include <math.h>
#include <stdlib.h>

enum { MU, VALID, FP_MU, FP_VALID, FP_DEFICIT, CHANNELS };
static const float MIN_DEPTH = 1e-4f; /* maps.MIN_DEPTH */

/* Critic weights, in this order (rollout_cost.fused_weights). */
enum { Q_POSITION, Q_YAW, REF_COS, REF_SIN, Q_TERMINAL, R_V, R_OMEGA, W_TRAVERSABILITY, W_CLEARANCE, WEIGHTS };

typedef struct {
    int T, K, H, W, always_near;
    float near_mu, near_r2, ramp;
} Problem;

/* Branch-free: every corner is read at a clamped index and weighs 0 when it lies outside the texture
 * (NaN coordinates too: their comparisons fail), as grid_sample's zero padding. */
static inline void lookup(const float *restrict tex, int H, int W, float gu, float gv, float out[CHANNELS]) {
    /* grid_sample's own rounding (align_corners: (g + 1) (size - 1) / 2), so both paths agree to float32. */
    const float ix = (gu + 1.0f) * ((float)(W - 1) / 2.0f), iy = (gv + 1.0f) * ((float)(H - 1) / 2.0f);
    const float fx = floorf(fminf(fmaxf(ix, -2.0f), (float)W + 1.0f));
    const float fy = floorf(fminf(fmaxf(iy, -2.0f), (float)H + 1.0f));
    const float wx = ix - fx, wy = iy - fy;
    const int x0 = (int)fx, y0 = (int)fy;
#pragma GCC unroll 5
    for (int c = 0; c < CHANNELS; c++) out[c] = 0.0f;
#pragma GCC unroll 4
    for (int n = 0; n < 4; n++) {
        const int cx = x0 + (n & 1), cy = y0 + (n >> 1);
        const float weight = ((n & 1) ? wx : 1.0f - wx) * ((n >> 1) ? wy : 1.0f - wy);
        const int in = (cx >= 0) & (cx < W) & (cy >= 0) & (cy < H) & (ix == ix) & (iy == iy);
        const float inside = in ? weight : 0.0f;
        const int xc = cx < 0 ? 0 : (cx > W - 1 ? W - 1 : cx), yc = cy < 0 ? 0 : (cy > H - 1 ? H - 1 : cy);
        const float *texel = tex + ((long)yc * W + xc) * CHANNELS;
#pragma GCC unroll 5
        for (int c = 0; c < CHANNELS; c++) out[c] += inside * texel[c];
    }
}

/* Per-sample state between steps, one plane each: a sample's steps are K floats apart, a power of two
 * at the usual K, so walking one sample through all its steps would hit the same cache sets each step. */
enum { HX, HY, HW, POSITION, HEADING, EFFORT, TRAVERSABILITY, CLEARANCE, STATE };

typedef struct {
    const float *restrict dx, *restrict dy, *restrict cos_yaw, *restrict sin_yaw, *restrict v, *restrict omega;
    const float *restrict tex, *restrict h, *restrict ref, *restrict w;
    float *restrict x, *restrict y, *restrict mu, *restrict footprint_mu, *restrict deficit, *restrict state;
} Planes;

/* Step t for samples [k0, k0 + n): look mu up at the positions of step t, score step t (score), and
 * move to step t + 1 (move). Inlined with constant flags, so no loop over samples tests them. */
static inline __attribute__((always_inline)) void advance(const Problem *p, const Planes *a, int t, int k0, int n,
                                                          const int has_map, const int score, const int move) {
    const int K = p->K;
    const float *restrict h = a->h, *restrict w = a->w;
    float *restrict state = a->state;
    const float *restrict dxs = a->dx, *restrict dys = a->dy;
    const float *restrict cos_yaw = a->cos_yaw, *restrict sin_yaw = a->sin_yaw;
    const float *restrict v = a->v, *restrict omega = a->omega, *restrict tex = a->tex;
    float *restrict x = a->x, *restrict y = a->y, *restrict mu = a->mu, *restrict fp = a->footprint_mu;
    float *restrict def = a->deficit;
    const float rx = a->ref[2 * t], ry = a->ref[2 * t + 1];
    const float near_r2 = p->near_r2, ramp = p->ramp, near_mu = p->near_mu;
    const int rows = p->H, cols = p->W;
    const int always_near = t <= p->always_near;
    for (int j = 0; j < n; j++) {
        const long i = (long)t * K + k0 + j;
        const float px = x[i], py = y[i];
        float m = 1.0f, footprint_mu = 1.0f, deficit = 0.0f;
        if (has_map) {
            float seen[CHANNELS];
            const float hw = state[HW * n + j], depth = hw > MIN_DEPTH ? hw : MIN_DEPTH;
            lookup(tex, rows, cols, state[HX * n + j] / depth, state[HY * n + j] / depth, seen);
            /* near_r2 = 0 (no near field) comes with near_mu = 0 */
            const float fade = always_near ? 1.0f : (px * px + py * py - near_r2) * -ramp;
            const float near = (fade < 0.0f ? 0.0f : fade > 1.0f ? 1.0f : fade) * near_mu;
            m = (seen[MU] - near * seen[VALID]) + near;
            footprint_mu = seen[FP_MU] + near * (1.0f - seen[FP_VALID]);
            deficit = seen[FP_DEFICIT];
        }
        mu[i] = m;
        fp[i] = footprint_mu;
        def[i] = deficit;
        if (score) {
            const float ex = px - rx, ey = py - ry, sx = px - x[i - K], sy = py - y[i - K];
            state[POSITION * n + j] += ex * ex + ey * ey;
            state[HEADING * n + j] += 1.0f - w[REF_COS] * cos_yaw[i] - w[REF_SIN] * sin_yaw[i];
            state[TRAVERSABILITY * n + j] += (1.0f - footprint_mu) * sqrtf(sx * sx + sy * sy);
            state[CLEARANCE * n + j] += deficit;
        }
        if (move) {
            const float dx = dxs[i], dy = dys[i];
            /* motion.rollout's order of operations, for the same rounding. */
            state[HX * n + j] += (dx * h[0] + dy * h[1]) * m;
            state[HY * n + j] += (dx * h[3] + dy * h[4]) * m;
            state[HW * n + j] += (dx * h[6] + dy * h[7]) * m;
            x[i + K] = px + dx * m;
            y[i + K] = py + dy * m;
            state[EFFORT * n + j] += w[R_V] * v[i] * v[i] + w[R_OMEGA] * omega[i] * omega[i];
        }
    }
}

static inline __attribute__((always_inline)) void steps(const Problem *p, const Planes *a, int k0, int n,
                                                        const int has_map) {
    advance(p, a, 0, k0, n, has_map, 0, 1);
    for (int t = 1; t < p->T; t++) advance(p, a, t, k0, n, has_map, 1, 1);
    advance(p, a, p->T, k0, n, has_map, 1, 0);
}

/* dx, dy: [T, K] displacement at mu = 1 (dt v cos yaw, dt v sin yaw); cos, sin: [T + 1, K];
 * v, omega: [T, K]; tex: [H, W, 5] or NULL (mu = 1 everywhere); h: the 3x3 ground -> grid transform
 * at the origin, row-major; ref: [T + 1, 2]; w: WEIGHTS floats.
 * Out: x, y, mu, footprint_mu, deficit [T + 1, K] (motion.Rollouts' planes) and cost [K], for samples
 * [k0, k1) only. */
void rollout_cost(const Problem *p, int k0, int k1, const float *dx, const float *dy, const float *cos_yaw,
                  const float *sin_yaw, const float *v, const float *omega, const float *tex, const float *h,
                  const float *ref, const float *w, float *x, float *y, float *mu, float *footprint_mu,
                  float *deficit, float *cost) {
    const int T = p->T, K = p->K, n = k1 - k0;
    float *state = calloc((size_t)STATE * n, sizeof(float));
    if (!state) return;
    const Planes a = {dx, dy, cos_yaw, sin_yaw, v, omega, tex, h, ref, w, x, y, mu, footprint_mu, deficit, state};
    for (int j = 0; j < n; j++) {
        state[HX * n + j] = h[2];
        state[HY * n + j] = h[5];
        state[HW * n + j] = h[8];
        x[k0 + j] = y[k0 + j] = 0.0f;
    }
    if (tex)
        steps(p, &a, k0, n, 1);
    else
        steps(p, &a, k0, n, 0);
    for (int j = 0; j < n; j++) {
        const long end = (long)T * K + k0 + j;
        const float ex = x[end] - ref[2 * T], ey = y[end] - ref[2 * T + 1];
        cost[k0 + j] = w[Q_TERMINAL] * (ex * ex + ey * ey) + w[Q_POSITION] * state[POSITION * n + j]
                       + w[Q_YAW] * 2.0f * state[HEADING * n + j] + state[EFFORT * n + j]
                       + w[W_TRAVERSABILITY] * state[TRAVERSABILITY * n + j]
                       + w[W_CLEARANCE] * state[CLEARANCE * n + j];
    }
    free(state);
}

/* The sequential part of an MPPI iteration on the CPU, fused: for samples [k0, k1), every step's mu
 * lookup (bilinear, as grid_sample with align_corners and zero padding), the near-field fill, the
 * position update, and the cost of every critic, in one pass. The torch reference is motion.rollout
 * followed by critics.build_critics' critics; tests/controller/test_rollout_cost.py checks they agree.
 *
 * Samples go through in tiles of TILE: a tile's state lives in small arrays that stay in L1 while
 * the tile walks all its steps, and the arithmetic over a tile's samples is a plain loop the
 * compiler vectorizes. The lookup cannot be vectorized over samples without gathers, so it is
 * vectorized over channels instead: a texel is 8 floats (7 channels, 1 zero), one vector load.
 * The texture carries a border of zero texels, so a corner outside the map reads 0 (grid_sample's
 * zero padding) without a bounds test per corner.
 *
 * Headings come precomputed (cos, sin and the displacements at mu = 1, from motion.headings) unless
 * the map carries nu (has_nu): then a step's turn rate is looked up at its position, and the tile
 * integrates yaw itself, as motion.rollout does then.
 *
 * Layout: [T (+1), K] planes, sample index fastest; texture [H + 2, W + 2, 8] (maps.MuMap.texels).
 * The rollouts' own planes (x, y, mu, footprint mu, deficit, and with has_nu yaw, cos, sin) are
 * written only when asked for: the optimizer needs the costs of all K samples but the trajectories
 * of a few. The final states are written always.
 */
#include <math.h>
#include <string.h>

enum { MU, VALID, FP_MU, FP_VALID, FP_DEFICIT, NU, NU_VALID, TEXEL = 8 };
static const float MIN_DEPTH = 1e-4f; /* maps.MIN_DEPTH */
enum { TILE = 64 };

/* Critic weights, in this order (rollout_cost.fused_weights). */
enum {
    Q_POSITION, Q_YAW, REF_COS, REF_SIN, Q_TERMINAL, R_V, R_OMEGA, W_TRAVERSABILITY, W_CLEARANCE, WEIGHTS
};

typedef float texel __attribute__((vector_size(TEXEL * sizeof(float))));

typedef struct {
    int T, K, H, W, always_near, has_nu;
    float near_mu, near_r2, ramp, nu, dt, yaw0; /* nu: the estimator's, where the map gives none */
} Problem;

static inline texel load(const float *p) {
    texel t;
    memcpy(&t, p, sizeof t);
    return t;
}

/* Channels at grid coordinates (gu, gv) in [-1, 1]; zero outside, and for NaN (its comparisons fail).
 * Branch-free: samples fall inside and outside the map at random, so a branch here mispredicts. */
static inline texel lookup(const float *restrict tex, int H, int W, float gu, float gv) {
    /* grid_sample's own rounding (align_corners: (g + 1) (size - 1) / 2), so both paths agree to float32. */
    const float ix = (gu + 1.0f) * ((float)(W - 1) / 2.0f), iy = (gv + 1.0f) * ((float)(H - 1) / 2.0f);
    const int inside = (ix > -1.0f) & (ix < (float)W) & (iy > -1.0f) & (iy < (float)H);
    /* fminf/fmaxf return the number for a NaN, so the index is always in the padded texture. */
    const float fx = floorf(fminf(fmaxf(ix, -1.0f), (float)(W - 1)));
    const float fy = floorf(fminf(fmaxf(iy, -1.0f), (float)(H - 1)));
    const float wx = inside ? ix - fx : 0.0f, wy = inside ? iy - fy : 0.0f; /* finite, so 0 * out is 0 */
    const long stride = (long)(W + 2) * TEXEL;
    const float *c = tex + ((long)((int)fy + 1) * (W + 2) + ((int)fx + 1)) * TEXEL;
    texel out = {0};
    /* grid_sample's order of corners and of the weights' products, for the same rounding. */
    out += ((1.0f - wx) * (1.0f - wy)) * load(c);
    out += (wx * (1.0f - wy)) * load(c + TEXEL);
    out += ((1.0f - wx) * wy) * load(c + stride);
    out += (wx * wy) * load(c + stride + TEXEL);
    return out * (inside ? 1.0f : 0.0f);
}

typedef struct {
    const float *restrict dx, *restrict dy, *restrict cos_yaw, *restrict sin_yaw, *restrict v, *restrict omega;
    const float *restrict tex, *restrict h, *restrict ref, *restrict w;
    float *restrict x, *restrict y, *restrict yaw, *restrict cos_out, *restrict sin_out, *restrict mu;
    float *restrict footprint_mu, *restrict deficit;
} Planes;

/* A tile's state between steps; (xp, yp) is the position one step before (x, y). With has_nu, yaw and its cosine and sine (c, sn) at (x, y), the displacements at mu = 1
 * toward the next step (dx, dy), and the yaw step per unit omega there (turn = dt nu). */
typedef struct {
    float hx[TILE], hy[TILE], hw[TILE], x[TILE], y[TILE], xp[TILE], yp[TILE], m[TILE], fp[TILE], def[TILE];
    float yaw[TILE], c[TILE], sn[TILE], dx[TILE], dy[TILE], turn[TILE];
    float position[TILE], heading[TILE], effort[TILE], traversability[TILE], clearance[TILE];
} Tile;

/* mu, footprint mu and deficit (and with has_nu the turn) at the tile's positions of step t. */
static inline __attribute__((always_inline)) void look(const Problem *p, const Planes *a, Tile *restrict s, int t,
                                                       int n, const int has_map, const int has_nu) {
    if (!has_map) {
        for (int j = 0; j < n; j++) s->m[j] = 1.0f, s->fp[j] = 1.0f, s->def[j] = 0.0f;
        return;
    }
    const float near_r2 = p->near_r2, ramp = p->ramp, near_mu = p->near_mu, nu = p->nu, dt = p->dt;
    const int always_near = t <= p->always_near;
    for (int j = 0; j < n; j++) {
        const float depth = fmaxf(s->hw[j], MIN_DEPTH);
        const texel seen = lookup(a->tex, p->H, p->W, s->hx[j] / depth, s->hy[j] / depth);
        /* near_r2 = 0 (no near field) comes with near_mu = 0 */
        const float px = s->x[j], py = s->y[j];
        const float fade = always_near ? 1.0f : (px * px + py * py - near_r2) * -ramp;
        const float near = fminf(fmaxf(fade, 0.0f), 1.0f) * near_mu;
        s->m[j] = (seen[MU] - near * seen[VALID]) + near;
        s->fp[j] = seen[FP_MU] + near * (1.0f - seen[FP_VALID]);
        s->def[j] = seen[FP_DEFICIT];
        if (has_nu) s->turn[j] = ((seen[NU] - nu * seen[NU_VALID]) + nu) * dt;
    }
}

/* Score step t (score) and move to step t + 1 (move), for samples [k, k + n); keep writes the planes. */
static inline __attribute__((always_inline)) void advance(const Problem *p, const Planes *a, Tile *restrict s,
                                                          int t, int k, int n, const int score, const int move,
                                                          const int keep, const int has_nu) {
    const long i = (long)t * p->K + k;
    const float *restrict h = a->h, *restrict w = a->w;
    const float rx = a->ref[2 * t], ry = a->ref[2 * t + 1];
    if (has_nu)
        for (int j = 0; j < n; j++) s->c[j] = cosf(s->yaw[j]), s->sn[j] = sinf(s->yaw[j]);
    if (keep) {
        memcpy(a->x + i, s->x, n * sizeof(float));
        memcpy(a->y + i, s->y, n * sizeof(float));
        memcpy(a->mu + i, s->m, n * sizeof(float));
        memcpy(a->footprint_mu + i, s->fp, n * sizeof(float));
        memcpy(a->deficit + i, s->def, n * sizeof(float));
        if (has_nu) {
            memcpy(a->yaw + i, s->yaw, n * sizeof(float));
            memcpy(a->cos_out + i, s->c, n * sizeof(float));
            memcpy(a->sin_out + i, s->sn, n * sizeof(float));
        }
    }
    if (score) {
        const float *restrict cos_yaw = has_nu ? s->c : a->cos_yaw + i;
        const float *restrict sin_yaw = has_nu ? s->sn : a->sin_yaw + i;
        for (int j = 0; j < n; j++) {
            const float ex = s->x[j] - rx, ey = s->y[j] - ry;
            const float sx = s->x[j] - s->xp[j], sy = s->y[j] - s->yp[j];
            s->position[j] += ex * ex + ey * ey;
            s->heading[j] += 1.0f - w[REF_COS] * cos_yaw[j] - w[REF_SIN] * sin_yaw[j];
            s->traversability[j] += (1.0f - s->fp[j]) * sqrtf(sx * sx + sy * sy);
            s->clearance[j] += s->def[j];
        }
    }
    if (move) {
        const float *restrict v = a->v + i, *restrict omega = a->omega + i;
        if (has_nu) {
            const float dt = p->dt;
            /* motion.headings' order of operations, one step. */
            for (int j = 0; j < n; j++) {
                s->dx[j] = (v[j] * s->c[j]) * dt;
                s->dy[j] = (v[j] * s->sn[j]) * dt;
                s->yaw[j] += s->turn[j] * omega[j];
            }
        }
        const float *restrict dxs = has_nu ? s->dx : a->dx + i, *restrict dys = has_nu ? s->dy : a->dy + i;
        for (int j = 0; j < n; j++) {
            const float dx = dxs[j], dy = dys[j], m = s->m[j];
            /* motion.rollout's order of operations, for the same rounding. */
            s->hx[j] += (dx * h[0] + dy * h[1]) * m;
            s->hy[j] += (dx * h[3] + dy * h[4]) * m;
            s->hw[j] += (dx * h[6] + dy * h[7]) * m;
            s->xp[j] = s->x[j];
            s->yp[j] = s->y[j];
            s->x[j] += dx * m;
            s->y[j] += dy * m;
            s->effort[j] += w[R_V] * v[j] * v[j] + w[R_OMEGA] * omega[j] * omega[j];
        }
    }
}

static inline __attribute__((always_inline)) void tile(const Problem *p, const Planes *a, int k, int n,
                                                       float *restrict cost, float *restrict ends, const int has_map,
                                                       const int keep, const int has_nu) {
    const float *restrict h = a->h, *restrict w = a->w, *restrict ref = a->ref;
    const int T = p->T;
    Tile s;
    memset(&s, 0, sizeof s);
    for (int j = 0; j < n; j++) s.hx[j] = h[2], s.hy[j] = h[5], s.hw[j] = h[8], s.yaw[j] = p->yaw0;
    for (int t = 0; t <= T; t++) {
        look(p, a, &s, t, n, has_map, has_nu);
        advance(p, a, &s, t, k, n, t > 0, t < T, keep, has_nu);
    }
    for (int j = 0; j < n; j++) {
        const float ex = s.x[j] - ref[2 * T], ey = s.y[j] - ref[2 * T + 1];
        cost[k + j] = w[Q_TERMINAL] * (ex * ex + ey * ey) + w[Q_POSITION] * s.position[j]
                      + w[Q_YAW] * 2.0f * s.heading[j] + s.effort[j]
                      + w[W_TRAVERSABILITY] * s.traversability[j] + w[W_CLEARANCE] * s.clearance[j];
        ends[k + j] = s.x[j];
        ends[p->K + k + j] = s.y[j];
        if (has_nu) ends[2L * p->K + k + j] = s.yaw[j];
    }
}

/* dx, dy: [T, K] displacement at mu = 1 (dt v cos yaw, dt v sin yaw); cos, sin: [T + 1, K] (all four
 * NULL with has_nu); v, omega: [T, K]; tex: [H + 2, W + 2, 8] or NULL (mu = 1 everywhere; has_nu
 * needs a map); h: the 3x3 ground -> grid transform at the origin, row-major; ref: [T + 1, 2]; w:
 * WEIGHTS floats.
 * Out: cost [K], ends [3, K] (x_T, y_T, and with has_nu yaw_T) and, when x is not NULL, x, y, mu,
 * footprint_mu, deficit [T + 1, K] (motion.Rollouts' planes; with has_nu yaw, cos_out, sin_out too),
 * for samples [k0, k1) only. */
void rollout_cost(const Problem *p, int k0, int k1, const float *dx, const float *dy, const float *cos_yaw,
                  const float *sin_yaw, const float *v, const float *omega, const float *tex, const float *h,
                  const float *ref, const float *w, float *x, float *y, float *yaw, float *cos_out, float *sin_out,
                  float *mu, float *footprint_mu, float *deficit, float *cost, float *ends) {
    const Planes a = {dx, dy, cos_yaw, sin_yaw, v, omega, tex, h, ref, w, x, y, yaw, cos_out, sin_out, mu,
                      footprint_mu, deficit};
    /* Constant flags into the inlined tile, so no loop over samples tests them. */
    for (int k = k0; k < k1; k += TILE) {
        const int n = k1 - k < TILE ? k1 - k : TILE;
        if (p->has_nu && x) tile(p, &a, k, n, cost, ends, 1, 1, 1);
        else if (p->has_nu) tile(p, &a, k, n, cost, ends, 1, 0, 1);
        else if (tex && x) tile(p, &a, k, n, cost, ends, 1, 1, 0);
        else if (tex) tile(p, &a, k, n, cost, ends, 1, 0, 0);
        else if (x) tile(p, &a, k, n, cost, ends, 0, 1, 0);
        else tile(p, &a, k, n, cost, ends, 0, 0, 0);
    }
}

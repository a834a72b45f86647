/* The arm-arm rows (d_self) of a pairwise self network: the C kernel of the self part of
 * `Controller._distances` (gms_jax/realtime/controller.py) for a kinematic pairwise network
 * with the silu activation, computing in float32 (`Controller(net_dtype="float32")`).
 *
 *   self_rows(cap_a, cap_b, S, moved_by, cap_radius, self_margin, self_gate, k,
 *             pair_keypoints, W0, pair_bias, hidden_W, hidden_b, w_out, b_out,
 *             d_out, grad_out) -> the number of pairs evaluated
 *
 * In one call, from the world capsule endpoints of both arms (12 capsules each; an arm's 24
 * keypoints are the 12 starts a, then the 12 ends b):
 *  1. the capsule pairs whose exact distance leaves them in reach of a row
 *     (`Controller._self_pairs`, `geometry.capsule_pair_distances`; the exact distance only
 *     of the pairs that bounds by the capsules' midpoints leave in reach: `self_pairs`);
 *  2. the network on those pairs (`NumpyMLP._pairwise_forward`): the pair's four smoothed
 *     keypoint distances sqrt(sq + eps^2) (sq: the squared distance of a left and a right
 *     keypoint) through the first layer W0 plus the pair's bias (the
 *     first bias + its embedding), silu hidden layers and a linear output;
 *  3. the k smallest outputs ascending (`NumpyMLP.smallest`), those at or above the gate taken
 *     as +inf; for each other the backward pass through the network (float32) to its four
 *     distances, and the chain rule through the joints' hinges to the 14 joint angles (float64,
 *     `KinematicFeatures.self_grad`).
 *
 * The network's loops exist three times (`Net.simd`): AVX-512 and AVX2 + FMA intrinsics (the
 * same numbers, common.h), taken where the CPU has them and H is a multiple of 8 (an AVX2
 * register's 8 lanes), and portable C for the rest. gcc's
 * own vectorisation of such loops proved fragile (register-blocked sums kept in memory, the
 * dot products' partial sums too, the silu not vectorised where its clamps and exp share a
 * loop); with the intrinsics the whole call is ~3.3x faster than with the portable loops on
 * the bundle's 3 x 128 network. There a dense layer runs on blocks of ROWS pairs by 16
 * outputs whose sums stay in registers over the layer's inputs, the weights read as stored
 * ((in, out) row-major), each weight row loaded once for the ROWS pairs.
 */
#include <float.h>
#include <stdint.h>
#include <stdlib.h>

#include "common.h"
#include "dense.h" /* the layers' products; ROWS pairs (forward) or rows (backward) a block */

#define N_CAPS 12                    /* capsules per arm */
#define N_KP (2 * N_CAPS)            /* keypoints per arm: a of every capsule, then b */
#define N_PAIRS (N_CAPS * N_CAPS)    /* capsule pairs (left i, right j), row-major */
#define N_ARM 7                      /* joints per arm */
#define KEYPOINT_EPS 1e-3            /* [m], features.KEYPOINT_EPS */
#define PAIR_SLACK 1e-9              /* [m], controller.PAIR_SLACK */
#define MAX_HIDDEN 16                /* the most middle (H x H) layers */
#define MAX_WIDTH 4096               /* the widest hidden layer H */

/* ---- geometry (float64) ------------------------------------------------------------------- */

/* The squared distance of left keypoint l and right keypoint r (flat = 24 l + r) of kp
 * (2, 24, 3). */
static double keypoint_sq(const double *kp, int64_t flat) {
    const double *p = kp + 3 * (flat / N_KP), *o = kp + 3 * (N_KP + flat % N_KP);
    const double dx = p[0] - o[0], dy = p[1] - o[1], dz = p[2] - o[2];
    return dx * dx + dy * dy + dz * dz;
}

/* max(x, 0) and min(a, b) as numpy's maximum / minimum: NaN propagates. */

/* a before b in numpy's ascending sort: NaN after every number. */
static int sorts_before(double a, double b) { return a < b || (isnan(b) && !isnan(a)); }

static double dot3(const double *x, const double *y) {
    return x[0] * y[0] + x[1] * y[1] + x[2] * y[2];
}

static void cross3(const double *x, const double *y, double *out) {
    out[0] = x[1] * y[2] - x[2] * y[1];
    out[1] = x[2] * y[0] - x[0] * y[2];
    out[2] = x[0] * y[1] - x[1] * y[0];
}

/* clip(num / den, 0, 1) where ok, else 0 (primitives._unit_ratio). */
static double unit_ratio(double num, double den, int ok) {
    if (!ok) return 0.0;
    const double c = num < 0.0 ? 0.0 : (num > den ? den : num);
    return c / den;
}

/* The signed distance [m] of left capsule i and right capsule j from their world endpoints
 * cap_a, cap_b (2, 12, 3) and radii (2, 12): the segments' distance by
 * `geometry.capsule_pair_distances`' formula (Ericson's, as
 * gms_jax.geometry.segment_segment_closest) minus both radii. */
static double pair_distance(const double *cap_a, const double *cap_b, const double *radius,
                            int i, int j) {
    const double eps2 = DBL_EPSILON * DBL_EPSILON, floor = sqrt(DBL_MIN);
    const double *a0 = cap_a + 3 * i, *a1 = cap_b + 3 * i;
    const double *b0 = cap_a + 3 * (N_CAPS + j), *b1 = cap_b + 3 * (N_CAPS + j);
    double d1[3], d2[3], r[3], n[3], c2r[3];
    for (int x = 0; x < 3; x++) {
        d1[x] = a1[x] - a0[x];
        d2[x] = b1[x] - b0[x];
        r[x] = a0[x] - b0[x];
    }
    const double aa = dot3(d1, d1), ee = dot3(d2, d2), bd = dot3(d1, d2);
    const double c = dot3(d1, r), f = dot3(d2, r);
    const double scale2 = aa + ee + dot3(r, r);
    const double lim = eps2 * scale2 > floor ? eps2 * scale2 : floor;
    const int ok1 = aa > lim, ok2 = ee > lim;
    cross3(d1, d2, n);
    cross3(d2, r, c2r);
    const double nn = dot3(n, n);
    const int skew = ok1 && ok2 && nn > (eps2 * aa * ee > floor ? eps2 * aa * ee : floor);
    double sp = unit_ratio(dot3(c2r, n), nn, skew);
    const double tp = unit_ratio(bd * sp + f, ee, ok2);
    sp = unit_ratio(bd * tp - c, aa, ok1);
    double gap = 0.0;
    for (int x = 0; x < 3; x++) {
        const double e = r[x] + sp * d1[x] - tp * d2[x];
        gap += e * e;
    }
    return sqrt(gap) - radius[i] - radius[N_CAPS + j];
}

/* Bounds lo <= D <= hi (144,) on the pair distances (to rounding): the segments' distance
 * lies between the distance of their midpoints minus both half lengths and the distance of
 * their midpoints (which lie on them); each minus both radii. */
static void pair_bounds(const double *cap_a, const double *cap_b, const double *radius,
                        double *lo, double *hi) {
    double mid[2 * N_CAPS][3], half[2 * N_CAPS];
    for (int c = 0; c < 2 * N_CAPS; c++) {
        double dd = 0.0;
        for (int x = 0; x < 3; x++) {
            mid[c][x] = 0.5 * (cap_a[3 * c + x] + cap_b[3 * c + x]);
            const double e = cap_b[3 * c + x] - cap_a[3 * c + x];
            dd += e * e;
        }
        half[c] = 0.5 * sqrt(dd);
    }
    for (int i = 0; i < N_CAPS; i++)
        for (int j = 0; j < N_CAPS; j++) {
            double dd = 0.0;
            for (int x = 0; x < 3; x++) {
                const double e = mid[i][x] - mid[N_CAPS + j][x];
                dd += e * e;
            }
            const double far = sqrt(dd) - radius[i] - radius[N_CAPS + j];
            hi[N_CAPS * i + j] = far;
            lo[N_CAPS * i + j] = far - half[i] - half[N_CAPS + j];
        }
}

/* The indices (ascending) of the k smallest of v (n,) in numpy's stable ascending order, by
 * insertion; returns min(k, n). */
static int smallest_k(const double *v, int n, int k, int *out) {
    int kept = 0;
    for (int p = 0; p < n; p++) {
        int at = kept;
        while (at > 0 && sorts_before(v[p], v[out[at - 1]])) at--;
        if (at >= k) continue;
        if (kept < k) kept++;
        for (int t = kept - 1; t > at; t--) out[t] = out[t - 1];
        out[at] = p;
    }
    return kept;
}

/* The candidate pairs (`Controller._self_pairs`), in the order the network runs on them:
 * those whose exact distance D minus the margin is below the k-th smallest distance plus the
 * margin (at least k outputs lie below that) and below the gate (both + PAIR_SLACK), every pair
 * for an infinite margin; ascending by (D, pair index). Fills D (144,); returns their count. */
static int self_pairs(const double *cap_a, const double *cap_b, const double *radius,
                      double margin, double gate, int k, int *pairs, double *D) {
    if (isinf(margin) && margin > 0) {
        for (int p = 0; p < N_PAIRS; p++) {
            D[p] = pair_distance(cap_a, cap_b, radius, p / N_CAPS, p % N_CAPS);
            pairs[p] = p;
        }
        return N_PAIRS;
    }
    /* The exact distance only where the bounds leave a pair in reach: D <= hi_k (the k-th
     * smallest upper bound) for the k-th smallest D, so a pair whose lower bound minus the
     * margin reaches min(hi_k + margin, gate) (+ slack for the rounding of either) cannot be
     * a candidate (+inf here). Where such a pair is among the k smallest D, the gate is the
     * cutoff below with or without it: the same candidates as from every exact distance. */
    double lo[N_PAIRS], hi[N_PAIRS];
    int order[N_PAIRS];
    pair_bounds(cap_a, cap_b, radius, lo, hi);
    smallest_k(hi, N_PAIRS, k, order);
    double reach = hi[order[k - 1]] + PAIR_SLACK + margin;
    if (gate < reach) reach = gate;
    for (int p = 0; p < N_PAIRS; p++)
        D[p] = lo[p] - PAIR_SLACK - margin >= reach + PAIR_SLACK
                   ? INFINITY
                   : pair_distance(cap_a, cap_b, radius, p / N_CAPS, p % N_CAPS);
    smallest_k(D, N_PAIRS, k, order);
    double cutoff = D[order[k - 1]] + margin;
    if (gate < cutoff) cutoff = gate;
    cutoff += PAIR_SLACK;
    int m = 0;
    for (int p = 0; p < N_PAIRS; p++) {
        if (!(D[p] - margin < cutoff)) continue;
        int at = m++; /* insertion by (D, index): the candidates are few */
        for (; at > 0 && D[pairs[at - 1]] > D[p]; at--) pairs[at] = pairs[at - 1];
        pairs[at] = p;
    }
    return m;
}

/* Whether evaluated row a comes before row b among the outputs v: by value (NaN last), ties
 * by pair index (numpy's stable order over the ascending pairs). */
static int row_before(const double *v, const int *pairs, int a, int b) {
    if (sorts_before(v[a], v[b])) return 1;
    return !sorts_before(v[b], v[a]) && pairs[a] < pairs[b];
}

/* The rows (k of them, fewer if n < k) of the k smallest of v (n,) by `row_before`, in that
 * order, by insertion; returns min(k, n). */
static int smallest_rows(const double *v, const int *pairs, int n, int k, int *out) {
    int kept = 0;
    for (int p = 0; p < n; p++) {
        int at = kept;
        while (at > 0 && row_before(v, pairs, p, out[at - 1])) at--;
        if (at >= k) continue;
        if (kept < k) kept++;
        for (int t = kept - 1; t > at; t--) out[t] = out[t - 1];
        out[at] = p;
    }
    return kept;
}

/* ---- the network (float32) ---------------------------------------------------------------- */

/* In place, x (n,) -> silu(x) = x s with s = 1 / (1 + exp(-x)), and dact (n,) = silu'(x) =
 * s (1 + x (1 - s)) (`mlp._act`, `_act_grad`). exp's argument is capped at 80 as in
 * `mlp._sigmoid`, and at -87 (s = 1 to float32's resolution); a NaN x gives exp(80) but stays
 * NaN in both outputs. Two passes (the clamped argument first, in dact), each vectorised. */
static void silu_c(float *restrict x, float *restrict dact, size_t n) {
    for (size_t i = 0; i < n; i++) {
        const float t = -x[i] < 80.0f ? -x[i] : 80.0f;
        dact[i] = t > -87.0f ? t : -87.0f;
    }
    for (size_t i = 0; i < n; i++) {
        const float s = 1.0f / (1.0f + expf_poly(dact[i]));
        dact[i] = s * (1.0f + x[i] * (1.0f - s));
        x[i] *= s;
    }
}

#ifdef HAVE_AVX2
/* `expf_poly` (common.h) on 8 lanes (the same reduction and polynomial, by FMAs). */
AVX2 static inline __m256 exp_avx2(__m256 t) {
    const __m256 n = _mm256_round_ps(_mm256_mul_ps(t, _mm256_set1_ps(1.44269504f)),
                                     _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
    __m256 f = _mm256_fnmadd_ps(n, _mm256_set1_ps(0.693359375f), t);
    f = _mm256_fmadd_ps(n, _mm256_set1_ps(2.12194440e-4f), f);
    __m256 p = _mm256_set1_ps(1.9875691500e-4f);
    p = _mm256_fmadd_ps(p, f, _mm256_set1_ps(1.3981999507e-3f));
    p = _mm256_fmadd_ps(p, f, _mm256_set1_ps(8.3334519073e-3f));
    p = _mm256_fmadd_ps(p, f, _mm256_set1_ps(4.1665795894e-2f));
    p = _mm256_fmadd_ps(p, f, _mm256_set1_ps(1.6666665459e-1f));
    p = _mm256_fmadd_ps(p, f, _mm256_set1_ps(5.0000001201e-1f));
    const __m256 e =
        _mm256_add_ps(_mm256_fmadd_ps(_mm256_mul_ps(p, f), f, f), _mm256_set1_ps(1.0f));
    const __m256i bits = _mm256_slli_epi32(
        _mm256_add_epi32(_mm256_cvtps_epi32(n), _mm256_set1_epi32(127)), 23);
    return _mm256_mul_ps(e, _mm256_castsi256_ps(bits));
}

/* `silu_c` on 8 lanes, n a multiple of 8 (min / max take the bound for a NaN, as there). */
AVX2 static void silu_avx2(float *x, float *dact, size_t n) {
    const __m256 one = _mm256_set1_ps(1.0f);
    for (size_t i = 0; i < n; i += 8) {
        const __m256 xi = _mm256_loadu_ps(x + i);
        __m256 t = _mm256_min_ps(_mm256_sub_ps(_mm256_setzero_ps(), xi), _mm256_set1_ps(80.0f));
        t = _mm256_max_ps(t, _mm256_set1_ps(-87.0f));
        const __m256 s = _mm256_div_ps(one, _mm256_add_ps(one, exp_avx2(t)));
        const __m256 d = _mm256_mul_ps(s, _mm256_fmadd_ps(xi, _mm256_sub_ps(one, s), one));
        _mm256_storeu_ps(dact + i, d);
        _mm256_storeu_ps(x + i, _mm256_mul_ps(xi, s));
    }
}

/* `exp_avx2` on 16 lanes (the same operations). */
AVX512 static inline __m512 exp_avx512(__m512 t) {
    const __m512 n = _mm512_roundscale_ps(_mm512_mul_ps(t, _mm512_set1_ps(1.44269504f)),
                                          _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
    __m512 f = _mm512_fnmadd_ps(n, _mm512_set1_ps(0.693359375f), t);
    f = _mm512_fmadd_ps(n, _mm512_set1_ps(2.12194440e-4f), f);
    __m512 p = _mm512_set1_ps(1.9875691500e-4f);
    p = _mm512_fmadd_ps(p, f, _mm512_set1_ps(1.3981999507e-3f));
    p = _mm512_fmadd_ps(p, f, _mm512_set1_ps(8.3334519073e-3f));
    p = _mm512_fmadd_ps(p, f, _mm512_set1_ps(4.1665795894e-2f));
    p = _mm512_fmadd_ps(p, f, _mm512_set1_ps(1.6666665459e-1f));
    p = _mm512_fmadd_ps(p, f, _mm512_set1_ps(5.0000001201e-1f));
    const __m512 e =
        _mm512_add_ps(_mm512_fmadd_ps(_mm512_mul_ps(p, f), f, f), _mm512_set1_ps(1.0f));
    const __m512i bits = _mm512_slli_epi32(
        _mm512_add_epi32(_mm512_cvtps_epi32(n), _mm512_set1_epi32(127)), 23);
    return _mm512_mul_ps(e, _mm512_castsi512_ps(bits));
}

/* `silu_avx2` on 16 lanes (n a multiple of 8: a last 8 by `silu_avx2`). */
AVX512 static void silu_avx512(float *x, float *dact, size_t n) {
    const __m512 one = _mm512_set1_ps(1.0f);
    size_t i = 0;
    for (; i + 16 <= n; i += 16) {
        const __m512 xi = _mm512_loadu_ps(x + i);
        __m512 t = _mm512_min_ps(_mm512_sub_ps(_mm512_setzero_ps(), xi), _mm512_set1_ps(80.0f));
        t = _mm512_max_ps(t, _mm512_set1_ps(-87.0f));
        const __m512 s = _mm512_div_ps(one, _mm512_add_ps(one, exp_avx512(t)));
        const __m512 d = _mm512_mul_ps(s, _mm512_fmadd_ps(xi, _mm512_sub_ps(one, s), one));
        _mm512_storeu_ps(dact + i, d);
        _mm512_storeu_ps(x + i, _mm512_mul_ps(xi, s));
    }
    if (i < n) silu_avx2(x + i, dact + i, n - i);
}
#endif

/* The network's float32 arrays (views into the caller's buffers): H wide, `hidden` middle
 * layers; simd: which loops run (`simd_for`: an ISA_* level). */
typedef struct {
    size_t H, hidden;
    int simd;
    const float *W0;            /* (4, H) first layer */
    const float *pair_bias;     /* (144, H) first bias + pair embedding */
    const float *W[MAX_HIDDEN]; /* (H, H) middle layers */
    const float *b[MAX_HIDDEN]; /* (H,) */
    const float *w_out;         /* (H,) output layer */
    float b_out;
} Net;

/* The layers' loops, AVX-512, AVX2 or portable (`Net.simd`); rows a multiple of ROWS. */
static void dense(const Net *net, const float *x, size_t rows, size_t n_in, const float *W,
                  size_t n, float *out) {
    dense_rows(x, rows, n_in, W, n, out, net->simd, NULL, 0);
}

static void dense_back(const Net *net, const float *g, size_t rows, size_t n, const float *W,
                       size_t n_in, float *out) {
    dense_back_rows(g, rows, n, W, n_in, out, net->simd);
}

static void silu(const Net *net, float *x, float *dact, size_t n) {
#ifdef HAVE_AVX2
    if (net->simd == ISA_AVX512) {
        silu_avx512(x, dact, n);
        return;
    }
    if (net->simd == ISA_AVX2) {
        silu_avx2(x, dact, n);
        return;
    }
#endif
    silu_c(x, dact, n);
}

/* Each of the rows (H,) of h set to b + stride * index[row] (index NULL: to b). */
static void fill_rows(float *h, size_t rows, size_t H, const float *b, size_t stride,
                      const int *index) {
    for (size_t p = 0; p < rows; p++)
        memcpy(h + p * H, b + (index ? stride * (size_t)index[p] : 0), H * sizeof(float));
}

/* The network on rows (a multiple of ROWS) pairs with inputs x (rows, 4): outputs out (rows,),
 * and each layer's activation derivative dact[layer] (rows, H) for `backward`; h0, h1
 * (rows, H) scratch. */
static void forward(const Net *net, const int *pairs, const float *x, size_t rows, float *h0,
                    float *h1, float *const *dact, float *out) {
    const size_t H = net->H;
    fill_rows(h0, rows, H, net->pair_bias, H, pairs);
    dense(net, x, rows, 4, net->W0, H, h0);
    silu(net, h0, dact[0], rows * H);
    for (size_t layer = 0; layer < net->hidden; layer++) {
        fill_rows(h1, rows, H, net->b[layer], 0, NULL);
        dense(net, h0, rows, H, net->W[layer], H, h1);
        silu(net, h1, dact[layer + 1], rows * H);
        float *swap = h0;
        h0 = h1;
        h1 = swap;
    }
    dense_back(net, h0, rows, H, net->w_out, 1, out); /* h w_out: one dot product per row */
    for (size_t p = 0; p < rows; p++) out[p] += net->b_out;
}

/* a (n,) *= b (n,) */
static void scale_by(float *a, const float *b, size_t n) {
    for (size_t i = 0; i < n; i++) a[i] *= b[i];
}

/* The gradients gx (rows, 4) of the outputs at `which` (rows, a multiple of ROWS; indices into
 * the forward pass's pairs) w.r.t. their inputs, from the forward pass's dact; g0, g1
 * (rows, H) scratch. */
static void backward(const Net *net, const int *which, size_t rows, float *const *dact,
                     float *g0, float *g1, float *gx) {
    const size_t H = net->H;
    fill_rows(g0, rows, H, net->w_out, 0, NULL);
    for (size_t layer = net->hidden; layer > 0; layer--) {
        for (size_t r = 0; r < rows; r++)
            scale_by(g0 + r * H, dact[layer] + (size_t)which[r] * H, H);
        dense_back(net, g0, rows, H, net->W[layer - 1], H, g1);
        float *swap = g0;
        g0 = g1;
        g1 = swap;
    }
    for (size_t r = 0; r < rows; r++) scale_by(g0 + r * H, dact[0] + (size_t)which[r] * H, H);
    dense_back(net, g0, rows, H, net->W0, 4, gx);
}

/* ---- the chain rule to the joints (float64) ----------------------------------------------- */

/* grad (14,) of one row from its gradients gx (4,) w.r.t. the distances at keypoint pairs
 * keypoints (4,) (flat l * 24 + r), `KinematicFeatures.self_grad`: the distance of left
 * keypoint k_l and right k_r moves with k_l by (k_l - k_r) / dist, and joint j turns the
 * keypoints it moves (moved_by) about its axis z_j through a_j, d k / d q_j = z_j x (k - a_j),
 * so its gradient is the sum of f . (z_j x (k - a_j)) over the forces f on its keypoints. */
static void joint_grad(const double *kp, const double *dist, const float *gx,
                       const int64_t *keypoints, const double *hinge_z, const double *hinge_a,
                       const double *moved_by, double *grad) {
    for (int j = 0; j < 2 * N_ARM; j++) grad[j] = 0.0;
    for (int c = 0; c < 4; c++) {
        const int64_t flat = keypoints[c];
        const int kpt[2] = {(int)(flat / N_KP), (int)(flat % N_KP)}; /* left l, right r */
        const double w = (double)gx[c] / dist[flat];
        const double *kl = kp + 3 * kpt[0], *kr = kp + 3 * (N_KP + kpt[1]);
        for (int arm = 0; arm < 2; arm++) {
            const double *k = arm ? kr : kl, *other = arm ? kl : kr;
            const double f[3] = {w * (k[0] - other[0]), w * (k[1] - other[1]),
                                 w * (k[2] - other[2])};
            for (int j = 0; j < N_ARM; j++) {
                const double moved = moved_by[N_KP * j + kpt[arm]];
                const double *z = hinge_z + 3 * (N_ARM * arm + j);
                const double *a = hinge_a + 3 * (N_ARM * arm + j);
                const double v[3] = {k[0] - a[0], k[1] - a[1], k[2] - a[2]};
                const double zxv[3] = {z[1] * v[2] - z[2] * v[1], z[2] * v[0] - z[0] * v[2],
                                       z[0] * v[1] - z[1] * v[0]};
                grad[N_ARM * arm + j] += moved * (f[0] * zxv[0] + f[1] * zxv[1] + f[2] * zxv[2]);
            }
        }
    }
}

/* ---- the call ----------------------------------------------------------------------------- */

/* Scratch of one call (one allocation): the forward pass on `rows` pairs, the backward pass on
 * `back_rows` rows, H wide with `layers` activations. */
typedef struct {
    float *block, *x, *h0, *h1, *out, *g0, *g1, *gx;
    float *dact[MAX_HIDDEN + 1];
} Scratch;

static int scratch_alloc(Scratch *s, size_t rows, size_t back_rows, size_t H, size_t layers) {
    const size_t size = rows * (4 + 1 + (2 + layers) * H) + back_rows * (4 + 2 * H);
    s->block = malloc(size * sizeof(float));
    if (!s->block) {
        PyErr_NoMemory();
        return 0;
    }
    float *at = s->block;
    s->x = at, at += 4 * rows;
    s->out = at, at += rows;
    s->h0 = at, at += rows * H;
    s->h1 = at, at += rows * H;
    for (size_t i = 0; i < layers; i++) s->dact[i] = at, at += rows * H;
    s->g0 = at, at += back_rows * H;
    s->g1 = at, at += back_rows * H;
    s->gx = at;
    return 1;
}

/* The rows: d (k,), grad (k, 14); returns the number of pairs evaluated, or -1 with an
 * exception set (out of memory). */
static int rows_of(const double *cap_a, const double *cap_b, const double *hinge_z,
                   const double *hinge_a, const double *moved_by, const double *radius,
                   double margin, double gate, int k,
                   const int64_t *pair_keypoints, const Net *net, double *d, double *grad) {
    double kp[2 * N_KP * 3]; /* keypoints (2, 24, 3): a, then b */
    for (int arm = 0; arm < 2; arm++) {
        memcpy(kp + 3 * N_KP * arm, cap_a + 3 * N_CAPS * arm, 3 * N_CAPS * sizeof(double));
        memcpy(kp + 3 * (N_KP * arm + N_CAPS), cap_b + 3 * N_CAPS * arm,
               3 * N_CAPS * sizeof(double));
    }
    int pairs[N_PAIRS + ROWS];
    double D[N_PAIRS];
    const int m = self_pairs(cap_a, cap_b, radius, margin, gate, k, pairs, D);
    for (int i = 0; i < k; i++) d[i] = INFINITY;
    memset(grad, 0, (size_t)k * 2 * N_ARM * sizeof(double));
    if (m == 0) return 0;
    Scratch s;
    if (!scratch_alloc(&s, round_to((size_t)m, ROWS), round_to((size_t)k, ROWS), net->H,
                       net->hidden + 1))
        return -1;
    /* The network on blocks of ROWS candidates, nearest first, until no candidate left can
     * be among the k smallest outputs below the gate: with every output within the margin of
     * its pair's distance, none whose D - margin exceeds the k-th smallest output so far, or
     * reaches the gate (`Controller._self_evaluated`; about half the pairs of the static bound
     * alone where the arms are close). */
    double dist[N_KP * N_KP]; /* sqrt(sq + eps^2), where the pairs read it */
    double out[N_PAIRS + ROWS];
    int which[N_PAIRS + ROWS], n = 0, done = 0;
    while (done < m) {
        int block[ROWS]; /* a short last block padded with copies of its last pair */
        for (int r = 0; r < ROWS; r++) block[r] = pairs[done + r < m ? done + r : m - 1];
        float *x = s.x + 4 * (size_t)done, *dact[MAX_HIDDEN + 1];
        for (size_t layer = 0; layer <= net->hidden; layer++)
            dact[layer] = s.dact[layer] + (size_t)done * net->H;
        for (int r = 0; r < ROWS; r++)
            for (int c = 0; c < 4; c++) {
                const int64_t flat = pair_keypoints[4 * block[r] + c];
                dist[flat] = sqrt(keypoint_sq(kp, flat) + KEYPOINT_EPS * KEYPOINT_EPS);
                x[4 * r + c] = (float)dist[flat];
            }
        forward(net, block, x, ROWS, s.h0, s.h1, dact, s.out + done);
        const int end = done + ROWS < m ? done + ROWS : m;
        for (int p = done; p < end; p++) out[p] = s.out[p];
        done = end;
        n = smallest_rows(out, pairs, done, k, which);
        if (done < m) {
            const double next = D[pairs[done]] - margin - PAIR_SLACK;
            if (next >= gate || (n == k && next > out[which[k - 1]])) break;
        }
    }
    int kept = 0; /* below the gate (the order keeps them first); +inf for gate None */
    for (int t = 0; t < n; t++) {
        d[t] = out[which[t]];
        if (isinf(gate) && gate > 0) kept++;
        else if (d[t] < gate) kept++;
        else d[t] = INFINITY;
    }
    if (kept) {
        const size_t back_rows = round_to((size_t)kept, ROWS);
        for (size_t t = (size_t)kept; t < back_rows; t++) which[t] = which[kept - 1];
        backward(net, which, back_rows, s.dact, s.g0, s.g1, s.gx);
        for (int t = 0; t < kept; t++)
            joint_grad(kp, dist, s.gx + 4 * t, pair_keypoints + 4 * pairs[which[t]], hinge_z,
                       hinge_a, moved_by, grad + 2 * N_ARM * t);
    }
    free(s.block);
    return done;
}

/* Joint j's world axis z and anchor (2, 7, 3) each: frame j + 1's z column and origin in the
 * joint frames S (2, 9, 4, 4). */
static void hinges_of(const double *S, double *hz, double *ha) {
    for (int arm = 0; arm < 2; arm++)
        for (int j = 0; j < N_ARM; j++)
            for (int x = 0; x < 3; x++) {
                const double *F = S + 16 * (9 * arm + 1 + j) + 4 * x;
                hz[3 * (N_ARM * arm + j) + x] = F[2];
                ha[3 * (N_ARM * arm + j) + x] = F[3];
            }
}

/* pair_keypoints (144, 4): entries in [0, 576), distinct within a pair (their gradients are
 * assigned, not summed, by the numpy code). */
static int check_pair_keypoints(const int64_t *pk) {
    for (int p = 0; p < N_PAIRS; p++)
        for (int c = 0; c < 4; c++) {
            const int64_t v = pk[4 * p + c];
            int ok = v >= 0 && v < N_KP * N_KP;
            for (int e = 0; e < c; e++) ok = ok && pk[4 * p + e] != v;
            if (!ok) {
                PyErr_Format(PyExc_ValueError,
                             "pair_keypoints: pair %d needs distinct entries in [0, %d)", p,
                             N_KP * N_KP);
                return 0;
            }
        }
    return 1;
}

/* The self network's arrays into net and *pk (the pair keypoints, checked), each buffer held
 * in args[*n_args ..] (4 + 2 MAX_HIDDEN of them at most; the caller releases them): `Plan` of
 * step.c takes them so too. 0 with ValueError set on a wrong type, size or value. */
static int parse_net(PyObject *pair_keypoints, PyObject *W0, PyObject *pair_bias,
                     PyObject *hidden_W, PyObject *hidden_b, PyObject *w_out, double b_out,
                     Arg *args, int *n_args, Net *net, const int64_t **pk) {
    if (!PyTuple_Check(hidden_W) || !PyTuple_Check(hidden_b) ||
        PyTuple_GET_SIZE(hidden_W) != PyTuple_GET_SIZE(hidden_b) ||
        PyTuple_GET_SIZE(hidden_W) > MAX_HIDDEN) {
        PyErr_Format(PyExc_ValueError,
                     "hidden_W, hidden_b: expected two tuples of at most %d layers each",
                     MAX_HIDDEN);
        return 0;
    }
    *pk = arg_array(pair_keypoints, &args[(*n_args)++], 'q', 4 * N_PAIRS, 0, "pair_keypoints");
    if (!*pk || !check_pair_keypoints(*pk)) return 0;
    Arg *bias_arg = &args[(*n_args)++];
    const float *bias = arg_array(pair_bias, bias_arg, 'f', -1, 0, "pair_bias");
    if (!bias) return 0;
    *net = (Net){.H = (size_t)(arg_count(bias_arg) / N_PAIRS),
                 .hidden = (size_t)PyTuple_GET_SIZE(hidden_W), .pair_bias = bias,
                 .b_out = (float)b_out};
    net->simd = simd_for(net->H);
    const Py_ssize_t H = (Py_ssize_t)net->H;
    if (H < 1 || H > MAX_WIDTH || arg_count(bias_arg) != N_PAIRS * H) {
        PyErr_Format(PyExc_ValueError, "pair_bias: expected (144, H) with 1 <= H <= %d",
                     MAX_WIDTH);
        return 0;
    }
    net->W0 = arg_array(W0, &args[(*n_args)++], 'f', 4 * H, 0, "W0");
    if (!net->W0) return 0;
    net->w_out = arg_array(w_out, &args[(*n_args)++], 'f', H, 0, "w_out");
    if (!net->w_out) return 0;
    for (size_t i = 0; i < net->hidden; i++) {
        net->W[i] = arg_array(PyTuple_GET_ITEM(hidden_W, i), &args[(*n_args)++], 'f', H * H, 0,
                              "hidden_W");
        if (!net->W[i]) return 0;
        net->b[i] = arg_array(PyTuple_GET_ITEM(hidden_b, i), &args[(*n_args)++], 'f', H, 0,
                              "hidden_b");
        if (!net->b[i]) return 0;
    }
    return 1;
}

#ifndef GMS_NATIVE_UNITY /* step.c includes this file for its functions */
enum { A_CAP_A, A_CAP_B, A_S, A_MOVED, A_RADIUS, A_D, A_GRAD, N_FIXED };

static PyObject *py_self_rows(PyObject *self, PyObject *a) {
    (void)self;
    PyObject *o[N_FIXED], *pk_obj, *W0, *bias, *hidden_W, *hidden_b, *w_out;
    Arg args[N_FIXED + 4 + 2 * MAX_HIDDEN] = {0};
    int n_args = N_FIXED;
    PyObject *result = NULL;
    double margin, gate, b_out;
    Py_ssize_t k;
    if (!PyArg_ParseTuple(a, "OOOOOddnOOOOOOdOO", &o[A_CAP_A], &o[A_CAP_B], &o[A_S],
                          &o[A_MOVED], &o[A_RADIUS], &margin, &gate, &k, &pk_obj, &W0, &bias,
                          &hidden_W, &hidden_b, &w_out, &b_out, &o[A_D], &o[A_GRAD]))
        return NULL;
    if (k < 1 || k > N_PAIRS) {
        PyErr_Format(PyExc_ValueError, "k: expected 1 .. %d rows, got %zd", N_PAIRS, k);
        return NULL;
    }
    if (!(margin >= 0.0)) {
        PyErr_SetString(PyExc_ValueError, "self_margin: expected >= 0 (+inf: every pair)");
        return NULL;
    }
    const double *cap_a = arg_array(o[A_CAP_A], &args[A_CAP_A], 'd', 6 * N_CAPS, 0, "cap_a");
    const double *cap_b =
        cap_a ? arg_array(o[A_CAP_B], &args[A_CAP_B], 'd', 6 * N_CAPS, 0, "cap_b") : NULL;
    const double *S = cap_b ? arg_array(o[A_S], &args[A_S], 'd', 2 * 9 * 16, 0, "S") : NULL;
    const double *moved =
        S ? arg_array(o[A_MOVED], &args[A_MOVED], 'd', N_ARM * N_KP, 0, "moved_by") : NULL;
    const double *radius =
        moved ? arg_array(o[A_RADIUS], &args[A_RADIUS], 'd', 2 * N_CAPS, 0, "cap_radius") : NULL;
    Net net;
    const int64_t *pk;
    if (!radius ||
        !parse_net(pk_obj, W0, bias, hidden_W, hidden_b, w_out, b_out, args, &n_args, &net, &pk))
        goto done;
    double *d = arg_array(o[A_D], &args[A_D], 'd', k, 1, "d_out");
    double *grad = d ? arg_array(o[A_GRAD], &args[A_GRAD], 'd', 2 * N_ARM * k, 1, "grad_out")
                     : NULL;
    if (!grad) goto done;
    double hz[6 * N_ARM], ha[6 * N_ARM];
    hinges_of(S, hz, ha);
    const int m = rows_of(cap_a, cap_b, hz, ha, moved, radius, margin, gate, (int)k, pk,
                          &net, d, grad);
    if (m >= 0) result = PyLong_FromLong(m);
done:
    arrays_release(args, n_args);
    return result;
}

static PyObject *py_self_pairs(PyObject *self, PyObject *a) {
    (void)self;
    PyObject *o[4];
    Arg args[4] = {0};
    double margin, gate;
    int k;
    if (!PyArg_ParseTuple(a, "OOOddiO", &o[0], &o[1], &o[2], &margin, &gate, &k, &o[3]))
        return NULL;
    PyObject *result = NULL;
    const double *cap_a = arg_array(o[0], &args[0], 'd', 6 * N_CAPS, 0, "cap_a");
    const double *cap_b = cap_a ? arg_array(o[1], &args[1], 'd', 6 * N_CAPS, 0, "cap_b") : NULL;
    const double *radius =
        cap_b ? arg_array(o[2], &args[2], 'd', 2 * N_CAPS, 0, "cap_radius") : NULL;
    int64_t *out = radius ? arg_array(o[3], &args[3], 'q', N_PAIRS, 1, "pairs_out") : NULL;
    if (!out) goto done;
    if (k < 1 || k > N_PAIRS || !(margin >= 0.0)) {
        PyErr_SetString(PyExc_ValueError, "self_pairs: k in [1, 144] and margin >= 0");
        goto done;
    }
    int pairs[N_PAIRS];
    double D[N_PAIRS];
    const int m = self_pairs(cap_a, cap_b, radius, margin, gate, k, pairs, D);
    for (int i = 0; i < m; i++) out[i] = pairs[i];
    result = PyLong_FromLong(m);
done:
    arrays_release(args, 4);
    return result;
}

static PyMethodDef methods[] = {
    {"self_pairs", py_self_pairs, METH_VARARGS,
     "self_pairs(cap_a, cap_b, cap_radius, self_margin, self_gate, k, pairs_out) -> m: the "
     "candidate pairs of `self_rows` (`Controller._self_pairs`) in pairs_out[:m], in the "
     "order it evaluates them (by exact distance, then index)."},
    {"self_rows", py_self_rows, METH_VARARGS,
     "self_rows(cap_a, cap_b, S, moved_by, cap_radius, self_margin, "
     "self_gate, k, pair_keypoints, W0, pair_bias, hidden_W, hidden_b, w_out, b_out, d_out, "
     "grad_out) -> pairs evaluated: the k arm-arm rows d_out (k,), grad_out (k, 14) of a "
     "pairwise self network (float32, silu)."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "gms_jax.realtime.native._selfdist",
                                    "The arm-arm rows of a pairwise self network (selfdist.c).",
                                    -1, methods, NULL, NULL, NULL, NULL};

PyMODINIT_FUNC PyInit__selfdist(void) {
#ifdef HAVE_AVX2
    __builtin_cpu_init(); /* for __builtin_cpu_supports (idempotent) */
#endif
    return PyModule_Create(&module);
}
#endif

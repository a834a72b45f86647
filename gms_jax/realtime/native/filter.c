/* The paper's point filter and the env network's candidate points: the C kernel of
 * `Controller._filter` and `Controller._link_points` (gms_jax/realtime/controller.py).
 *
 *   filter_points(points, seg_a, seg_b, cap_a, cap_b, cap_r, r_cap, margin, kept_out, d_out
 *                 [, float32=True])
 *       -> K: the points within r_cap of a vicinity segment and at least `margin` from every
 *       capsule; their indices (ascending) in kept_out[:K], their signed distances to the 24
 *       capsules in d_out[:24 K] (row j: kept point j). float32=False: the float64 pre-tests
 *       only (the same numbers; for the tests).
 *   link_points(d_caps, link_first, link_second, env_gate, candidates, links_out, left_out,
 *               right_out) -> (n_left, n_right): the 18 gated-in links (links_out) and per arm
 *       the indices of the points the env network runs on (left_out[:n_left],
 *       right_out[:n_right]). env_gate = +inf: every link; candidates = 0: every point.
 *
 * Distances are float64 by the direct clamped projection of `geometry.py`'s formula: the
 * closest point of segment a + t d to p is t = clip((p - a) . d / |d|^2, 0, 1) (t = 0 for
 * |d|^2 <= sqrt(DBL_MIN), a zero-length segment), and the squared distance |p - a - t d|^2.
 * Unlike numpy's expanded form (|p - a|^2 - t (2 (p - a) . d - t |d|^2), ~1e-16 m^2 of
 * cancellation) it loses nothing to cancellation.
 *
 * Three passes over the points: the segments' box +- r_cap (as numpy's; four points a vector
 * where the CPU has AVX2, eight with AVX-512); the points not surely on the robot and near a
 * segment; the exact capsule test of those (all 24 distances, in 4 lanes of float64 where the
 * CPU has AVX2, 8 with AVX-512: the same operations, so the same numbers). The second pass,
 * where the CPU has AVX2 and FMA, by float32 pre-tests of all segments and capsules at once
 * that decide only where they are sure (below: the float64 tests in the shell between; the
 * same with AVX-512, whose 16 lanes a vector, 48 for the 40 tests, were no faster here);
 * without AVX2, by float64 tests bounded by boxes: per block of BLOCK segments or capsules the
 * box of their endpoints padded by the reach of the test (a point in the global box lies in
 * ~1.4 of the 4 vicinity blocks' boxes and ~0.8 of the 6 capsule blocks', the paper
 * scenario's clouds), the points on the arms first by a squared pre-test without square
 * roots. (GCC vectorises the loops over segments
 * only where it judges them hot: check with -fopt-info-vec after changing the code around
 * them.) */
#include <float.h>

#include "common.h"

#define N_CAPS 24       /* capsules: left arm 12, then right 12 */
#define N_LINKS 18      /* links: left arm 9, then right 9 */
#define ARM_LINKS 9
#define MAX_SEGMENTS 64 /* vicinity segments (16 in use) */
#define BLOCK 4         /* segments per box */
#define MAX_BLOCKS (MAX_SEGMENTS / BLOCK)
/* Relative slack of the vicinity blocks' boxes and the capsules' squared pre-test: far above
 * float64 rounding (~1e-16), so neither drops a point the exact tests keep (for the boxes:
 * while r_cap SLACK exceeds the rounding of the coordinates, e.g. 2.5e-10 m against ~1e-16 m
 * for r_cap = 0.25 m and a robot within a few metres of the origin). */
#define SLACK 1e-9

typedef struct {
    double lo[3], hi[3];
} Box;

/* Bytes [lo, hi) to fetch into the caches (`filter_core`'s warm). */
typedef struct {
    const char *lo, *hi;
} Span;

/* Segments a + t d, t in [0, 1], as structure-of-arrays rows (vectorised loops over them),
 * with the box of each block of BLOCK (the last one may be shorter). */
typedef struct {
    double ax[MAX_SEGMENTS], ay[MAX_SEGMENTS], az[MAX_SEGMENTS];
    double dx[MAX_SEGMENTS], dy[MAX_SEGMENTS], dz[MAX_SEGMENTS];
    double inv_dd[MAX_SEGMENTS]; /* 1 / |d|^2, 0 for zero length (then t = 0) */
    Box box[MAX_BLOCKS];
    int n;
} Segments;

/* The robot's capsules: their segments (block boxes padded by r + margin), radii and the
 * squared distances below which a point is surely nearer than `margin` to the capsule:
 * (r + margin - SLACK (|r| + |margin|))^2, 0 (never) where that reach is not positive. */
typedef struct {
    Segments seg;
    double r[N_CAPS], reject_sq[N_CAPS];
} Capsules;

/* The box of the endpoints of segments [start, end) padded by `pad`. A NaN coordinate is
 * skipped (fmin / fmax semantics: `min_of`); a segment with one is near no point (its
 * distances are NaN), and where all are NaN the box is empty. */
static Box box_of(const double *a, const double *b, int start, int end, double pad) {
    Box box = {{INFINITY, INFINITY, INFINITY}, {-INFINITY, -INFINITY, -INFINITY}};
    for (int i = start; i < end; i++)
        for (int k = 0; k < 3; k++) {
            box.lo[k] = min_of(box.lo[k], min_of(a[3 * i + k], b[3 * i + k]));
            box.hi[k] = max_of(box.hi[k], max_of(a[3 * i + k], b[3 * i + k]));
        }
    for (int k = 0; k < 3; k++) box.lo[k] -= pad, box.hi[k] += pad;
    return box;
}

/* NaN compares false: a non-finite point is in no finite box. `&`, not `&&`: one branch, not
 * six (GCC does not merge float comparisons itself under -ftrapping-math). */
static inline int in_box(const Box *box, double x, double y, double z) {
    return (x >= box->lo[0]) & (x <= box->hi[0]) & (y >= box->lo[1]) & (y <= box->hi[1]) &
           (z >= box->lo[2]) & (z <= box->hi[2]);
}

/* Fills `s` with the n segments a -> b ((n, 3) each); a block's box is padded by the largest
 * reach[i] (n,) of its segments times 1 + SLACK: every point within reach[i] of segment i
 * lies in its block's box. */
static void segments_of(const double *a, const double *b, const double *reach, int n,
                        Segments *s) {
    const double floor_dd = sqrt(DBL_MIN); /* geometry._FLOOR */
    s->n = n;
    for (int i = 0; i < n; i++) {
        const double dx = b[3 * i] - a[3 * i], dy = b[3 * i + 1] - a[3 * i + 1],
                     dz = b[3 * i + 2] - a[3 * i + 2], dd = dx * dx + dy * dy + dz * dz;
        s->ax[i] = a[3 * i];
        s->ay[i] = a[3 * i + 1];
        s->az[i] = a[3 * i + 2];
        s->dx[i] = dx;
        s->dy[i] = dy;
        s->dz[i] = dz;
        s->inv_dd[i] = dd > floor_dd ? 1.0 / dd : 0.0;
    }
    for (int start = 0; start < n; start += BLOCK) {
        const int end = start + BLOCK < n ? start + BLOCK : n;
        double pad = 0.0;
        for (int i = start; i < end; i++) pad = max_of(pad, reach[i]);
        s->box[start / BLOCK] = box_of(a, b, start, end, pad * (1.0 + SLACK));
    }
}

static void capsules_of(const double *a, const double *b, const double *r, double margin,
                        Capsules *c) {
    double reach[N_CAPS];
    for (int i = 0; i < N_CAPS; i++) {
        reach[i] = r[i] + margin;
        const double sure = reach[i] - SLACK * (fabs(r[i]) + fabs(margin));
        c->r[i] = r[i];
        c->reject_sq[i] = sure > 0.0 ? sure * sure : 0.0;
    }
    segments_of(a, b, reach, N_CAPS, &c->seg);
}

/* max(u, 0) = (u + |u|) / 2, exactly (u + |u| is 2 u or 0): no comparison, which under GCC's
 * default -ftrapping-math would keep the loops below scalar (`u > 0 ? u : 0` stays a branch). */
static inline double positive_part(double u) { return 0.5 * (u + fabs(u)); }

/* Squared distance of p to segment i. clip(t, 0, 1) = 1 - max(1 - max(t, 0), 0) is exact for
 * t <= 0, t >= 1/2 (Sterbenz) and t >= 1, and within 2^-53 in between, where the distance is
 * stationary in t (an error of at most 2^-106 |d|^2). */
static inline double sq_distance(const Segments *restrict s, int i, double x, double y,
                                 double z) {
    const double px = x - s->ax[i], py = y - s->ay[i], pz = z - s->az[i];
    const double t_line = (px * s->dx[i] + py * s->dy[i] + pz * s->dz[i]) * s->inv_dd[i];
    const double t = 1.0 - positive_part(1.0 - positive_part(t_line));
    const double ex = px - t * s->dx[i], ey = py - t * s->dy[i], ez = pz - t * s->dz[i];
    return ex * ex + ey * ey + ez * ez;
}

/* The loops over a block: `unroll 1` keeps GCC from unrolling them completely (4 iterations)
 * before it vectorises, which would leave them scalar. The counts are doubles (an int count
 * of double comparisons keeps the loop scalar); a NaN distance does not count. */

/* Whether p lies within sqrt(r2) of some segment (r2 = r_cap^2, the boxes padded by r_cap). */
static int near_any(const Segments *restrict s, double x, double y, double z, double r2) {
    for (int start = 0; start < s->n; start += BLOCK) {
        if (!in_box(&s->box[start / BLOCK], x, y, z)) continue;
        const int end = start + BLOCK < s->n ? start + BLOCK : s->n;
        double hits = 0.0;
#pragma GCC unroll 1
        for (int i = start; i < end; i++) hits += sq_distance(s, i, x, y, z) <= r2 ? 1.0 : 0.0;
        if (hits > 0.0) return 1;
    }
    return 0;
}

/* Whether p is surely within `margin` of some capsule, by squared distances (no square root):
 * the points on the arms, most of those near them (the camera sees the arms). */
static int on_robot(const Capsules *restrict c, double x, double y, double z) {
    for (int start = 0; start < N_CAPS; start += BLOCK) {
        if (!in_box(&c->seg.box[start / BLOCK], x, y, z)) continue;
        double inside = 0.0;
#pragma GCC unroll 1
        for (int i = start; i < start + BLOCK; i++)
            inside += sq_distance(&c->seg, i, x, y, z) < c->reject_sq[i] ? 1.0 : 0.0;
        if (inside > 0.0) return 1;
    }
    return 0;
}

/* The exact test: whether p is at least `margin` from every capsule, sqrt(|p - segment|^2) -
 * r >= margin (a NaN fails it, as numpy's minimum), with the signed distances in out (24,). */
static int clear_of(const Capsules *restrict c, double x, double y, double z, double margin,
                    double *restrict out) {
    double clear = 0.0;
    for (int i = 0; i < N_CAPS; i++) {
        out[i] = sqrt(sq_distance(&c->seg, i, x, y, z)) - c->r[i];
        clear += out[i] >= margin ? 1.0 : 0.0;
    }
    return clear == N_CAPS;
}

/* The cursor over the spans to warm (`filter_core`), and its next two lines fetched. */
typedef struct {
    const Span *spans;
    int n, at;
    const char *line;
} Warm;

static inline void warm_step(Warm *w) {
    if (w->at < w->n) {
        __builtin_prefetch(w->line, 0, 2);
        __builtin_prefetch(w->line + 64, 0, 2);
        if ((w->line += 128) >= w->spans[w->at].hi && ++w->at < w->n) w->line = w->spans[w->at].lo;
    }
}

#ifdef HAVE_AVX2
/* The first pass on points [0, n4) (n4 a multiple of 4) of a bounded box: four points' 12
 * coordinates in three vectors against the bounds in the same order (x0 y0 z0 x1 | y1 z1 x2
 * y2 | z2 x3 y3 z3), a point in the box where its three bits are set (ordered comparisons: a
 * NaN or an infinite coordinate is in no bounded box); returns how many, their indices in
 * kept. */
AVX2 static Py_ssize_t box_pass_avx2(const double *P, Py_ssize_t n4, const Box *b, int64_t *kept,
                                     Warm *w) {
    const double *lo = b->lo, *hi = b->hi;
    const __m256d lo0 = _mm256_setr_pd(lo[0], lo[1], lo[2], lo[0]),
                  lo1 = _mm256_setr_pd(lo[1], lo[2], lo[0], lo[1]),
                  lo2 = _mm256_setr_pd(lo[2], lo[0], lo[1], lo[2]),
                  hi0 = _mm256_setr_pd(hi[0], hi[1], hi[2], hi[0]),
                  hi1 = _mm256_setr_pd(hi[1], hi[2], hi[0], hi[1]),
                  hi2 = _mm256_setr_pd(hi[2], hi[0], hi[1], hi[2]);
    Py_ssize_t n_box = 0;
    for (Py_ssize_t i = 0; i < n4; i += 4) {
        for (int k = 0; k < 4; k++) warm_step(w);
        const double *p = P + 3 * i;
        const __m256d v0 = _mm256_loadu_pd(p), v1 = _mm256_loadu_pd(p + 4),
                      v2 = _mm256_loadu_pd(p + 8);
        const int m0 = _mm256_movemask_pd(_mm256_and_pd(_mm256_cmp_pd(v0, lo0, _CMP_GE_OQ),
                                                        _mm256_cmp_pd(v0, hi0, _CMP_LE_OQ)));
        const int m1 = _mm256_movemask_pd(_mm256_and_pd(_mm256_cmp_pd(v1, lo1, _CMP_GE_OQ),
                                                        _mm256_cmp_pd(v1, hi1, _CMP_LE_OQ)));
        const int m2 = _mm256_movemask_pd(_mm256_and_pd(_mm256_cmp_pd(v2, lo2, _CMP_GE_OQ),
                                                        _mm256_cmp_pd(v2, hi2, _CMP_LE_OQ)));
        const int m = m0 | m1 << 4 | m2 << 8;
        for (int k = 0; k < 4; k++) {
            kept[n_box] = i + k;
            n_box += ((m >> (3 * k)) & 7) == 7;
        }
    }
    return n_box;
}
#endif

/* The third pass: in place in kept[:n], the points `clear_of` the capsules, their distances in
 * d_out; returns how many. Compiled for x86-64-v4 and -v3 too (the loop over the capsules in
 * 8 or 4 lanes of float64, not 2: the same IEEE operations in the same order, so the same
 * numbers, as -std=c11 contracts none to FMA), `clear_pass` taking the one common.h allows. */
static inline __attribute__((always_inline)) Py_ssize_t clear_points(
    const double *P, int64_t *kept, Py_ssize_t n, const Capsules *restrict caps, double margin,
    double *d_out) {
    Py_ssize_t k = 0;
    for (Py_ssize_t j = 0; j < n; j++) {
        const double *p = P + 3 * kept[j];
        /* row k is scratch until the point is kept (no branch on the outcome) */
        const int clear = clear_of(caps, p[0], p[1], p[2], margin, d_out + N_CAPS * k);
        kept[k] = kept[j];
        k += clear;
    }
    return k;
}

#if defined(HAVE_AVX2) && defined(__GNUC__) && !defined(__clang__)
__attribute__((target("arch=x86-64-v4"))) static Py_ssize_t clear_points_v4(
    const double *P, int64_t *kept, Py_ssize_t n, const Capsules *restrict caps, double margin,
    double *d_out) {
    return clear_points(P, kept, n, caps, margin, d_out);
}

__attribute__((target("arch=x86-64-v3"))) static Py_ssize_t clear_points_v3(
    const double *P, int64_t *kept, Py_ssize_t n, const Capsules *restrict caps, double margin,
    double *d_out) {
    return clear_points(P, kept, n, caps, margin, d_out);
}
#endif

static Py_ssize_t clear_pass(const double *P, int64_t *kept, Py_ssize_t n,
                             const Capsules *restrict caps, double margin, double *d_out) {
#if defined(HAVE_AVX2) && defined(__GNUC__) && !defined(__clang__)
    if (cpu_avx512()) return clear_points_v4(P, kept, n, caps, margin, d_out);
    if (cpu_avx2()) return clear_points_v3(P, kept, n, caps, margin, d_out);
#endif
    return clear_points(P, kept, n, caps, margin, d_out);
}

/* ---- the float32 pre-tests (AVX2) -------------------------------------------------------
 * Where the CPU has AVX2 and FMA, the second pass tests each point in the box against all 24
 * capsules and all vicinity segments at once, eight a vector in float32 and without a branch
 * on the outcome, instead of the float64 tests block by block (a branch per block whose
 * outcome follows no pattern over a new cloud). The float32 distances are used only where
 * they decide surely, so the kept points are the float64 tests': coordinates relative to the
 * centre c of the global box, all of them (the box's corners, the segments' and capsules'
 * endpoints) within R of c, are rounded to float32 (each by <= u R, u = 2^-24; the segments'
 * d = b - a by <= 2 u R) and the distance of the rounded point to the rounded segment moves
 * by <= 7 u R; the clamped projection in float32 then errs by <= ~16 u R (a component of
 * e = p - a - t d by <= ~9 u R whatever t in [0, 1] the rounding gives: e stays a vector to a
 * point of the segment, and t's error along it only second order), so by < F32_SLACK = 128
 * u R in all. A point is surely near (kept for the exact capsule test) below r_cap -
 * F32_SLACK from a segment, surely not above r_cap + F32_SLACK from all; in between (a
 * shell ~2e-5 m thick at R ~ 1 m) the float64 `near_any` decides. A point below r + margin -
 * F32_SLACK from a capsule is surely on the robot (the exact test would drop it); the others
 * go on to it. Non-finite segments or capsules: the float64 tests. */
#define F32_SLACK 128.0 /* in u R, u = 2^-24 */
#define LANES32 8
#define F32_SEGMENTS ((MAX_SEGMENTS + LANES32 - 1) / LANES32 * LANES32)

/* The float32 lanes of the segments (padded to 8 with far-away points, whose squared
 * distances overflow to inf: never near) and capsules, and their thresholds (squared, rounded
 * toward the safe side). */
typedef struct {
    float ax[F32_SEGMENTS], ay[F32_SEGMENTS], az[F32_SEGMENTS];
    float dx[F32_SEGMENTS], dy[F32_SEGMENTS], dz[F32_SEGMENTS], inv_dd[F32_SEGMENTS];
    int groups;
} Lanes;

typedef struct {
    Lanes seg, caps;
    float robot_sq[N_CAPS]; /* (r + margin - slack)^2 rounded down; -1 (never) where <= 0 */
    float near_lo, near_hi; /* (r_cap - slack)^2 rounded down, (r_cap + slack)^2 up */
    double c[3];
} Float32Tests;

/* x rounded to float32 toward zero (below), or away from it (above): a threshold on the safe
 * side of x. */
static float f32_below(double x) {
    float f = (float)x;
    return (double)f > x ? nextafterf(f, -INFINITY) : f;
}
static float f32_above(double x) {
    float f = (float)x;
    return (double)f < x ? nextafterf(f, INFINITY) : f;
}

/* The largest |coordinate - c| of the n segments of s (a and a + d); -1 where one is not
 * finite. */
static double extent_of(const Segments *s, const double c[3], double R) {
    for (int i = 0; i < s->n; i++) {
        const double a[3] = {s->ax[i], s->ay[i], s->az[i]}, d[3] = {s->dx[i], s->dy[i], s->dz[i]};
        for (int k = 0; k < 3; k++) {
            const double e0 = fabs(a[k] - c[k]), e1 = fabs(a[k] + d[k] - c[k]);
            if (!isfinite(e0) || !isfinite(e1) || !isfinite(s->inv_dd[i])) return -1.0;
            R = max_of(R, max_of(e0, e1));
        }
    }
    return R;
}

static void lanes_of(const Segments *s, const double c[3], Lanes *L) {
    L->groups = (s->n + LANES32 - 1) / LANES32;
    for (int i = 0; i < L->groups * LANES32; i++) {
        const int in = i < s->n;
        L->ax[i] = in ? (float)(s->ax[i] - c[0]) : 1e30f;
        L->ay[i] = in ? (float)(s->ay[i] - c[1]) : 1e30f;
        L->az[i] = in ? (float)(s->az[i] - c[2]) : 1e30f;
        L->dx[i] = in ? (float)s->dx[i] : 0.0f;
        L->dy[i] = in ? (float)s->dy[i] : 0.0f;
        L->dz[i] = in ? (float)s->dz[i] : 0.0f;
        L->inv_dd[i] = in ? (float)s->inv_dd[i] : 0.0f; /* (may overflow to inf: see sq8) */
    }
}

/* The float32 tests of the segments and capsules within the box `all`, or 0 where they do not
 * apply (a non-finite coordinate). */
static int float32_tests_of(const Segments *seg, const Capsules *caps, const Box *all,
                            double r_cap, double margin, Float32Tests *t) {
    double R = 0.0;
    for (int k = 0; k < 3; k++) {
        t->c[k] = 0.5 * (all->lo[k] + all->hi[k]);
        R = max_of(R, 0.5 * (all->hi[k] - all->lo[k]));
    }
    R = extent_of(seg, t->c, R);
    if (R >= 0.0) R = extent_of(&caps->seg, t->c, R);
    if (!(R >= 0.0) || !isfinite(R) || !isfinite(r_cap) || !isfinite(margin)) return 0;
    const double slack = F32_SLACK * 0x1p-24 * R;
    lanes_of(seg, t->c, &t->seg);
    lanes_of(&caps->seg, t->c, &t->caps);
    for (int i = 0; i < N_CAPS; i++) {
        const double sure = caps->r[i] + margin - slack;
        t->robot_sq[i] = sure > 0.0 ? f32_below(sure * sure) : -1.0f;
    }
    const double lo = r_cap - slack, hi = r_cap + slack;
    t->near_lo = lo > 0.0 ? f32_below(lo * lo) : -1.0f;
    t->near_hi = f32_above(hi * hi);
    return 1;
}

#ifdef HAVE_AVX2
/* Squared distances of p to the 8 segments of L at `at`: the clamped projection (max then min
 * return their second operand, 0 or 1, for a NaN t: inf * 0 of an overflowed inv_dd). */
AVX2 static inline __m256 sq8(const Lanes *L, int at, __m256 px, __m256 py, __m256 pz) {
    const __m256 dx = _mm256_loadu_ps(L->dx + at), dy = _mm256_loadu_ps(L->dy + at),
                 dz = _mm256_loadu_ps(L->dz + at);
    const __m256 ex = _mm256_sub_ps(px, _mm256_loadu_ps(L->ax + at)),
                 ey = _mm256_sub_ps(py, _mm256_loadu_ps(L->ay + at)),
                 ez = _mm256_sub_ps(pz, _mm256_loadu_ps(L->az + at));
    __m256 t = _mm256_fmadd_ps(ez, dz, _mm256_fmadd_ps(ey, dy, _mm256_mul_ps(ex, dx)));
    t = _mm256_mul_ps(t, _mm256_loadu_ps(L->inv_dd + at));
    t = _mm256_min_ps(_mm256_max_ps(t, _mm256_setzero_ps()), _mm256_set1_ps(1.0f));
    const __m256 fx = _mm256_fnmadd_ps(t, dx, ex), fy = _mm256_fnmadd_ps(t, dy, ey),
                 fz = _mm256_fnmadd_ps(t, dz, ez);
    return _mm256_fmadd_ps(fz, fz, _mm256_fmadd_ps(fy, fy, _mm256_mul_ps(fx, fx)));
}

/* The second pass by the float32 tests: in place in kept[:n_box], the points not surely on
 * the robot and near a segment (surely, or by `near_any` in the shell between); returns how
 * many. */
AVX2 static Py_ssize_t near_points_avx2(const double *P, int64_t *kept, Py_ssize_t n_box,
                                        const Float32Tests *t, const Segments *seg, double r2) {
    const __m256 lo = _mm256_set1_ps(t->near_lo), hi = _mm256_set1_ps(t->near_hi);
    Py_ssize_t n = 0;
    for (Py_ssize_t j = 0; j < n_box; j++) {
        const int64_t i = kept[j];
        const double *p = P + 3 * i;
        const __m256 px = _mm256_set1_ps((float)(p[0] - t->c[0])),
                     py = _mm256_set1_ps((float)(p[1] - t->c[1])),
                     pz = _mm256_set1_ps((float)(p[2] - t->c[2]));
        __m256 robot = _mm256_setzero_ps(), sure = robot, maybe = robot;
        for (int v = 0; v < N_CAPS; v += LANES32)
            robot = _mm256_or_ps(robot, _mm256_cmp_ps(sq8(&t->caps, v, px, py, pz),
                                                      _mm256_loadu_ps(t->robot_sq + v),
                                                      _CMP_LT_OQ));
        for (int v = 0; v < t->seg.groups * LANES32; v += LANES32) {
            const __m256 d2 = sq8(&t->seg, v, px, py, pz);
            sure = _mm256_or_ps(sure, _mm256_cmp_ps(d2, lo, _CMP_LT_OQ));
            maybe = _mm256_or_ps(maybe, _mm256_cmp_ps(d2, hi, _CMP_LE_OQ));
        }
        /* (integer masks, so that the only branch is the rare one: GCC turns a test of
         * `off & !near` into branches, which a new cloud's points do not let it predict) */
        const unsigned on = (unsigned)_mm256_movemask_ps(robot),
                       in = (unsigned)_mm256_movemask_ps(sure);
        const unsigned shell = (unsigned)_mm256_movemask_ps(maybe) & -(unsigned)((on | in) == 0);
        unsigned near = in != 0;
        if (__builtin_expect(shell != 0, 0)) near = (unsigned)near_any(seg, p[0], p[1], p[2], r2);
        kept[n] = i;
        n += (on == 0) & near;
    }
    return n;
}

/* `box_pass_avx2` in AVX-512, n8 a multiple of 8: eight points' 24 coordinates in three
 * vectors, a point in the box where its three bits of the 24 are set (gathered by pext), the
 * indices of those compressed into kept. */
AVX512 static Py_ssize_t box_pass_avx512(
    const double *P, Py_ssize_t n8, const Box *b, int64_t *kept, Warm *w) {
    const double *lo = b->lo, *hi = b->hi;
    const __m512d lo0 = _mm512_setr_pd(lo[0], lo[1], lo[2], lo[0], lo[1], lo[2], lo[0], lo[1]),
                  lo1 = _mm512_setr_pd(lo[2], lo[0], lo[1], lo[2], lo[0], lo[1], lo[2], lo[0]),
                  lo2 = _mm512_setr_pd(lo[1], lo[2], lo[0], lo[1], lo[2], lo[0], lo[1], lo[2]),
                  hi0 = _mm512_setr_pd(hi[0], hi[1], hi[2], hi[0], hi[1], hi[2], hi[0], hi[1]),
                  hi1 = _mm512_setr_pd(hi[2], hi[0], hi[1], hi[2], hi[0], hi[1], hi[2], hi[0]),
                  hi2 = _mm512_setr_pd(hi[1], hi[2], hi[0], hi[1], hi[2], hi[0], hi[1], hi[2]);
    const __m512i step = _mm512_set1_epi64(8);
    __m512i idx = _mm512_setr_epi64(0, 1, 2, 3, 4, 5, 6, 7);
    Py_ssize_t n_box = 0;
    for (Py_ssize_t i = 0; i < n8; i += 8, idx = _mm512_add_epi64(idx, step)) {
        for (int k = 0; k < 8; k++) warm_step(w);
        const double *p = P + 3 * i;
        const __m512d v0 = _mm512_loadu_pd(p), v1 = _mm512_loadu_pd(p + 8),
                      v2 = _mm512_loadu_pd(p + 16);
        const unsigned m0 = _mm512_cmp_pd_mask(v0, lo0, _CMP_GE_OQ) &
                            _mm512_cmp_pd_mask(v0, hi0, _CMP_LE_OQ),
                       m1 = _mm512_cmp_pd_mask(v1, lo1, _CMP_GE_OQ) &
                            _mm512_cmp_pd_mask(v1, hi1, _CMP_LE_OQ),
                       m2 = _mm512_cmp_pd_mask(v2, lo2, _CMP_GE_OQ) &
                            _mm512_cmp_pd_mask(v2, hi2, _CMP_LE_OQ);
        const unsigned m = m0 | m1 << 8 | m2 << 16;
        const __mmask8 in = (__mmask8)_pext_u32(m & m >> 1 & m >> 2, 0x249249u);
        /* (the 8 entries written at n_box <= i stay below n8 <= n) */
        _mm512_storeu_si512(kept + n_box, _mm512_maskz_compress_epi64(in, idx));
        n_box += __builtin_popcount(in);
    }
    return n_box;
}
#endif

/* `filter_points` on plain arrays: P (n, 3), the n_seg vicinity segments sa, sb, the 24
 * capsules ca, cb (24, 3) and radii cr (24,); returns K (kept[:K], d_out[:24 K]). The n_warm
 * spans `warm` are asked for in the caches meanwhile (prefetches, two lines a point of the
 * first pass, the rest after it): memory that the caller reads next, fetched while the
 * filter computes (step.c: the self network's weights and the step's code, which a step
 * after other work would otherwise wait for, line by line). */
static Py_ssize_t filter_core(const double *P, Py_ssize_t n, const double *sa, const double *sb,
                              int n_seg, const double *ca, const double *cb, const double *cr,
                              double r_cap, double margin, int64_t *kept, double *d_out,
                              const Span *warm, int n_warm, int float32) {
    double reach[MAX_SEGMENTS];
    for (int i = 0; i < n_seg; i++) reach[i] = r_cap;
    Segments seg;
    Capsules caps;
    segments_of(sa, sb, reach, n_seg, &seg);
    capsules_of(ca, cb, cr, margin, &caps);
    /* The box of `geometry.bounding_box`, by the same arithmetic (so the same box): every
     * point within r_cap of a segment lies in it. With no segments it is empty. */
    const Box all = box_of(sa, sb, 0, n_seg, r_cap);
    const double r2 = r_cap * r_cap;
    /* Three passes, in place in kept_out (the write position never passes the read one): the
     * points in the box, without a branch on the outcome (over a new cloud it follows no
     * pattern the branch predictor could learn: a mispredicted branch for about every other
     * point cost ~5 us of the ~30 of 2,000 points in a new order); those not surely on the
     * robot and near it (the cheap tests, robot points first: they are most of the points
     * near the arms); then the exact capsule test. */
    Py_ssize_t n_box = 0, n_near = 0, start = 0;
    Warm w = {warm, n_warm, 0, n_warm ? warm[0].lo : NULL};
#ifdef HAVE_AVX2
    int bounded = 1;
    for (int k = 0; k < 3; k++) bounded &= isfinite(all.lo[k]) && isfinite(all.hi[k]);
    if (bounded && cpu_avx512())
        n_box = box_pass_avx512(P, start = n / 8 * 8, &all, kept, &w);
    else if (bounded && cpu_avx2())
        n_box = box_pass_avx2(P, start = n / 4 * 4, &all, kept, &w);
#endif
    for (Py_ssize_t i = start; i < n; i++) {
        const double x = P[3 * i], y = P[3 * i + 1], z = P[3 * i + 2];
        warm_step(&w);
        /* the isfinite test only matters for an unbounded box (r_cap = inf) */
        kept[n_box] = i;
        n_box += in_box(&all, x, y, z) & (isfinite(x) != 0) & (isfinite(y) != 0) &
                 (isfinite(z) != 0);
    }
    for (; w.at < n_warm; w.line = ++w.at < n_warm ? warm[w.at].lo : NULL)
        for (; w.line < warm[w.at].hi; w.line += 64) __builtin_prefetch(w.line, 0, 2);
#ifdef HAVE_AVX2
    Float32Tests f32;
    if (float32 && cpu_avx2() && float32_tests_of(&seg, &caps, &all, r_cap, margin, &f32))
        n_near = near_points_avx2(P, kept, n_box, &f32, &seg, r2);
    else
#else
    (void)float32;
#endif
        for (Py_ssize_t j = 0; j < n_box; j++) {
            const double *p = P + 3 * kept[j];
            if (!on_robot(&caps, p[0], p[1], p[2]) && near_any(&seg, p[0], p[1], p[2], r2))
                kept[n_near++] = kept[j];
        }
    return clear_pass(P, kept, n_near, &caps, margin, d_out);
}

static PyObject *py_filter_points(PyObject *self, PyObject *a) {
    (void)self;
    PyObject *o[8];
    Arg args[8] = {0};
    PyObject *result = NULL;
    double r_cap, margin;
    int float32 = 1;
    if (!PyArg_ParseTuple(a, "OOOOOOddOO|p", &o[0], &o[1], &o[2], &o[3], &o[4], &o[5], &r_cap,
                          &margin, &o[6], &o[7], &float32))
        return NULL;
    const double *P = arg_array(o[0], &args[0], 'd', -1, 0, "points");
    if (!P) goto done;
    const Py_ssize_t n = arg_count(&args[0]) / 3;
    if (arg_count(&args[0]) % 3) {
        PyErr_SetString(PyExc_ValueError, "points: expected (N, 3) elements");
        goto done;
    }
    const double *sa = arg_array(o[1], &args[1], 'd', -1, 0, "seg_a");
    if (!sa) goto done;
    const Py_ssize_t n_seg = arg_count(&args[1]) / 3;
    if (arg_count(&args[1]) % 3 || n_seg > MAX_SEGMENTS) {
        PyErr_Format(PyExc_ValueError, "seg_a: expected (S, 3) elements, S <= %d",
                     MAX_SEGMENTS);
        goto done;
    }
    const double *sb = arg_array(o[2], &args[2], 'd', 3 * n_seg, 0, "seg_b");
    const double *ca = sb ? arg_array(o[3], &args[3], 'd', 3 * N_CAPS, 0, "cap_a") : NULL;
    const double *cb = ca ? arg_array(o[4], &args[4], 'd', 3 * N_CAPS, 0, "cap_b") : NULL;
    const double *cr = cb ? arg_array(o[5], &args[5], 'd', N_CAPS, 0, "cap_r") : NULL;
    int64_t *kept = cr ? arg_array(o[6], &args[6], 'q', n, 1, "kept_out") : NULL;
    double *d_out = kept ? arg_array(o[7], &args[7], 'd', N_CAPS * n, 1, "d_out") : NULL;
    if (!d_out) goto done;

    const Py_ssize_t k = filter_core(P, n, sa, sb, (int)n_seg, ca, cb, cr, r_cap, margin, kept,
                                     d_out, NULL, 0, float32);
    result = PyLong_FromSsize_t(k);
done:
    arrays_release(args, 8);
    return result;
}

/* numpy's order for argmin: NaN before everything, else by value. */
static inline int before(double a, double b) { return isnan(a) ? !isnan(b) : a < b; }

/* min(a, b) propagating NaN (np.minimum). */
static inline double nan_min(double a, double b) { return a < b || isnan(a) ? a : b; }

/* Marks in mark (K,) the c < K points nearest link (first, second) of d (K, 24): the first c
 * in (distance, index) order, which is what c passes of argmin (ties: the lower index) then
 * set to inf pick. An insertion into the c best so far (val, idx), scanning in index order: a
 * point enters only if strictly before the worst held, and after the held ones it ties. */
static void mark_nearest(const double *d, Py_ssize_t K, int64_t first, int64_t second,
                         Py_ssize_t c, double *val, Py_ssize_t *idx, int64_t *mark) {
    Py_ssize_t held = 0;
    for (Py_ssize_t j = 0; j < K; j++) {
        const double v = nan_min(d[N_CAPS * j + first], d[N_CAPS * j + second]);
        if (held == c && !before(v, val[c - 1])) continue;
        Py_ssize_t pos = held < c ? held++ : c - 1;
        for (; pos > 0 && before(v, val[pos - 1]); pos--) {
            val[pos] = val[pos - 1];
            idx[pos] = idx[pos - 1];
        }
        val[pos] = v;
        idx[pos] = j;
    }
    for (Py_ssize_t m = 0; m < c; m++) mark[idx[m]] = 1;
}

/* Rewrites the 0 / 1 marks (K,) in place as the ascending marked indices; returns how many.
 * In place: the write position never passes the read position. */
static Py_ssize_t compact(int64_t *mark, Py_ssize_t K) {
    Py_ssize_t n = 0;
    for (Py_ssize_t j = 0; j < K; j++)
        if (mark[j]) mark[n++] = j;
    return n;
}

/* Every point (0 .. K - 1 in out[arm]) for an arm with a gated-in link (count[arm] = K), none
 * for the other (the candidates' c = 0 or K <= c). */
static void every_point(const uint8_t *links, Py_ssize_t K, int64_t *const *out,
                        Py_ssize_t *count) {
    for (int arm = 0; arm < 2; arm++) {
        int any = 0;
        for (int l = 0; l < ARM_LINKS; l++) any |= links[ARM_LINKS * arm + l];
        count[arm] = any ? K : 0;
        for (Py_ssize_t j = 0; j < count[arm]; j++) out[arm][j] = j;
    }
}

#ifdef HAVE_AVX2
/* The permutes that gather the 18 links' two capsule distances (first, second) from a point's
 * 24 in three 8-lane vectors (links 0-7, 8-15, 16-17 and padding): capsules 0-15 from the
 * row's first two registers (permutex2var: an index's low 4 bits), 16-23 from its third
 * (permutexvar: the low 3 bits), chosen by `upper`. */
typedef struct {
    __m512i index[2][3];
    __mmask8 upper[2][3];
} LinkPermutes;

AVX512 static void link_permutes_of(const int64_t *first, const int64_t *second,
                                    LinkPermutes *P) {
    for (int v = 0; v < 3; v++)
        for (int s = 0; s < 2; s++) {
            int64_t ix[8];
            for (int k = 0; k < 8; k++)
                ix[k] = 8 * v + k < N_LINKS ? (s ? second : first)[8 * v + k] : 0;
            P->index[s][v] = _mm512_loadu_si512(ix);
            P->upper[s][v] = _mm512_cmpge_epi64_mask(P->index[s][v], _mm512_set1_epi64(16));
        }
}

/* `nan_min` in lanes: a where a < b or a is NaN, else b. */
AVX512 static inline __m512d nan_min8(__m512d a, __m512d b) {
    return _mm512_mask_blend_pd(
        _mm512_cmp_pd_mask(a, b, _CMP_LT_OQ) | _mm512_cmp_pd_mask(a, a, _CMP_UNORD_Q), b, a);
}

/* The 18 link distances nan_min(row[first], row[second]) of a point's row (24,) in lv[3]. */
AVX512 static inline __attribute__((always_inline)) void link_values8(const LinkPermutes *P,
                                                                     const double *row,
                                                                     __m512d *lv) {
    const __m512d r0 = _mm512_loadu_pd(row), r1 = _mm512_loadu_pd(row + 8),
                  r2 = _mm512_loadu_pd(row + 16);
    for (int v = 0; v < 3; v++) {
        __m512d x[2];
        for (int s = 0; s < 2; s++)
            x[s] = _mm512_mask_blend_pd(P->upper[s][v],
                                        _mm512_permutex2var_pd(r0, P->index[s][v], r1),
                                        _mm512_permutexvar_pd(P->index[s][v], r2));
        lv[v] = nan_min8(x[0], x[1]);
    }
}

/* `link_core` in AVX-512: each point's 18 link distances at once (`link_values8`), the
 * nearest per link by vector minima, and the c nearest points of every gated-in link in one
 * pass over the points, a point going to the scalar insertion of a link only where it enters
 * its c best (a vector test against each link's worst held): the same marks as
 * `mark_nearest`'s, link by link in index order (val, idx: N_LINKS c entries each). */
AVX512 static void link_core_avx512(const double *d, Py_ssize_t K, const int64_t *first,
                                    const int64_t *second, double gate, Py_ssize_t c,
                                    uint8_t *links, int64_t *const *out, double *val,
                                    Py_ssize_t *idx, Py_ssize_t *count) {
    LinkPermutes P;
    link_permutes_of(first, second, &P);
    __m512d nearest[3];
    for (int v = 0; v < 3; v++) nearest[v] = _mm512_set1_pd(INFINITY);
    for (Py_ssize_t j = 0; j < K; j++) {
        __m512d lv[3];
        link_values8(&P, d + N_CAPS * j, lv);
        for (int v = 0; v < 3; v++) nearest[v] = nan_min8(nearest[v], lv[v]);
    }
    double near_l[24];
    for (int v = 0; v < 3; v++) _mm512_storeu_pd(near_l + 8 * v, nearest[v]);
    const int every_link = isinf(gate) && gate > 0;
    for (int l = 0; l < N_LINKS; l++) links[l] = every_link || near_l[l] < gate;

    if (c == 0 || K <= c) {
        every_point(links, K, out, count);
        return;
    }
    /* per link: held entries, the c best (val, idx: l's at l c), its worst held (+inf until
     * c are held: then every point enters) */
    Py_ssize_t held[24] = {0};
    double worst[24];
    __mmask8 gated[3], always[3];
    for (int v = 0; v < 3; v++) {
        gated[v] = 0;
        for (int k = 0; k < 8; k++)
            if (8 * v + k < N_LINKS && links[8 * v + k]) gated[v] |= (__mmask8)(1u << k);
        always[v] = gated[v];
    }
    for (int l = 0; l < 24; l++) worst[l] = INFINITY;
    for (Py_ssize_t j = 0; j < K; j++) {
        __m512d lv[3];
        link_values8(&P, d + N_CAPS * j, lv);
        for (int v = 0; v < 3; v++) {
            if (!gated[v]) continue;
            const __m512d w = _mm512_loadu_pd(worst + 8 * v);
            /* before(x, w): x NaN and w not, or x < w */
            const __mmask8 ahead =
                _mm512_cmp_pd_mask(lv[v], w, _CMP_LT_OQ) |
                (_mm512_cmp_pd_mask(lv[v], lv[v], _CMP_UNORD_Q) &
                 _mm512_cmp_pd_mask(w, w, _CMP_ORD_Q));
            unsigned enter = (unsigned)(always[v] | (gated[v] & ahead));
            if (!enter) continue;
            double x[8];
            _mm512_storeu_pd(x, lv[v]);
            for (; enter; enter &= enter - 1) {
                const int k = __builtin_ctz(enter), l = 8 * v + k;
                double *vl = val + (size_t)l * (size_t)c;
                Py_ssize_t *il = idx + (size_t)l * (size_t)c;
                Py_ssize_t pos = held[l] < c ? held[l]++ : c - 1;
                for (; pos > 0 && before(x[k], vl[pos - 1]); pos--) {
                    vl[pos] = vl[pos - 1];
                    il[pos] = il[pos - 1];
                }
                vl[pos] = x[k];
                il[pos] = j;
                if (held[l] == c) {
                    worst[l] = vl[c - 1];
                    always[v] &= (__mmask8)~(1u << k);
                }
            }
        }
    }
    for (int arm = 0; arm < 2; arm++) {
        memset(out[arm], 0, (size_t)K * sizeof(int64_t));
        for (int l = ARM_LINKS * arm; l < ARM_LINKS * (arm + 1); l++)
            if (links[l])
                for (Py_ssize_t m = 0; m < c; m++) out[arm][idx[(size_t)l * (size_t)c + m]] = 1;
        count[arm] = compact(out[arm], K);
    }
}
#endif

/* `link_points` on plain arrays: the links (18,) within `gate` of the K points' capsule
 * distances d (K, 24) and per arm the indices of the env points in out[arm][:count[arm]];
 * val, idx: scratch of N_LINKS c entries each (unused for c = 0 or K <= c). With AVX-512,
 * `link_core_avx512` (the same numbers). */
static void link_core(const double *d, Py_ssize_t K, const int64_t *first, const int64_t *second,
                      double gate, Py_ssize_t c, uint8_t *links, int64_t *const *out,
                      double *val, Py_ssize_t *idx, Py_ssize_t *count) {
#ifdef HAVE_AVX2
    if (cpu_avx512()) {
        link_core_avx512(d, K, first, second, gate, c, links, out, val, idx, count);
        return;
    }
#endif
    /* A link's distance to the cloud: the minimum over the points of its capsules' minimum
     * (NaN propagating, as numpy's; a NaN is not below the gate). */
    double nearest[N_LINKS];
    for (int l = 0; l < N_LINKS; l++) nearest[l] = INFINITY;
    for (Py_ssize_t j = 0; j < K; j++)
        for (int l = 0; l < N_LINKS; l++)
            nearest[l] = nan_min(nearest[l], nan_min(d[N_CAPS * j + first[l]],
                                                     d[N_CAPS * j + second[l]]));
    const int every_link = isinf(gate) && gate > 0;
    for (int l = 0; l < N_LINKS; l++) links[l] = every_link || nearest[l] < gate;

    if (c == 0 || K <= c) {
        every_point(links, K, out, count);
    } else { /* the union of the c nearest points of each gated-in link */
        for (int arm = 0; arm < 2; arm++) {
            memset(out[arm], 0, (size_t)K * sizeof(int64_t));
            for (int l = ARM_LINKS * arm; l < ARM_LINKS * (arm + 1); l++)
                if (links[l]) mark_nearest(d, K, first[l], second[l], c, val, idx, out[arm]);
            count[arm] = compact(out[arm], K);
        }
    }
}

/* Whether every link's two capsules (18,) each are in [0, 24); else 0 with ValueError set. */
static int links_valid(const int64_t *first, const int64_t *second) {
    for (int l = 0; l < N_LINKS; l++)
        if (first[l] < 0 || first[l] >= N_CAPS || second[l] < 0 || second[l] >= N_CAPS) {
            PyErr_SetString(PyExc_ValueError, "link_first, link_second: capsules in [0, 24)");
            return 0;
        }
    return 1;
}

static PyObject *py_link_points(PyObject *self, PyObject *a) {
    (void)self;
    PyObject *o[6];
    Arg args[6] = {0};
    PyObject *result = NULL;
    double gate;
    Py_ssize_t c;
    double *val = NULL;
    if (!PyArg_ParseTuple(a, "OOOdnOOO", &o[0], &o[1], &o[2], &gate, &c, &o[3], &o[4], &o[5]))
        return NULL;
    const double *d = arg_array(o[0], &args[0], 'd', -1, 0, "d_caps");
    if (!d) goto done;
    const Py_ssize_t K = arg_count(&args[0]) / N_CAPS;
    if (arg_count(&args[0]) % N_CAPS) {
        PyErr_SetString(PyExc_ValueError, "d_caps: expected (K, 24) elements");
        goto done;
    }
    const int64_t *first = arg_array(o[1], &args[1], 'q', N_LINKS, 0, "link_first");
    const int64_t *second =
        first ? arg_array(o[2], &args[2], 'q', N_LINKS, 0, "link_second") : NULL;
    uint8_t *links = second ? arg_array(o[3], &args[3], 'B', N_LINKS, 1, "links_out") : NULL;
    int64_t *out[2];
    out[0] = links ? arg_array(o[4], &args[4], 'q', K, 1, "left_out") : NULL;
    out[1] = out[0] ? arg_array(o[5], &args[5], 'q', K, 1, "right_out") : NULL;
    if (!out[1]) goto done;
    if (!links_valid(first, second)) goto done;
    if (c < 0) {
        PyErr_SetString(PyExc_ValueError, "candidates: expected >= 0");
        goto done;
    }

    Py_ssize_t count[2];
    if (c > 0 && K > c) {
        val = PyMem_Malloc((size_t)(N_LINKS * c) * (sizeof(double) + sizeof(Py_ssize_t)));
        if (!val) {
            PyErr_NoMemory();
            goto done;
        }
    }
    link_core(d, K, first, second, gate, c, links, out, val,
              val ? (Py_ssize_t *)(val + N_LINKS * c) : NULL, count);
    result = Py_BuildValue("nn", count[0], count[1]);
done:
    PyMem_Free(val);
    arrays_release(args, 6);
    return result;
}

#ifndef GMS_NATIVE_UNITY /* step.c includes this file for its functions */
static PyMethodDef methods[] = {
    {"filter_points", py_filter_points, METH_VARARGS,
     "filter_points(points, seg_a, seg_b, cap_a, cap_b, cap_r, r_cap, margin, kept_out, d_out)"
     " -> K: the kept points' indices (kept_out[:K]) and capsule distances (d_out[:24 K])."},
    {"link_points", py_link_points, METH_VARARGS,
     "link_points(d_caps, link_first, link_second, env_gate, candidates, links_out, left_out, "
     "right_out) -> (n_left, n_right): the gated-in links and each arm's env points."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "gms_jax.realtime.native._filter",
                                    "The point filter and the env candidates (filter.c).", -1,
                                    methods, NULL, NULL, NULL, NULL};

PyMODINIT_FUNC PyInit__filter(void) {
#ifdef HAVE_AVX2
    __builtin_cpu_init(); /* for __builtin_cpu_supports (idempotent) */
#endif
    return PyModule_Create(&module);
}
#endif

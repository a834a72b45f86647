/* The paper's point filter and the env network's candidate points: the C kernel of
 * `Controller._filter` and `Controller._link_points` (gms_jax/realtime/controller.py).
 *
 *   filter_points(points, seg_a, seg_b, cap_a, cap_b, cap_r, r_cap, margin, kept_out, d_out)
 *       -> K: the points within r_cap of a vicinity segment and at least `margin` from every
 *       capsule; their indices (ascending) in kept_out[:K], their signed distances to the 24
 *       capsules in d_out[:24 K] (row j: kept point j).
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
 * The work per point is bounded by boxes: first the segments' box +- r_cap (as numpy's), then
 * per block of BLOCK segments or capsules the box of their endpoints padded by the reach of
 * the test. A point in the global box lies in ~1.4 of the 4 vicinity blocks' boxes and ~0.8 of
 * the 6 capsule blocks' (the paper scenario's clouds), so most segment distances are never
 * computed; within a block they are one vectorised loop. The points on the arms (most of those
 * in the box) go first, by a squared pre-test without square roots; only the points left get
 * all 24 exact capsule distances. (GCC vectorises the three loops over segments only where it
 * judges them hot: check with -fopt-info-vec after changing the code around them.) */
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

/* The box of the endpoints of segments [start, end) padded by `pad`. A NaN endpoint gives a
 * NaN bound, which no point passes. */
static Box box_of(const double *a, const double *b, int start, int end, double pad) {
    Box box = {{INFINITY, INFINITY, INFINITY}, {-INFINITY, -INFINITY, -INFINITY}};
    for (int i = start; i < end; i++)
        for (int k = 0; k < 3; k++) {
            box.lo[k] = fmin(box.lo[k], fmin(a[3 * i + k], b[3 * i + k]));
            box.hi[k] = fmax(box.hi[k], fmax(a[3 * i + k], b[3 * i + k]));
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
        for (int i = start; i < end; i++) pad = fmax(pad, reach[i]);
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

/* `filter_points` on plain arrays: P (n, 3), the n_seg vicinity segments sa, sb, the 24
 * capsules ca, cb (24, 3) and radii cr (24,); returns K (kept[:K], d_out[:24 K]). The n_warm
 * spans `warm` are asked for in the caches meanwhile (prefetches, two lines a point of the
 * first pass, the rest after it): memory that the caller reads next, fetched while the
 * filter computes (step.c: the self network's weights and the step's code, which a step
 * after other work would otherwise wait for, line by line). */
static Py_ssize_t filter_core(const double *P, Py_ssize_t n, const double *sa, const double *sb,
                              int n_seg, const double *ca, const double *cb, const double *cr,
                              double r_cap, double margin, int64_t *kept, double *d_out,
                              const Span *warm, int n_warm) {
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
    Py_ssize_t n_box = 0, n_near = 0, k = 0;
    int span = 0;
    const char *line = n_warm ? warm[0].lo : NULL;
    for (Py_ssize_t i = 0; i < n; i++) {
        const double x = P[3 * i], y = P[3 * i + 1], z = P[3 * i + 2];
        if (span < n_warm) {
            __builtin_prefetch(line, 0, 2);
            __builtin_prefetch(line + 64, 0, 2);
            if ((line += 128) >= warm[span].hi && ++span < n_warm) line = warm[span].lo;
        }
        /* the isfinite test only matters for an unbounded box (r_cap = inf) */
        kept[n_box] = i;
        n_box += in_box(&all, x, y, z) & (isfinite(x) != 0) & (isfinite(y) != 0) &
                 (isfinite(z) != 0);
    }
    for (; span < n_warm; line = ++span < n_warm ? warm[span].lo : NULL)
        for (; line < warm[span].hi; line += 64) __builtin_prefetch(line, 0, 2);
    for (Py_ssize_t j = 0; j < n_box; j++) {
        const double *p = P + 3 * kept[j];
        if (!on_robot(&caps, p[0], p[1], p[2]) && near_any(&seg, p[0], p[1], p[2], r2))
            kept[n_near++] = kept[j];
    }
    for (Py_ssize_t j = 0; j < n_near; j++) {
        const double *p = P + 3 * kept[j];
        /* row k is scratch until the point is kept */
        if (clear_of(&caps, p[0], p[1], p[2], margin, d_out + N_CAPS * k)) kept[k++] = kept[j];
    }
    return k;
}

static PyObject *py_filter_points(PyObject *self, PyObject *a) {
    (void)self;
    PyObject *o[8];
    Arg args[8] = {0};
    PyObject *result = NULL;
    double r_cap, margin;
    if (!PyArg_ParseTuple(a, "OOOOOOddOO", &o[0], &o[1], &o[2], &o[3], &o[4], &o[5], &r_cap,
                          &margin, &o[6], &o[7]))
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
                                     d_out, NULL, 0);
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

/* `link_points` on plain arrays: the links (18,) within `gate` of the K points' capsule
 * distances d (K, 24) and per arm the indices of the env points in out[arm][:count[arm]];
 * val, idx: scratch of c entries (unused for c = 0 or K <= c). */
static void link_core(const double *d, Py_ssize_t K, const int64_t *first, const int64_t *second,
                      double gate, Py_ssize_t c, uint8_t *links, int64_t *const *out,
                      double *val, Py_ssize_t *idx, Py_ssize_t *count) {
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

    if (c == 0 || K <= c) { /* every point for an arm with a gated-in link */
        for (int arm = 0; arm < 2; arm++) {
            int any = 0;
            for (int l = 0; l < ARM_LINKS; l++) any |= links[ARM_LINKS * arm + l];
            count[arm] = any ? K : 0;
            for (Py_ssize_t j = 0; j < count[arm]; j++) out[arm][j] = j;
        }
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
        val = PyMem_Malloc((size_t)c * (sizeof(double) + sizeof(Py_ssize_t)));
        if (!val) {
            PyErr_NoMemory();
            goto done;
        }
    }
    link_core(d, K, first, second, gate, c, links, out, val,
              val ? (Py_ssize_t *)(val + c) : NULL, count);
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

PyMODINIT_FUNC PyInit__filter(void) { return PyModule_Create(&module); }
#endif

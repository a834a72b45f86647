/* The env rows' kernel: the kinematic env network's inputs, layers, activations, row selection
 * and chain rule in `Controller._distances` (gms_jax/realtime/mlp.py, features.py).
 *
 *   inputs(q, q_lo, q_hi, S, frame_in_joint, world, n_left, W0, b0, pre_out[, next])
 *       the first layer's pre-activation (P, H) float32 of a `kinematic` env network: the
 *       joint features [x, sin q, cos q] of the point's arm (x = 2 (q - lo) / (hi - lo) - 1)
 *       and the point in the arm's 9 link frames, R_i^T (p - o_i), times W0 (48, H), plus b0;
 *       the first n_left world points (P, 3) belong to the left arm.
 *   dense(x, W, out[, next])
 *       out (P, n) = x (P, n_in) @ W (n_in, n), float32, P a multiple of 4 (dense.h: AVX2 +
 *       FMA where the CPU has them; 1.2-1.9x numpy's OpenBLAS on the env network's 8-24 rows
 *       by 256, which packs W every call); the array `next` (the next layer's weights) is
 *       fetched into the caches meanwhile.
 *   dense_t(g, W, out)
 *       out (m, n_in) = g (m, n) @ W^T for W (n_in, n), m a multiple of 4: the backward pass.
 *   silu(pre, bias, s_out, h_out)
 *       pre += bias (in place, per row), then s = sigmoid(pre), h = pre s (float32, (P, H)):
 *       a hidden layer's bias and activation.
 *   silu_grad(g, pre, s, rows, out)
 *       out = g * silu'(pre[rows]) with silu' = s (1 + x (1 - s)) at the chosen rows.
 *   select(out, first, second, n_left, links, k, d_out, rows_out, head_out)
 *       -> (m_left, m_right): per arm the k links nearest the cloud by the network, ascending
 *       (stable; gated-out links excluded): a link's distance at a point is the smaller of its
 *       two heads' outputs (`NumpyMLP.per_link`; first = second for one head per link), its
 *       row the arm's point of the smallest (the first on ties), head_out the output index.
 *   grad(q, q_lo, q_hi, S, frame_in_joint, world, slots, k, g, out)
 *       the joint gradients of the chosen rows (row slots[r] of out (R, 14), the arm's seven
 *       columns: slots below k are the left arm's) from the gradients g (m, 48) w.r.t. the
 *       network inputs: through the joint features, and through the link-frame coordinates
 *       by the hinges (d x / d q_j = z_j x (x - a_j), `KinematicFeatures.env_grad`).
 *
 * sigmoid uses `expf_poly` (common.h: ~1 ulp in float32, as numpy's exp) so that the loop
 * vectorises; the functions are
 * compiled twice, for x86-64-v3 (AVX2) and for the x86-64 baseline, and the loader picks one
 * (the products are not contracted to FMA: -std=c11 keeps -ffp-contract=off).
 */
#include <float.h>
#include <stdint.h>

#include "common.h"
#include "dense.h"

#define N_ARM 7
#define N_FRAMES 9
#define N_Q 21         /* joint features per arm: x, sin q, cos q */
#define N_X 27         /* link-frame coordinates of a point: 9 frames x 3 */
#define MAX_HIDDEN 2048

#if defined(__x86_64__) && defined(__GNUC__) && !defined(__clang__)
#define MULTIVERSION __attribute__((target_clones("arch=x86-64-v3", "default")))
#else
#define MULTIVERSION
#endif

/* ---- link frames ------------------------------------------------------------------------ */

/* The link frames L_i = S_i frame_in_joint_i (rotation R (9) and origin o (3)) of arm `arm`. */
static void link_frames(const double *S, const double *fij, int arm, double R[N_FRAMES][9],
                        double o[N_FRAMES][3]) {
    for (int i = 0; i < N_FRAMES; i++) {
        const double *A = S + 16 * (arm * N_FRAMES + i), *B = fij + 16 * (arm * N_FRAMES + i);
        for (int r = 0; r < 3; r++) {
            for (int c = 0; c < 3; c++)
                R[i][3 * r + c] = A[4 * r] * B[c] + A[4 * r + 1] * B[4 + c] + A[4 * r + 2] * B[8 + c];
            o[i][r] = A[4 * r] * B[3] + A[4 * r + 1] * B[7] + A[4 * r + 2] * B[11] + A[4 * r + 3];
        }
    }
}

/* The joint features [x, sin q, cos q] (21) of arm `arm`. */
static void joint_features(const double *q, const double *lo, const double *hi, int arm,
                           double *f) {
    for (int j = 0; j < N_ARM; j++) {
        const double v = q[arm * N_ARM + j];
        f[j] = 2.0 * (v - lo[j]) / (hi[j] - lo[j]) - 1.0;
        f[N_ARM + j] = sin(v);
        f[2 * N_ARM + j] = cos(v);
    }
}

/* ---- the first layer -------------------------------------------------------------------- */

MULTIVERSION
static void axpy(float *y, float a, const float *x, Py_ssize_t n) {
    for (Py_ssize_t h = 0; h < n; h++) y[h] += a * x[h];
}

static PyObject *py_inputs(PyObject *self, PyObject *a) {
    (void)self;
    PyObject *o[10] = {NULL};
    Arg args[10] = {0};
    PyObject *result = NULL;
    Py_ssize_t n_left;
    if (!PyArg_ParseTuple(a, "OOOOOOnOOO|O", &o[0], &o[1], &o[2], &o[3], &o[4], &o[5], &n_left,
                          &o[6], &o[7], &o[8], &o[9]))
        return NULL;
    const double *q = arg_array(o[0], &args[0], 'd', 2 * N_ARM, 0, "q");
    const double *lo = q ? arg_array(o[1], &args[1], 'd', N_ARM, 0, "q_lo") : NULL;
    const double *hi = lo ? arg_array(o[2], &args[2], 'd', N_ARM, 0, "q_hi") : NULL;
    const double *S = hi ? arg_array(o[3], &args[3], 'd', 2 * N_FRAMES * 16, 0, "S") : NULL;
    const double *fij =
        S ? arg_array(o[4], &args[4], 'd', 2 * N_FRAMES * 16, 0, "frame_in_joint") : NULL;
    const double *world = fij ? arg_array(o[5], &args[5], 'd', -1, 0, "world") : NULL;
    const float *b0 = world ? arg_array(o[7], &args[7], 'f', -1, 0, "b0") : NULL;
    if (!b0) goto done;
    const Py_ssize_t P = arg_count(&args[5]) / 3, H = arg_count(&args[7]);
    const float *W0 = arg_array(o[6], &args[6], 'f', (N_Q + N_X) * H, 0, "W0");
    float *pre = W0 ? arg_array(o[8], &args[8], 'f', P * H, 1, "pre_out") : NULL;
    if (!pre) goto done;
    const char *next = o[9] ? arg_array(o[9], &args[9], 'f', -1, 0, "next") : NULL;
    if (o[9] && !next) goto done;
    /* the next layer's weights fetched into the caches meanwhile, evenly over the points */
    const size_t lines = next ? ((size_t)args[9].view.len + 63) / 64 : 0;
    const size_t per = P ? (lines + (size_t)P - 1) / (size_t)P : 0;
    const char *line = next, *end = next ? next + 64 * lines : next;
    if (3 * P != arg_count(&args[5]) || n_left < 0 || n_left > P || H > MAX_HIDDEN) {
        PyErr_SetString(PyExc_ValueError, "world must be (P, 3) with 0 <= n_left <= P");
        goto done;
    }
    float joint[2][MAX_HIDDEN];
    double R[2][N_FRAMES][9], org[2][N_FRAMES][3];
    for (int arm = 0; arm < 2; arm++) {
        double f[N_Q];
        joint_features(q, lo, hi, arm, f);
        memcpy(joint[arm], b0, H * sizeof(float));
        for (int j = 0; j < N_Q; j++) axpy(joint[arm], (float)f[j], W0 + j * H, H);
        link_frames(S, fij, arm, R[arm], org[arm]);
    }
    for (Py_ssize_t p = 0; p < P; p++) {
        const int arm = p >= n_left;
        const double *x = world + 3 * p;
        float *row = pre + p * H;
        for (size_t k = 0; k < per && line < end; k++, line += 64) __builtin_prefetch(line, 0, 2);
        memcpy(row, joint[arm], H * sizeof(float));
        for (int i = 0; i < N_FRAMES; i++) { /* R_i^T (p - o_i) */
            const double v[3] = {x[0] - org[arm][i][0], x[1] - org[arm][i][1],
                                 x[2] - org[arm][i][2]};
            for (int c = 0; c < 3; c++) {
                const double *Ri = R[arm][i];
                const double u = Ri[c] * v[0] + Ri[3 + c] * v[1] + Ri[6 + c] * v[2];
                axpy(row, (float)u, W0 + (N_Q + 3 * i + c) * H, H);
            }
        }
    }
    result = Py_NewRef(Py_None);
done:
    arrays_release(args, 10);
    return result;
}

/* ---- silu ------------------------------------------------------------------------------- */

MULTIVERSION
static void silu_row(float *x, const float *bias, float *s, float *h, Py_ssize_t n) {
    for (Py_ssize_t i = 0; i < n; i++) {
        x[i] += bias[i];
        /* sigmoid(x) = 1 / (1 + e^-x), e^-x capped at e^80 as mlp._sigmoid (and at e^-87,
         * where 1 + e^-x is 1 in float32) */
        float v = -x[i]; /* (comparisons, not fminf / fmaxf: those do not vectorise) */
        v = v > 80.0f ? 80.0f : v;
        v = v < -87.0f ? -87.0f : v;
        const float e = expf_poly(v);
        s[i] = 1.0f / (1.0f + e);
        h[i] = x[i] * s[i];
    }
}

/* The shapes of a layer: W (n_in, n), x (rows, n_in) and out (rows, n), or for its backward
 * pass (back) g (rows, n) and out (rows, n_in); -1 with ValueError set where they do not
 * chain or rows is no multiple of ROWS. */
static int layer_shape(const Arg *x, const Arg *W, const Arg *out, int back, Py_ssize_t *rows,
                       Py_ssize_t *n_in, Py_ssize_t *n) {
    if (x->view.ndim != 2 || W->view.ndim != 2 || out->view.ndim != 2) {
        PyErr_SetString(PyExc_ValueError, "dense: 2-d arrays expected");
        return -1;
    }
    *rows = x->view.shape[0];
    *n_in = W->view.shape[0], *n = W->view.shape[1];
    const Py_ssize_t x_cols = back ? *n : *n_in, out_cols = back ? *n_in : *n;
    if (x->view.shape[1] != x_cols || out->view.shape[0] != *rows ||
        out->view.shape[1] != out_cols) {
        PyErr_SetString(PyExc_ValueError, "dense: the shapes do not chain");
        return -1;
    }
    if (*rows % ROWS) {
        PyErr_Format(PyExc_ValueError, "dense: %zd rows, not a multiple of %d", *rows, ROWS);
        return -1;
    }
    return 0;
}

/* dense(x, W, out[, next]) and dense_t(g, W, out) (back). */
static PyObject *layer(PyObject *a, int back) {
    PyObject *o[4] = {NULL, NULL, NULL, NULL};
    Arg args[4] = {0};
    PyObject *result = NULL;
    if (!PyArg_ParseTuple(a, back ? "OOO" : "OOO|O", &o[0], &o[1], &o[2], &o[3])) return NULL;
    const float *x = arg_array(o[0], &args[0], 'f', -1, 0, back ? "g" : "x");
    const float *W = x ? arg_array(o[1], &args[1], 'f', -1, 0, "W") : NULL;
    float *out = W ? arg_array(o[2], &args[2], 'f', -1, 1, "out") : NULL;
    Py_ssize_t rows, n_in, n;
    if (!out || layer_shape(&args[0], &args[1], &args[2], back, &rows, &n_in, &n) < 0) goto done;
    const float *next = o[3] ? arg_array(o[3], &args[3], 'f', -1, 0, "next") : NULL;
    if (o[3] && !next) goto done;
    const int avx2 = avx2_for((size_t)n);
    if (back) {
        dense_back_rows(x, (size_t)rows, (size_t)n, W, (size_t)n_in, out, avx2);
    } else {
        memset(out, 0, (size_t)(rows * n) * sizeof(float));
        dense_rows(x, (size_t)rows, (size_t)n_in, W, (size_t)n, out, avx2, next,
                   next ? (size_t)args[3].view.len : 0);
    }
    result = Py_NewRef(Py_None);
done:
    arrays_release(args, 4);
    return result;
}

static PyObject *py_dense(PyObject *self, PyObject *a) {
    (void)self;
    return layer(a, 0);
}

static PyObject *py_dense_t(PyObject *self, PyObject *a) {
    (void)self;
    return layer(a, 1);
}

static PyObject *py_silu(PyObject *self, PyObject *a) {
    (void)self;
    PyObject *o[4];
    Arg args[4] = {0};
    PyObject *result = NULL;
    if (!PyArg_ParseTuple(a, "OOOO", &o[0], &o[1], &o[2], &o[3])) return NULL;
    float *x = arg_array(o[0], &args[0], 'f', -1, 1, "pre");
    const float *bias = x ? arg_array(o[1], &args[1], 'f', -1, 0, "bias") : NULL;
    if (!bias) goto done;
    const Py_ssize_t n = arg_count(&args[0]), H = arg_count(&args[1]);
    float *s = arg_array(o[2], &args[2], 'f', n, 1, "s_out");
    float *h = s ? arg_array(o[3], &args[3], 'f', n, 1, "h_out") : NULL;
    if (!h) goto done;
    if (H == 0 || n % H) {
        PyErr_SetString(PyExc_ValueError, "pre must be (P, H) for a bias of H");
        goto done;
    }
    for (Py_ssize_t p = 0; p < n; p += H) silu_row(x + p, bias, s + p, h + p, H);
    result = Py_NewRef(Py_None);
done:
    arrays_release(args, 4);
    return result;
}

MULTIVERSION
static void silu_grad_row(const float *g, const float *x, const float *s, float *out,
                          Py_ssize_t n) {
    for (Py_ssize_t i = 0; i < n; i++) out[i] = g[i] * (s[i] * (1.0f + x[i] * (1.0f - s[i])));
}

static PyObject *py_silu_grad(PyObject *self, PyObject *a) {
    (void)self;
    PyObject *o[5];
    Arg args[5] = {0};
    PyObject *result = NULL;
    if (!PyArg_ParseTuple(a, "OOOOO", &o[0], &o[1], &o[2], &o[3], &o[4])) return NULL;
    const float *g = arg_array(o[0], &args[0], 'f', -1, 0, "g");
    const long long *rows = g ? arg_array(o[3], &args[3], 'q', -1, 0, "rows") : NULL;
    const float *x = rows ? arg_array(o[1], &args[1], 'f', -1, 0, "pre") : NULL;
    if (!x) goto done;
    const Py_ssize_t m = arg_count(&args[3]), H = m ? arg_count(&args[0]) / m : 0;
    const Py_ssize_t P = H ? arg_count(&args[1]) / H : 0;
    const float *s = arg_array(o[2], &args[2], 'f', P * H, 0, "s");
    float *out = s ? arg_array(o[4], &args[4], 'f', m * H, 1, "out") : NULL;
    if (!out) goto done;
    if (m * H != arg_count(&args[0]) || P * H != arg_count(&args[1])) {
        PyErr_SetString(PyExc_ValueError, "g must be (m, H) and pre (P, H)");
        goto done;
    }
    for (Py_ssize_t j = 0; j < m; j++) {
        if (rows[j] < 0 || rows[j] >= P) {
            PyErr_Format(PyExc_ValueError, "rows: %lld out of range", rows[j]);
            goto done;
        }
        silu_grad_row(g + j * H, x + rows[j] * H, s + rows[j] * H, out + j * H, H);
    }
    result = Py_NewRef(Py_None);
done:
    arrays_release(args, 5);
    return result;
}

/* ---- the rows --------------------------------------------------------------------------- */

static PyObject *py_select(PyObject *self, PyObject *a) {
    (void)self;
    PyObject *o[7];
    Arg args[7] = {0};
    PyObject *result = NULL;
    Py_ssize_t n_left;
    int k;
    if (!PyArg_ParseTuple(a, "OOOnOiOOO", &o[0], &o[1], &o[2], &n_left, &o[3], &k, &o[4], &o[5],
                          &o[6]))
        return NULL;
    const float *out = arg_array(o[0], &args[0], 'f', -1, 0, "out");
    const long long *first = out ? arg_array(o[1], &args[1], 'q', 9, 0, "first") : NULL;
    const long long *second = first ? arg_array(o[2], &args[2], 'q', 9, 0, "second") : NULL;
    const unsigned char *links = second ? arg_array(o[3], &args[3], 'B', 18, 0, "links") : NULL;
    double *d = links ? arg_array(o[4], &args[4], 'd', 2 * (Py_ssize_t)k, 1, "d_out") : NULL;
    long long *rows = d ? arg_array(o[5], &args[5], 'q', 2 * (Py_ssize_t)k, 1, "rows_out") : NULL;
    long long *head = rows ? arg_array(o[6], &args[6], 'q', 2 * (Py_ssize_t)k, 1, "head_out")
                           : NULL;
    if (!head) goto done;
    long long n_out = 0;
    for (int l = 0; l < 9; l++) n_out = first[l] + 1 > n_out ? first[l] + 1 : n_out;
    for (int l = 0; l < 9; l++) n_out = second[l] + 1 > n_out ? second[l] + 1 : n_out;
    const Py_ssize_t P = n_out ? arg_count(&args[0]) / n_out : 0;
    if (P * n_out != arg_count(&args[0]) || n_left < 0 || n_left > P || k < 1 || k > 9) {
        PyErr_SetString(PyExc_ValueError,
                        "out must be (P, outputs), 0 <= n_left <= P and 1 <= k <= 9");
        goto done;
    }
    Py_ssize_t count[2] = {0, 0};
    for (int arm = 0; arm < 2; arm++) {
        const Py_ssize_t start = arm ? n_left : 0, stop = arm ? P : n_left;
        float best[9];
        Py_ssize_t at[9];
        long long from[9];
        int order[9], n = 0;
        for (int l = 0; l < 9; l++) { /* the link's minimum over the arm's points */
            best[l] = INFINITY, at[l] = -1, from[l] = first[l];
            for (Py_ssize_t p = start; p < stop; p++) {
                const float u = out[n_out * p + first[l]], w = out[n_out * p + second[l]];
                const float v = w < u ? w : u;
                if (at[l] < 0 || v < best[l]) best[l] = v, at[l] = p, from[l] = w < u ? second[l] : first[l];
            }
            if (at[l] >= 0 && links[9 * arm + l] && isfinite(best[l])) {
                int i = n++; /* insertion sort, stable: equal values keep the link order */
                while (i > 0 && best[order[i - 1]] > best[l]) order[i] = order[i - 1], i--;
                order[i] = l;
            }
        }
        for (int i = 0; i < k; i++) {
            const int slot = k * arm + i;
            if (i < n) {
                const int l = order[i];
                d[slot] = best[l], rows[slot] = at[l], head[slot] = from[l];
                count[arm]++;
            } else {
                d[slot] = INFINITY, rows[slot] = -1, head[slot] = -1;
            }
        }
    }
    result = Py_BuildValue("nn", count[0], count[1]);
done:
    arrays_release(args, 7);
    return result;
}

static PyObject *py_grad(PyObject *self, PyObject *a) {
    (void)self;
    PyObject *o[9];
    Arg args[9] = {0};
    PyObject *result = NULL;
    int k;
    if (!PyArg_ParseTuple(a, "OOOOOOOiOO", &o[0], &o[1], &o[2], &o[3], &o[4], &o[5], &o[6], &k,
                          &o[7], &o[8]))
        return NULL;
    const double *q = arg_array(o[0], &args[0], 'd', 2 * N_ARM, 0, "q");
    const double *lo = q ? arg_array(o[1], &args[1], 'd', N_ARM, 0, "q_lo") : NULL;
    const double *hi = lo ? arg_array(o[2], &args[2], 'd', N_ARM, 0, "q_hi") : NULL;
    const double *S = hi ? arg_array(o[3], &args[3], 'd', 2 * N_FRAMES * 16, 0, "S") : NULL;
    const double *fij =
        S ? arg_array(o[4], &args[4], 'd', 2 * N_FRAMES * 16, 0, "frame_in_joint") : NULL;
    const long long *slots = fij ? arg_array(o[6], &args[6], 'q', -1, 0, "slots") : NULL;
    if (!slots) goto done;
    const Py_ssize_t m = arg_count(&args[6]);
    const double *world = arg_array(o[5], &args[5], 'd', 3 * m, 0, "world");
    const float *g = world ? arg_array(o[7], &args[7], 'f', -1, 0, "g") : NULL;
    double *out = g ? arg_array(o[8], &args[8], 'd', -1, 1, "out") : NULL;
    if (!out) goto done;
    const Py_ssize_t n_rows = arg_count(&args[8]) / (2 * N_ARM);
    if (arg_count(&args[7]) < m * (N_Q + N_X) || n_rows * 2 * N_ARM != arg_count(&args[8])) {
        PyErr_SetString(PyExc_ValueError, "g must hold (m, 48) and out be (R, 14)");
        goto done;
    }
    double R[2][N_FRAMES][9], org[2][N_FRAMES][3];
    for (int arm = 0; arm < 2; arm++) link_frames(S, fij, arm, R[arm], org[arm]);
    for (Py_ssize_t r = 0; r < m; r++) {
        if (slots[r] < 0 || slots[r] >= n_rows || slots[r] >= 2 * (Py_ssize_t)k) {
            PyErr_Format(PyExc_ValueError, "slots: %lld out of range", slots[r]);
            goto done;
        }
        const int arm = slots[r] >= k;
        const float *gr = g + r * (N_Q + N_X);
        double *dq = out + slots[r] * 2 * N_ARM + arm * N_ARM;
        for (int j = 0; j < N_ARM; j++) { /* through [x, sin q, cos q] */
            const double v = q[arm * N_ARM + j];
            dq[j] = gr[j] * (2.0 / (hi[j] - lo[j])) + gr[N_ARM + j] * cos(v) -
                    gr[2 * N_ARM + j] * sin(v);
        }
        /* through R_i^T (p - o_i): the world-frame cotangent R_i g_i of frame i, summed over
         * the frames after joint j (G_j), gives -z_j . ((p - a_j) x G_j) */
        double G[3] = {0.0, 0.0, 0.0};
        const double *p = world + 3 * r;
        for (int i = N_FRAMES - 1; i >= 1; i--) {
            const double *Ri = R[arm][i];
            const float *gi = gr + N_Q + 3 * i;
            for (int c = 0; c < 3; c++)
                G[c] += Ri[3 * c] * gi[0] + Ri[3 * c + 1] * gi[1] + Ri[3 * c + 2] * gi[2];
            const int j = i - 1; /* joint j moves frames j + 1 .. (the hand: no joint 8) */
            if (j >= N_ARM) continue;
            const double *F = S + 16 * (arm * N_FRAMES + j + 1);
            const double z[3] = {F[2], F[6], F[10]};
            const double v[3] = {p[0] - F[3], p[1] - F[7], p[2] - F[11]};
            const double cx = v[1] * G[2] - v[2] * G[1], cy = v[2] * G[0] - v[0] * G[2],
                         cz = v[0] * G[1] - v[1] * G[0];
            dq[j] -= z[0] * cx + z[1] * cy + z[2] * cz;
        }
    }
    result = Py_NewRef(Py_None);
done:
    arrays_release(args, 9);
    return result;
}

static PyMethodDef methods[] = {
    {"inputs", py_inputs, METH_VARARGS,
     "inputs(q, q_lo, q_hi, S, frame_in_joint, world, n_left, W0, b0, pre_out)"},
    {"dense", py_dense, METH_VARARGS,
     "dense(x, W, out[, next]): out = x @ W (float32), next fetched into the caches"},
    {"dense_t", py_dense_t, METH_VARARGS, "dense_t(g, W, out): out = g @ W.T (float32)"},
    {"silu", py_silu, METH_VARARGS, "silu(pre, bias, s_out, h_out)"},
    {"silu_grad", py_silu_grad, METH_VARARGS, "silu_grad(g, pre, s, rows, out)"},
    {"select", py_select, METH_VARARGS,
     "select(out, first, second, n_left, links, k, d_out, rows_out, head_out) -> (m_left, "
     "m_right)"},
    {"grad", py_grad, METH_VARARGS,
     "grad(q, q_lo, q_hi, S, frame_in_joint, world, slots, k, g, out)"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "gms_jax.realtime.native._envnet",
                                    "The env rows around the env network's products (envnet.c).",
                                    -1, methods, NULL, NULL, NULL, NULL};

PyMODINIT_FUNC PyInit__envnet(void) {
#ifdef HAVE_AVX2
    __builtin_cpu_init(); /* for __builtin_cpu_supports (idempotent) */
#endif
    return PyModule_Create(&module);
}

/* The env rows' kernel: the kinematic env network's inputs, layers, activations, row selection
 * and chain rule in `Controller._distances` (gms_jax/realtime/mlp.py, features.py), in one
 * call (`rows`; step.c runs the same `env_rows` inside its step).
 *
 *   rows(env, q, S, world, n_left, links, k, d_out, grad_out) -> (m_left, m_right)
 *       env = (first, second, q_lo, q_hi, frame_in_joint, kernels, biases): a kinematic
 *       float32 silu env network (`EnvNet`); the network on the world points (P, 3) (the
 *       first n_left the left arm's): its first layer's inputs the joint features
 *       [x, sin q, cos q] of the point's arm (x = 2 (q - lo) / (hi - lo) - 1) and the point in
 *       the arm's 9 link frames, R_i^T (p - o_i); then per arm the k links nearest the cloud
 *       by the network among the gated-in ones (links (18,)), ascending (stable): a link's
 *       distance at a point is the smaller of its two heads' outputs (`NumpyMLP.per_link`;
 *       first = second for one head per link), its row the arm's point of the smallest (the
 *       first on ties), into d_out (2 k,) (inf where an arm has fewer links); and their
 *       joint gradients by the backward pass of the chosen rows into grad_out (R, 14) (row
 *       slot, the arm's seven columns; the other rows untouched): through the joint features,
 *       and through the link-frame coordinates by the hinges (d x / d q_j = z_j x (x - a_j),
 *       `KinematicFeatures.env_grad`). Returns the links taken per arm.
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
 * (dense, dense_t and silu: the layers of `rows`, bound for their tests.)
 *
 * sigmoid uses `expf_poly` (common.h: ~1 ulp in float32, as numpy's exp) so that the loop
 * vectorises; the activation loops are compiled twice, for x86-64-v3 (AVX2) and for the
 * x86-64 baseline, and the loader picks one (the products are not contracted to FMA:
 * -std=c11 keeps -ffp-contract=off; dense.h's AVX2 products are FMAs).
 */
#include <float.h>
#include <stdint.h>
#include <stdlib.h>

#include "common.h"
#include "dense.h"

#define N_ARM 7
#define N_FRAMES 9
#define N_Q 21         /* joint features per arm: x, sin q, cos q */
#define N_X 27         /* link-frame coordinates of a point: 9 frames x 3 */
#define MAX_HIDDEN_WIDTH 2048 /* the widest hidden layer */

#if defined(__x86_64__) && defined(__GNUC__) && !defined(__clang__)
#define MULTIVERSION __attribute__((target_clones("arch=x86-64-v4", "arch=x86-64-v3", "default")))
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
                R[i][3 * r + c] =
                    A[4 * r] * B[c] + A[4 * r + 1] * B[4 + c] + A[4 * r + 2] * B[8 + c];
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

/* ---- silu ------------------------------------------------------------------------------- */

MULTIVERSION
static void silu_row(float *x, const float *bias, float *s, float *h, Py_ssize_t n) {
    if (bias)
        for (Py_ssize_t i = 0; i < n; i++) x[i] += bias[i];
    for (Py_ssize_t i = 0; i < n; i++) {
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
    const int simd = simd_for((size_t)n);
    if (back) {
        dense_back_rows(x, (size_t)rows, (size_t)n, W, (size_t)n_in, out, simd);
    } else {
        memset(out, 0, (size_t)(rows * n) * sizeof(float));
        dense_rows(x, (size_t)rows, (size_t)n_in, W, (size_t)n, out, simd, next,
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

/* ---- the env rows ----------------------------------------------------------------------- */

#define ENV_MAX_LAYERS 16                   /* weight matrices: first, hidden ones, output */
#define ENV_ARRAYS (5 + 2 * ENV_MAX_LAYERS) /* the array arguments of a spec */
#define ENV_MAX_K 9                         /* env rows per arm (links) */
#define G_ROWS ((2 * ENV_MAX_K + ROWS - 1) / ROWS * ROWS) /* backward rows, padded */

/* A kinematic float32 silu env network as `rows` takes it: its L weight matrices W[0]
 * (48, n[0]), W[l] (n[l - 1], n[l]) and biases b[l] (n[l],) (b[0] in the first layer's
 * pre-activation, b[l] for l >= 1 added before the activation, the output layer's after its
 * product; the output layer may be zero-padded to 8 columns), the heads first, second (9,) of
 * each link, the input normalisation's joint limits q_lo, q_hi (7,) and frame_in_joint
 * (2, 9, 4, 4). */
typedef struct {
    int layers;
    const float *W[ENV_MAX_LAYERS], *b[ENV_MAX_LAYERS];
    size_t n[ENV_MAX_LAYERS];
    const int64_t *first, *second;
    const double *q_lo, *q_hi, *fij;
} EnvNet;

/* Parses spec = (first, second, q_lo, q_hi, frame_in_joint, kernels, biases) into net, the
 * buffers held in args[*n_args ...] (ENV_ARRAYS at most); 0 with ValueError set where the
 * arrays do not chain. */
static int env_net_of(PyObject *spec, Arg *args, int *n_args, EnvNet *net) {
    PyObject *o[5], *W, *b;
    if (!PyTuple_Check(spec) ||
        !PyArg_ParseTuple(spec, "OOOOOO!O!", &o[0], &o[1], &o[2], &o[3], &o[4], &PyTuple_Type, &W,
                          &PyTuple_Type, &b)) {
        PyErr_SetString(PyExc_ValueError, "env: expected (first, second, q_lo, q_hi, "
                                          "frame_in_joint, kernels, biases)");
        return 0;
    }
    const Py_ssize_t L = PyTuple_GET_SIZE(W);
    if (L < 2 || L > ENV_MAX_LAYERS || PyTuple_GET_SIZE(b) != L) {
        PyErr_Format(PyExc_ValueError, "env: kernels, biases: 2 .. %d layers each",
                     ENV_MAX_LAYERS);
        return 0;
    }
    net->layers = (int)L;
    if (!(net->first = arg_array(o[0], &args[(*n_args)++], 'q', 9, 0, "env first")) ||
        !(net->second = arg_array(o[1], &args[(*n_args)++], 'q', 9, 0, "env second")) ||
        !(net->q_lo = arg_array(o[2], &args[(*n_args)++], 'd', N_ARM, 0, "env q_lo")) ||
        !(net->q_hi = arg_array(o[3], &args[(*n_args)++], 'd', N_ARM, 0, "env q_hi")) ||
        !(net->fij = arg_array(o[4], &args[(*n_args)++], 'd', 2 * N_FRAMES * 16, 0,
                               "env frame_in_joint")))
        return 0;
    size_t n_in = N_Q + N_X;
    for (int l = 0; l < L; l++) {
        Arg *bias = &args[(*n_args)++];
        if (!(net->b[l] = arg_array(PyTuple_GET_ITEM(b, l), bias, 'f', -1, 0, "env biases")))
            return 0;
        net->n[l] = (size_t)arg_count(bias);
        if (net->n[l] < 1 || (l < L - 1 && net->n[l] > MAX_HIDDEN_WIDTH)) {
            PyErr_Format(PyExc_ValueError, "env biases: hidden widths 1 .. %d", MAX_HIDDEN_WIDTH);
            return 0;
        }
        if (!(net->W[l] = arg_array(PyTuple_GET_ITEM(W, l), &args[(*n_args)++], 'f',
                                    (Py_ssize_t)(n_in * net->n[l]), 0, "env kernels")))
            return 0;
        n_in = net->n[l];
    }
    for (int l = 0; l < 9; l++)
        if (net->first[l] < 0 || net->second[l] < 0 || (size_t)net->first[l] >= n_in ||
            (size_t)net->second[l] >= n_in) {
            PyErr_SetString(PyExc_ValueError, "env first, second: heads out of range");
            return 0;
        }
    return 1;
}

/* The floats of `env_rows`' scratch for P points (each part 64-byte aligned, as the whole). */
static size_t env_scratch_floats(const EnvNet *net, Py_ssize_t P) {
    const size_t rows = round_to((size_t)P, ROWS);
    size_t widest = N_Q + N_X, floats = round_to(rows * N_X, 16);
    for (int l = 0; l < net->layers - 1; l++) {
        floats += 2 * round_to(rows * net->n[l], 16); /* pre-activation, sigmoid */
        widest = net->n[l] > widest ? net->n[l] : widest;
    }
    floats += round_to(rows * widest, 16);                          /* activation */
    floats += round_to(rows * net->n[net->layers - 1], 16);         /* outputs */
    return floats + 2 * round_to(G_ROWS * widest, 16);              /* backward */
}

/* Per arm the k links nearest the cloud by the network's outputs out (P, stride), ascending
 * (stable; gated-out links excluded): a link's distance at a point is the smaller of its two
 * heads' outputs (the first head on ties), its row the arm's point of the smallest (the first
 * on ties), head the output index; d, rows, head (2 k,) (the unused slots inf, -1, -1),
 * count the links taken per arm. */
static void select_rows(const float *out, size_t stride, Py_ssize_t P, Py_ssize_t n_left,
                        const int64_t *first, const int64_t *second, const uint8_t *links, int k,
                        double *d, int64_t *rows, int64_t *head, Py_ssize_t count[2]) {
    for (int arm = 0; arm < 2; arm++) {
        const Py_ssize_t start = arm ? n_left : 0, stop = arm ? P : n_left;
        float best[9];
        Py_ssize_t at[9];
        int64_t from[9];
        int order[9], n = 0;
        for (int l = 0; l < 9; l++) { /* the link's minimum over the arm's points */
            best[l] = INFINITY, at[l] = -1, from[l] = first[l];
            for (Py_ssize_t p = start; p < stop; p++) {
                const float u = out[stride * p + first[l]], w = out[stride * p + second[l]];
                const float v = w < u ? w : u;
                if (at[l] < 0 || v < best[l])
                    best[l] = v, at[l] = p, from[l] = w < u ? second[l] : first[l];
            }
            if (at[l] >= 0 && links[9 * arm + l] && isfinite(best[l])) {
                int i = n++; /* insertion sort, stable: equal values keep the link order */
                while (i > 0 && best[order[i - 1]] > best[l]) order[i] = order[i - 1], i--;
                order[i] = l;
            }
        }
        count[arm] = 0;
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
}

/* The joint gradients of the m chosen rows into row slot[r] of grad (., 14) (the arm's seven
 * columns: slots below k are the left arm's), from the gradients g (., 48) w.r.t. the network
 * inputs at the world points world[at[r]]: through the joint features, and through the
 * link-frame coordinates by the hinges (d x / d q_j = z_j x (x - a_j),
 * `KinematicFeatures.env_grad`). */
static void grad_rows(const EnvNet *net, const double *q, const double *S, const double *world,
                      const int64_t *at, const int *slot, int m, int k, const float *g,
                      double *grad) {
    double R[2][N_FRAMES][9], org[2][N_FRAMES][3];
    for (int arm = 0; arm < 2; arm++) link_frames(S, net->fij, arm, R[arm], org[arm]);
    for (int r = 0; r < m; r++) {
        const int arm = slot[r] >= k;
        const float *gr = g + r * (N_Q + N_X);
        double *dq = grad + slot[r] * 2 * N_ARM + arm * N_ARM;
        for (int j = 0; j < N_ARM; j++) { /* through [x, sin q, cos q] */
            const double v = q[arm * N_ARM + j];
            dq[j] = gr[j] * (2.0 / (net->q_hi[j] - net->q_lo[j])) + gr[N_ARM + j] * cos(v) -
                    gr[2 * N_ARM + j] * sin(v);
        }
        /* through R_i^T (p - o_i): the world-frame cotangent R_i g_i of frame i, summed over
         * the frames after joint j (G_j), gives -z_j . ((p - a_j) x G_j) */
        double G[3] = {0.0, 0.0, 0.0};
        const double *p = world + 3 * at[r];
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
}

/* The env rows of `Controller._distances`: the network on the P world points (P, 3) (the
 * first n_left the left arm's), the k nearest gated-in links (links (18,)) per arm into the
 * slots of d (2 k,) and rows of grad (., 14) (the slots' rows only), the links taken per arm
 * in count; scratch: `env_scratch_floats(net, P)` floats, 64-byte aligned. Each layer's next
 * one's weights are fetched into the caches while it computes. Rows run in blocks of ROWS
 * (the padding rows zero inputs, their outputs not read); each row's numbers are independent
 * of the rows beside it. */
static void env_rows(const EnvNet *net, const double *q, const double *S, const double *world,
                     Py_ssize_t P, Py_ssize_t n_left, const uint8_t *links, int k,
                     float *scratch, double *d, double *grad, Py_ssize_t count[2]) {
    const int L = net->layers;
    const size_t rows = round_to((size_t)P, ROWS), H0 = net->n[0];
    float *feats = scratch, *pre[ENV_MAX_LAYERS], *sig[ENV_MAX_LAYERS];
    float *next = feats + round_to(rows * N_X, 16);
    size_t widest = N_Q + N_X;
    for (int l = 0; l < L - 1; l++) {
        pre[l] = next, sig[l] = pre[l] + round_to(rows * net->n[l], 16);
        next = sig[l] + round_to(rows * net->n[l], 16);
        widest = net->n[l] > widest ? net->n[l] : widest;
    }
    float *h = next, *out = h + round_to(rows * widest, 16);
    float *g = out + round_to(rows * net->n[L - 1], 16), *g_in = g + round_to(G_ROWS * widest, 16);
    /* the first layer: b0 and the joint features' rows per arm, then the link-frame
     * coordinates R_i^T (p - o_i) (27 a point) through W0's last rows */
    float joint[2][MAX_HIDDEN_WIDTH];
    double R[2][N_FRAMES][9], org[2][N_FRAMES][3];
    for (int arm = 0; arm < 2; arm++) {
        double f[N_Q];
        joint_features(q, net->q_lo, net->q_hi, arm, f);
        memcpy(joint[arm], net->b[0], H0 * sizeof(float));
        for (int j = 0; j < N_Q; j++) axpy(joint[arm], (float)f[j], net->W[0] + j * H0, H0);
        link_frames(S, net->fij, arm, R[arm], org[arm]);
    }
    for (size_t p = 0; p < rows; p++) {
        float *x = feats + p * N_X, *row = pre[0] + p * H0;
        if (p >= (size_t)P) {
            memset(x, 0, N_X * sizeof(float)), memset(row, 0, H0 * sizeof(float));
            continue;
        }
        const int arm = (Py_ssize_t)p >= n_left;
        const double *w = world + 3 * p;
        for (int i = 0; i < N_FRAMES; i++) {
            const double v[3] = {w[0] - org[arm][i][0], w[1] - org[arm][i][1],
                                 w[2] - org[arm][i][2]};
            const double *Ri = R[arm][i];
            for (int c = 0; c < 3; c++)
                x[3 * i + c] = (float)(Ri[c] * v[0] + Ri[3 + c] * v[1] + Ri[6 + c] * v[2]);
        }
        memcpy(row, joint[arm], H0 * sizeof(float));
    }
    dense_rows(feats, rows, N_X, net->W[0] + N_Q * H0, H0, pre[0], simd_for(H0), net->W[1],
               net->n[0] * net->n[1] * sizeof(float));
    /* the hidden layers' activations, each followed by the next product */
    for (int l = 1; l < L; l++) {
        const size_t n_in = net->n[l - 1], n = net->n[l];
        for (size_t p = 0; p < rows; p++)
            silu_row(pre[l - 1] + p * n_in, l > 1 ? net->b[l - 1] : NULL, sig[l - 1] + p * n_in,
                     h + p * n_in, (Py_ssize_t)n_in);
        float *y = l < L - 1 ? pre[l] : out;
        memset(y, 0, rows * n * sizeof(float));
        dense_rows(h, rows, n_in, net->W[l], n, y, simd_for(n), l + 1 < L ? net->W[l + 1] : NULL,
                   l + 1 < L ? n * net->n[l + 1] * sizeof(float) : 0);
    }
    const size_t n_out = net->n[L - 1];
    for (Py_ssize_t p = 0; p < P; p++)
        for (size_t j = 0; j < n_out; j++) out[p * n_out + j] += net->b[L - 1][j];
    int64_t at[2 * ENV_MAX_K], head[2 * ENV_MAX_K];
    select_rows(out, n_out, P, n_left, net->first, net->second, links, k, d, at, head, count);
    /* the backward pass of the chosen rows (padded to ROWS by the last one) */
    int m = 0, slot[2 * ENV_MAX_K];
    int64_t row_of[G_ROWS], head_of[G_ROWS];
    for (int s = 0; s < 2 * k; s++)
        if (at[s] >= 0) slot[m] = s, row_of[m] = at[s], head_of[m] = head[s], m++;
    if (m == 0) return;
    const size_t m_rows = round_to((size_t)m, ROWS), H = net->n[L - 2];
    for (size_t r = (size_t)m; r < m_rows; r++)
        row_of[r] = row_of[m - 1], head_of[r] = head_of[m - 1];
    for (size_t r = 0; r < m_rows; r++) /* d out / d h: the head's column of the output layer */
        for (size_t a = 0; a < H; a++) g[r * H + a] = net->W[L - 1][a * n_out + head_of[r]];
    for (int l = L - 2; l >= 0; l--) {
        const size_t n = net->n[l], n_in = l ? net->n[l - 1] : N_Q + N_X;
        for (size_t r = 0; r < m_rows; r++)
            silu_grad_row(g + r * n, pre[l] + row_of[r] * n, sig[l] + row_of[r] * n, g + r * n,
                          (Py_ssize_t)n);
        dense_back_rows(g, m_rows, n, net->W[l], n_in, g_in, simd_for(n));
        float *t = g;
        g = g_in, g_in = t;
    }
    grad_rows(net, q, S, world, row_of, slot, m, k, g, grad);
}

static PyObject *py_rows(PyObject *self, PyObject *a) {
    (void)self;
    PyObject *spec, *o[6];
    Arg args[6 + ENV_ARRAYS] = {0};
    int n_args = 6, k;
    Py_ssize_t n_left;
    PyObject *result = NULL;
    float *scratch = NULL;
    if (!PyArg_ParseTuple(a, "OOOOnOiOO", &spec, &o[0], &o[1], &o[2], &n_left, &o[3], &k, &o[4],
                          &o[5]))
        return NULL;
    EnvNet net;
    if (!env_net_of(spec, args, &n_args, &net)) goto done;
    const double *q = arg_array(o[0], &args[0], 'd', 2 * N_ARM, 0, "q");
    const double *S = q ? arg_array(o[1], &args[1], 'd', 2 * N_FRAMES * 16, 0, "S") : NULL;
    const double *world = S ? arg_array(o[2], &args[2], 'd', -1, 0, "world") : NULL;
    const uint8_t *links = world ? arg_array(o[3], &args[3], 'B', 18, 0, "links") : NULL;
    if (!links) goto done;
    if (k < 1 || k > ENV_MAX_K) {
        PyErr_Format(PyExc_ValueError, "k: expected 1 .. %d rows per arm, got %d", ENV_MAX_K, k);
        goto done;
    }
    const Py_ssize_t P = arg_count(&args[2]) / 3;
    double *d = arg_array(o[4], &args[4], 'd', 2 * (Py_ssize_t)k, 1, "d_out");
    double *grad = d ? arg_array(o[5], &args[5], 'd', -1, 1, "grad_out") : NULL;
    if (!grad) goto done;
    if (3 * P != arg_count(&args[2]) || n_left < 0 || n_left > P) {
        PyErr_SetString(PyExc_ValueError, "world must be (P, 3) with 0 <= n_left <= P");
        goto done;
    }
    if (arg_count(&args[5]) % (2 * N_ARM) || arg_count(&args[5]) < 2 * k * 2 * N_ARM) {
        PyErr_SetString(PyExc_ValueError, "grad_out must be (R, 14) with R >= 2 k");
        goto done;
    }
    if (!(scratch = aligned_alloc(64, round_to(env_scratch_floats(&net, P) * sizeof(float), 64)))) {
        PyErr_NoMemory();
        goto done;
    }
    Py_ssize_t count[2];
    env_rows(&net, q, S, world, P, n_left, links, k, scratch, d, grad, count);
    result = Py_BuildValue("nn", count[0], count[1]);
done:
    free(scratch);
    arrays_release(args, n_args);
    return result;
}

#ifndef GMS_NATIVE_UNITY /* step.c includes this file for its functions */
static PyMethodDef methods[] = {
    {"dense", py_dense, METH_VARARGS,
     "dense(x, W, out[, next]): out = x @ W (float32), next fetched into the caches"},
    {"dense_t", py_dense_t, METH_VARARGS, "dense_t(g, W, out): out = g @ W.T (float32)"},
    {"silu", py_silu, METH_VARARGS, "silu(pre, bias, s_out, h_out)"},
    {"rows", py_rows, METH_VARARGS,
     "rows(env, q, S, world, n_left, links, k, d_out, grad_out) -> (m_left, m_right)"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "gms_jax.realtime.native._envnet",
                                    "The env rows of a kinematic env network (envnet.c).", -1,
                                    methods, NULL, NULL, NULL, NULL};

PyMODINIT_FUNC PyInit__envnet(void) {
#ifdef HAVE_AVX2
    __builtin_cpu_init(); /* for __builtin_cpu_supports (idempotent) */
#endif
    return PyModule_Create(&module);
}
#endif

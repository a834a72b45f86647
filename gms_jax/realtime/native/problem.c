/* The safety filter's QP of one step (paper Eq. 4-5): the C kernel of the problem assembly in
 * `Controller._step` and `Controller._rows` (gms_jax/realtime/controller.py).
 *
 *   problem(q, q_de, dq_task, d, grad, q_min, q_max, dq_min, dq_max, task_clip, alpha, beta,
 *           thresholds, activations, d_floor, kind, cbf_k, g_out, lo_out, hi_out, A_out,
 *           b_out, on_out) -> finite
 *
 * with n = 14 joints and R rows:
 *   dq_task (n,) is clipped to [-task_clip, task_clip] in place;
 *   g = -alpha dq_task + beta (q - q_de)                        (h, constant, is the caller's);
 *   lo = max(q_min - q, dq_min), hi = min(q_max - q, dq_max), then lo = min(lo, dq_max),
 *   hi = max(hi, dq_min) (the box stays non-empty where a joint is past its limit);
 *   per row r: on = d finite and d < activation; kind 0 (the log barrier): d_s = max(d or 1 if
 *   not finite, d_floor), b = -ln(d_s / threshold), A = grad / d_s; kind 1 (the paper's form):
 *   the same b, A = grad; kind 2 (CBF): A = grad, b = -cbf_k (d - threshold); b = 0 where off.
 * Returns whether grad, dq_task and q_de are finite and no d is NaN (else the step holds).
 */
#include "common.h"

#define N 14

/* `problem` on plain arrays (R rows); returns `finite`. */
static int problem_core(const double *q, const double *q_de, double *dq_task, const double *d,
                        const double *grad, Py_ssize_t R, const double *q_min,
                        const double *q_max, const double *dq_min, const double *dq_max,
                        const double *clip, double alpha, double beta, const double *threshold,
                        const double *activation, double d_floor, int kind, double cbf_k,
                        double *g, double *lo, double *hi, double *A, double *b,
                        unsigned char *on) {
    int finite = 1;
    for (int j = 0; j < N; j++) {
        finite &= isfinite(dq_task[j]) && isfinite(q_de[j]);
        dq_task[j] = min_of(max_of(dq_task[j], -clip[j]), clip[j]);
        g[j] = -alpha * dq_task[j] + beta * (q[j] - q_de[j]);
        const double l = max_of(q_min[j] - q[j], dq_min[j]), h = min_of(q_max[j] - q[j], dq_max[j]);
        lo[j] = min_of(l, dq_max[j]);
        hi[j] = max_of(h, dq_min[j]);
    }
    for (Py_ssize_t r = 0; r < R; r++) {
        const double dr = d[r];
        finite &= !isnan(dr);
        on[r] = isfinite(dr) && dr < activation[r];
        const double d_safe = max_of(isfinite(dr) ? dr : 1.0, d_floor);
        for (int j = 0; j < N; j++) {
            finite &= isfinite(grad[N * r + j]);
            /* as numpy's grad / d_safe: a division, not the reciprocal's product */
            A[N * r + j] = kind == 0 ? grad[N * r + j] / d_safe : grad[N * r + j];
        }
        const double row_b = kind == 2 ? -cbf_k * (dr - threshold[r]) : -log(d_safe / threshold[r]);
        b[r] = on[r] ? row_b : 0.0;
    }
    return finite;
}

static PyObject *py_problem(PyObject *self, PyObject *a) {
    (void)self;
    PyObject *o[20];
    Arg args[20] = {0};
    PyObject *result = NULL;
    double alpha, beta, d_floor, cbf_k;
    int kind;
    if (!PyArg_ParseTuple(a, "OOOOOOOOOOddOOdidOOOOOO", &o[0], &o[1], &o[2], &o[3], &o[4],
                          &o[5], &o[6], &o[7], &o[8], &o[9], &alpha, &beta, &o[10], &o[11],
                          &d_floor, &kind, &cbf_k, &o[12], &o[13], &o[14], &o[15], &o[16],
                          &o[17]))
        return NULL;
    static const char *names[10] = {"q",      "q_de",   "dq_task", NULL,     NULL,
                                    "q_min",  "q_max",  "dq_min",  "dq_max", "task_clip"};
    const double *v[10] = {0};
    double *dq_task = NULL;
    for (int i = 0; i < 10; i++) {
        if (i == 3 || i == 4) continue; /* d and grad: below */
        v[i] = arg_array(o[i], &args[i], 'd', N, i == 2, names[i]);
        if (!v[i]) goto done;
    }
    dq_task = (double *)v[2];
    const double *d = arg_array(o[3], &args[3], 'd', -1, 0, "d");
    if (!d) goto done;
    const Py_ssize_t R = arg_count(&args[3]);
    const double *grad = arg_array(o[4], &args[4], 'd', R * N, 0, "grad");
    const double *threshold = grad ? arg_array(o[10], &args[10], 'd', R, 0, "thresholds") : NULL;
    const double *activation =
        threshold ? arg_array(o[11], &args[11], 'd', R, 0, "activations") : NULL;
    double *g = activation ? arg_array(o[12], &args[12], 'd', N, 1, "g_out") : NULL;
    double *lo = g ? arg_array(o[13], &args[13], 'd', N, 1, "lo_out") : NULL;
    double *hi = lo ? arg_array(o[14], &args[14], 'd', N, 1, "hi_out") : NULL;
    double *A = hi ? arg_array(o[15], &args[15], 'd', R * N, 1, "A_out") : NULL;
    double *b = A ? arg_array(o[16], &args[16], 'd', R, 1, "b_out") : NULL;
    unsigned char *on = b ? arg_array(o[17], &args[17], 'B', R, 1, "on_out") : NULL;
    if (!on) goto done;
    if (kind < 0 || kind > 2) {
        PyErr_SetString(PyExc_ValueError, "kind: 0 (log), 1 (paper) or 2 (cbf)");
        goto done;
    }
    const int finite = problem_core(v[0], v[1], dq_task, d, grad, R, v[5], v[6], v[7], v[8], v[9],
                                    alpha, beta, threshold, activation, d_floor, kind, cbf_k, g,
                                    lo, hi, A, b, on);
    result = PyBool_FromLong(finite);
done:
    arrays_release(args, 20);
    return result;
}

#ifndef GMS_NATIVE_UNITY /* step.c includes this file for its functions */
static PyMethodDef methods[] = {
    {"problem", py_problem, METH_VARARGS,
     "problem(q, q_de, dq_task, d, grad, q_min, q_max, dq_min, dq_max, task_clip, alpha, beta, "
     "thresholds, activations, d_floor, kind, cbf_k, g_out, lo_out, hi_out, A_out, b_out, "
     "on_out) -> finite"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "gms_jax.realtime.native._problem",
                                    "The safety filter's QP of one step (problem.c).", -1,
                                    methods, NULL, NULL, NULL, NULL};

PyMODINIT_FUNC PyInit__problem(void) { return PyModule_Create(&module); }
#endif

/* The safety filter's QP in C: gms_jax/realtime/qp.py's dual Newton method, step for step.
 *
 *     minimise 1/2 x^T diag(h) x + g^T x   s.t.   A x >= b (rows where mask),  lo <= x <= hi
 *
 * Projected Newton on the multipliers 0 <= y <= rho of the kept rows, the box in closed form
 * x(y) = clip((A^T y - g) / h, lo, hi), an exact line search over the 2n breakpoints of x(y)
 * along the direction. Every quantity, branch and stopping rule is the one of the numpy code
 * (`_Dual`, `_direction`, `_small_solve`, `_line_search`, `solve_box_qp`), so the two agree to
 * float rounding; the m x m Newton systems, which numpy hands to LAPACK gesv, are solved here by
 * Gaussian elimination with partial pivoting (the same factorisation, small enough to inline).
 *
 * NaN semantics follow numpy where the reference can meet a NaN (a singular system): np.maximum
 * / np.minimum and array .max() / .min() propagate NaN (`np_max`, `np_min`), Python's builtin
 * max() / min() keep the first argument unless the second compares larger / smaller (`py_max`,
 * `py_min`). Build without -ffast-math: the isnan / isfinite tests must stay. */
#include <float.h>

#include "common.h"

#define QP_MAX_N 64 /* variables */
#define QP_MAX_M 64 /* rows */
#define QP_MAX_CAND (2 * QP_MAX_N + 2)

enum { SOLVED = 0, INFEASIBLE = 1, MAX_ITER = 2, INVALID_INPUT = 3 };

static const double EPS = DBL_EPSILON;
static const double TINY = DBL_MIN;

static inline double np_max(double a, double b) { return (a >= b || isnan(a)) ? a : b; }
static inline double np_min(double a, double b) { return (a <= b || isnan(a)) ? a : b; }
static inline double py_max(double a, double b) { return b > a ? b : a; }
static inline double py_min(double a, double b) { return b < a ? b : a; }
static inline double clip(double v, double lo, double hi) { return np_min(np_max(v, lo), hi); }

/* The problem after masking: the kept rows of A (m x n, row-major) and b, and the constants
 * of the loop (rho the L1 penalty, box_abs = max(|lo|, |hi|), tau the Newton regulariser). */
typedef struct {
    int n, m;
    const double *h, *g, *lo, *hi;
    double A[QP_MAX_M * QP_MAX_N];
    double b[QP_MAX_M];
    double box_abs[QP_MAX_N];
    double rho, tau;
} Problem;

/* `_Dual`: the dual point y, its unclipped primal u = (A^T y - g) / h, the free set
 * lo < u < hi, the dual gradient r = b - A x(y), the Newton matrix M = A_F diag(1/h_F) A_F^T,
 * the binding set, the scaled projected gradient pg and the scaled violation viol. */
typedef struct {
    double y[QP_MAX_M], u[QP_MAX_N], r[QP_MAX_M];
    double M[QP_MAX_M * QP_MAX_M];
    unsigned char free[QP_MAX_N], binding[QP_MAX_M];
    double pg, viol;
} Dual;

/* out = y @ A, or y @ |A| (length n). */
static void combine_rows(const Problem *p, const double *y, int absolute, double *out) {
    for (int j = 0; j < p->n; j++) out[j] = 0.0;
    for (int i = 0; i < p->m; i++) {
        const double *a = p->A + i * p->n;
        for (int j = 0; j < p->n; j++) out[j] += y[i] * (absolute ? fabs(a[j]) : a[j]);
    }
}

/* Fills s from s->y: the numpy `_Dual.__init__`. The scale of each row's residual,
 * 1 + |b| + |A| (box_abs + cancel), bounds the magnitude of the terms that cancel in r. */
static void dual_eval(const Problem *p, Dual *s) {
    const int n = p->n, m = p->m;
    double ya[QP_MAX_N], yabs[QP_MAX_N], x[QP_MAX_N], wf[QP_MAX_N], reach[QP_MAX_N];
    int free_idx[QP_MAX_N], n_free = 0;
    combine_rows(p, s->y, 0, ya);
    combine_rows(p, s->y, 1, yabs);
    for (int j = 0; j < n; j++) {
        double u = (ya[j] - p->g[j]) / p->h[j];
        s->u[j] = u;
        x[j] = clip(u, p->lo[j], p->hi[j]);
        s->free[j] = u > p->lo[j] && u < p->hi[j];
        double cancel = s->free[j] ? (yabs[j] + fabs(p->g[j])) / p->h[j] : 0.0;
        wf[j] = s->free[j] ? 1.0 / p->h[j] : 0.0;
        if (s->free[j]) free_idx[n_free++] = j;
        reach[j] = p->box_abs[j] + cancel;
    }
    double pg = 0.0, viol = 0.0;
    for (int i = 0; i < m; i++) {
        const double *a = p->A + i * n;
        for (int k = 0; k < m; k++) {
            const double *c = p->A + k * n;
            double acc = 0.0; /* the fixed coordinates (wf = 0) add exact zeros: skipped */
            for (int f = 0; f < n_free; f++) {
                int j = free_idx[f];
                acc += a[j] * wf[j] * c[j];
            }
            s->M[i * m + k] = acc;
        }
        double ax = 0.0, areach = 0.0;
        for (int j = 0; j < n; j++) {
            ax += a[j] * x[j];
            areach += fabs(a[j]) * reach[j];
        }
        double r = p->b[i] - ax, y = s->y[i];
        double scale = 1.0 + fabs(p->b[i]) + areach;
        s->r[i] = r;
        s->binding[i] = (y <= 0 && r <= 0) || (y >= p->rho && r >= 0);
        double pg_i = fabs(s->binding[i] ? 0.0 : r) / scale;
        double viol_i = np_max(r, 0.0) / scale;
        pg = i ? np_max(pg, pg_i) : pg_i;
        viol = i ? np_max(viol, viol_i) : viol_i;
    }
    s->pg = pg;
    s->viol = viol;
}

/* Solves a x = rhs in place (a (m, m) row-major, destroyed; rhs becomes x) by Gaussian
 * elimination with partial pivoting, the first largest |pivot| of the column as in LAPACK's
 * getrf. An exactly zero pivot (singular a) gives x = NaN, as numpy's gesv ufunc does. */
static void lu_solve(double *a, double *rhs, int m) {
    for (int k = 0; k < m; k++) {
        int piv = k;
        double best = fabs(a[k * m + k]);
        for (int i = k + 1; i < m; i++) {
            if (fabs(a[i * m + k]) > best) {
                piv = i;
                best = fabs(a[i * m + k]);
            }
        }
        if (best == 0.0) {
            for (int i = 0; i < m; i++) rhs[i] = NAN;
            return;
        }
        if (piv != k) {
            for (int j = 0; j < m; j++) {
                double t = a[k * m + j];
                a[k * m + j] = a[piv * m + j];
                a[piv * m + j] = t;
            }
            double t = rhs[k];
            rhs[k] = rhs[piv];
            rhs[piv] = t;
        }
        for (int i = k + 1; i < m; i++) {
            double l = a[i * m + k] / a[k * m + k];
            for (int j = k + 1; j < m; j++) a[i * m + j] -= l * a[k * m + j];
            rhs[i] -= l * rhs[k];
        }
    }
    for (int i = m - 1; i >= 0; i--) {
        double acc = rhs[i];
        for (int j = i + 1; j < m; j++) acc -= a[i * m + j] * rhs[j];
        rhs[i] = acc / a[i * m + i];
    }
}

/* `_small_solve`: (M + 10 eps diag(M) + tau I) d = r on the `act` rows, d = 0 elsewhere, as
 * one m x m system whose inactive rows and columns are those of the identity. */
static void small_solve(const double *M, const double *r, const unsigned char *act, double tau,
                        int m, double *d) {
    double sub[QP_MAX_M * QP_MAX_M];
    for (int i = 0; i < m; i++) {
        for (int k = 0; k < m; k++) sub[i * m + k] = M[i * m + k] * (double)(act[i] && act[k]);
        double diag = M[i * m + i];
        sub[i * m + i] = act[i] ? diag + 10 * EPS * diag + tau : 1.0;
        d[i] = act[i] ? r[i] : 0.0;
    }
    lu_solve(sub, d, m);
}

/* A step that would push y_i out of [0, rho] where it already sits on that bound. */
static inline int blocked(double d, double y, double rho) {
    return (d < 0 && y <= 0) || (d > 0 && y >= rho);
}

/* `_direction`: the Newton step on the non-binding rows, re-solved once without the rows
 * that it would push out of [0, rho]; blocked components then set to 0. */
static void direction(const Problem *p, const Dual *s, double *d) {
    const int m = p->m;
    unsigned char act[QP_MAX_M];
    for (int i = 0; i < m; i++) act[i] = !s->binding[i];
    small_solve(s->M, s->r, act, p->tau, m, d);
    if (m > 1) {
        for (int i = 0; i < m; i++) act[i] = act[i] && !blocked(d[i], s->y[i], p->rho);
        small_solve(s->M, s->r, act, p->tau, m, d);
    }
    for (int i = 0; i < m; i++)
        if (blocked(d[i], s->y[i], p->rho)) d[i] = 0.0;
}

/* `_line_search`: the exact maximiser of the concave piecewise-quadratic dual along y + t d
 * inside 0 <= y <= rho. Its slope dpsi(t) = d^T b - v^T x(y + t d), v = A^T d, is piecewise
 * linear with kinks where a coordinate of u + t v / h crosses lo or hi; evaluated at those
 * breakpoints (and 0, t_max), the root lies between the last breakpoint of positive slope
 * (t_a) and the first of non-positive slope (t_b), found by linear interpolation. */
static void line_search(const Problem *p, const Dual *s, const double *d, double *y_new) {
    const int n = p->n, m = p->m, nc = 2 * n + 2;
    const double rho = p->rho;
    double v[QP_MAX_N], w[QP_MAX_N], t_lim[QP_MAX_M], t_cand[QP_MAX_CAND];
    combine_rows(p, d, 0, v);
    for (int j = 0; j < n; j++) w[j] = v[j] / p->h[j];
    double t_max = 0.0;
    for (int i = 0; i < m; i++) {
        double d_safe = d[i] != 0 ? d[i] : 1.0;
        t_lim[i] = d[i] > 0 ? (rho - s->y[i]) / d_safe : d[i] < 0 ? -s->y[i] / d_safe : INFINITY;
        t_max = i ? np_min(t_max, t_lim[i]) : t_lim[i];
    }
    t_max = t_max < INFINITY ? t_max : 0.0;
    t_cand[0] = 0.0;
    t_cand[1] = t_max;
    for (int j = 0; j < n; j++) {
        double inv_w = w[j] != 0 ? 1.0 / w[j] : 0.0;
        t_cand[2 + 2 * j] = (p->lo[j] - s->u[j]) * inv_w;
        t_cand[3 + 2 * j] = (p->hi[j] - s->u[j]) * inv_w;
    }
    double db = 0.0;
    for (int i = 0; i < m; i++) db += d[i] * p->b[i];
    double t_a = 0.0, s_a = -INFINITY, t_b = INFINITY, s_b = -INFINITY;
    int any_pos = 0, any_neg = 0;
    for (int c = 0; c < nc; c++) {
        double t = np_min(np_max(t_cand[c], 0.0), t_max), vx = 0.0;
        for (int j = 0; j < n; j++) vx += v[j] * clip(s->u[j] + w[j] * t, p->lo[j], p->hi[j]);
        double dpsi = db - vx;
        if (dpsi > 0) {
            t_a = any_pos ? np_max(t_a, t) : t;
            s_a = any_pos ? np_min(s_a, dpsi) : dpsi;
            any_pos = 1;
        } else {
            t_b = any_neg ? np_min(t_b, t) : t;
            s_b = any_neg ? np_max(s_b, dpsi) : dpsi;
            any_neg = 1;
        }
    }
    double den = s_a - s_b;
    double t_int = t_a + (isfinite(den) && den > 0 ? s_a * (t_b - t_a) / den : 0.0);
    double t = isfinite(s_a) ? py_min(py_max(t_int, t_a), t_b) : 0.0;
    t = isfinite(t_b) ? t : t_max;
    for (int i = 0; i < m; i++)
        y_new[i] = t >= t_lim[i] ? (d[i] > 0 ? rho : 0.0) : clip(s->y[i] + t * d[i], 0.0, rho);
}

/* The results besides x and y. */
typedef struct {
    int status;
    long long iterations;
    double kkt, viol;
} Outcome;

/* The numpy `solve_box_qp` after its input checks and the box-only case: runs the loop from
 * s->y and writes x; s holds the last dual point. */
static Outcome iterate(const Problem *p, Dual *s, long long max_iter, double tol, double *x) {
    const int n = p->n, m = p->m;
    double d[QP_MAX_M], y_new[QP_MAX_M], ya[QP_MAX_N];
    dual_eval(p, s);
    long long k = 0;
    while (k < max_iter && s->pg > tol) {
        direction(p, s, d);
        line_search(p, s, d, y_new);
        memcpy(s->y, y_new, sizeof(double) * (size_t)m);
        dual_eval(p, s);
        k++;
    }
    combine_rows(p, s->y, 0, ya);
    double stat = 0.0, compl = 0.0, viol = 0.0;
    for (int j = 0; j < n; j++) {
        x[j] = clip(s->u[j], p->lo[j], p->hi[j]);
        double stat_j = s->free[j] ? fabs(p->h[j] * x[j] + p->g[j] - ya[j]) : 0.0;
        stat = j ? np_max(stat, stat_j) : stat_j;
    }
    int capped = 0;
    for (int i = 0; i < m; i++) {
        double y = s->y[i], r = s->r[i];
        double compl_i = y >= p->rho ? -r : y > 0 ? fabs(r) : r;
        compl = i ? np_max(compl, compl_i) : compl_i;
        viol = i ? np_max(viol, np_max(r, 0.0)) : np_max(r, 0.0);
        capped |= y >= p->rho && r > 0;
    }
    Outcome out = {MAX_ITER, k, py_max(py_max(stat, compl), 0.0), viol};
    if (s->pg <= tol) out.status = (s->viol > tol || capped) ? INFEASIBLE : SOLVED;
    return out;
}

/* The inputs as the caller passed them (A (m_all, n) with all rows, mask over them). */
typedef struct {
    int n, m_all;
    const double *h, *g, *A, *b, *lo, *hi, *y_init;
    const unsigned char *mask;
} Inputs;

/* Non-finite data on the kept rows, h <= 0 or lo > hi: the numpy checks, in one pass. */
static int inputs_valid(const Inputs *in) {
    const int n = in->n;
    int ok = 1;
    for (int j = 0; j < n; j++)
        ok &= isfinite(in->h[j]) && isfinite(in->g[j]) && isfinite(in->lo[j]) &&
              isfinite(in->hi[j]) && in->h[j] > 0 && in->lo[j] <= in->hi[j];
    for (int i = 0; i < in->m_all; i++) {
        if (!in->mask[i]) continue;
        ok &= isfinite(in->b[i]);
        for (int j = 0; j < n; j++) ok &= isfinite(in->A[i * n + j]);
    }
    return ok;
}

/* Solves one QP into x (n) and y_full (m_all, 0 on masked rows), which must not overlap the
 * inputs (`solve_into` gives that guarantee to its caller). */
static Outcome solve_qp(const Inputs *in, long long max_iter, double tol, double penalty,
                        double *x, double *y_full) {
    const int n = in->n;
    for (int i = 0; i < in->m_all; i++) y_full[i] = 0.0;
    if (!inputs_valid(in)) { /* the hold command clip(0, lo, hi) where the box is sound */
        for (int j = 0; j < n; j++) {
            double lo = in->lo[j], hi = in->hi[j];
            int box_ok = isfinite(lo) && isfinite(hi) && lo <= hi;
            x[j] = box_ok ? clip(0.0, lo, hi) : 0.0;
        }
        return (Outcome){INVALID_INPUT, 0, INFINITY, INFINITY};
    }
    Problem p;
    Dual s;
    p.n = n;
    p.h = in->h, p.g = in->g, p.lo = in->lo, p.hi = in->hi;
    p.rho = penalty;
    int m = 0;
    double sum_a2h = 0.0;
    for (int i = 0; i < in->m_all; i++) {
        if (!in->mask[i]) continue;
        const double *a = in->A + i * n;
        for (int j = 0; j < n; j++) {
            p.A[m * n + j] = a[j];
            sum_a2h += a[j] * a[j] / in->h[j];
        }
        p.b[m] = in->b[i];
        double y0 = in->y_init[i];
        s.y[m] = isfinite(y0) ? np_min(np_max(y0, 0.0), penalty) : 0.0;
        m++;
    }
    p.m = m;
    if (m == 0) { /* the box alone: exact in closed form */
        for (int j = 0; j < n; j++) x[j] = clip(-in->g[j] / in->h[j], in->lo[j], in->hi[j]);
        return (Outcome){SOLVED, 0, 0.0, 0.0};
    }
    for (int j = 0; j < n; j++) p.box_abs[j] = np_max(fabs(in->lo[j]), fabs(in->hi[j]));
    p.tau = 10 * EPS * (sum_a2h + TINY);
    Outcome out = iterate(&p, &s, max_iter, tol, x);
    for (int i = 0, kept = 0; i < in->m_all; i++)
        if (in->mask[i]) y_full[i] = s.y[kept++];
    return out;
}

/* `solve_qp` into local buffers, then copied out: x_out and y_out may alias inputs (a warm
 * start y_init updated in place as y_out). */
static Outcome solve_into(const Inputs *in, long long max_iter, double tol, double penalty,
                          double *x_out, double *y_out) {
    double x[QP_MAX_N], y[QP_MAX_M];
    Outcome out = solve_qp(in, max_iter, tol, penalty, x, y);
    memcpy(x_out, x, sizeof(double) * (size_t)in->n);
    memcpy(y_out, y, sizeof(double) * (size_t)in->m_all);
    return out;
}

#ifndef GMS_NATIVE_UNITY /* step.c includes this file for its functions */
PyDoc_STRVAR(solve_doc,
             "solve(h, g, A, b, lo, hi, mask, y_init, x_out, y_out, max_iter, tol, penalty)\n"
             "    -> (status, iterations, kkt_residual, max_violation)\n\n"
             "gms_jax.realtime.qp.solve_box_qp in C. h, g, lo, hi, x_out: float64 (n); A: float64\n"
             "(m, n); b, y_init, y_out: float64 (m); mask: bool / uint8 (m); all C-contiguous,\n"
             "n in 1..64, m in 0..64. Writes x into x_out and y (0 on masked rows) into y_out\n"
             "(which may be y_init: a warm start updated in place).");

/* Takes the ten array arguments (h, g, A, b, lo, hi, mask, y_init, x_out, y_out) into `in`
 * and the outputs; 0 with ValueError set on a wrong type, size or shape. */
static int get_arrays(PyObject **obj, Arg *arg, Inputs *in, double **x_out, double **y_out) {
    if (!(in->h = arg_array(obj[0], &arg[0], 'd', -1, 0, "h"))) return 0;
    if (!(in->b = arg_array(obj[3], &arg[3], 'd', -1, 0, "b"))) return 0;
    Py_ssize_t n = arg_count(&arg[0]), m = arg_count(&arg[3]);
    if (n < 1 || n > QP_MAX_N || m > QP_MAX_M) {
        PyErr_Format(PyExc_ValueError, "solve: n = %zd must be in 1..%d and m = %zd in 0..%d", n,
                     QP_MAX_N, m, QP_MAX_M);
        return 0;
    }
    in->n = (int)n, in->m_all = (int)m;
    if (!(in->g = arg_array(obj[1], &arg[1], 'd', n, 0, "g"))) return 0;
    if (!(in->A = arg_array(obj[2], &arg[2], 'd', m * n, 0, "A"))) return 0;
    if (arg[2].view.ndim != 2 || arg[2].view.shape[0] != m || arg[2].view.shape[1] != n) {
        PyErr_Format(PyExc_ValueError, "A: expected shape (%zd, %zd)", m, n);
        return 0;
    }
    return (in->lo = arg_array(obj[4], &arg[4], 'd', n, 0, "lo")) &&
           (in->hi = arg_array(obj[5], &arg[5], 'd', n, 0, "hi")) &&
           (in->mask = arg_array(obj[6], &arg[6], 'B', m, 0, "mask")) &&
           (in->y_init = arg_array(obj[7], &arg[7], 'd', m, 0, "y_init")) &&
           (*x_out = arg_array(obj[8], &arg[8], 'd', n, 1, "x_out")) &&
           (*y_out = arg_array(obj[9], &arg[9], 'd', m, 1, "y_out"));
}

static PyObject *py_solve(PyObject *self, PyObject *args) {
    (void)self;
    PyObject *obj[10];
    long long max_iter;
    double tol, penalty;
    if (!PyArg_ParseTuple(args, "OOOOOOOOOOLdd:solve", &obj[0], &obj[1], &obj[2], &obj[3],
                          &obj[4], &obj[5], &obj[6], &obj[7], &obj[8], &obj[9], &max_iter, &tol,
                          &penalty))
        return NULL;
    Arg arg[10] = {0};
    Inputs in;
    double *x_out = NULL, *y_out = NULL;
    PyObject *result = NULL;
    if (get_arrays(obj, arg, &in, &x_out, &y_out)) {
        Outcome out;
        Py_BEGIN_ALLOW_THREADS
        out = solve_into(&in, max_iter, tol, penalty, x_out, y_out);
        Py_END_ALLOW_THREADS
        result = Py_BuildValue("iLdd", out.status, out.iterations, out.kkt, out.viol);
    }
    arrays_release(arg, 10);
    return result;
}

static PyMethodDef methods[] = {
    {"solve", py_solve, METH_VARARGS, solve_doc},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT,
    .m_name = "gms_jax.realtime.native._qp",
    .m_doc = "The realtime QP's dual Newton solver in C (gms_jax/realtime/qp.py, step for step).",
    .m_size = -1,
    .m_methods = methods,
};

PyMODINIT_FUNC PyInit__qp(void) { return PyModule_Create(&module); }
#endif

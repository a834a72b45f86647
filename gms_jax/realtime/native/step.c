/* The control step in two calls: the C kernel of `Controller._step_fast`
 * (gms_jax/realtime/controller.py), the stages of kin.c, filter.c, selfdist.c, problem.c and
 * qp.c one after the other without Python between them (this file includes theirs: the same
 * functions, so the same numbers as the stage-by-stage step).
 *
 *   plan = Plan(chain, ik, filter, self_, task, problem, qp, env_rows)
 *       the controller's fixed arrays and parameters, held for the plan's life (see `Plan`);
 *   plan.head(q_init, q, points, target_pos, target_rot, q_de_out, S_out, kept_out,
 *             d_caps_out, links_out, left_out, right_out, times_out) -> (K, n_left, n_right)
 *       the IK from q_init (`kinematics.ik_dls`), the joint frames S at q, the point filter
 *       (kept_out[:K], d_caps_out[:24 K], `Controller._filter`) and the env candidates
 *       (links_out, left_out[:n_left], right_out[:n_right], `Controller._link_points`);
 *   plan.tail(q, q_de, S, target_pos, target_rot, d, grad, y_init, A_out, b_out, on_out,
 *             x_out, y_out, times_out) -> (status, iterations, kkt_residual, max_violation,
 *             finite)
 *       with the env rows already in d[:2 env_rows], grad[:2 env_rows] (the caller's, around
 *       numpy's matrix products): the arm-arm rows into the rest (selfdist.c), the task term,
 *       the QP's rows and box (problem.c) and the QP (qp.c).
 * times_out: the stages' seconds (head: IK, filter, candidates; tail: arm-arm rows, QP). */
#pragma GCC diagnostic ignored "-Wunused-function" /* the included files' Python wrappers */
#define GMS_NATIVE_UNITY
#include "kin.c"
#undef N_ARM
#undef N_FRAMES
#undef HAND
#include "filter.c"
#undef N_CAPS
#undef N_LINKS
#undef ARM_LINKS
#undef BLOCK
#include "selfdist.c"
#undef N_CAPS
#undef N_ARM
#include "qp.c"
#include "problem.c"
#undef N

#include <time.h>

#define STEP_N 14        /* joints */
#define STEP_CAPS 24     /* capsules, both arms */
#define STEP_SEGMENTS 16 /* vicinity segments, both arms */
#define STEP_ARRAYS 26   /* array arguments of Plan, but the hidden layers' */

typedef struct {
    PyObject_HEAD
    Arg args[STEP_ARRAYS + 2 * MAX_HIDDEN];
    int n_args;
    Chain chain;
    const double *tcp, *q_min, *q_max;
    int ik_iters;
    double ik_damping, ik_step_clip, ik_rot_weight;
    const long long *cap_frame;
    const double *cap_a, *cap_b, *cap_r; /* (2, 12, 3) in their joint frames; radii (24,) */
    double r_cap, margin;
    const int64_t *link_first, *link_second;
    double env_gate;
    Py_ssize_t candidates;
    double *val; /* link_core's scratch: candidates values, then as many indices */
    Net net;
    const double *moved_by;
    const int64_t *pair_keypoints;
    double self_margin, self_gate;
    int self_rows;
    double pinv_damping, task_gain;
    const double *box_q_min, *box_q_max, *dq_min, *dq_max, *task_clip;
    double alpha, beta;
    const double *thresholds, *activations;
    double d_floor, cbf_k;
    int kind;
    const double *h;
    long long max_iter;
    double tol, penalty;
    int env_rows, R;
} Plan;

static double now(void) {
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return (double)t.tv_sec + 1e-9 * (double)t.tv_nsec;
}

/* The next array argument of the plan, held until the plan is freed. */
static void *plan_array(Plan *p, PyObject *obj, char kind, Py_ssize_t count, const char *name) {
    return arg_array(obj, &p->args[p->n_args++], kind, count, 0, name);
}

static void plan_dealloc(Plan *p) {
    arrays_release(p->args, p->n_args);
    PyMem_Free(p->val);
    Py_TYPE(p)->tp_free((PyObject *)p);
}

static PyObject *plan_new(PyTypeObject *type, PyObject *a, PyObject *kw) {
    (void)kw;
    PyObject *c[7], *f[6], *s[7], *pr[7], *h;
    Plan *p = (Plan *)type->tp_alloc(type, 0);
    if (!p) return NULL;
    double b_out;
    if (!PyArg_ParseTuple(a, "(OOOOOOO)(iddd)(OOOOddOOdn)(OOOOOOOdddi)(dd)(OOOOOddOOdid)(OLdd)i",
                          &c[0], &c[1], &c[2], &c[3], &c[4], &c[5], &c[6], &p->ik_iters,
                          &p->ik_damping, &p->ik_step_clip, &p->ik_rot_weight, &f[0], &f[1],
                          &f[2], &f[3], &p->r_cap, &p->margin, &f[4], &f[5], &p->env_gate,
                          &p->candidates, &s[0], &s[1], &s[2], &s[3], &s[4], &s[5], &s[6],
                          &b_out, &p->self_margin, &p->self_gate, &p->self_rows,
                          &p->pinv_damping, &p->task_gain, &pr[0], &pr[1], &pr[2], &pr[3],
                          &pr[4], &p->alpha, &p->beta, &pr[5], &pr[6], &p->d_floor, &p->kind,
                          &p->cbf_k, &h, &p->max_iter, &p->tol, &p->penalty, &p->env_rows))
        goto fail;
    p->R = 2 * p->env_rows + p->self_rows;
    if (p->env_rows < 1 || p->self_rows < 1 || p->R > QP_MAX_M || p->candidates < 0 ||
        p->kind < 0 || p->kind > 2 || !(p->self_margin >= 0.0)) {
        PyErr_SetString(PyExc_ValueError, "Plan: rows, candidates, kind or self_margin invalid");
        goto fail;
    }
    /* the chain */
    if (!(p->chain.template_ = plan_array(p, c[0], 'd', 2 * 9 * 16, "template")) ||
        !(p->chain.cols = plan_array(p, c[1], 'd', 2 * 7 * 8, "cols")) ||
        !(p->chain.cols_turned = plan_array(p, c[2], 'd', 2 * 7 * 8, "cols_turned")) ||
        !(p->chain.q_ref = plan_array(p, c[3], 'd', STEP_N, "q_ref")) ||
        !(p->tcp = plan_array(p, c[4], 'd', 2 * 16, "tcp")) ||
        !(p->q_min = plan_array(p, c[5], 'd', STEP_N, "q_min")) ||
        !(p->q_max = plan_array(p, c[6], 'd', STEP_N, "q_max")))
        goto fail;
    /* the filter and the candidates */
    if (!(p->cap_frame = plan_array(p, f[0], 'q', 12, "cap_frame")) ||
        !(p->cap_a = plan_array(p, f[1], 'd', 3 * STEP_CAPS, "cap_a")) ||
        !(p->cap_b = plan_array(p, f[2], 'd', 3 * STEP_CAPS, "cap_b")) ||
        !(p->cap_r = plan_array(p, f[3], 'd', STEP_CAPS, "cap_r")) ||
        !(p->link_first = plan_array(p, f[4], 'q', 18, "link_first")) ||
        !(p->link_second = plan_array(p, f[5], 'q', 18, "link_second")))
        goto fail;
    if (!frames_valid(p->cap_frame, 12) || !links_valid(p->link_first, p->link_second))
        goto fail;
    if (p->candidates > 0) {
        p->val = PyMem_Malloc((size_t)p->candidates * (sizeof(double) + sizeof(Py_ssize_t)));
        if (!p->val) {
            PyErr_NoMemory();
            goto fail;
        }
    }
    /* the self network (as py_self_rows) */
    if (!(p->moved_by = plan_array(p, s[0], 'd', 7 * 24, "moved_by")) ||
        !parse_net(s[1], s[2], s[3], s[4], s[5], s[6], b_out, p->args, &p->n_args, &p->net,
                   &p->pair_keypoints))
        goto fail;
    /* the QP */
    if (!(p->box_q_min = plan_array(p, pr[0], 'd', STEP_N, "box q_min")) ||
        !(p->box_q_max = plan_array(p, pr[1], 'd', STEP_N, "box q_max")) ||
        !(p->dq_min = plan_array(p, pr[2], 'd', STEP_N, "dq_min")) ||
        !(p->dq_max = plan_array(p, pr[3], 'd', STEP_N, "dq_max")) ||
        !(p->task_clip = plan_array(p, pr[4], 'd', STEP_N, "task_clip")) ||
        !(p->thresholds = plan_array(p, pr[5], 'd', p->R, "thresholds")) ||
        !(p->activations = plan_array(p, pr[6], 'd', p->R, "activations")) ||
        !(p->h = plan_array(p, h, 'd', STEP_N, "h")))
        goto fail;
    return (PyObject *)p;
fail:
    Py_DECREF(p);
    return NULL;
}

static PyObject *plan_head(Plan *p, PyObject *a) {
    PyObject *o[13];
    Arg args[13] = {0};
    PyObject *result = NULL;
    if (!PyArg_ParseTuple(a, "OOOOOOOOOOOOO", &o[0], &o[1], &o[2], &o[3], &o[4], &o[5], &o[6],
                          &o[7], &o[8], &o[9], &o[10], &o[11], &o[12]))
        return NULL;
    const double *q_init = arg_array(o[0], &args[0], 'd', STEP_N, 0, "q_init");
    const double *q = q_init ? arg_array(o[1], &args[1], 'd', STEP_N, 0, "q") : NULL;
    const double *P = q ? arg_array(o[2], &args[2], 'd', -1, 0, "points") : NULL;
    if (!P) goto done;
    const Py_ssize_t n = arg_count(&args[2]) / 3;
    if (arg_count(&args[2]) % 3) {
        PyErr_SetString(PyExc_ValueError, "points: expected (N, 3) elements");
        goto done;
    }
    const double *tp = arg_array(o[3], &args[3], 'd', 6, 0, "target_pos");
    const double *tr = tp ? arg_array(o[4], &args[4], 'd', 18, 0, "target_rot") : NULL;
    double *q_de = tr ? arg_array(o[5], &args[5], 'd', STEP_N, 1, "q_de_out") : NULL;
    double *S = q_de ? arg_array(o[6], &args[6], 'd', 2 * 9 * 16, 1, "S_out") : NULL;
    int64_t *kept = S ? arg_array(o[7], &args[7], 'q', n, 1, "kept_out") : NULL;
    double *d_caps = kept ? arg_array(o[8], &args[8], 'd', STEP_CAPS * n, 1, "d_caps_out") : NULL;
    uint8_t *links = d_caps ? arg_array(o[9], &args[9], 'B', 18, 1, "links_out") : NULL;
    int64_t *out[2];
    out[0] = links ? arg_array(o[10], &args[10], 'q', n, 1, "left_out") : NULL;
    out[1] = out[0] ? arg_array(o[11], &args[11], 'q', n, 1, "right_out") : NULL;
    double *times = out[1] ? arg_array(o[12], &args[12], 'd', 3, 1, "times_out") : NULL;
    if (!times) goto done;
    Py_ssize_t K, count[2];
    Py_BEGIN_ALLOW_THREADS
    const double t0 = now();
    ik_solve(&p->chain, q_init, tp, tr, p->tcp, p->q_min, p->q_max, p->ik_iters, p->ik_damping,
             p->ik_step_clip, p->ik_rot_weight, q_de);
    const double t1 = now();
    double seg_a[3 * STEP_SEGMENTS], seg_b[3 * STEP_SEGMENTS];
    double cap_a[3 * STEP_CAPS], cap_b[3 * STEP_CAPS];
    for (int arm = 0; arm < 2; arm++) arm_frames(&p->chain, arm, q, S + arm * 9 * 16);
    vicinity_of(S, p->tcp, seg_a, seg_b);
    capsules_world(S, p->cap_frame, 12, p->cap_a, p->cap_b, cap_a, cap_b);
    K = filter_core(P, n, seg_a, seg_b, STEP_SEGMENTS, cap_a, cap_b, p->cap_r, p->r_cap,
                    p->margin, kept, d_caps);
    const double t2 = now();
    link_core(d_caps, K, p->link_first, p->link_second, p->env_gate, p->candidates, links, out,
              p->val, p->val ? (Py_ssize_t *)(p->val + p->candidates) : NULL, count);
    times[0] = t1 - t0, times[1] = t2 - t1, times[2] = now() - t2;
    Py_END_ALLOW_THREADS
    result = Py_BuildValue("nnn", K, count[0], count[1]);
done:
    arrays_release(args, 13);
    return result;
}

static PyObject *plan_tail(Plan *p, PyObject *a) {
    PyObject *o[14];
    Arg args[14] = {0};
    PyObject *result = NULL;
    const Py_ssize_t R = p->R;
    if (!PyArg_ParseTuple(a, "OOOOOOOOOOOOOO", &o[0], &o[1], &o[2], &o[3], &o[4], &o[5], &o[6],
                          &o[7], &o[8], &o[9], &o[10], &o[11], &o[12], &o[13]))
        return NULL;
    const double *q = arg_array(o[0], &args[0], 'd', STEP_N, 0, "q");
    const double *q_de = q ? arg_array(o[1], &args[1], 'd', STEP_N, 0, "q_de") : NULL;
    const double *S = q_de ? arg_array(o[2], &args[2], 'd', 2 * 9 * 16, 0, "S") : NULL;
    const double *tp = S ? arg_array(o[3], &args[3], 'd', 6, 0, "target_pos") : NULL;
    const double *tr = tp ? arg_array(o[4], &args[4], 'd', 18, 0, "target_rot") : NULL;
    double *d = tr ? arg_array(o[5], &args[5], 'd', R, 1, "d") : NULL;
    double *grad = d ? arg_array(o[6], &args[6], 'd', R * STEP_N, 1, "grad") : NULL;
    const double *y_init = grad ? arg_array(o[7], &args[7], 'd', R, 0, "y_init") : NULL;
    double *A = y_init ? arg_array(o[8], &args[8], 'd', R * STEP_N, 1, "A_out") : NULL;
    double *b = A ? arg_array(o[9], &args[9], 'd', R, 1, "b_out") : NULL;
    unsigned char *on = b ? arg_array(o[10], &args[10], 'B', R, 1, "on_out") : NULL;
    double *x = on ? arg_array(o[11], &args[11], 'd', STEP_N, 1, "x_out") : NULL;
    double *y = x ? arg_array(o[12], &args[12], 'd', R, 1, "y_out") : NULL;
    double *times = y ? arg_array(o[13], &args[13], 'd', 2, 1, "times_out") : NULL;
    if (!times) goto done;
    const int k_env = 2 * p->env_rows;
    double cap_a[3 * STEP_CAPS], cap_b[3 * STEP_CAPS], hz[6 * 7], ha[6 * 7];
    const double t0 = now();
    capsules_world(S, p->cap_frame, 12, p->cap_a, p->cap_b, cap_a, cap_b);
    hinges_of(S, hz, ha);
    if (rows_of(cap_a, cap_b, hz, ha, p->moved_by, p->cap_r, p->self_margin, p->self_gate,
                p->self_rows, p->pair_keypoints, &p->net, d + k_env, grad + STEP_N * k_env) < 0)
        goto done; /* out of memory */
    const double t1 = now();
    double dq_task[STEP_N], g[STEP_N], lo[STEP_N], hi[STEP_N];
    task_apply(S, p->tcp, tp, tr, p->pinv_damping, p->task_gain, dq_task);
    const int finite = problem_core(q, q_de, dq_task, d, grad, R, p->box_q_min, p->box_q_max,
                                    p->dq_min, p->dq_max, p->task_clip, p->alpha, p->beta,
                                    p->thresholds, p->activations, p->d_floor, p->kind, p->cbf_k,
                                    g, lo, hi, A, b, on);
    const Inputs in = {.n = STEP_N, .m_all = (int)R, .h = p->h, .g = g, .A = A, .b = b,
                       .lo = lo, .hi = hi, .y_init = y_init, .mask = on};
    const Outcome sol = solve_into(&in, p->max_iter, p->tol, p->penalty, x, y);
    times[0] = t1 - t0, times[1] = now() - t1;
    result = Py_BuildValue("iLddO", sol.status, sol.iterations, sol.kkt, sol.viol,
                           finite ? Py_True : Py_False);
done:
    arrays_release(args, 14);
    return result;
}

static PyMethodDef plan_methods[] = {
    {"head", (PyCFunction)plan_head, METH_VARARGS,
     "head(q_init, q, points, target_pos, target_rot, q_de_out, S_out, kept_out, d_caps_out, "
     "links_out, left_out, right_out, times_out) -> (K, n_left, n_right)"},
    {"tail", (PyCFunction)plan_tail, METH_VARARGS,
     "tail(q, q_de, S, target_pos, target_rot, d, grad, y_init, A_out, b_out, on_out, x_out, "
     "y_out, times_out) -> (status, iterations, kkt_residual, max_violation, finite)"},
    {NULL, NULL, 0, NULL},
};

static PyTypeObject PlanType = {
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = "gms_jax.realtime.native._step.Plan",
    .tp_basicsize = sizeof(Plan),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "Plan(chain, ik, filter, self_, task, problem, qp, env_rows): the controller's "
              "fixed arrays for head() and tail() (step.c).",
    .tp_new = plan_new,
    .tp_dealloc = (destructor)plan_dealloc,
    .tp_methods = plan_methods,
};

static struct PyModuleDef step_module = {PyModuleDef_HEAD_INIT, "gms_jax.realtime.native._step",
                                         "The control step in two calls (step.c).", -1, NULL,
                                         NULL, NULL, NULL, NULL};

PyMODINIT_FUNC PyInit__step(void) {
#ifdef HAVE_AVX2
    __builtin_cpu_init();
#endif
    if (PyType_Ready(&PlanType) < 0) return NULL;
    PyObject *m = PyModule_Create(&step_module);
    if (!m) return NULL;
    if (PyModule_AddObjectRef(m, "Plan", (PyObject *)&PlanType) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}

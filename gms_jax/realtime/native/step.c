/* The control step in one call: the C kernel of `Controller._fast_step`
 * (gms_jax/realtime/controller.py), the stages of kin.c, filter.c, envnet.c, selfdist.c,
 * problem.c and qp.c one after the other without Python between them (this file includes
 * theirs: the same functions, so the same numbers as the stage-by-stage step).
 *
 *   plan = Plan(chain, ik, filter, self_, task, problem, qp, env_rows, env, buffers)
 *       the controller's fixed arrays and parameters, and the step's buffers (`buffers`:
 *       written in place by every step), held for the plan's life (see `Plan`); env: the
 *       env network as envnet.c's `rows` takes it, or None (a network it does not run: the
 *       caller's, between `step` and `finish`);
 *   plan.reserve(kept, d_caps, left, right)
 *       binds the per-point buffers, for clouds of up to len(kept) points;
 *   plan.step(q, q_init, points, targets) -> (dq, snapshot) or stage
 *       takes the inputs as they come where they are C-contiguous float64 arrays (else
 *       STAGE_CONVERT: nothing done; a numpy array's data read in place, others' through
 *       the buffer protocol), checks them (q (14,) finite, points (N, 3), targets
 *       poses (2, 4, 4) finite or a tuple (pos (2, 3), rot (2, 3, 3)) finite; else
 *       STAGE_INVALID, and `Controller._validate` says which failed), then runs the IK from
 *       q_init (`kinematics.ik_dls`), the joint frames S at q, the point filter (kept[:K],
 *       d_caps[:24 K], `Controller._filter`; meanwhile the self network's weights are
 *       fetched into the caches), the env candidates (links, left[:n_left],
 *       right[:n_right], `Controller._link_points`) and their env rows into d[:2 env_rows],
 *       grad[:2 env_rows] (envnet.c's `env_rows`), then the rest of the step (STAGE_DONE):
 *       the arm-arm rows into d[2 env_rows:], grad[2 env_rows:] (selfdist.c), the task term,
 *       the QP's rows and box (problem.c), the QP (qp.c) into x, y, A, b, on, and
 *       q_next = q + x; without an env network, where there are candidates, it stops before
 *       their rows (STAGE_ENV). A whole step returns dq, a new float64 array (14,) (x), and
 *       its snapshot, a bytearray copy of the buffer `out` (x, q_next, q_de, d, b, A, on and
 *       stats lie in it: the next step overwrites them); any other stage its number;
 *   plan.finish() -> (dq, snapshot) or stage
 *       after STAGE_ENV, with the env rows in d[:2 env_rows], grad[:2 env_rows] (the
 *       caller's, between the calls): the rest of the step.
 * The step's counts and outcome go to the buffer `stats` (STAT_*), not into Python objects:
 * the caller reads what it needs from the snapshot, when it needs it. The step's inputs and
 * results are numpy arrays through numpy's C API (the other kernels take the buffer protocol
 * only): after other work (as at 40 Hz beside other processes) a step finds numpy's code out
 * of the caches, and its buffer export and the array copies a step made in Python cost ~8 us
 * of memory trips (docs/results.md). */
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
#undef N_ARM
#undef N_FRAMES
#include "envnet.c"

#include <link.h> /* dl_iterate_phdr (glibc; Python.h defines _GNU_SOURCE) */
#include <time.h>

#define NPY_NO_DEPRECATED_API NPY_1_22_API_VERSION
#include <numpy/arrayobject.h>

/* This module's code (its executable segment): found at import (`code_of`). */
static Span code;

static int code_of(struct dl_phdr_info *info, size_t size, void *unused) {
    (void)size, (void)unused;
    const char *self = (const char *)(uintptr_t)&code_of;
    for (int i = 0; i < info->dlpi_phnum; i++) {
        const ElfW(Phdr) *ph = &info->dlpi_phdr[i];
        const char *lo = (const char *)(info->dlpi_addr + ph->p_vaddr);
        if (ph->p_type == PT_LOAD && (ph->p_flags & PF_X) && lo <= self &&
            self < lo + ph->p_memsz) {
            code = (Span){lo, lo + ph->p_memsz};
            return 1;
        }
    }
    return 0;
}

#define STEP_N 14        /* joints */
#define STEP_CAPS 24     /* capsules, both arms */
#define STEP_SEGMENTS 16 /* vicinity segments, both arms */
#define STEP_LINKS 18    /* links, both arms (filter.c's N_LINKS) */
#define STEP_ARRAYS 41   /* array arguments of Plan, but the networks' layers' */
#define ENV_POINTS 64    /* env network points the plan's scratch holds at first without
                          * candidates (with c candidates: the most there can be, 18 c, up
                          * to ENV_MAX_POINTS) */
#define ENV_MAX_POINTS 1024
#define WARM_MAX_BYTES 16384 /* the largest of the plan's arrays warmed but the weights */
#define WARM_AFTER_S 2e-3    /* the warming only after a gap this long since the last step */
/* What `step` and `finish` did: their result. */
#define STAGE_DONE 0    /* the whole step: status, iterations, ... are the QP's */
#define STAGE_ENV 1     /* up to the env rows, which the caller computes (a plan without an
                         * env network), then `finish` */
#define STAGE_INVALID 2 /* an input failed a check: nothing done */
#define STAGE_GROW 3    /* more points than the bound buffers hold: nothing done */
#define STAGE_CONVERT 4 /* an input is no C-contiguous float64 array: nothing done */
#define STAGE_NONFINITE 5 /* the whole step, but the task term or a row's gradient was not
                           * finite (a hold) */
/* The entries of `stats` (float64): the cloud's points (also where the buffers are too small),
 * the points kept, the env network's points per arm, the QP's status, iterations, KKT residual
 * and largest violation, and the seconds of the IK, the filter, the candidates and rows (the
 * env rows' too; the caller's: from step's return to finish) and the QP. Only STAT_POINTS
 * after STAGE_GROW. */
enum { STAT_POINTS, STAT_KEPT, STAT_LEFT, STAT_RIGHT, STAT_STATUS, STAT_ITERATIONS, STAT_KKT,
       STAT_VIOLATION, STAT_IK_S, STAT_FILTER_S, STAT_ROWS_S, STAT_QP_S, STATS };

typedef struct {
    PyObject_HEAD
    Arg args[STEP_ARRAYS + 2 * MAX_HIDDEN + ENV_ARRAYS];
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
    double *val; /* link_core's scratch: 18 x candidates values, then as many indices */
    Net net;
    /* the env network, where the plan runs it (has_env), and its scratch: the world points
     * (env_world) and `env_rows`' (env_scratch) for up to env_points points */
    EnvNet env;
    int has_env;
    float *env_mem, *env_scratch;
    double *env_world;
    Py_ssize_t env_points;
    /* what the step reads after its filter, fetched into the caches while it runs
     * (`filter_core`): the self network's weights (one buffer), the plan's smaller arrays
     * (WARM_MAX_BYTES at most each: not the pair biases, of which a step reads a few rows)
     * and the step's code */
    Span warm[STEP_ARRAYS + 2 * MAX_HIDDEN + 2];
    int n_warm;
    double last_end; /* when the last step ended [s, CLOCK_MONOTONIC] */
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
    /* the step's buffers, bound at construction (frames (2, 9, 4, 4), links (18,), grad
     * (R, 14), y (R,): the QP's warm start, updated in place, q_next, q_de, x (14,), d,
     * b (R,), A (R, 14), on (R,), the rows' values without a network row, no_rows (R,), and
     * stats (STATS,)) */
    double *S, *grad, *y, *q_next, *q_de, *x, *d, *A, *b, *stats;
    uint8_t *links, *on;
    const char *out; /* the buffer that x, q_next, q_de, d, b, A, on and stats lie in */
    Py_ssize_t out_bytes;
    const double *no_rows;
    /* the per-point buffers, bound by `reserve` for up to `capacity` points */
    Arg point_args[4];
    int64_t *kept, *left, *right;
    double *d_caps;
    Py_ssize_t capacity;
    /* the step between `step` and `finish` (pending) */
    double q[STEP_N], tp[6], tr[18], times[5], env_from;
    double world_a[3 * STEP_CAPS], world_b[3 * STEP_CAPS]; /* the capsules at q (world) */
    Py_ssize_t n, K, count[2];
    int pending;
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

/* The next output buffer of the plan (writable), held until the plan is freed. */
static void *plan_out(Plan *p, PyObject *obj, char kind, Py_ssize_t count, const char *name) {
    return arg_array(obj, &p->args[p->n_args++], kind, count, 1, name);
}

/* The buffer of arg to warm during the filter (`Plan.warm`). */
static void warm_add(Plan *p, const Arg *arg) {
    const char *lo = arg->view.buf;
    p->warm[p->n_warm++] = (Span){lo, lo + arg->view.len};
}

static void plan_dealloc(Plan *p) {
    arrays_release(p->args, p->n_args);
    arrays_release(p->point_args, 4);
    PyMem_Free(p->val);
    free(p->env_mem);
    Py_TYPE(p)->tp_free((PyObject *)p);
}

/* The env scratch for n points (grown only; 0 with MemoryError set where out of memory),
 * written once: its pages mapped here, not in a later step. */
static int env_reserve(Plan *p, Py_ssize_t n) {
    if (n <= p->env_points) return 1;
    n = n > 2 * p->env_points ? n : 2 * p->env_points;
    const size_t world = round_to(6 * (size_t)n, 16); /* (n, 3) float64, in floats */
    const size_t floats = world + env_scratch_floats(&p->env, n);
    const size_t bytes = round_to(floats * sizeof(float), 64);
    float *mem = aligned_alloc(64, bytes);
    if (!mem) {
        PyErr_NoMemory();
        return 0;
    }
    memset(mem, 0, bytes);
    free(p->env_mem);
    p->env_mem = mem, p->env_world = (double *)mem, p->env_scratch = mem + world;
    p->env_points = n;
    return 1;
}

static PyObject *plan_new(PyTypeObject *type, PyObject *a, PyObject *kw) {
    (void)kw;
    PyObject *c[7], *f[6], *s[8], *pr[7], *h, *env, *u[14];
    Plan *p = (Plan *)type->tp_alloc(type, 0);
    if (!p) return NULL;
    double b_out;
    if (!PyArg_ParseTuple(a, "(OOOOOOO)(iddd)(OOOOddOOdn)(OOOOOOOdddiO)(dd)(OOOOOddOOdid)(OLdd)iO"
                          "(OOOOOOOOOOOOOO)",
                          &c[0], &c[1], &c[2], &c[3], &c[4], &c[5], &c[6], &p->ik_iters,
                          &p->ik_damping, &p->ik_step_clip, &p->ik_rot_weight, &f[0], &f[1],
                          &f[2], &f[3], &p->r_cap, &p->margin, &f[4], &f[5], &p->env_gate,
                          &p->candidates, &s[0], &s[1], &s[2], &s[3], &s[4], &s[5], &s[6],
                          &b_out, &p->self_margin, &p->self_gate, &p->self_rows, &s[7],
                          &p->pinv_damping, &p->task_gain, &pr[0], &pr[1], &pr[2], &pr[3],
                          &pr[4], &p->alpha, &p->beta, &pr[5], &pr[6], &p->d_floor, &p->kind,
                          &p->cbf_k, &h, &p->max_iter, &p->tol, &p->penalty, &p->env_rows, &env,
                          &u[0], &u[1], &u[2], &u[3], &u[4], &u[5], &u[6], &u[7], &u[8], &u[9],
                          &u[10], &u[11], &u[12], &u[13]))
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
        p->val = PyMem_Malloc((size_t)(STEP_LINKS * p->candidates) *
                              (sizeof(double) + sizeof(Py_ssize_t)));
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
    if (!plan_array(p, s[7], 'f', -1, "warm")) goto fail;
    const int weights = p->n_args - 1;
    /* the env network (None: the caller's, between step and finish) */
    const int first_env = p->n_args;
    p->has_env = env != Py_None && p->env_rows <= ENV_MAX_K;
    if (p->has_env && (!env_net_of(env, p->args, &p->n_args, &p->env) ||
                       !env_reserve(p, p->candidates && p->candidates <= ENV_MAX_POINTS / 18
                                           ? 18 * p->candidates : ENV_POINTS)))
        goto fail;
    const int after_env = p->n_args;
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
    /* the step's buffers (written in place) */
    const Py_ssize_t R = p->R;
    if (!(p->S = plan_out(p, u[0], 'd', 2 * 9 * 16, "S")) ||
        !(p->links = plan_out(p, u[1], 'B', 18, "links")) ||
        !(p->grad = plan_out(p, u[2], 'd', R * STEP_N, "grad")) ||
        !(p->y = plan_out(p, u[3], 'd', R, "y")) ||
        !(p->q_next = plan_out(p, u[4], 'd', STEP_N, "q_next")) ||
        !(p->q_de = plan_out(p, u[5], 'd', STEP_N, "q_de")) ||
        !(p->x = plan_out(p, u[6], 'd', STEP_N, "x")) ||
        !(p->d = plan_out(p, u[7], 'd', R, "d")) ||
        !(p->A = plan_out(p, u[8], 'd', R * STEP_N, "A")) ||
        !(p->b = plan_out(p, u[9], 'd', R, "b")) ||
        !(p->on = plan_out(p, u[10], 'B', R, "on")) ||
        !(p->no_rows = plan_array(p, u[11], 'd', R, "no_rows")) ||
        !(p->stats = plan_out(p, u[12], 'd', STATS, "stats")) ||
        !(p->out = plan_out(p, u[13], 'd', -1, "out")))
        goto fail;
    p->out_bytes = p->args[p->n_args - 1].view.len;
    warm_add(p, &p->args[weights]); /* first: the most of it, read first */
    for (int i = 0; i < p->n_args; i++) /* (not the env network's: not every step reads it) */
        if (i != weights && (i < first_env || i >= after_env) &&
            p->args[i].view.len <= WARM_MAX_BYTES)
            warm_add(p, &p->args[i]);
    if (code.hi) p->warm[p->n_warm++] = code;
    return (PyObject *)p;
fail:
    Py_DECREF(p);
    return NULL;
}

/* obj as a C-contiguous float64 buffer (held in arg), or NULL without an exception: the
 * caller converts it then (STAGE_CONVERT). */
static const double *float64_buffer(PyObject *obj, Arg *arg) {
    if (PyArray_CheckExact(obj)) { /* (its fields, not numpy's code: no buffer to export) */
        PyArrayObject *a = (PyArrayObject *)obj;
        if (PyArray_TYPE(a) == NPY_DOUBLE && PyArray_IS_C_CONTIGUOUS(a) && PyArray_ISALIGNED(a) &&
            PyArray_ISNOTSWAPPED(a)) {
            const int ndim = PyArray_NDIM(a);
            Py_ssize_t count = 1;
            for (int i = 0; i < ndim; i++) count *= PyArray_DIMS(a)[i];
            arg->held = 0;
            arg->view.buf = PyArray_DATA(a), arg->view.ndim = ndim;
            arg->view.shape = (Py_ssize_t *)PyArray_DIMS(a);
            arg->view.itemsize = sizeof(double), arg->view.len = count * (Py_ssize_t)sizeof(double);
            return arg->view.buf;
        }
    }
    const double *x = arg_array(obj, arg, 'd', -1, 0, "");
    if (!x) PyErr_Clear();
    return x;
}

/* Whether the held buffer has shape (d0, d1, d2)[:ndim] (d < 0: any extent). */
static int shaped(const Arg *arg, int ndim, Py_ssize_t d0, Py_ssize_t d1, Py_ssize_t d2) {
    const Py_ssize_t want[3] = {d0, d1, d2};
    if (arg->view.ndim != ndim) return 0;
    for (int i = 0; i < ndim; i++)
        if (want[i] >= 0 && arg->view.shape[i] != want[i]) return 0;
    return 1;
}

/* Whether x (n,) is finite: x * 0 is 0 for a finite x and NaN for inf or NaN. */
static int all_finite(const double *x, int n) {
    double sum = 0.0;
    for (int i = 0; i < n; i++) sum += x[i] * 0.0;
    return sum == 0.0;
}

/* The stage (`step`'s result), its counts and outcome in `stats` (sol NULL: a step stopped
 * before the QP). */
static PyObject *result_of(const Plan *p, int stage, Py_ssize_t K, const Outcome *sol) {
    const int done = stage == STAGE_DONE || stage == STAGE_NONFINITE;
    const int ran = done || stage == STAGE_ENV;
    const double *t = p->times;
    double *s = p->stats;
    s[STAT_POINTS] = (double)p->n, s[STAT_KEPT] = (double)K;
    s[STAT_LEFT] = ran ? (double)p->count[0] : 0.0, s[STAT_RIGHT] = ran ? (double)p->count[1] : 0.0;
    s[STAT_STATUS] = sol ? sol->status : 0, s[STAT_ITERATIONS] = sol ? (double)sol->iterations : 0;
    s[STAT_KKT] = sol ? sol->kkt : 0.0, s[STAT_VIOLATION] = sol ? sol->viol : 0.0;
    s[STAT_IK_S] = done ? t[0] : 0.0, s[STAT_FILTER_S] = done ? t[1] : 0.0;
    s[STAT_ROWS_S] = done ? t[2] + t[3] : 0.0, s[STAT_QP_S] = done ? t[4] : 0.0;
    return PyLong_FromLong(stage); /* (a cached small int) */
}

/* What a whole step returns: (dq, snapshot) (module comment). */
static PyObject *step_done(const Plan *p) {
    npy_intp n = STEP_N;
    PyObject *dq = PyArray_SimpleNew(1, &n, NPY_DOUBLE);
    PyObject *snap = dq ? PyByteArray_FromStringAndSize(p->out, p->out_bytes) : NULL;
    PyObject *result = snap ? PyTuple_Pack(2, dq, snap) : NULL;
    if (result) memcpy(PyArray_DATA((PyArrayObject *)dq), p->x, STEP_N * sizeof(double));
    Py_XDECREF(dq), Py_XDECREF(snap);
    return result;
}

/* The arm-arm rows, the task term, the QP's rows and box and the QP, on the step held in the
 * plan (its q, q_de, targets, frames and env rows); the result of `step`. */
static PyObject *plan_tail(Plan *p, Py_ssize_t K) {
    const Py_ssize_t R = p->R;
    const int k_env = 2 * p->env_rows;
    double hz[6 * 7], ha[6 * 7];
    const double t0 = now();
    hinges_of(p->S, hz, ha);
    if (rows_of(p->world_a, p->world_b, hz, ha, p->moved_by, p->cap_r, p->self_margin, p->self_gate,
                p->self_rows, p->pair_keypoints, &p->net, p->d + k_env,
                p->grad + STEP_N * k_env) < 0)
        return NULL; /* out of memory */
    const double t1 = now();
    double dq_task[STEP_N], g[STEP_N], lo[STEP_N], hi[STEP_N];
    task_apply(p->S, p->tcp, p->tp, p->tr, p->pinv_damping, p->task_gain, dq_task);
    const int finite = problem_core(p->q, p->q_de, dq_task, p->d, p->grad, R, p->box_q_min,
                                    p->box_q_max, p->dq_min, p->dq_max, p->task_clip, p->alpha,
                                    p->beta, p->thresholds, p->activations, p->d_floor,
                                    p->kind, p->cbf_k, g, lo, hi, p->A, p->b, p->on);
    const Inputs in = {.n = STEP_N, .m_all = (int)R, .h = p->h, .g = g, .A = p->A, .b = p->b,
                       .lo = lo, .hi = hi, .y_init = p->y, .mask = p->on};
    const Outcome sol = solve_into(&in, p->max_iter, p->tol, p->penalty, p->x, p->y);
    for (int j = 0; j < STEP_N; j++) p->q_next[j] = p->q[j] + p->x[j];
    p->last_end = now();
    p->times[3] = t1 - t0, p->times[4] = p->last_end - t1;
    PyObject *stage = result_of(p, finite ? STAGE_DONE : STAGE_NONFINITE, K, &sol);
    if (!finite) return stage;
    Py_DECREF(stage);
    return step_done(p);
}

static PyObject *plan_step(Plan *p, PyObject *const *o, Py_ssize_t n_args) {
    Arg args[5] = {0};
    PyObject *result = NULL;
    if (n_args != 4) {
        PyErr_SetString(PyExc_TypeError, "step: expected 4 arguments (q, q_init, points, "
                                         "targets)");
        return NULL;
    }
    p->pending = 0, p->n = 0;
    /* the targets: poses (2, 4, 4), or a tuple (pos (2, 3), rot (2, 3, 3)) */
    const int pair = PyTuple_Check(o[3]) && PyTuple_GET_SIZE(o[3]) == 2;
    PyObject *in[5] = {o[0], o[1], o[2], pair ? PyTuple_GET_ITEM(o[3], 0) : o[3],
                       pair ? PyTuple_GET_ITEM(o[3], 1) : NULL};
    const double *x[5] = {NULL};
    for (int i = 0; i < 4 + pair; i++)
        if (!(x[i] = float64_buffer(in[i], &args[i]))) {
            result = result_of(p, STAGE_CONVERT, 0, NULL);
            goto done;
        }
    const double *q = x[0], *q_init = x[1], *P = x[2], *T = x[3], *R_in = x[4];
    /* the checks of `Controller._validate`, which names what failed */
    int valid = shaped(&args[0], 1, STEP_N, 0, 0) && all_finite(q, STEP_N) &&
                arg_count(&args[1]) == STEP_N && shaped(&args[2], 2, -1, 3, 0);
    if (valid && !R_in) { /* poses (2, 4, 4), the last rows too */
        valid = shaped(&args[3], 3, 2, 4, 4) && all_finite(T, 32);
        for (int arm = 0; valid && arm < 2; arm++)
            for (int i = 0; i < 3; i++) {
                p->tp[3 * arm + i] = T[16 * arm + 4 * i + 3];
                for (int j = 0; j < 3; j++) p->tr[9 * arm + 3 * i + j] = T[16 * arm + 4 * i + j];
            }
    } else if (valid) { /* (pos (2, 3), rot (2, 3, 3)) */
        valid = shaped(&args[3], 2, 2, 3, 0) && shaped(&args[4], 3, 2, 3, 3) &&
                all_finite(T, 6) && all_finite(R_in, 18);
        if (valid) memcpy(p->tp, T, 6 * sizeof(double)), memcpy(p->tr, R_in, 18 * sizeof(double));
    }
    if (!valid) {
        result = result_of(p, STAGE_INVALID, 0, NULL);
        goto done;
    }
    const Py_ssize_t n = p->n = args[2].view.shape[0];
    if (n > p->capacity) {
        result = result_of(p, STAGE_GROW, 0, NULL);
        goto done;
    }
    memcpy(p->q, q, STEP_N * sizeof(double));
    Py_ssize_t K;
    int64_t *out[2] = {p->left, p->right};
    /* The filter first, the code and weights of what follows fetched meanwhile (the IK too:
     * it does not depend on the filter), only after a gap (other work in between, as at 40 Hz
     * beside other processes: step after step the memory is in the caches already, and the
     * prefetches cost ~1 us). With the GIL held: releasing and taking it back cost a step
     * after other work a few us, and the step is short. */
    const double t0 = now();
    const int n_warm = t0 - p->last_end > WARM_AFTER_S ? p->n_warm : 0;
    double seg_a[3 * STEP_SEGMENTS], seg_b[3 * STEP_SEGMENTS];
    for (int arm = 0; arm < 2; arm++) arm_frames(&p->chain, arm, q, p->S + arm * 9 * 16);
    vicinity_of(p->S, p->tcp, seg_a, seg_b);
    capsules_world(p->S, p->cap_frame, 12, p->cap_a, p->cap_b, p->world_a, p->world_b);
    K = filter_core(P, n, seg_a, seg_b, STEP_SEGMENTS, p->world_a, p->world_b, p->cap_r, p->r_cap,
                    p->margin, p->kept, p->d_caps, p->warm, n_warm, 1);
    const double t1 = now();
    ik_solve(&p->chain, q_init, p->tp, p->tr, p->tcp, p->q_min, p->q_max, p->ik_iters,
             p->ik_damping, p->ik_step_clip, p->ik_rot_weight, p->q_de);
    const double t2 = now();
    link_core(p->d_caps, K, p->link_first, p->link_second, p->env_gate, p->candidates, p->links,
              out, p->val, p->val ? (Py_ssize_t *)(p->val + STEP_LINKS * p->candidates) : NULL,
              p->count);
    memcpy(p->d, p->no_rows, (size_t)p->R * sizeof(double));
    memset(p->grad, 0, (size_t)p->R * STEP_N * sizeof(double));
    p->times[0] = t2 - t1, p->times[1] = t1 - t0, p->times[2] = now() - t2;
    const Py_ssize_t n_env = p->count[0] + p->count[1];
    if (n_env > 0 && p->has_env && env_reserve(p, n_env)) { /* the env rows here */
        for (Py_ssize_t i = 0; i < n_env; i++) {
            const int64_t j = i < p->count[0] ? p->left[i] : p->right[i - p->count[0]];
            memcpy(p->env_world + 3 * i, P + 3 * p->kept[j], 3 * sizeof(double));
        }
        Py_ssize_t taken[2];
        env_rows(&p->env, p->q, p->S, p->env_world, n_env, p->count[0], p->links, p->env_rows,
                 p->env_scratch, p->d, p->grad, taken);
        p->times[2] = now() - t2;
        result = plan_tail(p, K);
    } else if (n_env > 0) { /* the env rows next, the caller's (then `finish`) */
        PyErr_Clear(); /* (env_reserve's MemoryError: the caller's env rows allocate their own) */
        p->pending = 1, p->K = K;
        result = result_of(p, STAGE_ENV, K, NULL);
        p->env_from = now();
    } else {
        result = plan_tail(p, K);
    }
done:
    arrays_release(args, 5);
    return result;
}

static PyObject *plan_finish(Plan *p, PyObject *unused) {
    (void)unused;
    if (!p->pending) {
        PyErr_SetString(PyExc_RuntimeError, "finish: no step waits for its env rows");
        return NULL;
    }
    p->pending = 0;
    p->times[2] += now() - p->env_from; /* the env rows' */
    return plan_tail(p, p->K);
}

/* Binds the per-point buffers (kept (C,), d_caps (C, 24), left, right (C,)) for clouds of up
 * to C points, releasing those bound before. */
static PyObject *plan_reserve(Plan *p, PyObject *a) {
    PyObject *o[4];
    Arg args[4] = {0};
    if (!PyArg_ParseTuple(a, "OOOO", &o[0], &o[1], &o[2], &o[3])) return NULL;
    int64_t *kept = arg_array(o[0], &args[0], 'q', -1, 1, "kept");
    const Py_ssize_t c = kept ? arg_count(&args[0]) : 0;
    double *d_caps = kept ? arg_array(o[1], &args[1], 'd', STEP_CAPS * c, 1, "d_caps") : NULL;
    int64_t *left = d_caps ? arg_array(o[2], &args[2], 'q', c, 1, "left") : NULL;
    int64_t *right = left ? arg_array(o[3], &args[3], 'q', c, 1, "right") : NULL;
    if (!right) {
        arrays_release(args, 4);
        return NULL;
    }
    arrays_release(p->point_args, 4);
    memcpy(p->point_args, args, sizeof args);
    p->kept = kept, p->d_caps = d_caps, p->left = left, p->right = right, p->capacity = c;
    p->pending = 0;
    Py_RETURN_NONE;
}

static PyMethodDef plan_methods[] = {
    {"step", (PyCFunction)(void (*)(void))plan_step, METH_FASTCALL,
     "step(q, q_init, points, targets) -> (dq, snapshot) or stage; counts and outcome in "
     "stats (step.c)"},
    {"finish", (PyCFunction)plan_finish, METH_NOARGS,
     "finish() -> (dq, snapshot) or stage: the rest of the step whose env rows are now in d "
     "and grad"},
    {"reserve", (PyCFunction)plan_reserve, METH_VARARGS,
     "reserve(kept, d_caps, left, right): the per-point buffers, for clouds of up to "
     "len(kept) points"},
    {NULL, NULL, 0, NULL},
};

static PyTypeObject PlanType = {
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = "gms_jax.realtime.native._step.Plan",
    .tp_basicsize = sizeof(Plan),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "Plan(chain, ik, filter, self_, task, problem, qp, env_rows, env, buffers): the "
              "controller's fixed arrays and the step's buffers for step() and finish() (step.c).",
    .tp_new = plan_new,
    .tp_dealloc = (destructor)plan_dealloc,
    .tp_methods = plan_methods,
};

/* simd() -> the SIMD loops the kernels take on this CPU (common.h): "avx512", "avx2" or
 * "portable". */
static PyObject *py_simd(PyObject *self, PyObject *unused) {
    (void)self, (void)unused;
    return PyUnicode_FromString(cpu_avx512() ? "avx512" : cpu_avx2() ? "avx2" : "portable");
}

static PyMethodDef step_methods[] = {
    {"simd", py_simd, METH_NOARGS,
     "simd() -> 'avx512', 'avx2' or 'portable': the SIMD loops the kernels take here."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef step_module = {PyModuleDef_HEAD_INIT, "gms_jax.realtime.native._step",
                                         "The control step in one call (step.c).", -1,
                                         step_methods, NULL, NULL, NULL, NULL};

PyMODINIT_FUNC PyInit__step(void) {
    import_array(); /* (returns NULL with ImportError where numpy cannot be imported) */
#ifdef HAVE_AVX2
    __builtin_cpu_init();
#endif
    dl_iterate_phdr(code_of, NULL); /* (none found: an empty span) */
    if (PyType_Ready(&PlanType) < 0) return NULL;
    PyObject *m = PyModule_Create(&step_module);
    if (!m) return NULL;
    if (PyModule_AddObjectRef(m, "Plan", (PyObject *)&PlanType) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}

/* Joint frames, TCP Jacobians and the damped-least-squares IK of the dual arm: the C kernel of
 * gms_jax/realtime/kinematics.py (read its module docstring for the joint-frame chain).
 *
 * The chain of arm a is S_0 = P_0, S_1 = P_1, S_i = S_{i-1} P_i (i = 2 .. 8), with P the
 * chain's template (2, 9, 4, 4) whose columns 0 and 1 of P_1 .. P_7 are
 * cols cos(theta) + cols_turned sin(theta), theta = q - q_ref (`ArmChain.frames`; the numpy
 * code takes the same product as a 3-step prefix scan, equal to rounding). Every frame is
 * affine, so a product is a 3 x 3 rotation product plus a translation.
 *
 *   frames(q, template, cols, cols_turned, q_ref, S_out)
 *   ik(q_init, target_pos, target_rot, template, cols, cols_turned, q_ref, tcp, q_min, q_max,
 *      iters, damping, step_clip, rot_weight, q_out)       -> `kinematics.ik_dls`
 *   task(S, tcp, target_pos, target_rot, damping, gain, dq_out)
 *      -> `damped_pinv_apply(J, damping, gain * err)` of `pose_error` at frames S
 *   capsules(S, cap_frame, cap_a, cap_b, a_out, b_out)  -> `Controller._capsules`
 *   vicinity(S, tcp, a_out, b_out)                      -> `ArmChain.vicinity_segments`
 */
#include <float.h>

#include "common.h"

#define N_ARM 7
#define N_FRAMES 9
#define HAND 8

/* The chain's fixed arrays (views into the caller's buffers). */
typedef struct {
    const double *template_;   /* (2, 9, 4, 4) */
    const double *cols;        /* (2, 7, 4, 2) */
    const double *cols_turned; /* (2, 7, 4, 2) */
    const double *q_ref;       /* (14,) */
} Chain;

/* C = A B for affine 4 x 4 (row-major; the last rows are 0 0 0 1). */
static void affine_mul(const double *A, const double *B, double *C) {
    for (int r = 0; r < 3; r++) {
        const double a0 = A[4 * r], a1 = A[4 * r + 1], a2 = A[4 * r + 2];
        for (int c = 0; c < 4; c++) C[4 * r + c] = a0 * B[c] + a1 * B[4 + c] + a2 * B[8 + c];
        C[4 * r + 3] += A[4 * r + 3];
    }
    C[12] = C[13] = C[14] = 0.0;
    C[15] = 1.0;
}

/* The joint frames S (9, 4, 4) of arm `arm` at joints q (14,). */
static void arm_frames(const Chain *ch, int arm, const double *q, double *S) {
    const double *T = ch->template_ + arm * N_FRAMES * 16;
    memcpy(S, T, 16 * sizeof(double)); /* S_0: the base */
    double P[16];
    for (int i = 1; i < N_FRAMES; i++) {
        memcpy(P, T + 16 * i, sizeof P);
        if (i <= N_ARM) { /* C_i Rz(theta): only columns 0 and 1 change */
            const int j = arm * N_ARM + i - 1;
            const double th = q[j] - ch->q_ref[j], c = cos(th), s = sin(th);
            const double *cl = ch->cols + j * 8, *tn = ch->cols_turned + j * 8;
            for (int r = 0; r < 4; r++) {
                P[4 * r] = cl[2 * r] * c + tn[2 * r] * s;
                P[4 * r + 1] = cl[2 * r + 1] * c + tn[2 * r + 1] * s;
            }
        }
        if (i == 1)
            memcpy(S + 16, P, sizeof P); /* the template's P_1 already holds the base */
        else
            affine_mul(S + 16 * (i - 1), P, S + 16 * i);
    }
}

/* The TCP pose X (4, 4) = S_hand tcp, the Jacobian J (6, 7) (rows: linear, angular; column j:
 * [z_j x (p - a_j); z_j], z_j and a_j the z column and origin of S_j) and the pose error
 * err (6,) = [p* - p; rotation_error(R*, R)] of one arm. */
static void rotation_error(const double *Rt, const double *R, double *out);

static void arm_pose_error(const double *S, const double *tcp, const double *tp,
                           const double *tr, double *J, double *err) {
    double X[16];
    affine_mul(S + 16 * HAND, tcp, X);
    const double p[3] = {X[3], X[7], X[11]};
    for (int j = 0; j < N_ARM; j++) {
        const double *F = S + 16 * (j + 1);
        const double z[3] = {F[2], F[6], F[10]};
        const double v[3] = {p[0] - F[3], p[1] - F[7], p[2] - F[11]};
        J[0 * N_ARM + j] = z[1] * v[2] - z[2] * v[1];
        J[1 * N_ARM + j] = z[2] * v[0] - z[0] * v[2];
        J[2 * N_ARM + j] = z[0] * v[1] - z[1] * v[0];
        J[3 * N_ARM + j] = z[0];
        J[4 * N_ARM + j] = z[1];
        J[5 * N_ARM + j] = z[2];
    }
    for (int i = 0; i < 3; i++) err[i] = tp[i] - p[i];
    const double R[9] = {X[0], X[1], X[2], X[4], X[5], X[6], X[8], X[9], X[10]};
    rotation_error(tr, R, err + 3);
}

/* Axis-angle vector of E = Rt R^T (`kinematics.rotation_error`): the skew part's axis, or
 * past pi/2 the symmetric part's. */
static void rotation_error(const double *Rt, const double *R, double *out) {
    double e[9];
    for (int r = 0; r < 3; r++)
        for (int c = 0; c < 3; c++)
            e[3 * r + c] =
                Rt[3 * r] * R[3 * c] + Rt[3 * r + 1] * R[3 * c + 1] + Rt[3 * r + 2] * R[3 * c + 2];
    /* vee(E - E^T) / 2 = sin(angle) axis, trace = 1 + 2 cos(angle) */
    const double x = 0.5 * (e[7] - e[5]), y = 0.5 * (e[2] - e[6]), z = 0.5 * (e[3] - e[1]);
    const double trace = e[0] + e[4] + e[8];
    const double s = sqrt(x * x + y * y + z * z);
    const double c = min_of(max_of(0.5 * (trace - 1.0), -1.0), 1.0);
    const double angle = atan2(s, c);
    if (c < 0) { /* the axis from the symmetric part (E + E^T) / 2 - c I = (1 - c) u u^T */
        double outer[9];
        for (int r = 0; r < 3; r++)
            for (int k = 0; k < 3; k++)
                outer[3 * r + k] = 0.5 * (e[3 * r + k] + e[3 * k + r]) - (r == k ? c : 0.0);
        int i = 0;
        for (int k = 1; k < 3; k++)
            if (outer[4 * k] > outer[4 * i]) i = k;
        const double scale = 1.0 / sqrt(max_of(outer[4 * i] * (1.0 - c), DBL_MIN));
        const double col[3] = {outer[i] * scale, outer[3 + i] * scale, outer[6 + i] * scale};
        const double sign = col[0] * x + col[1] * y + col[2] * z < 0 ? -angle : angle;
        for (int k = 0; k < 3; k++) out[k] = sign * col[k];
    } else { /* angle / s -> 1 as s -> 0 */
        const double f = angle / max_of(s, DBL_MIN);
        out[0] = x * f, out[1] = y * f, out[2] = z * f;
    }
}

/* dq (7,) = J^T (J J^T + damping^2 I)^-1 v for J (6, 7), v (6,): the Gram matrix is symmetric
 * positive definite (damping > 0), so by Cholesky. */
static void damped_pinv_apply(const double *J, double damping, const double *v, double *dq) {
    double G[36], L[36] = {0}, w[6];
    for (int r = 0; r < 6; r++)
        for (int c = 0; c <= r; c++) {
            double sum = r == c ? damping * damping : 0.0;
            for (int k = 0; k < N_ARM; k++) sum += J[r * N_ARM + k] * J[c * N_ARM + k];
            G[6 * r + c] = G[6 * c + r] = sum;
        }
    for (int r = 0; r < 6; r++) {
        for (int c = 0; c <= r; c++) {
            double sum = G[6 * r + c];
            for (int k = 0; k < c; k++) sum -= L[6 * r + k] * L[6 * c + k];
            L[6 * r + c] = r == c ? sqrt(sum) : sum / L[6 * c + c];
        }
    }
    for (int r = 0; r < 6; r++) { /* L w = v, then L^T w = w */
        double sum = v[r];
        for (int k = 0; k < r; k++) sum -= L[6 * r + k] * w[k];
        w[r] = sum / L[6 * r + r];
    }
    for (int r = 5; r >= 0; r--) {
        double sum = w[r];
        for (int k = r + 1; k < 6; k++) sum -= L[6 * k + r] * w[k];
        w[r] = sum / L[6 * r + r];
    }
    for (int k = 0; k < N_ARM; k++) {
        double sum = 0.0;
        for (int r = 0; r < 6; r++) sum += J[r * N_ARM + k] * w[r];
        dq[k] = sum;
    }
}

/* `kinematics.ik_dls`: q (14,) from q_init clipped to [lo, hi], `iters` damped-least-squares
 * steps towards the TCP targets tp (2, 3), tr (2, 3, 3), each arm's step scaled to
 * |dq|_inf <= step_clip, the rotation rows weighted by rot_weight. */
static void ik_solve(const Chain *ch, const double *q_init, const double *tp, const double *tr,
                     const double *tcp, const double *lo, const double *hi, int iters,
                     double damping, double step_clip, double rot_weight, double *q) {
    const double w[6] = {1.0, 1.0, 1.0, rot_weight, rot_weight, rot_weight};
    for (int j = 0; j < 2 * N_ARM; j++) q[j] = min_of(max_of(q_init[j], lo[j]), hi[j]);
    for (int it = 0; it < iters; it++) {
        double S[2 * N_FRAMES * 16], J[6 * N_ARM], err[6], dq[2 * N_ARM];
        for (int arm = 0; arm < 2; arm++) {
            double *Sa = S + arm * N_FRAMES * 16;
            arm_frames(ch, arm, q, Sa);
            arm_pose_error(Sa, tcp + 16 * arm, tp + 3 * arm, tr + 9 * arm, J, err);
            if (rot_weight != 1.0)
                for (int r = 0; r < 6; r++) {
                    err[r] *= w[r];
                    for (int k = 0; k < N_ARM; k++) J[r * N_ARM + k] *= w[r];
                }
            double *d = dq + arm * N_ARM;
            damped_pinv_apply(J, damping, err, d);
            double largest = 0.0; /* |dq|_inf <= step_clip */
            for (int k = 0; k < N_ARM; k++) largest = max_of(largest, fabs(d[k]));
            if (largest > step_clip)
                for (int k = 0; k < N_ARM; k++) d[k] *= step_clip / largest;
        }
        for (int j = 0; j < 2 * N_ARM; j++) q[j] = min_of(max_of(q[j] + dq[j], lo[j]), hi[j]);
    }
}

/* The task term (2, 7) at frames S: J^T (J J^T + damping^2 I)^-1 (gain err) per arm. */
static void task_apply(const double *S, const double *tcp, const double *tp, const double *tr,
                       double damping, double gain, double *dq) {
    for (int arm = 0; arm < 2; arm++) {
        double J[6 * N_ARM], err[6];
        arm_pose_error(S + arm * N_FRAMES * 16, tcp + 16 * arm, tp + 3 * arm, tr + 9 * arm, J,
                       err);
        for (int r = 0; r < 6; r++) err[r] *= gain;
        damped_pinv_apply(J, damping, err, dq + arm * N_ARM);
    }
}

/* World capsule endpoints wa, wb (2, n, 3): frame[c]'s joint frame of S applied to the
 * endpoints ca, cb (2, n, 3) in that frame (frames checked in [0, 9) by the caller). */
static void capsules_world(const double *S, const long long *frame, Py_ssize_t n,
                           const double *ca, const double *cb, double *wa, double *wb) {
    for (int arm = 0; arm < 2; arm++)
        for (Py_ssize_t c = 0; c < n; c++) {
            const double *F = S + 16 * (arm * N_FRAMES + frame[c]);
            const Py_ssize_t at = 3 * (arm * n + c);
            for (int r = 0; r < 3; r++) {
                const double *row = F + 4 * r;
                wa[at + r] = row[0] * ca[at] + row[1] * ca[at + 1] + row[2] * ca[at + 2] + row[3];
                wb[at + r] = row[0] * cb[at] + row[1] * cb[at + 1] + row[2] * cb[at + 2] + row[3];
            }
        }
}

/* Whether every capsule frame (n,) is a joint frame in [0, 9); else 0 with ValueError set. */
static int frames_valid(const long long *frame, Py_ssize_t n) {
    for (Py_ssize_t c = 0; c < n; c++)
        if (frame[c] < 0 || frame[c] >= N_FRAMES) {
            PyErr_Format(PyExc_ValueError, "cap_frame: frame %lld out of range", frame[c]);
            return 0;
        }
    return 1;
}

/* The vicinity segments sa, sb (2, 8, 3) between adjacent joint centres at frames S. */
static void vicinity_of(const double *S, const double *tcp, double *sa, double *sb) {
    for (int arm = 0; arm < 2; arm++) {
        const double *Sa = S + arm * N_FRAMES * 16;
        double centre[9][3], X[16];
        for (int i = 0; i <= N_ARM; i++)
            for (int r = 0; r < 3; r++) centre[i][r] = Sa[16 * i + 4 * r + 3];
        affine_mul(Sa + 16 * HAND, tcp + 16 * arm, X);
        for (int r = 0; r < 3; r++) centre[8][r] = X[4 * r + 3];
        for (int i = 0; i < 8; i++)
            for (int r = 0; r < 3; r++) {
                sa[3 * (8 * arm + i) + r] = centre[i][r];
                sb[3 * (8 * arm + i) + r] = centre[i + 1][r];
            }
    }
}

/* Parses the chain's four arrays from args[first ..]; returns 0 with an error set. */
static int parse_chain(PyObject **objs, Arg *args, Chain *ch) {
    ch->template_ = arg_array(objs[0], &args[0], 'd', 2 * N_FRAMES * 16, 0, "template");
    if (!ch->template_) return 0;
    ch->cols = arg_array(objs[1], &args[1], 'd', 2 * N_ARM * 8, 0, "cols");
    if (!ch->cols) return 0;
    ch->cols_turned = arg_array(objs[2], &args[2], 'd', 2 * N_ARM * 8, 0, "cols_turned");
    if (!ch->cols_turned) return 0;
    ch->q_ref = arg_array(objs[3], &args[3], 'd', 2 * N_ARM, 0, "q_ref");
    return ch->q_ref != NULL;
}

static PyObject *py_frames(PyObject *self, PyObject *a) {
    (void)self;
    PyObject *o[6];
    Arg args[6] = {0};
    PyObject *result = NULL;
    Chain ch;
    if (!PyArg_ParseTuple(a, "OOOOOO", &o[0], &o[1], &o[2], &o[3], &o[4], &o[5])) return NULL;
    const double *q = arg_array(o[0], &args[0], 'd', 2 * N_ARM, 0, "q");
    if (!q || !parse_chain(o + 1, args + 1, &ch)) goto done;
    double *S = arg_array(o[5], &args[5], 'd', 2 * N_FRAMES * 16, 1, "S_out");
    if (!S) goto done;
    for (int arm = 0; arm < 2; arm++) arm_frames(&ch, arm, q, S + arm * N_FRAMES * 16);
    result = Py_NewRef(Py_None);
done:
    arrays_release(args, 6);
    return result;
}

static PyObject *py_ik(PyObject *self, PyObject *a) {
    (void)self;
    PyObject *o[11];
    Arg args[11] = {0};
    PyObject *result = NULL;
    Chain ch;
    int iters;
    double damping, step_clip, rot_weight;
    if (!PyArg_ParseTuple(a, "OOOOOOOOOOidddO", &o[0], &o[1], &o[2], &o[3], &o[4], &o[5], &o[6],
                          &o[7], &o[8], &o[9], &iters, &damping, &step_clip, &rot_weight,
                          &o[10]))
        return NULL;
    const double *q_init = arg_array(o[0], &args[0], 'd', 2 * N_ARM, 0, "q_init");
    const double *tp = q_init ? arg_array(o[1], &args[1], 'd', 6, 0, "target_pos") : NULL;
    const double *tr = tp ? arg_array(o[2], &args[2], 'd', 18, 0, "target_rot") : NULL;
    if (!tr || !parse_chain(o + 3, args + 3, &ch)) goto done;
    const double *tcp = arg_array(o[7], &args[7], 'd', 2 * 16, 0, "tcp");
    const double *lo = tcp ? arg_array(o[8], &args[8], 'd', 2 * N_ARM, 0, "q_min") : NULL;
    const double *hi = lo ? arg_array(o[9], &args[9], 'd', 2 * N_ARM, 0, "q_max") : NULL;
    double *q = hi ? arg_array(o[10], &args[10], 'd', 2 * N_ARM, 1, "q_out") : NULL;
    if (!q) goto done;
    ik_solve(&ch, q_init, tp, tr, tcp, lo, hi, iters, damping, step_clip, rot_weight, q);
    result = Py_NewRef(Py_None);
done:
    arrays_release(args, 11);
    return result;
}

static PyObject *py_task(PyObject *self, PyObject *a) {
    (void)self;
    PyObject *o[5];
    Arg args[5] = {0};
    PyObject *result = NULL;
    double damping, gain;
    if (!PyArg_ParseTuple(a, "OOOOddO", &o[0], &o[1], &o[2], &o[3], &damping, &gain, &o[4]))
        return NULL;
    const double *S = arg_array(o[0], &args[0], 'd', 2 * N_FRAMES * 16, 0, "S");
    const double *tcp = S ? arg_array(o[1], &args[1], 'd', 2 * 16, 0, "tcp") : NULL;
    const double *tp = tcp ? arg_array(o[2], &args[2], 'd', 6, 0, "target_pos") : NULL;
    const double *tr = tp ? arg_array(o[3], &args[3], 'd', 18, 0, "target_rot") : NULL;
    double *dq = tr ? arg_array(o[4], &args[4], 'd', 2 * N_ARM, 1, "dq_out") : NULL;
    if (!dq) goto done;
    task_apply(S, tcp, tp, tr, damping, gain, dq);
    result = Py_NewRef(Py_None);
done:
    arrays_release(args, 5);
    return result;
}

/* World capsule endpoints a, b (2, 12, 3): frame cap_frame[c]'s joint frame S applied to the
 * endpoints in that frame (`Controller._capsules`). */
static PyObject *py_capsules(PyObject *self, PyObject *a) {
    (void)self;
    PyObject *o[6];
    Arg args[6] = {0};
    PyObject *result = NULL;
    if (!PyArg_ParseTuple(a, "OOOOOO", &o[0], &o[1], &o[2], &o[3], &o[4], &o[5])) return NULL;
    const double *S = arg_array(o[0], &args[0], 'd', 2 * N_FRAMES * 16, 0, "S");
    const long long *frame = S ? arg_array(o[1], &args[1], 'q', -1, 0, "cap_frame") : NULL;
    if (!frame) goto done;
    const Py_ssize_t n = arg_count(&args[1]);
    const double *ca = arg_array(o[2], &args[2], 'd', 2 * n * 3, 0, "cap_a");
    const double *cb = ca ? arg_array(o[3], &args[3], 'd', 2 * n * 3, 0, "cap_b") : NULL;
    double *wa = cb ? arg_array(o[4], &args[4], 'd', 2 * n * 3, 1, "a_out") : NULL;
    double *wb = wa ? arg_array(o[5], &args[5], 'd', 2 * n * 3, 1, "b_out") : NULL;
    if (!wb) goto done;
    if (!frames_valid(frame, n)) goto done;
    capsules_world(S, frame, n, ca, cb, wa, wb);
    result = Py_NewRef(Py_None);
done:
    arrays_release(args, 6);
    return result;
}

/* The vicinity segments a, b (2, 8, 3) between adjacent joint centres (the base, the seven
 * anchors, the TCP: `ArmChain.vicinity_segments`) at frames S. */
static PyObject *py_vicinity(PyObject *self, PyObject *a) {
    (void)self;
    PyObject *o[4];
    Arg args[4] = {0};
    PyObject *result = NULL;
    if (!PyArg_ParseTuple(a, "OOOO", &o[0], &o[1], &o[2], &o[3])) return NULL;
    const double *S = arg_array(o[0], &args[0], 'd', 2 * N_FRAMES * 16, 0, "S");
    const double *tcp = S ? arg_array(o[1], &args[1], 'd', 2 * 16, 0, "tcp") : NULL;
    double *sa = tcp ? arg_array(o[2], &args[2], 'd', 2 * 8 * 3, 1, "a_out") : NULL;
    double *sb = sa ? arg_array(o[3], &args[3], 'd', 2 * 8 * 3, 1, "b_out") : NULL;
    if (!sb) goto done;
    vicinity_of(S, tcp, sa, sb);
    result = Py_NewRef(Py_None);
done:
    arrays_release(args, 4);
    return result;
}

#ifndef GMS_NATIVE_UNITY /* step.c includes this file for its functions */
static PyMethodDef methods[] = {
    {"capsules", py_capsules, METH_VARARGS,
     "capsules(S, cap_frame, cap_a, cap_b, a_out, b_out): world capsule endpoints (2, n, 3)."},
    {"vicinity", py_vicinity, METH_VARARGS,
     "vicinity(S, tcp, a_out, b_out): the vicinity segments (2, 8, 3)."},
    {"frames", py_frames, METH_VARARGS,
     "frames(q, template, cols, cols_turned, q_ref, S_out): joint frames (2, 9, 4, 4)."},
    {"ik", py_ik, METH_VARARGS,
     "ik(q_init, target_pos, target_rot, template, cols, cols_turned, q_ref, tcp, q_min, q_max, "
     "iters, damping, step_clip, rot_weight, q_out): damped-least-squares IK (14,)."},
    {"task", py_task, METH_VARARGS,
     "task(S, tcp, target_pos, target_rot, damping, gain, dq_out): J^T (J J^T + d^2 I)^-1 "
     "gain err per arm (2, 7)."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "gms_jax.realtime.native._kin",
                                    "Joint frames and IK of the dual arm (kin.c).", -1, methods,
                                    NULL, NULL, NULL, NULL};

PyMODINIT_FUNC PyInit__kin(void) { return PyModule_Create(&module); }
#endif

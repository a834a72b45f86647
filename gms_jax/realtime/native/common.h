/* Shared helpers of the real-time controller's C kernels (gms_jax/realtime/native).
 *
 * The kernels take numpy arrays through the buffer protocol (no numpy C API, so they build
 * against Python.h alone; step.c's step reads its inputs and makes its results through
 * numpy's, step.c says why): every array argument is a C-contiguous float64 ("d"),
 * float32 ("f"), int64 ("q" / "l") or uint8/bool ("B" / "?") buffer whose element count the
 * caller states; outputs are buffers the Python side allocates and the kernel fills.
 * A wrong type or size raises ValueError naming the argument. */
#ifndef GMS_NATIVE_COMMON_H
#define GMS_NATIVE_COMMON_H

#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

/* One array argument: the buffer view (released by `arrays_release`) and its data. */
typedef struct {
    Py_buffer view;
    int held;
} Arg;

/* Gets `obj` as a C-contiguous buffer of `count` elements of `kind` ('d' float64, 'f'
 * float32, 'q' int64, 'B' uint8 / bool); count < 0 accepts any count (returned through
 * view.len / itemsize). Returns the data pointer, or NULL with ValueError set. */
static inline void *arg_array(PyObject *obj, Arg *arg, char kind, Py_ssize_t count, int writable,
                       const char *name) {
    int flags = PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0);
    arg->held = 0;
    if (PyObject_GetBuffer(obj, &arg->view, flags) != 0) {
        PyErr_Format(PyExc_ValueError, "%s: not a%s C-contiguous array", name,
                     writable ? " writable" : "");
        return NULL;
    }
    arg->held = 1;
    const char *f = arg->view.format ? arg->view.format : "B";
    if (*f == '<' || *f == '=' || *f == '@') f++;
    char got = *f;
    if (got == 'l' && arg->view.itemsize == 8) got = 'q';
    if (got == '?') got = 'B';
    Py_ssize_t size = kind == 'd' || kind == 'q' ? 8 : kind == 'f' ? 4 : 1;
    if (got != kind || f[1] != '\0' || arg->view.itemsize != size) {
        PyErr_Format(PyExc_ValueError, "%s: expected dtype code '%c', got '%s'", name, kind,
                     arg->view.format ? arg->view.format : "B");
        return NULL;
    }
    if (count >= 0 && arg->view.len != count * size) {
        PyErr_Format(PyExc_ValueError, "%s: expected %zd elements, got %zd", name, count,
                     arg->view.len / size);
        return NULL;
    }
    return arg->view.buf;
}

/* SIMD code paths: AVX2 + FMA (`AVX2` functions) and AVX-512 (`AVX512` functions: F, VL, DQ,
 * BW, with AVX2, FMA and BMI2), taken where `cpu_avx2` / `cpu_avx512` say the CPU and OS have them
 * (after __builtin_cpu_init, which each module's init calls). The environment variable
 * GMS_NATIVE_ISA caps them, read once per module: "portable" (neither), "avx2" (no AVX-512),
 * anything else (both where present); the tests compare the paths. Each AVX-512 loop computes
 * what its AVX2 loop does, bit for bit (the same operations on each element, in the same
 * order; only more elements a vector). (envnet.c's elementwise loops, which GCC vectorises
 * itself, are target_clones that the loader picks from the CPU alone: the same IEEE
 * operations whichever runs.) */
#if defined(__x86_64__) && (defined(__GNUC__) || defined(__clang__))
#include <immintrin.h>
#define HAVE_AVX2 1
#define AVX2 __attribute__((target("avx2,fma")))
#define AVX512 __attribute__((target("avx2,fma,bmi2,avx512f,avx512vl,avx512dq,avx512bw")))
#endif

/* The SIMD levels, in order. */
enum { ISA_PORTABLE = 0, ISA_AVX2 = 2, ISA_AVX512 = 3 };

/* The path the kernels take (an ISA_* level): what the CPU and OS have capped by
 * GMS_NATIVE_ISA; worked out once per module (after __builtin_cpu_init). */
static inline int isa_level(void) {
    static int level = -1;
    if (level < 0) {
        const char *v = getenv("GMS_NATIVE_ISA");
        int cap = ISA_AVX512;
        if (v && !strcmp(v, "portable"))
            cap = ISA_PORTABLE;
        else if (v && !strcmp(v, "avx2"))
            cap = ISA_AVX2;
        int have = ISA_PORTABLE;
#ifdef HAVE_AVX2
        if (__builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma")) {
            have = ISA_AVX2;
            if (__builtin_cpu_supports("bmi2") && __builtin_cpu_supports("avx512f") &&
                __builtin_cpu_supports("avx512vl") && __builtin_cpu_supports("avx512dq") &&
                __builtin_cpu_supports("avx512bw"))
                have = ISA_AVX512;
        }
#endif
        level = have < cap ? have : cap;
    }
    return level;
}

static inline int cpu_avx2(void) { return isa_level() >= ISA_AVX2; }

static inline int cpu_avx512(void) { return isa_level() >= ISA_AVX512; }

/* n rounded up to a multiple of m. */
static inline size_t round_to(size_t n, size_t m) { return (n + m - 1) / m * m; }

/* fmin / fmax (where one operand is NaN, the other) as inline comparisons: GCC calls libm's
 * for them unless it may assume no NaN (-ffinite-math-only). */
static inline double min_of(double a, double b) { return isnan(a) ? b : b < a ? b : a; }
static inline double max_of(double a, double b) { return isnan(a) ? b : b > a ? b : a; }

static inline Py_ssize_t arg_count(const Arg *arg) { return arg->view.len / arg->view.itemsize; }

static inline void arrays_release(Arg *args, int n) {
    for (int i = 0; i < n; i++)
        if (args[i].held) PyBuffer_Release(&args[i].view);
}

/* exp(t) in float32 for t in [-87, 80] (the caller clamps; n + 127 stays in 1 .. 243): t =
 * n ln 2 + f (n by the 1.5 * 2^23 rounding trick, n ln 2 in two parts, Cody-Waite), exp(f) by
 * Cephes's expf polynomial (~1 ulp on |f| <= ln 2 / 2), 2^n through the exponent bits. Plain
 * arithmetic, so the loops that call it vectorise (libm's expf does not). */
static inline float expf_poly(float t) {
    const float shift = 12582912.0f;
    const float n = (t * 1.44269504088896341f + shift) - shift;
    const float f = (t - n * 0.693359375f) + n * 2.12194440e-4f;
    float p = 1.9875691500e-4f;
    p = p * f + 1.3981999507e-3f;
    p = p * f + 8.3334519073e-3f;
    p = p * f + 4.1665795894e-2f;
    p = p * f + 1.6666665459e-1f;
    p = p * f + 5.0000001201e-1f;
    const float e = p * f * f + f + 1.0f;
    const union {
        int32_t bits;
        float value;
    } scale = {.bits = ((int32_t)n + 127) << 23};
    return e * scale.value;
}

#endif

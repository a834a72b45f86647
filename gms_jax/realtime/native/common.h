/* Shared helpers of the real-time controller's C kernels (gms_jax/realtime/native).
 *
 * The kernels take numpy arrays through the buffer protocol only (no numpy C API, so they
 * build against Python.h alone): every array argument is a C-contiguous float64 ("d"),
 * float32 ("f"), int64 ("q" / "l") or uint8/bool ("B" / "?") buffer whose element count the
 * caller states; outputs are buffers the Python side allocates and the kernel fills.
 * A wrong type or size raises ValueError naming the argument. */
#ifndef GMS_NATIVE_COMMON_H
#define GMS_NATIVE_COMMON_H

#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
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

static inline Py_ssize_t arg_count(const Arg *arg) { return arg->view.len / arg->view.itemsize; }

static inline void arrays_release(Arg *args, int n) {
    for (int i = 0; i < n; i++)
        if (args[i].held) PyBuffer_Release(&args[i].view);
}

#endif

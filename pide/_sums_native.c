/* pide._sums_native: NumPy's pairwise sums of float64 products, compiled.
 *
 *   weighted_sum(w, v)     = np.add.reduce(np.multiply(w, v))          (the exact law's U = w_xu . [x, u])
 *   weighted_sum(w, raw, k)  the same of the float64 values k, k+1, ... of the bytes ``raw`` (as many as w)
 *   weighted_sum_sq(w, v)  = np.add.reduce(np.multiply(v * v, w))      (||x||^2 with trapezoid weights)
 *
 * Each forms the products one by one and adds them in NumPy's pairwise order (native/pairwise.h), so it
 * gives the same double as the NumPy expression it replaces, in one call with no temporary array
 * (tests/test_native.py holds both to NumPy). Compiled with -ffp-contract=off.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <stdint.h>
#include <string.h>

#include "buffers.h"
#include "pairwise.h"

static int
doubles(PyObject *obj, Py_buffer *view)
{
    return pide_get_array(obj, 'd', 1, 0, 0, view);
}

/* both vectors of one length, or an error */
static int
pair(PyObject *const *args, Py_ssize_t nargs, Py_buffer *w, Py_buffer *v)
{
    if (nargs != 2) {
        PyErr_SetString(PyExc_TypeError, "a weighted sum takes two vectors (w, v)");
        return 0;
    }
    if (!doubles(args[0], w)) {
        return 0;
    }
    if (!doubles(args[1], v)) {
        PyBuffer_Release(w);
        return 0;
    }
    if (w->len != v->len) {
        PyErr_Format(PyExc_ValueError, "weighted sum: %zd weights for %zd values", w->len / 8, v->len / 8);
        PyBuffer_Release(w);
        PyBuffer_Release(v);
        return 0;
    }
    return 1;
}

static PyObject *
weighted_sum(PyObject *module, PyObject *const *args, Py_ssize_t nargs)
{
    (void)module;
    if (nargs == 3) {
        /* (w, raw, offset): the values are raw float64 bytes (a decoded State's buffer), from value ``offset`` */
        Py_buffer w, raw;
        Py_ssize_t offset = PyLong_AsSsize_t(args[2]);
        if (offset == -1 && PyErr_Occurred()) {
            return NULL;
        }
        if (!doubles(args[0], &w)) {
            return NULL;
        }
        if (PyObject_GetBuffer(args[1], &raw, PyBUF_SIMPLE) < 0) {
            PyBuffer_Release(&w);
            return NULL;
        }
        Py_ssize_t n = w.len / 8;
        if (offset < 0 || raw.len % 8 || offset > raw.len / 8 - n) {
            PyErr_Format(PyExc_ValueError, "weighted sum: %zd weights for values %zd.. of %zd bytes", n, offset,
                         raw.len);
            PyBuffer_Release(&w);
            PyBuffer_Release(&raw);
            return NULL;
        }
        double v_buf[512];
        const double *v;
        double *copy = NULL;
        const char *at = (const char *)raw.buf + 8 * offset;
        if (((uintptr_t)at & 7) == 0) {
            v = (const double *)at;
        }
        else {  /* unaligned: read the values through an aligned copy */
            copy = n <= 512 ? v_buf : PyMem_Malloc((size_t)n * sizeof(double));
            if (copy == NULL) {
                PyBuffer_Release(&w);
                PyBuffer_Release(&raw);
                return PyErr_NoMemory();
            }
            memcpy(copy, at, (size_t)n * sizeof(double));
            v = copy;
        }
        double s = pide_pairwise_dot((const double *)w.buf, v, n);
        if (copy != NULL && copy != v_buf) {
            PyMem_Free(copy);
        }
        PyBuffer_Release(&w);
        PyBuffer_Release(&raw);
        return PyFloat_FromDouble(s);
    }
    Py_buffer w, v;
    if (!pair(args, nargs, &w, &v)) {
        return NULL;
    }
    double s = pide_pairwise_dot((const double *)w.buf, (const double *)v.buf, w.len / 8);
    PyBuffer_Release(&w);
    PyBuffer_Release(&v);
    return PyFloat_FromDouble(s);
}

static PyObject *
weighted_sum_sq(PyObject *module, PyObject *const *args, Py_ssize_t nargs)
{
    (void)module;
    Py_buffer w, v;
    if (!pair(args, nargs, &w, &v)) {
        return NULL;
    }
    Py_ssize_t n = w.len / 8;
    const double *x = v.buf;
    double sq_buf[256];
    double *sq = n <= 256 ? sq_buf : PyMem_Malloc((size_t)n * sizeof(double));
    if (sq == NULL) {
        PyBuffer_Release(&w);
        PyBuffer_Release(&v);
        return PyErr_NoMemory();
    }
    for (Py_ssize_t i = 0; i < n; i++) {
        sq[i] = x[i] * x[i];
    }
    double s = pide_pairwise_dot(sq, (const double *)w.buf, n);
    if (sq != sq_buf) {
        PyMem_Free(sq);
    }
    PyBuffer_Release(&w);
    PyBuffer_Release(&v);
    return PyFloat_FromDouble(s);
}

static PyMethodDef methods[] = {
    {"weighted_sum", (PyCFunction)(void (*)(void))weighted_sum, METH_FASTCALL,
     "weighted_sum(w, v) -> float: np.add.reduce(np.multiply(w, v)), bit for bit (float64 vectors); "
     "weighted_sum(w, raw, k): v the float64 values of the bytes raw from value k on"},
    {"weighted_sum_sq", (PyCFunction)(void (*)(void))weighted_sum_sq, METH_FASTCALL,
     "weighted_sum_sq(w, v) -> float: np.add.reduce(np.multiply(v * v, w)), bit for bit (float64 vectors)"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module_def = {
    PyModuleDef_HEAD_INIT, "pide._sums_native", "NumPy's pairwise sums of products, compiled (see the source).",
    -1, methods, NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC
PyInit__sums_native(void)
{
    return PyModule_Create(&module_def);
}

/* The arrays pide's C modules take: C-contiguous NumPy arrays of float64 or int64 values, read through the
 * buffer protocol (no NumPy headers needed to build). */
#ifndef PIDE_BUFFERS_H
#define PIDE_BUFFERS_H

#include <Python.h>
#include <string.h>

/* ``obj``'s buffer in ``view`` when it is C-contiguous, of 8-byte items of ``kind`` ('d': float64, 'q': int64, as
 * NumPy's struct codes write them), with ``ndim`` dimensions (-1: any) and, with ``writable``, writable; otherwise
 * 0, with a TypeError set unless ``quiet`` (then no error: the caller leaves the case to its Python reference) */
static int
pide_get_array(PyObject *obj, char kind, int ndim, int writable, int quiet, Py_buffer *view)
{
    int flags = PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0);
    if (PyObject_GetBuffer(obj, view, flags) < 0) {
        if (quiet) {
            PyErr_Clear();
        }
        return 0;
    }
    const char *f = view->format;
    int ok = f != NULL && view->itemsize == 8 && (ndim < 0 || view->ndim == ndim);
    if (ok) {
        if (*f == '<' || *f == '=') {
            f++;
        }
        ok = kind == 'd' ? strcmp(f, "d") == 0 : (strcmp(f, "q") == 0 || strcmp(f, "l") == 0);
    }
    if (!ok) {
        PyBuffer_Release(view);
        if (!quiet) {
            PyErr_Format(PyExc_TypeError, "expected a contiguous %s array%s", kind == 'd' ? "float64" : "int64",
                         ndim == 1 ? " of one dimension" : "");
        }
    }
    return ok;
}

#endif

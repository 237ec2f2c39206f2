/* plant_sim._upwind_native: one control period of the upwind plant in C.
 *
 * step(x, u, B, dtc, mu, U, substeps, before) does what UpwindPlant.step's NumPy path does
 * (plant_sim/upwind.py), operation for operation and in the same order, in place on x and u:
 *
 *     x_0 = U                                              (PAPER convention: before the substep)
 *     y_i = sum_j B_ij x_j                                 (NumPy's pairwise sum of the products of row i,
 *                                                            np.add.reduce(B * x, axis=1): native/pairwise.h)
 *     x_i = y_i + dtc_i u_{i,0};  x_0 = U
 *     d_p = u_{p+1} - u_p;  d_p *= mu_p;  u_p += d_p       (p < (n+1)^2 - 1, every d from the old u)
 *     u_{i,n} = x_n
 *
 * so the plant gives the same bits with or without it (tests/test_upwind_native.py). Compiled with
 * -ffp-contract=off, as a fused multiply-add would round once instead of twice.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <string.h>

#include "buffers.h"
#include "pairwise.h"
#include "upwind.h"

static int
doubles(PyObject *obj, int writable, Py_buffer *view)
{
    return pide_get_array(obj, 'd', -1, writable, 0, view);
}

static PyObject *
step(PyObject *module, PyObject *const *args, Py_ssize_t nargs)
{
    (void)module;
    if (nargs != 8) {
        PyErr_SetString(PyExc_TypeError, "step(x, u, B, dtc, mu, U, substeps, before)");
        return NULL;
    }
    double U = PyFloat_AsDouble(args[5]);
    long substeps = PyLong_AsLong(args[6]);
    int before = PyObject_IsTrue(args[7]);
    if (PyErr_Occurred() || before < 0) {
        return NULL;
    }
    Py_buffer b[5];
    int writable[5] = {1, 1, 0, 0, 0};
    for (int k = 0; k < 5; k++) {
        if (!doubles(args[k], writable[k], &b[k])) {
            for (int j = 0; j < k; j++) {
                PyBuffer_Release(&b[j]);
            }
            return NULL;
        }
    }
    Py_ssize_t m = b[0].len / 8, cells = m * m;
    PyObject *ret = NULL;
    if (m < 2 || b[1].len != 8 * cells || b[2].len != 8 * cells || b[3].len != 8 * m || b[4].len != 8 * (cells - 1)
        || substeps < 0) {
        PyErr_Format(PyExc_ValueError, "step: x of %zd values needs u and B of %zd, dtc of %zd, mu of %zd and "
                     "substeps >= 0", m, cells, m, cells - 1);
    }
    else {
        double y_buf[256];
        double *y = m <= 256 ? y_buf : PyMem_Malloc((size_t)m * sizeof(double));
        if (y == NULL) {
            PyErr_NoMemory();
        }
        else {
            for (long k = 0; k < substeps; k++) {
                pide_upwind_substep(b[0].buf, b[1].buf, b[2].buf, b[3].buf, b[4].buf, U, before, m, y);
            }
            if (y != y_buf) {
                PyMem_Free(y);
            }
            ret = Py_None;
            Py_INCREF(ret);
        }
    }
    for (int k = 0; k < 5; k++) {
        PyBuffer_Release(&b[k]);
    }
    return ret;
}

static PyMethodDef methods[] = {
    {"step", (PyCFunction)(void (*)(void))step, METH_FASTCALL,
     "step(x, u, B, dtc, mu, U, substeps, before): one control period of the upwind plant, in place on "
     "x (n+1,) and u (n+1, n+1); B (n+1, n+1), dtc (n+1,), mu ((n+1)^2 - 1,)"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module_def = {
    PyModuleDef_HEAD_INIT, "plant_sim._upwind_native",
    "One control period of the upwind plant in C (see the source's header).", -1, methods,
    NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC
PyInit__upwind_native(void)
{
    return PyModule_Create(&module_def);
}

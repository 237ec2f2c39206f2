/* plant_sim._characteristics_native: one control period of the exact-transport plant (quadrature source) in C.
 *
 * step(x, pred, U, matvec, c, ypad, j, pad, substeps, dt, half_dt,
 *      d_i0, d_i1, d_w0, d_w1, d_zero, q_i0, q_i1, q_w0, q_w1, q_zero, q_weight, q_cell) -> j
 *
 * does what CharacteristicsPlant._step_compiled does with plant_sim.kernels (plant_sim/characteristics.py),
 * operation for operation and in the same order, for ``substeps`` substeps, in place on x (M+1,) and on the
 * padded history ``ypad``; it returns the new plant step index j. The two matrix-vector products of each
 * substep stay NumPy's: ``matvec`` (the plant's ``A.dot``) is called on x and then on ``pred`` (a scratch array
 * of M+1), so the bits are the BLAS product's, as in the NumPy step. The lag reads: value i of a lag set is
 * ``w0[i] ypad[i0[i] + k] + w1[i] ypad[i1[i] + k]``, and the entries ``zero.get(k)`` read 0 (the jump at t = 0).
 *
 * Every index is checked against the arrays before the first substep. Compiled with -ffp-contract=off.
 * tests/test_native.py holds it to the NumPy step bit for bit.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <string.h>

#include "buffers.h"

enum { X, PRED, C, YPAD, D_I0, D_I1, D_W0, D_W1, Q_I0, Q_I1, Q_W0, Q_W1, Q_WEIGHT, Q_CELL, N_BUFS };

static int
get(PyObject *obj, int writable, char kind, Py_buffer *view)
{
    return pide_get_array(obj, kind, 1, writable, 0, view);
}

/* entries ``zb`` (int64, those inside [0, n)) of ``lag`` set to 0, and ``zb`` released */
static void
zero_lags(double *lag, Py_ssize_t n, Py_buffer *zb)
{
    const int64_t *z = zb->buf;
    for (Py_ssize_t i = 0; i < zb->len / 8; i++) {
        if (z[i] >= 0 && z[i] < n) {
            lag[z[i]] = 0.0;
        }
    }
    PyBuffer_Release(zb);
}

/* the entries of a lag set that read 0 at step k (an int64 array in ``zero``, or none) */
static int
zero_entries(PyObject *zero, Py_ssize_t k, Py_buffer *view, int *has)
{
    *has = 0;
    PyObject *key = PyLong_FromSsize_t(k);
    if (key == NULL) {
        return 0;
    }
    PyObject *arr = PyDict_GetItemWithError(zero, key);   /* borrowed */
    Py_DECREF(key);
    if (arr == NULL) {
        return !PyErr_Occurred();
    }
    if (!get(arr, 0, 'q', view)) {
        return 0;
    }
    *has = 1;
    return 1;
}

/* the M+1 values of matvec(arg), read into out */
static int
product(PyObject *matvec, PyObject *arg, double *out, Py_ssize_t m)
{
    PyObject *res = PyObject_CallOneArg(matvec, arg);
    if (res == NULL) {
        return 0;
    }
    Py_buffer v;
    int ok = get(res, 0, 'd', &v);
    if (ok) {
        ok = v.len == 8 * m;
        if (ok) {
            memcpy(out, v.buf, (size_t)(8 * m));
        }
        else {
            PyErr_SetString(PyExc_ValueError, "characteristics step: the product has the wrong size");
        }
        PyBuffer_Release(&v);
    }
    Py_DECREF(res);
    return ok;
}

/* min and max of an index array plus ``k`` stay in [0, size) for k in [k0, k1] */
static int
indices_within(const Py_buffer *b, Py_ssize_t k0, Py_ssize_t k1, Py_ssize_t size)
{
    const int64_t *v = b->buf;
    Py_ssize_t n = b->len / 8;
    for (Py_ssize_t i = 0; i < n; i++) {
        if (v[i] + k0 < 0 || v[i] + k1 >= size) {
            return 0;
        }
    }
    return 1;
}

static PyObject *
step(PyObject *module, PyObject *const *args, Py_ssize_t nargs)
{
    (void)module;
    if (nargs != 23) {
        PyErr_SetString(PyExc_TypeError, "step(x, pred, U, matvec, c, ypad, j, pad, substeps, dt, half_dt, d_i0, "
                                         "d_i1, d_w0, d_w1, d_zero, q_i0, q_i1, q_w0, q_w1, q_zero, q_weight, q_cell)");
        return NULL;
    }
    double U = PyFloat_AsDouble(args[2]);
    Py_ssize_t j = PyLong_AsSsize_t(args[6]), pad = PyLong_AsSsize_t(args[7]), substeps = PyLong_AsSsize_t(args[8]);
    double dt = PyFloat_AsDouble(args[9]), half_dt = PyFloat_AsDouble(args[10]);
    PyObject *matvec = args[3], *d_zero = args[15], *q_zero = args[20];
    if (PyErr_Occurred()) {
        return NULL;
    }
    if (!PyDict_Check(d_zero) || !PyDict_Check(q_zero)) {
        PyErr_SetString(PyExc_TypeError, "characteristics step: the zero entries come as dicts");
        return NULL;
    }
    PyObject *objs[N_BUFS] = {args[0], args[1], args[4], args[5], args[11], args[12], args[13], args[14],
                              args[16], args[17], args[18], args[19], args[21], args[22]};
    const char kinds[N_BUFS] = {'d', 'd', 'd', 'd', 'q', 'q', 'd', 'd', 'q', 'q', 'd', 'd', 'd', 'q'};
    const int writable[N_BUFS] = {1, 1, 0, 1, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0};
    Py_buffer b[N_BUFS];
    int got = 0;
    for (; got < N_BUFS; got++) {
        if (!get(objs[got], writable[got], kinds[got], &b[got])) {
            break;
        }
    }
    PyObject *ret = NULL;
    double *work = NULL;
    if (got < N_BUFS) {
        goto done;
    }
    Py_ssize_t m = b[X].len / 8, nodes = b[Q_I0].len / 8, lags = b[D_I0].len / 8, ysize = b[YPAD].len / 8;
    /* the sizes, and every read and write of ypad and of D inside its array, for every substep */
    int ok = m >= 2 && b[PRED].len == 8 * m && b[C].len == 8 * m && lags == m && b[D_I1].len == 8 * m
             && b[D_W0].len == 8 * m && b[D_W1].len == 8 * m && b[Q_I1].len == 8 * nodes
             && b[Q_W0].len == 8 * nodes && b[Q_W1].len == 8 * nodes && b[Q_WEIGHT].len == 8 * nodes
             && b[Q_CELL].len == 8 * nodes && j >= 0 && pad >= 0 && substeps >= 0
             && pad + j + substeps < ysize;
    for (int k = D_I0; ok && k <= D_I1; k++) {
        ok = indices_within(&b[k], j, j + substeps, ysize);
    }
    for (int k = Q_I0; ok && k <= Q_I1; k++) {
        ok = indices_within(&b[k], j, j + substeps, ysize);
    }
    if (ok) {
        ok = indices_within(&b[Q_CELL], 0, 0, m);
    }
    if (!ok) {
        PyErr_SetString(PyExc_ValueError, "characteristics step: arrays of inconsistent sizes or indices outside "
                                          "the history");
        goto done;
    }
    work = PyMem_Malloc((size_t)(3 * m + nodes) * sizeof(double));
    if (work == NULL) {
        PyErr_NoMemory();
        goto done;
    }
    double *Ax0 = work, *Apred = work + m, *D = work + 2 * m, *qlag = work + 3 * m;
    double *x = b[X].buf, *pred = b[PRED].buf, *ypad = b[YPAD].buf;
    const double *c = b[C].buf, *dw0 = b[D_W0].buf, *dw1 = b[D_W1].buf, *qw0 = b[Q_W0].buf, *qw1 = b[Q_W1].buf;
    const double *qweight = b[Q_WEIGHT].buf;
    const int64_t *di0 = b[D_I0].buf, *di1 = b[D_I1].buf, *qi0 = b[Q_I0].buf, *qi1 = b[Q_I1].buf;
    const int64_t *cell = b[Q_CELL].buf;
    for (Py_ssize_t s = 0; s < substeps; s++, j++) {
        Py_buffer zb;
        int has;
        x[0] = U;
        if (!product(matvec, objs[X], Ax0, m)) {
            goto done;
        }
        /* predictor: S0 = Ax0 + c * y(t_j - tau), pred = (U, x[:-1] + dt S0[:-1]) */
        if (!zero_entries(d_zero, j, &zb, &has)) {
            goto done;
        }
        double *lag = Apred;   /* (free until the second product) */
        for (Py_ssize_t i = 0; i < m; i++) {
            lag[i] = dw0[i] * ypad[di0[i] + j] + dw1[i] * ypad[di1[i] + j];
        }
        if (has) {
            zero_lags(lag, m, &zb);
        }
        pred[0] = U;
        for (Py_ssize_t i = 1; i < m; i++) {
            double S0 = Ax0[i - 1] + c[i - 1] * lag[i - 1];
            pred[i] = x[i - 1] + dt * S0;
        }
        ypad[pad + j + 1] = pred[m - 1];   /* provisional, for lags shorter than dt */
        if (!product(matvec, objs[PRED], Apred, m)) {
            goto done;
        }
        /* corrector: D per cell (node order), new = (U, x[:-1] + dt/2 (Ax0[:-1] + Apred[1:]) + D[1:]) */
        if (!zero_entries(q_zero, j, &zb, &has)) {
            goto done;
        }
        for (Py_ssize_t i = 0; i < nodes; i++) {
            qlag[i] = qw0[i] * ypad[qi0[i] + j] + qw1[i] * ypad[qi1[i] + j];
        }
        if (has) {
            zero_lags(qlag, nodes, &zb);
        }
        for (Py_ssize_t i = 0; i < m; i++) {
            D[i] = 0.0;
        }
        for (Py_ssize_t i = 0; i < nodes; i++) {
            D[cell[i]] += qweight[i] * qlag[i];
        }
        /* new[i] from x[i - 1]: written from the end so that x can hold it in place */
        for (Py_ssize_t i = m - 1; i >= 1; i--) {
            double inner = Ax0[i - 1] + Apred[i];
            double v = x[i - 1] + half_dt * inner;
            x[i] = v + D[i];
        }
        x[0] = U;
        ypad[pad + j + 1] = x[m - 1];
    }
    ret = PyLong_FromSsize_t(j);
done:
    PyMem_Free(work);
    for (int k = 0; k < got; k++) {
        PyBuffer_Release(&b[k]);
    }
    return ret;
}

static PyMethodDef methods[] = {
    {"step", (PyCFunction)(void (*)(void))step, METH_FASTCALL,
     "step(x, pred, U, matvec, c, ypad, j, pad, substeps, dt, half_dt, d_i0, d_i1, d_w0, d_w1, d_zero, q_i0, q_i1, "
     "q_w0, q_w1, q_zero, q_weight, q_cell) -> j: substeps of the exact-transport plant (quadrature source), in "
     "place on x and ypad"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module_def = {
    PyModuleDef_HEAD_INIT, "plant_sim._characteristics_native",
    "One control period of the exact-transport plant in C (see the source's header).", -1, methods,
    NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC
PyInit__characteristics_native(void)
{
    return PyModule_Create(&module_def);
}

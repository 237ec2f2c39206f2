/* plant_sim._lockstep_native: the upwind plant node's lockstep step as one compiled call.
 *
 * Stepper(x, u, B, dtc, mu, substeps, before, norm_w, tau, head, run_id, versions, max_payload, period, steps,
 * bound, clock, wall) holds the plant's arrays (x and u written in place, as plant_sim._upwind_native.step writes them) and the
 * run's constants. Its advance(payload, k, rtt_ns, diverged, backend) does, for a Control payload, what the plant
 * node's full path does for it (services.schema.decode_control, PlantRun's lockstep apply, the upwind step, the
 * ||x|| check and services.schema.encode_state), in one call:
 *
 *   1. the payload must be a plain Control of at most ``max_payload`` bytes that decode_control accepts with the
 *      same values (services._wire_native's checks, native/wire.h) of run ``run_id``, from ``backend`` (a name the full path already accepted), and
 *      answering seq ``k``; for anything else advance returns None and has changed nothing (the full path then reads
 *      the payload again and applies it, or refuses it with its reason);
 *   2. ``substeps`` upwind substeps under U (native/upwind.h, the operations of UpwindPlant.step);
 *   3. ||x|| = sqrt(sum_i w_i x_i^2) summed as pide.sums.weighted_square_sum sums it, and whether the state is the
 *      run's last: seq k + 1 = ``steps``, ``diverged`` already, or ||x|| not within ``bound`` (NaN included);
 *   4. the State of seq k + 1 at t = (k + 1) ``period``, stamped with ``clock()`` and ``wall()`` read after the
 *      step, u_applied = U, last_rtt_ns = ``rtt_ns``, attempt 0, written as encode_state writes it (native/wire.h).
 *
 * It returns (U, gain_solve_ns, x_norm, final, state_payload, send_mono_ns). The tests hold it to the full path bit
 * for bit: the same states, the same trajectory (tests/test_lockstep_lane.py). Compiled with -ffp-contract=off.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <string.h>

#include "buffers.h"
#include "pairwise.h"
#include "upwind.h"
#include "wire.h"

#define MAX_NODES 4096    /* m = n + 1 (the scenario's bound on n is far below) */

typedef struct {
    PyObject_HEAD
    Py_buffer x, u, B, dtc, mu, w, tau;
    int held;              /* buffers acquired (all seven) */
    long substeps;
    int before;
    Py_ssize_t m;
    PyObject *head;        /* bytes: the State's run id and schema version, encoded */
    PyObject *run_id;      /* bytes: the run id in UTF-8 */
    unsigned long versions;
    Py_ssize_t max_payload;    /* the largest Control the full path reads [bytes] */
    double period, bound;
    long long steps;
    PyObject *clock, *wall;
} Stepper;

static void
release(Stepper *self)
{
    if (self->held) {
        PyBuffer_Release(&self->x);
        PyBuffer_Release(&self->u);
        PyBuffer_Release(&self->B);
        PyBuffer_Release(&self->dtc);
        PyBuffer_Release(&self->mu);
        PyBuffer_Release(&self->w);
        PyBuffer_Release(&self->tau);
        self->held = 0;
    }
}

static void
Stepper_dealloc(Stepper *self)
{
    release(self);
    Py_XDECREF(self->head);
    Py_XDECREF(self->run_id);
    Py_XDECREF(self->clock);
    Py_XDECREF(self->wall);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

static int
Stepper_init(Stepper *self, PyObject *args, PyObject *kwds)
{
    if (kwds != NULL && PyDict_GET_SIZE(kwds)) {
        PyErr_SetString(PyExc_TypeError, "Stepper takes no keyword arguments");
        return -1;
    }
    PyObject *arr[5], *w_obj, *tau_obj, *head, *run_id, *clock, *wall;
    long substeps;
    int before;
    unsigned long versions;
    Py_ssize_t max_payload;
    double period, bound;
    long long steps;
    if (!PyArg_ParseTuple(args, "OOOOOlpOOSUkndLdOO:Stepper", &arr[0], &arr[1], &arr[2], &arr[3], &arr[4],
                          &substeps, &before, &w_obj, &tau_obj, &head, &run_id, &versions, &max_payload, &period,
                          &steps, &bound, &clock, &wall)) {
        return -1;
    }
    if (self->held) {
        PyErr_SetString(PyExc_TypeError, "Stepper is initialised once");
        return -1;
    }
    Py_buffer *views[7] = {&self->x, &self->u, &self->B, &self->dtc, &self->mu, &self->w, &self->tau};
    PyObject *objs[7] = {arr[0], arr[1], arr[2], arr[3], arr[4], w_obj, tau_obj};
    for (int k = 0; k < 7; k++) {
        if (!pide_get_array(objs[k], 'd', -1, k < 2, 0, views[k])) {
            for (int j = 0; j < k; j++) {
                PyBuffer_Release(views[j]);
            }
            return -1;
        }
    }
    self->held = 1;
    Py_ssize_t m = self->x.len / 8, cells = m * m;
    if (m < 2 || m > MAX_NODES || self->u.len != 8 * cells || self->B.len != 8 * cells || self->dtc.len != 8 * m
        || self->mu.len != 8 * (cells - 1) || self->w.len != 8 * m || self->tau.len != 8 * m || substeps < 0
        || steps < 0 || !PyCallable_Check(clock) || !PyCallable_Check(wall)) {
        release(self);
        PyErr_Format(PyExc_ValueError, "Stepper: x of %zd values (2..%d) needs u and B of %zd, dtc, norm_w and tau "
                     "of %zd, mu of %zd, substeps >= 0, steps >= 0 and two callable clocks", m, MAX_NODES, cells, m,
                     cells - 1);
        return -1;
    }
    PyObject *utf8 = PyUnicode_AsUTF8String(run_id);
    if (utf8 == NULL) {
        release(self);
        return -1;
    }
    self->m = m;
    self->substeps = substeps;
    self->before = before;
    self->versions = versions;
    self->max_payload = max_payload;
    self->period = period;
    self->bound = bound;
    self->steps = steps;
    Py_INCREF(head);
    Py_INCREF(clock);
    Py_INCREF(wall);
    self->head = head;
    self->run_id = utf8;
    self->clock = clock;
    self->wall = wall;
    return 0;
}

static PyObject *
Stepper_advance(Stepper *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 5) {
        PyErr_SetString(PyExc_TypeError, "advance(payload, k, rtt_ns, diverged, backend)");
        return NULL;
    }
    if (!self->held) {
        PyErr_SetString(PyExc_ValueError, "advance: the Stepper was not initialised");
        return NULL;
    }
    PyObject *payload = args[0], *backend = args[4];
    long long k = PyLong_AsLongLong(args[1]);
    long long rtt = PyLong_AsLongLong(args[2]);
    int diverged = PyObject_IsTrue(args[3]);
    if ((k == -1 || rtt == -1) && PyErr_Occurred()) {
        return NULL;
    }
    if (diverged < 0) {
        return NULL;
    }
    /* 1. what the full path would apply, or None (nothing changed) */
    if (!PyBytes_CheckExact(payload) || PyBytes_GET_SIZE(payload) > self->max_payload
        || !PyUnicode_CheckExact(backend) || k < 0) {
        Py_RETURN_NONE;
    }
    pide_control c;
    if (!pide_read_control((const uint8_t *)PyBytes_AS_STRING(payload), PyBytes_GET_SIZE(payload), self->versions,
                           1, &c)) {
        Py_RETURN_NONE;
    }
    Py_ssize_t backend_len;
    const char *name = PyUnicode_AsUTF8AndSize(backend, &backend_len);
    if (name == NULL) {
        PyErr_Clear();
        Py_RETURN_NONE;
    }
    if (c.v[3] != (uint64_t)k || c.run_len != PyBytes_GET_SIZE(self->run_id)
        || (c.run_len && memcmp(c.run, PyBytes_AS_STRING(self->run_id), (size_t)c.run_len) != 0)
        || c.backend_len != backend_len || (backend_len && memcmp(c.backend, name, (size_t)backend_len) != 0)) {
        Py_RETURN_NONE;
    }
    double U = as_double(c.v[4]);
    int64_t gain_ns = (int64_t)c.v[12];
    Py_ssize_t m = self->m, head_len = PyBytes_GET_SIZE(self->head);
    double *x = self->x.buf, *u = self->u.buf;
    pide_state st = {k + 1, 0, 0, rtt, 0, (double)(k + 1) * self->period, 0.0, U, 0, 0,
                     self->tau.buf, x, m, u, 8 * m * m};
    /* the output first: past the step nothing may fail but the clocks (as on the full path) */
    PyObject *out = PyBytes_FromStringAndSize(NULL, pide_state_cap(head_len, &st));
    if (out == NULL) {
        return NULL;
    }
    /* 2. the step */
    double y[MAX_NODES];
    for (long s = 0; s < self->substeps; s++) {
        pide_upwind_substep(x, u, self->B.buf, self->dtc.buf, self->mu.buf, U, self->before, m, y);
    }
    /* 3. ||x|| (the squares first, as weighted_square_sum), and whether this is the last state */
    for (Py_ssize_t i = 0; i < m; i++) {
        y[i] = x[i] * x[i];
    }
    double xn = sqrt(pide_pairwise_dot(y, self->w.buf, m));
    st.final = k + 1 == self->steps || diverged || !(xn <= self->bound);
    /* 4. the State */
    st.mono = pide_read_clock(self->clock);
    if (st.mono < 0) {
        Py_DECREF(out);
        return NULL;
    }
    st.wall = pide_read_clock(self->wall);
    if (st.wall < 0) {
        Py_DECREF(out);
        return NULL;
    }
    uint8_t *start = (uint8_t *)PyBytes_AS_STRING(out);
    memcpy(start, PyBytes_AS_STRING(self->head), (size_t)head_len);
    uint8_t *end = pide_write_state(start + head_len, &st);
    if (_PyBytes_Resize(&out, (Py_ssize_t)(end - start)) < 0) {
        return NULL;
    }
    return Py_BuildValue("(dLdNNL)", U, (long long)gain_ns, xn, PyBool_FromLong(st.final), out,
                         (long long)st.mono);
}

static PyMethodDef Stepper_methods[] = {
    {"advance", (PyCFunction)(void (*)(void))Stepper_advance, METH_FASTCALL,
     "advance(payload, k, rtt_ns, diverged, backend) -> (U, gain_solve_ns, x_norm, final, state_payload, "
     "send_mono_ns) or None: apply a Control answering seq k and write the State of seq k + 1 (see the module "
     "header); None, with nothing changed, for a payload the full path must read"},
    {NULL, NULL, 0, NULL},
};

static PyTypeObject StepperType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "plant_sim._lockstep_native.Stepper",
    .tp_basicsize = sizeof(Stepper),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "Stepper(x, u, B, dtc, mu, substeps, before, norm_w, tau, head, run_id, versions, max_payload, "
              "period, steps, bound, clock, wall): the upwind plant node's lockstep step (see the module header)",
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)Stepper_init,
    .tp_dealloc = (destructor)Stepper_dealloc,
    .tp_methods = Stepper_methods,
};

static struct PyModuleDef module_def = {
    PyModuleDef_HEAD_INIT, "plant_sim._lockstep_native",
    "The upwind plant node's lockstep step in one compiled call (see the source's header).", -1, NULL,
    NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC
PyInit__lockstep_native(void)
{
    if (PyType_Ready(&StepperType) < 0) {
        return NULL;
    }
    PyObject *mod = PyModule_Create(&module_def);
    if (mod == NULL) {
        return NULL;
    }
    Py_INCREF(&StepperType);
    if (PyModule_AddObject(mod, "Stepper", (PyObject *)&StepperType) < 0) {
        Py_DECREF(&StepperType);
        Py_DECREF(mod);
        return NULL;
    }
    return mod;
}

/* services._wire_native: the State and Control messages of pide's wire, read and written in C.
 *
 * The compiled half of services/schema.py's hot path. Each function does what the generated
 * protobuf code and schema.py's checks do together for the canonical message, and nothing more:
 *
 * - parse_state / parse_control return the decoded fields only when the payload is plain (every field
 *   at most once, with its declared wire type, no unknown field, varints that fit their field) and
 *   passes every check of decode_state / decode_control. Anything else returns None, and schema.py
 *   then takes its reference path (the generated parser and the checks in Python), which decodes the
 *   unusual message or raises the error that names what is wrong. So the fast path can refuse a valid
 *   message (it is then read the slow way) but never accepts one the reference refuses.
 * - pack_state / pack_control write the bytes the reference writes (fields in number order, proto3
 *   defaults omitted, -0.0 written), or return None for an argument they do not take (a list, a
 *   float32 array, a negative seq, an int beyond 64 bits), which the reference then handles or refuses.
 *
 * The tests hold every function to its reference bit for bit (tests/test_wire_native.py).
 * Little-endian hosts only, as the wire's float64 arrays are little-endian.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <string.h>
#include <time.h>

#include "buffers.h"
#include "pairwise.h"
#include "wire.h"      /* the reading and writing helpers, shared with plant_sim._lockstep_native */

/* ------------------------------------------------------------------------------------------ arguments */

/* the str of a string field: ``expected`` itself when the bytes are its UTF-8, NULL (no error set)
 * when they differ from it or are not valid UTF-8 */
static PyObject *
string_field(const uint8_t *data, Py_ssize_t len, PyObject *expected)
{
    if (expected != Py_None) {
        Py_ssize_t elen;
        const char *e = PyUnicode_AsUTF8AndSize(expected, &elen);
        if (e == NULL) {
            PyErr_Clear();
            return NULL;
        }
        if (elen != len || memcmp(e, data, (size_t)len) != 0) {
            return NULL;
        }
        Py_INCREF(expected);
        return expected;
    }
    PyObject *s = PyUnicode_DecodeUTF8((const char *)data, len, "strict");
    if (s == NULL) {
        PyErr_Clear();
    }
    return s;
}

/* a float64 array argument with ``ndim`` dimensions (shape checked by the caller); 0 (no error set) when it is
 * something else, which the caller leaves to the Python reference */
static int
vector_arg(PyObject *obj, int ndim, Py_buffer *view)
{
    return pide_get_array(obj, 'd', ndim, 0, 1, view);
}

static int
as_i64(PyObject *obj, int64_t *out)
{
    if (!PyLong_Check(obj)) {
        return 0;
    }
    int overflow;
    long long v = PyLong_AsLongLongAndOverflow(obj, &overflow);
    if (overflow || (v == -1 && PyErr_Occurred())) {
        PyErr_Clear();
        return 0;
    }
    *out = (int64_t)v;
    return 1;
}

static int
as_f64(PyObject *obj, double *out)
{
    if (PyFloat_Check(obj)) {
        *out = PyFloat_AS_DOUBLE(obj);
        return 1;
    }
    if (PyLong_Check(obj)) {
        double d = PyLong_AsDouble(obj);
        if (d == -1.0 && PyErr_Occurred()) {
            PyErr_Clear();
            return 0;
        }
        *out = d;
        return 1;
    }
    return 0;
}


/* ------------------------------------------------------------------------------------------ State */

/* wire types of pide.v1.State's fields 1..19 (pide.proto) */
static const signed char STATE_TYPES[20] = {
    -1,
    WT_VARINT,   /* 1 schema_version */
    WT_LEN,      /* 2 run_id */
    WT_VARINT,   /* 3 seq */
    WT_FIXED64,  /* 4 t */
    WT_VARINT,   /* 5 n */
    WT_LEN,      /* 6 tau */
    WT_LEN,      /* 7 x */
    WT_LEN,      /* 8 u */
    WT_LEN,      /* 9 u_shape (packed) */
    WT_VARINT,   /* 10 send_mono_ns */
    WT_VARINT,   /* 11 send_wall_ns */
    WT_FIXED64,  /* 12 u_applied */
    WT_FIXED64,  /* 13 x_rms */
    WT_VARINT,   /* 14 last_rtt_ns */
    WT_VARINT,   /* 15 final */
    WT_VARINT,   /* 16 attempt */
    WT_LEN,      /* 17 history */
    WT_FIXED64,  /* 18 history_dt */
    WT_FIXED64,  /* 19 history_t0 */
};

enum { FORM_ANY = 0, FORM_GRID = 1, FORM_HISTORY = 2 };

/* the instance-dict keys of a decoded State, in the order parse_state fills them (interned at import) */
#define STATE_KEYS 16
static const char *const STATE_KEY_NAMES[STATE_KEYS] = {
    "run_id", "seq", "t", "n", "buffer", "is_history", "send_mono_ns", "send_wall_ns", "u_applied", "x_rms",
    "last_rtt_ns", "final", "attempt", "history_dt", "schema_version", "tau_bytes",
};
static PyObject *state_keys[STATE_KEYS];
static PyObject *key_u, *key_xu, *key_history;

/* sum_i w[i] * v[at + i] over the float64 values v of ``buf`` (``count`` of them), pairwise as pide.sums; 0 when
 * w is not a float64 vector, the values do not reach, or they are not 8-byte aligned (the caller then leaves the
 * sum to the law) */
static int
dot_at(PyObject *w_obj, Py_ssize_t at, const char *buf, Py_ssize_t count, double *out)
{
    Py_buffer w;
    if (!pide_get_array(w_obj, 'd', 1, 0, 1, &w)) {
        return 0;
    }
    Py_ssize_t k = w.len / 8;
    const char *v = buf + 8 * at;
    int ok = at >= 0 && at <= count - k && ((uintptr_t)v & 7) == 0;
    if (ok) {
        *out = pide_pairwise_dot((const double *)w.buf, (const double *)v, k);
    }
    PyBuffer_Release(&w);
    return ok;
}

static int64_t
monotonic_ns(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (int64_t)ts.tv_sec * 1000000000 + ts.tv_nsec;
}

/* what a plain State holds (see read_state) */
typedef struct {
    uint64_t sv, seq, nn, mono, wall, rtt, fin, attempt;
    double t, u_applied, x_rms, hdt;
    const uint8_t *run, *tau, *x, *delay;
    Py_ssize_t run_len, m, delay_len;
    int is_history;
} state_view;

/* 1 when the payload is a plain State that passes decode_state's checks (of n ``want_n``, -1: any; of the delay
 * state's ``form``, with ``want_hist_len`` samples ``want_hist_dt`` apart for FORM_HISTORY; of a schema version in
 * ``versions``), its fields in ``s``; 0 for anything else. The run id is the caller's to check. */
static int
read_state(const uint8_t *data, Py_ssize_t len, long want_n, long form, long want_hist_len, double want_hist_dt,
           unsigned long versions, state_view *s)
{
    reader r = {data, data + len};
    uint64_t seen = 0, sv = 0, seq = 0, nn = 0, mono = 0, wall = 0, rtt = 0, fin = 0, attempt = 0;
    uint64_t t_bits = 0, ua_bits = 0, rms_bits = 0, hdt_bits = 0, ht0_bits = 0;
    const uint8_t *run = NULL, *tau = NULL, *x = NULL, *u = NULL, *shape = NULL, *hist = NULL;
    Py_ssize_t run_len = 0, tau_len = 0, x_len = 0, u_len = 0, shape_len = 0, hist_len = 0;
    field f = {0, 0, NULL, 0};
    int got;
    while ((got = next_field(&r, STATE_TYPES, 20, &seen, &f)) == 1) {
        switch (f.number) {
        case 1: sv = f.value; break;
        case 2: run = f.data; run_len = f.len; break;
        case 3: seq = f.value; break;
        case 4: t_bits = f.value; break;
        case 5: nn = f.value; break;
        case 6: tau = f.data; tau_len = f.len; break;
        case 7: x = f.data; x_len = f.len; break;
        case 8: u = f.data; u_len = f.len; break;
        case 9: shape = f.data; shape_len = f.len; break;
        case 10: mono = f.value; break;
        case 11: wall = f.value; break;
        case 12: ua_bits = f.value; break;
        case 13: rms_bits = f.value; break;
        case 14: rtt = f.value; break;
        case 15: fin = f.value; break;
        case 16: attempt = f.value; break;
        case 17: hist = f.data; hist_len = f.len; break;
        case 18: hdt_bits = f.value; break;
        case 19: ht0_bits = f.value; break;
        }
    }
    if (got < 0 || sv > 0xFFFFFFFFu || nn > 0xFFFFFFFFu || attempt > 0xFFFFFFFFu || fin > 1) {
        return 0;
    }
    /* the checks of decode_state, in its order */
    if (sv >= 8 * sizeof(unsigned long) || !((versions >> sv) & 1) || nn < 1 || (want_n >= 0 && nn != (uint64_t)want_n)
        || nn > 1000000) {
        return 0;
    }
    Py_ssize_t m = (Py_ssize_t)nn + 1;
    if (tau_len != 8 * m || x_len != 8 * m) {
        return 0;
    }
    double t = as_double(t_bits), u_applied = as_double(ua_bits), x_rms = as_double(rms_bits);
    double hdt = as_double(hdt_bits), ht0 = as_double(ht0_bits);
    const uint8_t *delay;
    Py_ssize_t delay_len;
    int is_history = hist_len > 0;
    if (is_history) {
        if (u_len || shape_len || (hist_len & 7) || hist_len < 16 || !(isfinite(hdt) && hdt > 0)) {
            return 0;
        }
        if (form == FORM_GRID
            || (form == FORM_HISTORY && (hist_len != 8 * want_hist_len || hdt != want_hist_dt))) {
            return 0;
        }
        if (!isfinite(ht0)) {
            return 0;
        }
        delay = hist;
        delay_len = hist_len;
    }
    else {
        if (u_len != 8 * m * m || form == FORM_HISTORY) {
            return 0;
        }
        /* u_shape: exactly the two packed varints m, m */
        reader sr = {shape, shape + shape_len};
        uint64_t d0, d1;
        if (shape == NULL || !read_varint(&sr, &d0) || !read_varint(&sr, &d1) || sr.p != sr.end
            || d0 != (uint64_t)m || d1 != (uint64_t)m) {
            return 0;
        }
        delay = u;
        delay_len = u_len;
    }
    if (!isfinite(t) || !isfinite(u_applied) || !isfinite(x_rms) || (int64_t)mono < 0 || (int64_t)wall < 0
        || (int64_t)rtt < -1) {
        return 0;
    }
    if (!all_finite(tau, m) || !all_finite(x, m) || !all_finite(delay, delay_len / 8)) {
        return 0;
    }
    s->sv = sv;
    s->seq = seq;
    s->nn = nn;
    s->mono = mono;
    s->wall = wall;
    s->rtt = rtt;
    s->fin = fin;
    s->attempt = attempt;
    s->t = t;
    s->u_applied = u_applied;
    s->x_rms = x_rms;
    s->hdt = hdt;
    s->run = run ? run : (const uint8_t *)"";
    s->run_len = run_len;
    s->tau = tau;
    s->x = x;
    s->delay = delay;
    s->m = m;
    s->delay_len = delay_len;
    s->is_history = is_history;
    return 1;
}

static PyObject *
parse_state(PyObject *module, PyObject *const *args, Py_ssize_t nargs)
{
    (void)module;
    if (nargs != 7 && nargs != 12) {
        PyErr_SetString(PyExc_TypeError, "parse_state(payload, run_id, n, form, history_len, history_dt, versions"
                        "[, tau, w1, at1, w2, at2])");
        return NULL;
    }
    if (!PyBytes_CheckExact(args[0])) {
        Py_RETURN_NONE;
    }
    PyObject *want_run = args[1];
    long want_n = PyLong_AsLong(args[2]);
    long form = PyLong_AsLong(args[3]);
    long want_hist_len = PyLong_AsLong(args[4]);
    double want_hist_dt = PyFloat_AsDouble(args[5]);
    unsigned long versions = PyLong_AsUnsignedLong(args[6]);
    if (PyErr_Occurred()) {
        return NULL;
    }

    state_view sv_;
    if (!read_state((const uint8_t *)PyBytes_AS_STRING(args[0]), PyBytes_GET_SIZE(args[0]), want_n, form,
                    want_hist_len, want_hist_dt, versions, &sv_)) {
        Py_RETURN_NONE;
    }
    const uint8_t *run = sv_.run, *tau = sv_.tau, *x = sv_.x, *delay = sv_.delay;
    Py_ssize_t run_len = sv_.run_len, m = sv_.m, delay_len = sv_.delay_len;
    uint64_t sv = sv_.sv, seq = sv_.seq, nn = sv_.nn, mono = sv_.mono, wall = sv_.wall, rtt = sv_.rtt;
    uint64_t fin = sv_.fin, attempt = sv_.attempt;
    double t = sv_.t, u_applied = sv_.u_applied, x_rms = sv_.x_rms, hdt = sv_.hdt;
    int is_history = sv_.is_history;
    PyObject *run_id = string_field(run, run_len, want_run);
    if (run_id == NULL) {
        Py_RETURN_NONE;
    }
    /* tau, x and the delay state as one buffer (the reader's float64 views share it) */
    PyObject *every = PyBytes_FromStringAndSize(NULL, 16 * m + delay_len);
    if (every == NULL) {
        Py_DECREF(run_id);
        return NULL;
    }
    char *dst = PyBytes_AS_STRING(every);
    memcpy(dst, tau, (size_t)(8 * m));
    memcpy(dst + 8 * m, x, (size_t)(8 * m));
    memcpy(dst + 16 * m, delay, (size_t)delay_len);

    /* the fields as the instance dict of a decoded State (services.schema._WireState) */
    PyObject *out = PyDict_New();
    if (out == NULL) {
        Py_DECREF(run_id);
        Py_DECREF(every);
        return NULL;
    }
    PyObject *values[STATE_KEYS] = {
        run_id,
        PyLong_FromUnsignedLongLong(seq),
        PyFloat_FromDouble(t),
        PyLong_FromUnsignedLongLong(nn),
        every,
        PyBool_FromLong(is_history),
        PyLong_FromLongLong((long long)(int64_t)mono),
        PyLong_FromLongLong((long long)(int64_t)wall),
        PyFloat_FromDouble(u_applied),
        PyFloat_FromDouble(x_rms),
        PyLong_FromLongLong((long long)(int64_t)rtt),
        PyBool_FromLong((long)fin),
        PyLong_FromUnsignedLongLong(attempt),
        PyFloat_FromDouble(hdt),
        PyLong_FromUnsignedLongLong(sv),
        PyBytes_FromStringAndSize((const char *)tau, 8 * m),
    };
    int failed = 0;
    for (int i = 0; i < STATE_KEYS; i++) {
        if (values[i] == NULL || PyDict_SetItem(out, state_keys[i], values[i]) < 0) {
            failed = 1;
        }
        Py_XDECREF(values[i]);
    }
    /* the delay state it does not carry */
    if (!failed) {
        if (is_history) {
            failed = PyDict_SetItem(out, key_u, Py_None) < 0 || PyDict_SetItem(out, key_xu, Py_None) < 0;
        }
        else {
            failed = PyDict_SetItem(out, key_history, Py_None) < 0;
        }
    }
    if (failed) {
        Py_DECREF(out);
        return NULL;
    }
    if (nargs == 7) {
        return out;
    }
    /* (fields, sum, ns): the law's sum when its weights are for this state's delay (their tau, byte for byte) and
     * fit its values, else (fields, None, 0) */
    double d1 = 0.0, d2 = 0.0;
    int64_t t0 = 0, t1 = 0;
    int ok = 0;
    if (PyBytes_CheckExact(args[7]) && PyBytes_GET_SIZE(args[7]) == 8 * m
        && memcmp(PyBytes_AS_STRING(args[7]), tau, (size_t)(8 * m)) == 0) {
        Py_ssize_t a1 = PyLong_AsSsize_t(args[9]), a2 = PyLong_AsSsize_t(args[11]);
        if (PyErr_Occurred()) {
            Py_DECREF(out);
            return NULL;
        }
        Py_ssize_t count = 2 * m + delay_len / 8;
        t0 = monotonic_ns();
        ok = dot_at(args[8], a1, dst, count, &d1) && (args[10] == Py_None || dot_at(args[10], a2, dst, count, &d2));
        t1 = monotonic_ns();
    }
    if (!ok) {
        return Py_BuildValue("(NOi)", out, Py_None, 0);
    }
    /* Python's weighted_sum(w1, ...) [+ weighted_sum(w2, ...)]: one rounding per addition, as there */
    return Py_BuildValue("(NdL)", out, args[10] == Py_None ? d1 : d1 + d2, (long long)(t1 - t0 > 0 ? t1 - t0 : 1));
}

static PyObject *
pack_state(PyObject *module, PyObject *const *args, Py_ssize_t nargs)
{
    (void)module;
    if (nargs != 14) {
        PyErr_SetString(PyExc_TypeError, "pack_state(head, seq, t, tau, x, u, history, history_dt, send_mono_ns, "
                                         "send_wall_ns, u_applied, last_rtt_ns, final, attempt)");
        return NULL;
    }
    PyObject *head = args[0];
    int64_t seq, mono, wall, rtt, attempt;
    double t, hdt, u_applied;
    if (!PyBytes_CheckExact(head) || !as_i64(args[1], &seq) || !as_f64(args[2], &t) || !as_f64(args[7], &hdt)
        || !as_i64(args[8], &mono) || !as_i64(args[9], &wall) || !as_f64(args[10], &u_applied)
        || !as_i64(args[11], &rtt) || !as_i64(args[13], &attempt) || !PyBool_Check(args[12])) {
        Py_RETURN_NONE;
    }
    if (seq < 0 || mono < 0 || wall < 0 || attempt < 0 || attempt > 0xFFFFFFFFLL) {
        Py_RETURN_NONE;
    }
    int final = args[12] == Py_True;
    Py_buffer tau, x, delay;
    if (!vector_arg(args[3], 1, &tau)) {
        Py_RETURN_NONE;
    }
    if (!vector_arg(args[4], 1, &x)) {
        PyBuffer_Release(&tau);
        Py_RETURN_NONE;
    }
    int is_history = args[6] != Py_None;
    Py_ssize_t m = x.len / 8;
    int ok = m >= 2 && tau.len == x.len;
    if (ok) {
        ok = is_history ? vector_arg(args[6], 1, &delay) : vector_arg(args[5], 2, &delay);
        if (ok) {
            ok = is_history ? delay.len >= 16
                            : (delay.shape[0] == m && delay.shape[1] == m);
            if (!ok) {
                PyBuffer_Release(&delay);
            }
        }
    }
    if (!ok) {
        PyBuffer_Release(&tau);
        PyBuffer_Release(&x);
        Py_RETURN_NONE;
    }
    pide_state st = {seq, mono, wall, rtt, attempt, t, hdt, u_applied, final, is_history,
                     (const double *)tau.buf, (const double *)x.buf, m, delay.buf, delay.len};
    Py_ssize_t head_len = PyBytes_GET_SIZE(head);
    PyObject *out = PyBytes_FromStringAndSize(NULL, pide_state_cap(head_len, &st));
    if (out == NULL) {
        PyBuffer_Release(&tau);
        PyBuffer_Release(&x);
        PyBuffer_Release(&delay);
        return NULL;
    }
    uint8_t *start = (uint8_t *)PyBytes_AS_STRING(out);
    memcpy(start, PyBytes_AS_STRING(head), (size_t)head_len);
    uint8_t *end = pide_write_state(start + head_len, &st);
    PyBuffer_Release(&tau);
    PyBuffer_Release(&x);
    PyBuffer_Release(&delay);
    if (_PyBytes_Resize(&out, (Py_ssize_t)(end - start)) < 0) {
        return NULL;
    }
    return out;
}

/* ------------------------------------------------------------------------------------------ Control */

/* the instance-dict keys of a services.schema.ControlData, in its field order (interned at import) */
#define CONTROL_KEYS 13
static const char *const CONTROL_KEY_NAMES[CONTROL_KEYS] = {
    "run_id", "seq", "u", "backend", "compute_ns", "send_mono_ns", "send_wall_ns", "state_send_mono_ns", "t",
    "shadow", "gain_solve_ns", "state_recv_mono_ns", "state_latency_ns",
};
static PyObject *control_keys[CONTROL_KEYS];

static PyObject *
parse_control(PyObject *module, PyObject *const *args, Py_ssize_t nargs)
{
    (void)module;
    if (nargs != 4) {
        PyErr_SetString(PyExc_TypeError, "parse_control(payload, run_id, require_finite, versions)");
        return NULL;
    }
    if (!PyBytes_CheckExact(args[0])) {
        Py_RETURN_NONE;
    }
    PyObject *want_run = args[1];
    int require_finite = PyObject_IsTrue(args[2]);
    unsigned long versions = PyLong_AsUnsignedLong(args[3]);
    if (require_finite < 0 || PyErr_Occurred()) {
        return NULL;
    }
    pide_control c;
    if (!pide_read_control((const uint8_t *)PyBytes_AS_STRING(args[0]), PyBytes_GET_SIZE(args[0]), versions,
                           require_finite, &c)) {
        Py_RETURN_NONE;
    }
    const uint64_t *v = c.v;
    const uint8_t *run = c.run, *backend = c.backend;
    Py_ssize_t run_len = c.run_len, backend_len = c.backend_len;
    double u = as_double(v[4]), t = as_double(v[10]);
    PyObject *run_id = string_field(run ? run : (const uint8_t *)"", run_len, want_run);
    if (run_id == NULL) {
        Py_RETURN_NONE;
    }
    PyObject *name = string_field(backend ? backend : (const uint8_t *)"", backend_len, Py_None);
    if (name == NULL) {
        Py_DECREF(run_id);
        Py_RETURN_NONE;
    }
    /* the fields as the instance dict of a services.schema.ControlData */
    PyObject *out = PyDict_New();
    if (out == NULL) {
        Py_DECREF(run_id);
        Py_DECREF(name);
        return NULL;
    }
    PyObject *values[CONTROL_KEYS] = {
        run_id,
        PyLong_FromUnsignedLongLong(v[3]),
        PyFloat_FromDouble(u),
        name,
        PyLong_FromLongLong((long long)(int64_t)v[6]),
        PyLong_FromLongLong((long long)(int64_t)v[7]),
        PyLong_FromLongLong((long long)(int64_t)v[8]),
        PyLong_FromLongLong((long long)(int64_t)v[9]),
        PyFloat_FromDouble(t),
        PyBool_FromLong((long)v[11]),
        PyLong_FromLongLong((long long)(int64_t)v[12]),
        PyLong_FromLongLong((long long)(int64_t)v[13]),
        PyLong_FromLongLong((long long)(int64_t)v[14]),
    };
    int failed = 0;
    for (int i = 0; i < CONTROL_KEYS; i++) {
        if (values[i] == NULL || PyDict_SetItem(out, control_keys[i], values[i]) < 0) {
            failed = 1;
        }
        Py_XDECREF(values[i]);
    }
    if (failed) {
        Py_DECREF(out);
        return NULL;
    }
    return out;
}

/* a Control's bytes, fields in number order (proto3 defaults omitted), as the generated serializer writes them */
static PyObject *
control_bytes(int64_t sv, const char *run, Py_ssize_t run_len, int64_t seq, double u, const char *backend,
              Py_ssize_t backend_len, int64_t compute, int64_t mono, int64_t wall, int64_t state_send, double t,
              int shadow, int64_t gain, int64_t recv, int64_t latency)
{
    Py_ssize_t cap = run_len + backend_len + 2 * 11 + 12 * 11 + 2 * 9;
    PyObject *out = PyBytes_FromStringAndSize(NULL, cap);
    if (out == NULL) {
        return NULL;
    }
    writer w = {(uint8_t *)PyBytes_AS_STRING(out)};
    put_varint_field(&w, 1, (uint64_t)sv);
    put_len_field(&w, 2, run, run_len);
    put_varint_field(&w, 3, (uint64_t)seq);
    put_double_field(&w, 4, u);
    put_len_field(&w, 5, backend, backend_len);
    put_varint_field(&w, 6, (uint64_t)compute);
    put_varint_field(&w, 7, (uint64_t)mono);
    put_varint_field(&w, 8, (uint64_t)wall);
    put_varint_field(&w, 9, (uint64_t)state_send);
    put_double_field(&w, 10, t);
    put_varint_field(&w, 11, (uint64_t)(shadow != 0));
    put_varint_field(&w, 12, (uint64_t)gain);
    put_varint_field(&w, 13, (uint64_t)recv);
    put_varint_field(&w, 14, (uint64_t)latency);
    Py_ssize_t size = (Py_ssize_t)(w.p - (uint8_t *)PyBytes_AS_STRING(out));
    if (_PyBytes_Resize(&out, size) < 0) {
        return NULL;
    }
    return out;
}

static PyObject *
pack_control(PyObject *module, PyObject *const *args, Py_ssize_t nargs)
{
    (void)module;
    if (nargs != 14) {
        PyErr_SetString(PyExc_TypeError, "pack_control(schema_version, run_id, seq, u, backend, compute_ns, "
                                         "send_mono_ns, send_wall_ns, state_send_mono_ns, t, shadow, "
                                         "gain_solve_ns, state_recv_mono_ns, state_latency_ns)");
        return NULL;
    }
    int64_t sv, seq, compute, mono, wall, state_send, gain, recv, latency;
    double u, t;
    if (!as_i64(args[0], &sv) || !PyUnicode_CheckExact(args[1]) || !as_i64(args[2], &seq) || !as_f64(args[3], &u)
        || !PyUnicode_CheckExact(args[4]) || !as_i64(args[5], &compute) || !as_i64(args[6], &mono)
        || !as_i64(args[7], &wall) || !as_i64(args[8], &state_send) || !as_f64(args[9], &t)
        || !PyBool_Check(args[10]) || !as_i64(args[11], &gain) || !as_i64(args[12], &recv)
        || !as_i64(args[13], &latency) || seq < 0 || sv < 0 || sv > 0xFFFFFFFFLL) {
        Py_RETURN_NONE;
    }
    Py_ssize_t run_len, backend_len;
    const char *run = PyUnicode_AsUTF8AndSize(args[1], &run_len);
    const char *backend = run ? PyUnicode_AsUTF8AndSize(args[4], &backend_len) : NULL;
    if (backend == NULL) {
        PyErr_Clear();     /* a lone surrogate: the reference refuses it */
        Py_RETURN_NONE;
    }
    return control_bytes(sv, run, run_len, seq, u, backend, backend_len, compute, mono, wall, state_send, t,
                         args[10] == Py_True, gain, recv, latency);
}

/* ------------------------------------------------------------------------------------------ a State answered */

/* answer_state(payload, run_id, n, form, history_len, history_dt, versions, tau, w1, at1, w2, at2, schema_version,
 * backend, recv_mono_ns, clock, wall) -> (seq, attempt, t, send_mono_ns, final, U, sum_ns, control) or None
 *
 * parse_state's 12-argument form for a caller that answers the state with the sum alone (the controller's express
 * lane): the same checks, the sum over the same values, but no decoded fields are built; instead the Control
 * answering the state with U = the sum is written as encode_control writes it (compute_ns = the sum's ns, send
 * times read from ``clock`` and ``wall`` after the sum, state_recv_mono_ns = ``recv_mono_ns``). None, for the
 * caller's full path, wherever parse_state would not give a finite sum: a payload it leaves to the reference, a
 * state of another run or delay, weights that do not fit, a sum that is not finite. */
static PyObject *
answer_state(PyObject *module, PyObject *const *args, Py_ssize_t nargs)
{
    (void)module;
    if (nargs != 17) {
        PyErr_SetString(PyExc_TypeError, "answer_state(payload, run_id, n, form, history_len, history_dt, versions, "
                        "tau, w1, at1, w2, at2, schema_version, backend, recv_mono_ns, clock, wall)");
        return NULL;
    }
    if (!PyBytes_CheckExact(args[0]) || !PyUnicode_CheckExact(args[1]) || !PyBytes_CheckExact(args[7])
        || !PyUnicode_CheckExact(args[13])) {
        Py_RETURN_NONE;
    }
    long want_n = PyLong_AsLong(args[2]);
    long form = PyLong_AsLong(args[3]);
    long want_hist_len = PyLong_AsLong(args[4]);
    double want_hist_dt = PyFloat_AsDouble(args[5]);
    unsigned long versions = PyLong_AsUnsignedLong(args[6]);
    Py_ssize_t a1 = PyLong_AsSsize_t(args[9]), a2 = PyLong_AsSsize_t(args[11]);
    long long sv = PyLong_AsLongLong(args[12]), recv = PyLong_AsLongLong(args[14]);
    if (PyErr_Occurred()) {
        return NULL;
    }
    if (sv < 0 || sv > 0xFFFFFFFFLL || recv < 0) {
        Py_RETURN_NONE;
    }
    state_view st;
    if (!read_state((const uint8_t *)PyBytes_AS_STRING(args[0]), PyBytes_GET_SIZE(args[0]), want_n, form,
                    want_hist_len, want_hist_dt, versions, &st)) {
        Py_RETURN_NONE;
    }
    Py_ssize_t run_len, backend_len, m = st.m;
    const char *run = PyUnicode_AsUTF8AndSize(args[1], &run_len);
    const char *backend = run ? PyUnicode_AsUTF8AndSize(args[13], &backend_len) : NULL;
    if (backend == NULL) {
        PyErr_Clear();
        Py_RETURN_NONE;
    }
    if (st.run_len != run_len || memcmp(st.run, run, (size_t)run_len) != 0 || PyBytes_GET_SIZE(args[7]) != 8 * m
        || memcmp(PyBytes_AS_STRING(args[7]), st.tau, (size_t)(8 * m)) != 0) {
        Py_RETURN_NONE;
    }
    /* the values tau, x, delay state, aligned and in one piece (as parse_state's buffer) */
    Py_ssize_t count = 2 * m + st.delay_len / 8;
    double v_buf[4096];
    double *v = count <= 4096 ? v_buf : PyMem_Malloc((size_t)count * sizeof(double));
    if (v == NULL) {
        return PyErr_NoMemory();
    }
    memcpy(v, st.tau, (size_t)(8 * m));
    memcpy(v + m, st.x, (size_t)(8 * m));
    memcpy(v + 2 * m, st.delay, (size_t)st.delay_len);
    double d1 = 0.0, d2 = 0.0;
    int64_t t0 = monotonic_ns();
    int ok = dot_at(args[8], a1, (const char *)v, count, &d1)
             && (args[10] == Py_None || dot_at(args[10], a2, (const char *)v, count, &d2));
    int64_t t1 = monotonic_ns();
    if (v != v_buf) {
        PyMem_Free(v);
    }
    double U = args[10] == Py_None ? d1 : d1 + d2;    /* one rounding per addition, as weighted_sum's */
    if (!ok || !isfinite(U)) {
        Py_RETURN_NONE;
    }
    int64_t sum_ns = t1 - t0 > 0 ? t1 - t0 : 1;
    int64_t mono = pide_read_clock(args[15]);
    int64_t wall = mono < 0 ? -1 : pide_read_clock(args[16]);
    if (wall < 0) {
        return NULL;
    }
    int64_t state_send = (int64_t)st.mono;
    int64_t latency = recv && state_send ? recv - state_send : 0;
    PyObject *control = control_bytes(sv, run, run_len, (int64_t)st.seq, U, backend, backend_len, sum_ns, mono, wall,
                                      state_send, st.t, 0, 0, recv, latency);
    if (control == NULL) {
        return NULL;
    }
    return Py_BuildValue("(KKdLNdLN)", (unsigned long long)st.seq, (unsigned long long)st.attempt, st.t,
                         (long long)state_send, PyBool_FromLong((long)st.fin), U, (long long)sum_ns, control);
}

/* ------------------------------------------------------------------------------------------ module */

static PyMethodDef methods[] = {
    {"parse_state", (PyCFunction)(void (*)(void))parse_state, METH_FASTCALL,
     "parse_state(payload, run_id, n, form, history_len, history_dt, versions) -> tuple or None\n\n"
     "The fields of a plain, valid State as a dict (run_id, seq, t, n, send_mono_ns, ..., schema_version; "
     "buffer: tau, x and the delay state's float64 bytes in one bytes object; tau_bytes; is_history, history_dt; "
     "u and xu or history None); None for anything else.\n\n"
     "parse_state(..., versions, tau, w1, at1, w2, at2) -> (dict, sum, ns) or None: also, when tau (bytes) is the "
     "state's tau byte for byte, sum = weighted_sum(w1, buffer, at1) [+ weighted_sum(w2, buffer, at2) unless w2 is "
     "None] and the monotonic ns it took; (dict, None, 0) when the weights are for another tau or do not fit."},
    {"pack_state", (PyCFunction)(void (*)(void))pack_state, METH_FASTCALL,
     "pack_state(head, seq, t, tau, x, u, history, history_dt, send_mono_ns, send_wall_ns, u_applied, "
     "last_rtt_ns, final, attempt) -> bytes or None"},
    {"parse_control", (PyCFunction)(void (*)(void))parse_control, METH_FASTCALL,
     "parse_control(payload, run_id, require_finite, versions) -> dict or None: the fields of a plain, valid "
     "Control (ControlData's instance dict); None for anything else"},
    {"answer_state", (PyCFunction)(void (*)(void))answer_state, METH_FASTCALL,
     "answer_state(payload, run_id, n, form, history_len, history_dt, versions, tau, w1, at1, w2, at2, "
     "schema_version, backend, recv_mono_ns, clock, wall) -> (seq, attempt, t, send_mono_ns, final, U, sum_ns, "
     "control) or None: a State summed as parse_state's 12-argument form sums it, and the Control answering it "
     "with U = the sum, encoded; None where that form would give no finite sum"},
    {"pack_control", (PyCFunction)(void (*)(void))pack_control, METH_FASTCALL,
     "pack_control(schema_version, run_id, seq, u, backend, compute_ns, send_mono_ns, send_wall_ns, "
     "state_send_mono_ns, t, shadow, gain_solve_ns, state_recv_mono_ns, state_latency_ns) -> bytes or None"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module_def = {
    PyModuleDef_HEAD_INIT, "services._wire_native",
    "pide's State and Control codec in C (the reference is services/schema.py; see the source's header).", -1,
    methods, NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC
PyInit__wire_native(void)
{
    for (int i = 0; i < STATE_KEYS; i++) {
        state_keys[i] = PyUnicode_InternFromString(STATE_KEY_NAMES[i]);
        if (state_keys[i] == NULL) {
            return NULL;
        }
    }
    for (int i = 0; i < CONTROL_KEYS; i++) {
        control_keys[i] = PyUnicode_InternFromString(CONTROL_KEY_NAMES[i]);
        if (control_keys[i] == NULL) {
            return NULL;
        }
    }
    key_u = PyUnicode_InternFromString("u");
    key_xu = PyUnicode_InternFromString("xu");
    key_history = PyUnicode_InternFromString("history");
    if (key_u == NULL || key_xu == NULL || key_history == NULL) {
        return NULL;
    }
    return PyModule_Create(&module_def);
}

/* The wire's reading and writing in C, shared by the modules that speak it: services._wire_native (the State and
 * Control codec) and plant_sim._lockstep_native (the plant's lockstep step). Header-only: each module compiles its
 * own copy of these static functions. What they must equal is the generated protobuf code and the checks of
 * services/schema.py (the module header of services/_wire_native.c says how).
 * Little-endian hosts only, as the wire's float64 arrays are little-endian.
 */
#ifndef PIDE_WIRE_H
#define PIDE_WIRE_H

#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <string.h>

#include "buffers.h"
#include "pairwise.h"

#if !defined(__BYTE_ORDER__) || __BYTE_ORDER__ != __ORDER_LITTLE_ENDIAN__
#error "pide's wire modules read float64 arrays in place: little-endian hosts only"
#endif

#define EXP_MASK 0x7FF0000000000000ULL

/* ------------------------------------------------------------------------------------------ reading */

typedef struct {
    const uint8_t *p;
    const uint8_t *end;
} reader;

/* one base-128 varint of at most 10 bytes whose value fits 64 bits; 0 when there is none */
static inline int
read_varint(reader *r, uint64_t *out)
{
    uint64_t v = 0;
    for (int i = 0; i < 10; i++) {
        if (r->p >= r->end) {
            return 0;
        }
        uint8_t b = *r->p++;
        if (i == 9 && b > 1) {
            return 0;
        }
        v |= (uint64_t)(b & 0x7F) << (7 * i);
        if (!(b & 0x80)) {
            *out = v;
            return 1;
        }
    }
    return 0;
}

static inline int
read_fixed64(reader *r, uint64_t *out)
{
    if (r->end - r->p < 8) {
        return 0;
    }
    memcpy(out, r->p, 8);
    r->p += 8;
    return 1;
}

static inline int
read_len(reader *r, const uint8_t **data, Py_ssize_t *len)
{
    uint64_t n;
    if (!read_varint(r, &n) || n > (uint64_t)(r->end - r->p)) {
        return 0;
    }
    *data = r->p;
    *len = (Py_ssize_t)n;
    r->p += n;
    return 1;
}

static inline double
as_double(uint64_t bits)
{
    double d;
    memcpy(&d, &bits, 8);
    return d;
}

static inline int
all_finite(const uint8_t *data, Py_ssize_t count)
{
    uint64_t bits;
    for (Py_ssize_t i = 0; i < count; i++) {
        memcpy(&bits, data + 8 * i, 8);
        if ((bits & EXP_MASK) == EXP_MASK) {
            return 0;
        }
    }
    return 1;
}

/* one field of a message: its number, wire type and value; 0 at the end or on what the fast path leaves */
typedef struct {
    uint32_t number;
    uint64_t value;          /* varint or fixed64 bits */
    const uint8_t *data;     /* length-delimited */
    Py_ssize_t len;
} field;

enum { WT_VARINT = 0, WT_FIXED64 = 1, WT_LEN = 2 };

/* the next field, checked against ``types`` (wire type per field number, -1: not a field of the message)
 * and against ``seen`` (each field once): 1 read, 0 at the end, -1 left to the reference */
static inline int
next_field(reader *r, const signed char *types, uint32_t count, uint64_t *seen, field *f)
{
    if (r->p >= r->end) {
        return 0;
    }
    uint64_t tag;
    if (!read_varint(r, &tag) || tag > 0xFFFFFFFFu) {
        return -1;
    }
    uint32_t number = (uint32_t)(tag >> 3), wt = (uint32_t)(tag & 7);
    if (number == 0 || number >= count || types[number] != (signed char)wt) {
        return -1;
    }
    uint64_t bit = 1ULL << number;
    if (*seen & bit) {
        return -1;
    }
    *seen |= bit;
    f->number = number;
    switch (wt) {
    case WT_VARINT:
        return read_varint(r, &f->value) ? 1 : -1;
    case WT_FIXED64:
        return read_fixed64(r, &f->value) ? 1 : -1;
    default:
        return read_len(r, &f->data, &f->len) ? 1 : -1;
    }
}

/* ------------------------------------------------------------------------------------------ writing */

typedef struct {
    uint8_t *p;
} writer;

static inline void
put_varint(writer *w, uint64_t v)
{
    while (v >= 0x80) {
        *w->p++ = (uint8_t)(v | 0x80);
        v >>= 7;
    }
    *w->p++ = (uint8_t)v;
}

static inline void
put_bytes(writer *w, const void *data, size_t len)
{
    memcpy(w->p, data, len);
    w->p += len;
}

/* a field's tag: number << 3 | wire type, as a varint */
static inline void
put_tag(writer *w, uint32_t number, uint32_t wt)
{
    put_varint(w, ((uint64_t)number << 3) | wt);
}

/* a varint field, omitted when 0 (proto3) */
static inline void
put_varint_field(writer *w, uint32_t number, uint64_t v)
{
    if (v) {
        put_tag(w, number, WT_VARINT);
        put_varint(w, v);
    }
}

/* a double field, omitted when its bits are those of +0.0 (-0.0 is written) */
static inline void
put_double_field(writer *w, uint32_t number, double d)
{
    uint64_t bits;
    memcpy(&bits, &d, 8);
    if (bits) {
        put_tag(w, number, WT_FIXED64);
        put_bytes(w, &bits, 8);
    }
}

static inline void
put_len_field(writer *w, uint32_t number, const void *data, Py_ssize_t len)
{
    if (len) {
        put_tag(w, number, WT_LEN);
        put_varint(w, (uint64_t)len);
        put_bytes(w, data, (size_t)len);
    }
}

/* sqrt(mean(x^2)) as schema._rms computes it (NumPy's pairwise sum; rescaled when the sum overflows) */
static double
rms(const double *x, Py_ssize_t m)
{
    double ss = pide_pairwise_dot(x, x, m);
    if (isfinite(ss)) {
        return sqrt(ss / (double)m);
    }
    double scale = 0.0;
    for (Py_ssize_t i = 0; i < m; i++) {
        double a = fabs(x[i]);
        if (isnan(a)) {
            return INFINITY;   /* NumPy's max propagates NaN, and the reference returns inf then */
        }
        if (a > scale) {
            scale = a;
        }
    }
    if (!isfinite(scale)) {
        return INFINITY;
    }
    double y_buf[256];
    double *y = m <= 256 ? y_buf : PyMem_Malloc((size_t)m * sizeof(double));
    if (y == NULL) {
        return NAN;
    }
    for (Py_ssize_t i = 0; i < m; i++) {
        y[i] = x[i] / scale;
    }
    double r = scale * sqrt(pide_pairwise_dot(y, y, m) / (double)m);
    if (y != y_buf) {
        PyMem_Free(y);
    }
    return r;
}

/* ------------------------------------------------------------------------------------------ Control */

/* wire types of pide.v1.Control's fields 1..14 */
static const signed char CONTROL_TYPES[15] = {
    -1,
    WT_VARINT,   /* 1 schema_version */
    WT_LEN,      /* 2 run_id */
    WT_VARINT,   /* 3 seq */
    WT_FIXED64,  /* 4 u */
    WT_LEN,      /* 5 backend */
    WT_VARINT,   /* 6 compute_ns */
    WT_VARINT,   /* 7 send_mono_ns */
    WT_VARINT,   /* 8 send_wall_ns */
    WT_VARINT,   /* 9 state_send_mono_ns */
    WT_FIXED64,  /* 10 t */
    WT_VARINT,   /* 11 shadow */
    WT_VARINT,   /* 12 gain_solve_ns */
    WT_VARINT,   /* 13 state_recv_mono_ns */
    WT_VARINT,   /* 14 state_latency_ns */
};

/* a clock's reading [ns] for a message's send time: ``clock()`` (the node's own, injected or the system's), a
 * non-negative int; -1 with an error set otherwise */
static int64_t
pide_read_clock(PyObject *clock)
{
    PyObject *r = PyObject_CallNoArgs(clock);
    if (r == NULL) {
        return -1;
    }
    long long v = PyLong_Check(r) ? PyLong_AsLongLong(r) : -1;
    Py_DECREF(r);
    if (v < 0 && !PyErr_Occurred()) {
        PyErr_SetString(PyExc_ValueError, "a clock gave no non-negative int of ns");
    }
    return v < 0 ? -1 : (int64_t)v;
}

/* ------------------------------------------------------------------------------------------ the two messages' cores */

/* the fields of a plain Control (see the module header of services/_wire_native.c): the varints and fixed64 bits by
 * field number, and where the run id and the backend name lie in the payload */
typedef struct {
    uint64_t v[15];
    const uint8_t *run, *backend;
    Py_ssize_t run_len, backend_len;
} pide_control;

/* 1 when the ``len`` bytes at ``data`` are a plain Control that passes decode_control's checks of its numbers (a
 * readable schema version in ``versions``, a finite t and, with ``require_finite``, a finite U, no negative time,
 * shadow 0 or 1); 0 for anything else. The run id and the backend name are the caller's to check. */
static int
pide_read_control(const uint8_t *data, Py_ssize_t len, unsigned long versions, int require_finite, pide_control *c)
{
    reader r = {data, data + len};
    uint64_t seen = 0;
    field f = {0, 0, NULL, 0};
    int got;
    memset(c, 0, sizeof(*c));
    while ((got = next_field(&r, CONTROL_TYPES, 15, &seen, &f)) == 1) {
        if (f.number == 2) {
            c->run = f.data;
            c->run_len = f.len;
        }
        else if (f.number == 5) {
            c->backend = f.data;
            c->backend_len = f.len;
        }
        else {
            c->v[f.number] = f.value;
        }
    }
    uint64_t sv = c->v[1];
    double u = as_double(c->v[4]), t = as_double(c->v[10]);
    if (got < 0 || sv > 0xFFFFFFFFu || c->v[11] > 1 || sv >= 8 * sizeof(unsigned long) || !((versions >> sv) & 1)
        || (require_finite && !isfinite(u)) || !isfinite(t)) {
        return 0;
    }
    /* compute_ns, send_mono_ns, send_wall_ns, state_send_mono_ns, gain_solve_ns, state_recv_mono_ns >= 0 */
    return !((int64_t)c->v[6] < 0 || (int64_t)c->v[7] < 0 || (int64_t)c->v[8] < 0 || (int64_t)c->v[9] < 0
             || (int64_t)c->v[12] < 0 || (int64_t)c->v[13] < 0);
}

/* a State's values (seq, t, ... as pack_state takes them; ``delay``: the grid u, m * m values, or the outlet history,
 * ``delay_len`` bytes) */
typedef struct {
    int64_t seq, mono, wall, rtt, attempt;
    double t, hdt, u_applied;
    int final, is_history;
    const double *tau, *x;
    Py_ssize_t m;
    const void *delay;
    Py_ssize_t delay_len;
} pide_state;

/* a bound on the size of a State with a head of ``head_len`` bytes [bytes] */
static inline Py_ssize_t
pide_state_cap(Py_ssize_t head_len, const pide_state *s)
{
    /* head + seq + t + n + tau + x + (u + u_shape | history) + the scalars */
    return head_len + 11 + 9 + 11 + 2 * (11 + 8 * s->m) + 11 + s->delay_len + 2 * 11 + 11 + 7 * 12 + 3 * 10;
}

/* the State after its head (run id and schema version, written by the caller), fields in number order as the
 * generated serializer writes them; returns the end of what was written */
static uint8_t *
pide_write_state(uint8_t *p, const pide_state *s)
{
    writer w = {p};
    Py_ssize_t m = s->m;
    put_varint_field(&w, 3, (uint64_t)s->seq);
    put_double_field(&w, 4, s->t);
    put_varint_field(&w, 5, (uint64_t)(m - 1));
    put_len_field(&w, 6, s->tau, 8 * m);
    put_len_field(&w, 7, s->x, 8 * m);
    if (!s->is_history) {
        put_len_field(&w, 8, s->delay, s->delay_len);
        uint8_t shape[22];
        writer sw = {shape};
        put_varint(&sw, (uint64_t)m);
        put_varint(&sw, (uint64_t)m);
        put_len_field(&w, 9, shape, sw.p - shape);
    }
    put_varint_field(&w, 10, (uint64_t)s->mono);
    put_varint_field(&w, 11, (uint64_t)s->wall);
    put_double_field(&w, 12, s->u_applied);
    put_double_field(&w, 13, rms(s->x, m));
    put_varint_field(&w, 14, (uint64_t)s->rtt);
    put_varint_field(&w, 15, (uint64_t)s->final);
    put_varint_field(&w, 16, (uint64_t)s->attempt);
    if (s->is_history) {
        Py_ssize_t H = s->delay_len / 8;
        put_len_field(&w, 17, s->delay, s->delay_len);
        put_double_field(&w, 18, s->hdt);
        put_double_field(&w, 19, s->t - (double)(H - 1) * s->hdt);
    }
    return w.p;
}

#endif

"""The fuzzing properties (hypothesis) of everything that parses input from the bus or from a file.

Every decoder of :mod:`services.schema`, the key layout of :mod:`services.keys`, the scenario
sections a RunMeta carries (:meth:`pide.scenario.Scenario.from_dict`) and the expression
language of :mod:`pide.expr` get random and mutated input. The contract checked for each: the
only exception is the module's own (``SchemaError``, ``ValueError`` for keys and scenarios,
``ExpressionError``) and anything accepted satisfies what the consumers rely on (sizes, finite
numbers, names that are key chunks, a float64 array of the broadcast shape). For protobuf
States the hand-written fast path and the generated parser must agree field by field.

Each property is a plain function ``check_<name>(value) -> outcome`` plus a strategy, listed in
:data:`PROPERTIES`; :func:`property_test` makes the hypothesis test of one. tests/test_fuzz.py runs
them with a fixed seed (``derandomize``) and a few thousand examples in all, and
``benchmarks/fuzz_long.py`` runs the same properties with many more examples and prints the outcome counts.
"""

from __future__ import annotations

import ast
import functools
import json
import math
import struct
import time
from collections.abc import Callable

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pide.expr import ARITY, FUNCTIONS, MAX_LENGTH, Expression, ExpressionError
from pide.scenario import Scenario
from pide_testkit import stamped
from services import keys, schema
from services import pide_pb2 as pb
from services.enums import LogLevel, NodeStatus, RunMode

#: longest random payload [bytes] and expression text [characters]: bounded, so nothing can hang
MAX_PAYLOAD = 600
MAX_TEXT = 300
#: one case of the expression parser (parse and evaluate) must take less than this [s] even on a busy machine
EXPR_CASE_LIMIT_S = 5.0

U64, I64_MIN, I64_MAX, U32 = (1 << 64) - 1, -(1 << 63), (1 << 63) - 1, (1 << 32) - 1

# ----------------------------------------------------------------------------- strategies

#: valid key chunks: letters, digits, '_', '.', '-' after a letter or digit (kind words excluded)
_chunk = st.builds(lambda a, b: a + b, st.sampled_from("aZ09"), st.text("az09_.-", max_size=5)).filter(
    lambda c: c not in keys.KIND_WORDS)
run_ids = st.lists(_chunk, min_size=1, max_size=3).map("/".join)
#: text that is often almost a name: the characters of names plus the ones that must be refused
_name_alphabet = st.sampled_from(list("aZ09_.-/*") + ["state", "end", "\n", " ", "\x00", "é", "**"])
name_like = st.one_of(run_ids, st.lists(_name_alphabet, max_size=12).map("".join), st.text(max_size=20))
floats = st.floats(allow_nan=True, allow_infinity=True, width=64)
_MOSTLY = st.integers(0, 3).map(bool)   # True 3 times in 4
small_n = st.integers(min_value=0, max_value=5)


@functools.lru_cache(maxsize=None)
def doubles(k: int) -> st.SearchStrategy[list[float]]:
    """``k`` float64 values: any bit pattern (NaN, inf, subnormal, -0.0 included), or one repeated value."""
    return st.one_of(st.binary(min_size=8 * k, max_size=8 * k).map(lambda b: np.frombuffer(b, "<f8").tolist()),
                     floats.map(lambda v: [v] * k), st.floats(-1e3, 1e3).map(lambda v: [v + i for i in range(k)]))


_VERSIONS = st.sampled_from([schema.SCHEMA_VERSION] * 3 + [0, 1, 7])
_U64S, _I64S = st.integers(0, U64), st.integers(I64_MIN, I64_MAX)
_SHORT_TEXT = st.text(max_size=10)
_ONE_IN_TEN = st.integers(0, 9)
_RANDOM_BYTES = st.binary(max_size=MAX_PAYLOAD)
_LEVELS = st.one_of(st.sampled_from([lv.value for lv in LogLevel]), _SHORT_TEXT)
_STATUSES = st.one_of(st.sampled_from([s.value for s in NodeStatus]), _SHORT_TEXT)
#: keys of NodeSummary.published: (of the summary's own run?, another run id, what follows the run)
_PUBLISHED = st.lists(st.tuples(st.booleans(), run_ids, st.sampled_from(
    ["state", "meta", "control", "event/x", "end/plant", "event/a b", "alive/x", "nokind", "", "state/extra"])),
    max_size=3)
_RUN_OR_NAME = st.one_of(run_ids, name_like)
_POSITIVE = st.one_of(st.floats(1e-4, 1e3), floats)
_VERSIONS_MAP = st.dictionaries(st.text(max_size=5), st.text(max_size=5), max_size=3)


def packed(fmt: str) -> st.SearchStrategy[tuple]:
    """A tuple of numbers read with ``struct.unpack(fmt)`` from random bytes: one draw for many fields."""
    return st.binary(min_size=struct.calcsize(fmt), max_size=struct.calcsize(fmt)).map(
        lambda b: struct.unpack(fmt, b))


#: State.seq, send_mono_ns, send_wall_ns, u_applied, x_rms, last_rtt_ns, attempt
_STATE_SCALARS = packed("<QqqddqI")
_STATE_VERSIONS = st.sampled_from([schema.SCHEMA_VERSION] * 12 + [0, 1, 3, U32])
_RUN_OR_TEXT = st.one_of(run_ids, st.text(max_size=12))
_U32S = st.integers(0, U32)
_SIZE_SLACK = st.integers(-3, 2)
_TIMES = st.one_of(st.floats(0, 1e4), floats)
_BAD_SHAPE = st.lists(_U32S, max_size=3)


@st.composite
def state_messages(draw) -> pb.State:
    """A ``pide.v1.State`` with random fields: mostly consistent sizes, sometimes not, any float."""
    n = draw(small_n)
    m = n + 1
    consistent = draw(_MOSTLY)

    def arr(size):
        return draw(doubles(size if consistent else max(0, size + draw(_SIZE_SLACK))))

    def raw(size):
        return _f64(arr(size)) if draw(_MOSTLY) else draw(st.binary(max_size=8 * size + 9))

    seq, mono, wall, u_applied, x_rms, rtt, attempt = draw(_STATE_SCALARS)
    msg = pb.State(
        schema_version=draw(_STATE_VERSIONS), run_id=draw(_RUN_OR_TEXT), seq=seq, t=draw(_TIMES),
        n=n if draw(_MOSTLY) else draw(_U32S), tau=raw(m), x=raw(m), send_mono_ns=mono, send_wall_ns=wall,
        u_applied=u_applied, x_rms=x_rms, last_rtt_ns=rtt, final=draw(st.booleans()), attempt=attempt,
    )
    form = draw(st.sampled_from(["grid", "grid", "history", "both"]))
    if form in ("grid", "both"):
        msg.u = raw(m * m)
        msg.u_shape.extend([m, m] if consistent else draw(_BAD_SHAPE))
    if form in ("history", "both"):
        msg.history = raw(draw(st.integers(0, 12)))
        msg.history_dt = draw(_POSITIVE)
        msg.history_t0 = draw(_TIMES)
    return msg


def _f64(values) -> bytes:
    return np.asarray(values, dtype="<f8").tobytes()


def _field_bytes(msg, name: str) -> bytes:
    """The encoding of one field of ``msg`` alone (empty when it holds the default)."""
    one = type(msg)()
    value = getattr(msg, name)
    if isinstance(value, (int, float, str, bool, bytes)):
        setattr(one, name, value)
    else:
        getattr(one, name).extend(value)
    return one.SerializeToString()


@st.composite
def reencoded_states(draw) -> tuple[pb.State, bytes]:
    """A State and another legal encoding of it: its fields in random order."""
    msg = draw(state_messages())
    parts = [_field_bytes(msg, fd.name) for fd in pb.State.DESCRIPTOR.fields]
    return msg, b"".join(draw(st.permutations(parts)))


_SMALL_VALUES = st.floats(-10, 10)
_SMALL_SEQ = st.integers(0, 1000)
_VALID_N = st.integers(1, 4)


def _valid_state_payload(draw) -> bytes:
    """A valid State from the project's own encoder (n = 1..4)."""
    m = draw(_VALID_N) + 1
    a = np.array(draw(st.lists(_SMALL_VALUES, min_size=m * m + 2 * m, max_size=m * m + 2 * m)))
    return stamped.encode_state(draw(run_ids), draw(_SMALL_SEQ), abs(a[0]), a[:m], a[m:2 * m], a[2 * m:].reshape(m, m),
                               final=draw(st.booleans()), attempt=draw(_SMALL_SEQ))


#: byte-level mutations: (operation, position, length, bytes); positions are taken modulo the payload's length
_MUTATIONS = st.lists(st.tuples(st.sampled_from(["flip", "set", "cut", "insert", "repeat", "truncate"]),
                                st.integers(0, 1 << 16), st.integers(1, 40), st.binary(min_size=1, max_size=12)),
                      min_size=1, max_size=4)
_SPECIAL_BYTES = (0x00, 0x7F, 0x80, 0xFF, 0x08, 0x0A, 0x12)


def mutate(base: bytes, ops) -> bytes:
    """``base`` with the mutations ``ops`` applied: bit flips, special bytes, cuts, insertions, repeats."""
    b = bytearray(base)
    for op, pos, length, extra in ops:
        if not b:
            b += extra
            continue
        i = pos % len(b)
        if op == "flip":
            b[i] ^= 1 << (length % 8)
        elif op == "set":
            b[i] = _SPECIAL_BYTES[length % len(_SPECIAL_BYTES)]
        elif op == "cut":
            del b[i:i + length]
        elif op == "insert":
            b[i:i] = extra
        elif op == "repeat":
            b[i:i] = b[i:i + length]
        else:
            del b[i:]
    return bytes(b[:MAX_PAYLOAD * 4])


_MUTATION_SETS = st.lists(_MUTATIONS, max_size=10)


def with_mutations(draw, payload: bytes) -> list[bytes]:
    """``payload`` and up to ten mutations of it (each example of a property decodes them all)."""
    return [payload] + [mutate(payload, ops) for ops in draw(_MUTATION_SETS)]


_STATE_PAYLOAD_KINDS = st.sampled_from(["random", "valid", "protobuf"])


@st.composite
def state_payloads(draw) -> list[bytes]:
    """Random bytes, or a valid State (from the project's encoder or a random protobuf one) and its mutations."""
    kind = draw(_STATE_PAYLOAD_KINDS)
    if kind == "random":
        return [draw(_RANDOM_BYTES)]
    base = _valid_state_payload(draw) if kind == "valid" else draw(state_messages()).SerializeToString()
    return with_mutations(draw, base)


def _json_texts() -> st.SearchStrategy[str]:
    """JSON-ish text: objects, other JSON values, broken JSON, numbers too long for int(), deep nesting."""
    leaves = st.one_of(st.none(), st.booleans(), st.integers(-10**6, 10**6), st.floats(allow_nan=False),
                       st.text(max_size=8))
    values = st.recursive(leaves, lambda c: st.one_of(st.lists(c, max_size=3),
                                                      st.dictionaries(st.text(max_size=6), c, max_size=3)),
                          max_leaves=10)
    return st.one_of(
        st.dictionaries(st.text(max_size=8), values, max_size=4).map(json.dumps),
        values.map(json.dumps),
        st.text(max_size=40),
        st.integers(4000, 6000).map(lambda k: '{"a": ' + "7" * k + "}"),
        st.integers(1, 3000).map(lambda k: "[" * k + "]" * k),
        st.just("{"), st.just(""), st.just('{"a": NaN}'),
    )


def _scenario_dicts() -> st.SearchStrategy[dict]:
    """Dicts shaped like ``Scenario.to_dict()`` with any section or value replaced by something else."""
    any_value = st.one_of(st.none(), st.booleans(), st.integers(-10, 10**6), floats, st.text(max_size=12),
                          st.lists(st.integers(), max_size=2), st.dictionaries(st.text(max_size=4), st.integers(),
                                                                                max_size=2))
    functions = st.fixed_dictionaries({}, optional={
        "c": st.one_of(st.just("20*(1-s)"), any_value), "f": st.one_of(st.just("5*cos(2*pi*s)"), any_value),
        "tau": st.one_of(st.just("0.5*exp(-1.6*s)"), any_value), "x0": st.one_of(st.just("1"), any_value)})
    grid = st.fixed_dictionaries({}, optional={"n": st.one_of(st.integers(-5, 1200), any_value)})
    time_ = st.fixed_dictionaries({}, optional={"T": st.one_of(st.sampled_from([0.05, 1.0]), any_value),
                                                "control_period": st.one_of(st.just(0.005), any_value)})
    plant = st.fixed_dictionaries({}, optional={
        "scheme": st.one_of(st.sampled_from(["upwind", "characteristics"]), any_value),
        "cells": st.one_of(st.integers(0, 400), any_value), "dt": st.one_of(st.none(), any_value),
        "sensor": st.one_of(st.sampled_from(["point", "average"]), any_value)})
    anything = st.fixed_dictionaries({}, optional={
        "name": st.one_of(st.text(max_size=8), any_value), "description": any_value,
        "functions": st.one_of(functions, any_value), "grid": st.one_of(grid, any_value),
        "time": st.one_of(time_, any_value), "plant": st.one_of(plant, any_value), "domain": any_value,
        "other": any_value})
    # a valid scenario (a short run of paper-d2) with up to two of its values replaced by anything
    base = Scenario.from_dict({"functions": {"c": "20*(1-s)", "f": "5*cos(2*pi*s) + 5*sin(2*pi*q)",
                                             "tau": "0.5*exp(-1.6*s)", "x0": "5*cos(4*arccos(s-0.2))"},
                               "grid": {"n": 8}, "time": {"T": 0.05}}).to_dict()
    leaves = [(sec, k) for sec, v in base.items() if isinstance(v, dict) for k in v] + [(k, None) for k in base]

    def replace(changes):
        d = json.loads(json.dumps(base))
        for i, value in changes:
            sec, k = leaves[i % len(leaves)]
            if k is None:
                d[sec] = value
            elif isinstance(d[sec], dict):   # (an earlier change may have replaced the whole section)
                d[sec][k] = value
        return d

    edited = st.lists(st.tuples(st.integers(0, 1000), any_value), max_size=2).map(replace)
    return st.one_of(edited, anything)


JSON_TEXTS = _json_texts()
SCENARIO_DICTS = _scenario_dicts()
MODES = st.one_of(st.sampled_from([m.value for m in RunMode]), st.text(max_size=10))


@st.composite
def meta_payloads(draw) -> list[bytes]:
    """A RunMeta with random fields (or its mutation, or random bytes)."""
    if draw(_ONE_IN_TEN) == 0:
        return [draw(_RANDOM_BYTES)]
    n = draw(small_n)
    k = n + 1 if draw(_MOSTLY) else draw(small_n)
    msg = pb.RunMeta(
        schema_version=draw(_VERSIONS), run_id=draw(_RUN_OR_NAME),
        scenario_json=draw(st.one_of(SCENARIO_DICTS.map(json.dumps), JSON_TEXTS)), n=n,
        s=draw(doubles(k)), r=draw(doubles(k)), control_period=draw(_POSITIVE), steps=draw(_U64S), mode=draw(MODES),
        rate_hz=draw(_POSITIVE), versions=draw(_VERSIONS_MAP), scheme="upwind", domain="D2", start_wall_ns=draw(_I64S))
    return with_mutations(draw, msg.SerializeToString())


@st.composite
def control_payloads(draw) -> list[bytes]:
    """A Control with random fields (or its mutation, or random bytes)."""
    if draw(_ONE_IN_TEN) == 0:
        return [draw(_RANDOM_BYTES)]
    seq, compute, mono, gain = draw(_CONTROL_SCALARS)
    msg = pb.Control(
        schema_version=draw(_VERSIONS), run_id=draw(_RUN_OR_NAME), seq=seq, u=draw(floats), backend=draw(_SHORT_TEXT),
        compute_ns=compute, send_mono_ns=mono, t=draw(floats), shadow=draw(st.booleans()), gain_solve_ns=gain)
    return with_mutations(draw, msg.SerializeToString())


_CONTROL_SCALARS = packed("<Qqqq")


@st.composite
def event_payloads(draw) -> list[bytes]:
    """An Event with random fields (or its mutation, or random bytes)."""
    if draw(_ONE_IN_TEN) == 0:
        return [draw(_RANDOM_BYTES)]
    msg = pb.Event(
        schema_version=draw(_VERSIONS), run_id=draw(_RUN_OR_NAME), node=draw(_RUN_OR_NAME), level=draw(_LEVELS),
        kind=draw(_SHORT_TEXT), text=draw(_SHORT_TEXT), seq=draw(_U64S), value=draw(floats),
        reason=draw(_SHORT_TEXT))
    return with_mutations(draw, msg.SerializeToString())


@st.composite
def summary_payloads(draw) -> list[bytes]:
    """A NodeSummary with random fields, published keys of its run or not (or its mutation, or random bytes)."""
    if draw(_ONE_IN_TEN) == 0:
        return [draw(_RANDOM_BYTES)]
    run = draw(_RUN_OR_NAME)
    published = {f"pide/{run if own else other}/{rest}".rstrip("/"): 1 for own, other, rest in draw(_PUBLISHED)}
    msg = pb.NodeSummary(
        schema_version=draw(_VERSIONS), run_id=run, node=draw(_RUN_OR_NAME), status=draw(_STATUSES),
        published=published, steps=draw(_U64S), final_x_norm=draw(floats), stats_json=draw(JSON_TEXTS),
        reason=draw(_SHORT_TEXT))
    return with_mutations(draw, msg.SerializeToString())


any_payload = st.tuples(st.one_of(st.sampled_from(sorted(schema.DECODERS)), st.text(max_size=16)),
                        st.one_of(state_payloads(), control_payloads(), meta_payloads(), event_payloads(),
                                  summary_payloads())).map(lambda c: [(c[0], p) for p in c[1]])

# --- expressions: random syntax trees (of allowed and forbidden nodes) and random text
_names = st.sampled_from(["s", "q", "pi", "e", "x", "t", "__import__", "open", "os", "np"])
_constants = st.one_of(st.integers(-10, 10), st.integers(10**300, 10**310), st.floats(), st.booleans(), st.none(),
                       st.text(max_size=3), st.complex_numbers(max_magnitude=5), st.just(10**400))
_binops = st.sampled_from([ast.Add, ast.Sub, ast.Mult, ast.Div, ast.Pow, ast.Mod, ast.FloorDiv, ast.MatMult,
                           ast.BitAnd, ast.BitOr, ast.BitXor, ast.LShift, ast.RShift])
_unops = st.sampled_from([ast.UAdd, ast.USub, ast.Not, ast.Invert])
_cmpops = st.sampled_from([ast.Lt, ast.LtE, ast.Gt, ast.GtE, ast.Eq, ast.NotEq, ast.Is, ast.In])
_funcs = st.sampled_from(["sin", "cos", "exp", "log", "sqrt", "abs", "arctan2", "where", "clip", "min", "max",
                          "heaviside", "minimum", "eval", "exec", "getattr", "print"])


def _extend(children):
    return st.one_of(
        st.builds(lambda a, op, b: ast.BinOp(a, op(), b), children, _binops, children),
        st.builds(lambda op, a: ast.UnaryOp(op(), a), _unops, children),
        st.builds(lambda a, ops, cs: ast.Compare(a, [o() for o in ops], cs[:len(ops)] + [ast.Constant(1)] *
                                                 max(0, len(ops) - len(cs))),
                  children, st.lists(_cmpops, min_size=1, max_size=2), st.lists(children, min_size=1, max_size=2)),
        st.builds(lambda f, args: ast.Call(ast.Name(f, ast.Load()), args, []), _funcs,
                  st.lists(children, max_size=4)),
        st.builds(lambda f, a: ast.Call(ast.Name(f, ast.Load()), [a], [ast.keyword("out", a)]), _funcs, children),
        st.builds(lambda a, nm: ast.Attribute(a, nm, ast.Load()), children, st.sampled_from(["real", "__class__"])),
        st.builds(lambda a, b: ast.Subscript(a, b, ast.Load()), children, children),
        st.builds(lambda a, b, c: ast.IfExp(a, b, c), children, children, children),
        st.builds(lambda a: ast.Lambda(ast.arguments([], [], None, [], [], None, []), a), children),
        st.builds(lambda xs: ast.Tuple(xs, ast.Load()), st.lists(children, max_size=3)),
        st.builds(lambda a, b: ast.BoolOp(ast.And(), [a, b]), children, children),
    )


def _extend_allowed(children):
    """Only what the language allows, with the right number of arguments: these trees parse and evaluate."""
    calls = st.sampled_from(sorted(ARITY)).flatmap(
        lambda f: st.lists(children, min_size=ARITY[f][0], max_size=ARITY[f][1]).map(
            lambda args: ast.Call(ast.Name(f, ast.Load()), args, [])))
    return st.one_of(
        st.builds(lambda a, op, b: ast.BinOp(a, op(), b), children,
                  st.sampled_from([ast.Add, ast.Sub, ast.Mult, ast.Div, ast.Pow, ast.Mod]), children),
        st.builds(lambda op, a: ast.UnaryOp(op(), a), st.sampled_from([ast.UAdd, ast.USub]), children),
        st.builds(lambda a, op, b: ast.Compare(a, [op()], [b]), children,
                  st.sampled_from([ast.Lt, ast.LtE, ast.Gt, ast.GtE, ast.Eq, ast.NotEq]), children),
        calls)


_allowed_leaves = st.one_of(st.builds(ast.Name, st.sampled_from(["s", "q", "pi", "e"]), st.just(ast.Load())),
                            st.builds(ast.Constant, st.one_of(st.integers(0, 10), st.floats(0, 1e3))))
expression_trees = st.one_of(
    st.recursive(_allowed_leaves, _extend_allowed, max_leaves=16),
    st.recursive(st.one_of(st.builds(ast.Name, _names, st.just(ast.Load())), st.builds(ast.Constant, _constants)),
                 _extend, max_leaves=24))
_expr_tokens = st.sampled_from(["s", "q", "pi", "e", "1", "0", "2.5", "1e308", "1e999", "(", ")", "+", "-", "*",
                                "/", "**", "%", "<", "==", "!=", ",", " ", "sin(", "exp(", "where(", "clip(", "max(",
                                "arctan2(", "lambda:", "[", "]", ".", "__class__", "import", "if", "else", "j", "'",
                                "\n", "\x00", "@", "//", "~", "not ", "and "])
expression_texts = st.one_of(
    st.lists(_expr_tokens, max_size=60).map("".join),
    st.text(max_size=MAX_TEXT),
    st.integers(0, 3).flatmap(lambda i: st.sampled_from(["(" * 150 + "s" + ")" * 150, "-" * 1990 + "s",
                                                          "s" + "**s" * 600, "1" * 1999, "s" * (MAX_LENGTH + 1)])),
)


# ----------------------------------------------------------------------------- checks
def _same(a, b) -> bool:
    """Equal values, bit for bit for floats (NaN equals NaN, -0.0 differs from 0.0)."""
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        a, b = np.asarray(a, dtype="<f8"), np.asarray(b, dtype="<f8")
        return a.shape == b.shape and a.tobytes() == b.tobytes()
    if isinstance(a, float) and isinstance(b, float):
        return struct.pack("<d", a) == struct.pack("<d", b)
    return a == b


def _check_valid_state(s: schema.StateData, run_id: str | None = None) -> None:
    m = s.n + 1
    assert s.n >= 1 and s.tau.shape == (m,) and s.x.shape == (m,)
    assert (s.u is None) != (s.history is None)           # exactly one delay state
    delay = s.u if s.u is not None else s.history.y
    assert s.u is None or s.u.shape == (m, m)
    assert s.history is None or (s.history.length >= 2 and math.isfinite(s.history.dt) and s.history.dt > 0)
    assert np.isfinite(s.tau).all() and np.isfinite(s.x).all() and np.isfinite(delay).all() and math.isfinite(s.t)
    assert math.isfinite(s.u_applied) and math.isfinite(s.x_rms)
    assert s.send_mono_ns >= 0 and s.send_wall_ns >= 0 and s.last_rtt_ns >= -1
    assert run_id is None or s.run_id == run_id
    assert 0 <= s.seq <= U64 and 0 <= s.attempt <= U32


def check_state_decoder_agrees_with_protobuf(msg: pb.State) -> str:
    """A State written by the generated encoder: decode_state accepts it exactly when its fields are valid, and
    then every field is the message's (the arrays bit for bit)."""
    return _state_outcome(msg.SerializeToString(), msg)


def _state_outcome(payload: bytes, msg: pb.State) -> str:
    try:
        s = schema.decode_state(payload)
    except schema.SchemaError as exc:
        return f"SchemaError: {exc.reason}"
    _check_valid_state(s)
    assert (s.run_id, s.seq, s.n, s.attempt, s.final) == (msg.run_id, msg.seq, msg.n, msg.attempt, msg.final)
    assert _same(s.x, np.frombuffer(msg.x, "<f8")) and _same(s.tau, np.frombuffer(msg.tau, "<f8"))
    if s.u is not None:
        assert _same(s.u.ravel(), np.frombuffer(msg.u, "<f8"))
    else:
        assert _same(s.history.y, np.frombuffer(msg.history, "<f8")) and s.history.dt == msg.history_dt
    # and the project's own encoder writes it back to a payload that decodes to the same state
    again = schema.decode_state(stamped.encode_state(s.run_id, s.seq, s.t, s.tau, s.x, s.delay, u_applied=s.u_applied,
                                                     last_rtt_ns=s.last_rtt_ns, send_mono_ns=s.send_mono_ns,
                                                     send_wall_ns=s.send_wall_ns, final=s.final, attempt=s.attempt))
    for name in ("run_id", "seq", "t", "n", "tau", "x", "send_mono_ns", "send_wall_ns", "u_applied",
                 "last_rtt_ns", "final", "attempt"):
        assert _same(getattr(again, name), getattr(s, name)), name
    assert _same(again.u if s.u is not None else again.history.y, s.u if s.u is not None else s.history.y)
    return "valid"


def check_state_any_encoding(case: tuple[pb.State, bytes]) -> str:
    """Another legal encoding of the same State (field order, unpacked arrays) decodes to the same result."""
    msg, payload = case
    return _state_outcome(payload, msg)


def check_state_bytes(payload: bytes) -> str:
    """Random or mutated bytes: SchemaError or a valid state."""
    try:
        s = schema.decode_state(payload, run_id=None)
    except schema.SchemaError as exc:
        return f"SchemaError: {exc.reason}"
    _check_valid_state(s)
    try:
        schema.decode_state(payload, run_id=s.run_id, n=s.n + 1)
    except schema.SchemaError as exc:
        assert exc.reason == "grid size"
    else:
        raise AssertionError("a state of another grid size was accepted")
    return "valid"


def check_control(payload: bytes) -> str:
    try:
        c = schema.decode_control(payload, run_id=None)
    except schema.SchemaError as exc:
        return f"SchemaError: {exc.reason}"
    assert math.isfinite(c.u) and 0 <= c.seq <= U64 and isinstance(c.backend, str)
    try:
        schema.decode_control(payload, run_id=c.run_id + "x")
    except schema.SchemaError as exc:
        assert exc.reason == "other run"
    else:
        raise AssertionError("a control of another run was accepted")
    return "valid"


def check_meta(payload: bytes) -> str:
    try:
        m = schema.decode_meta(payload)
    except schema.SchemaError as exc:
        return f"SchemaError: {exc.reason}"
    keys.check_run(m.run_id)
    assert isinstance(m.scenario, dict) and m.n >= 1 and m.s.shape == m.r.shape == (m.n + 1,)
    assert math.isfinite(m.control_period) and m.control_period > 0
    assert math.isfinite(m.rate_hz) and m.rate_hz >= 0 and isinstance(m.mode, RunMode)
    # what the controller and the recorder do next with an accepted RunMeta: only ValueError may come out
    return "valid, " + check_scenario_dict(m.scenario)


def check_scenario_dict(d: dict) -> str:
    """``Scenario.from_dict(d).validate()`` raises only ValueError (ScenarioError), as its callers expect."""
    try:
        sc = Scenario.from_dict(d).validate()
    except ValueError as exc:
        return f"refused: {type(exc).__name__}"
    assert 4 <= sc.n and sc.steps >= 0
    return "scenario valid"


def check_event(payload: bytes) -> str:
    try:
        e = schema.decode_event(payload)
    except schema.SchemaError as exc:
        return f"SchemaError: {exc.reason}"
    keys.check_chunk(e.node, "node name")
    assert isinstance(e.level, LogLevel)
    return "valid"


def check_summary(payload: bytes) -> str:
    try:
        s = schema.decode_summary(payload)
    except schema.SchemaError as exc:
        return f"SchemaError: {exc.reason}"
    keys.check_run(s.run_id)
    keys.check_chunk(s.node, "node name")
    assert isinstance(s.status, NodeStatus) and isinstance(s.stats, dict)
    assert all(keys.parse(k)[0] == s.run_id for k in s.published)
    json.dumps(s.stats)   # what a node does with it next (report, summaries)
    return "valid"


def check_decode_any(case: tuple[str, bytes]) -> str:
    type_name, payload = case
    try:
        msg = schema.decode_any(type_name, payload)
        seq, send = schema.send_times(msg)
    except schema.SchemaError as exc:
        return f"SchemaError: {exc.reason}"
    assert type_name in schema.DECODERS and isinstance(seq, int) and isinstance(send, int) and send >= 0
    assert getattr(msg, "run_id", None) is not None
    return f"valid {type_name}"


_FULL_CHUNK = __import__("re").compile(r"[A-Za-z0-9][A-Za-z0-9_.\-]*")


def check_key_text(text: str) -> str:
    """keys.parse and check_run on any text: ValueError, or names made of allowed characters only, and the
    parts rebuild the very key."""
    try:
        run = keys.check_run(text)
    except ValueError:
        run = None
    if run is not None:
        chunks = run.split("/")
        assert len(chunks) <= keys.MAX_RUN_CHUNKS
        assert all(_FULL_CHUNK.fullmatch(c) and c not in keys.KIND_WORDS for c in chunks), repr(run)
    try:
        r, kind, detail = keys.parse(text)
    except ValueError:
        return "run id" if run is not None else "refused"
    assert kind in keys.KIND_WORDS and keys.check_run(r) == r
    assert detail is None or _FULL_CHUNK.fullmatch(detail), repr(detail)
    assert f"pide/{r}/{kind}" + (f"/{detail}" if detail is not None else "") == text
    return f"key {kind}"


def check_key_roundtrip(case: tuple[str, str, str]) -> str:
    """Keys built from valid parts parse back to those parts."""
    run, kind, name = case
    build = {"meta": keys.meta, "state": keys.state, "control": keys.control}
    if kind == "alive":
        key = keys.alive(run, name, name)          # a node's token: its name and an instance id
        assert keys.parse_alive(key) == (run, name, name), key
        return kind
    if kind in build:
        key, want = build[kind](run), (run, kind, None)
    else:
        key = {"shadow": keys.shadow, "event": keys.event, "end": keys.end}[kind](run, name)
        want = (run, kind, name)
    assert keys.parse(key) == want, (key, keys.parse(key), want)
    if kind != "alive":
        assert keys.message_type(key) == keys.MESSAGE_TYPES[kind]
    return kind


_S = np.linspace(0.0, 1.0, 6)
_Q = np.linspace(0.0, 1.0, 6)[:, None]


def check_expression_text(text: str) -> str:
    """Parse (and evaluate what parses): only ExpressionError, never a hang, a float64 array of the right shape."""
    t0 = time.perf_counter()
    try:
        expr = Expression(text, ("s", "q"), name="f")
        out = expr(_S, _Q)
    except ExpressionError:
        outcome = "ExpressionError"
    else:
        assert out.dtype == np.float64 and out.shape == (6, 6)
        assert len(expr.text) <= MAX_LENGTH
        outcome = "valid" + ("" if np.isfinite(out).all() else " (non-finite values)")
    took = time.perf_counter() - t0
    assert took < EXPR_CASE_LIMIT_S, f"{took:.1f} s for {text[:60]!r}"
    return outcome


def check_expression_tree(tree: ast.AST) -> str:
    """A random syntax tree, written out as text by ast.unparse, goes through the parser like any text."""
    try:
        text = ast.unparse(ast.fix_missing_locations(ast.Expression(tree)))
    except (ValueError, TypeError, RecursionError):   # a tree even Python cannot write out: nothing to test
        return "not writable"
    outcome = check_expression_text(text)
    if outcome.startswith("valid"):
        # accepted text: every name and call in it is on the allow-list
        for node in ast.walk(ast.parse(text, mode="eval")):
            if isinstance(node, ast.Call):
                assert isinstance(node.func, ast.Name) and node.func.id in FUNCTIONS, ast.dump(node)
            assert not isinstance(node, (ast.Attribute, ast.Subscript, ast.Lambda, ast.IfExp, ast.BoolOp))
    return outcome


# ----------------------------------------------------------------------------- registry and tests
#: name -> (strategy, check, examples in the test suite, whether an example is a list of cases)
PROPERTIES: dict[str, tuple[st.SearchStrategy, Callable[..., str], int, bool]] = {
    "state_decoder_agrees": (state_messages(), check_state_decoder_agrees_with_protobuf, 200, False),
    "state_any_encoding": (reencoded_states(), check_state_any_encoding, 80, False),
    "state_bytes": (state_payloads(), check_state_bytes, 200, True),
    "control": (control_payloads(), check_control, 100, True),
    "meta": (meta_payloads(), check_meta, 100, True),
    "scenario_dict": (SCENARIO_DICTS, check_scenario_dict, 100, False),
    "event": (event_payloads(), check_event, 80, True),
    "summary": (summary_payloads(), check_summary, 100, True),
    "decode_any": (any_payload, check_decode_any, 100, True),
    "key_text": (name_like.map(lambda r: [r, f"pide/{r}/state", f"pide/{r}/end/{r}", f"pide/{r}", r + "\n"]),
                 check_key_text, 200, True),
    "key_roundtrip": (st.tuples(run_ids, st.sampled_from(sorted(keys.KIND_WORDS)), _chunk), check_key_roundtrip,
                      120, False),
    "expression_text": (expression_texts, check_expression_text, 250, False),
    "expression_tree": (expression_trees, check_expression_tree, 160, False),
}


def run_settings(examples: int, derandomize: bool = True) -> settings:
    """Settings of a fuzzing run: no deadline (a busy machine), fixed seed for CI, no example database."""
    return settings(max_examples=examples, deadline=None, derandomize=derandomize, database=None,
                    suppress_health_check=list(HealthCheck), print_blob=True)


def property_test(name: str, examples: int | None = None, derandomize: bool = True,
                  on_outcome: Callable[[str], None] | None = None):
    """The hypothesis test of one property; ``on_outcome`` sees the outcome of each case (each input decoded)."""
    strategy, check, default, batched = PROPERTIES[name]

    def run_case(value):
        for case in (value if batched else [value]):
            outcome = check(case)
            if on_outcome is not None:
                on_outcome(outcome)

    run_case.__name__ = f"fuzz_{name}"
    return run_settings(examples or default, derandomize)(given(strategy)(run_case))

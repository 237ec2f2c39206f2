"""The compiled hot path (pide.native) equals the Python reference it replaces, bit for bit, and reads hostile
payloads no less strictly.

Four C modules here: ``services._wire_native`` (State and Control; a State read with a law's sum of its values, and
answered), ``pide._sums_native`` (NumPy's pairwise sums of products), ``plant_sim._upwind_native`` (one control period
of the upwind plant) and ``plant_sim._characteristics_native`` (the exact-transport plant's substeps); the fifth,
``plant_sim._lockstep_native`` (the plant node's lockstep step), is held to the node's full path in
tests/test_lockstep_lane.py. Each test compares a compiled result with the reference's on the same input; a test of a
module that is not built is skipped, except in CI, where ``PIDE_REQUIRE_NATIVE=1`` makes a missing module a failure.
"""

from __future__ import annotations

import dataclasses
import math
import os
import struct
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pide import native, norms
from pide import sums as pide_sums
from pide.delay_state import DelayStateKind, OutletHistory
from pide.scenario import load_scenario
from pide_cli.bench import NATIVE_MODULES, hot_path
from plant_sim import upwind
from plant_sim.characteristics import CharacteristicsPlant
from plant_sim.upwind import UpwindConvention, UpwindPlant
from services import keys, schema

wire = native.load("services._wire_native")
sums = native.load("pide._sums_native")
step_c = native.load("plant_sim._upwind_native")
needs = {name: pytest.mark.skipif(mod is None, reason=f"{name} is not built (the compiled path is optional)")
         for name, mod in (("wire", wire), ("sums", sums), ("step", step_c))}
VERSIONS = sum(1 << v for v in schema.READABLE_VERSIONS)


def _same(a, b) -> bool:
    """Equal bit for bit (NaN where NaN, the sign of zero included)."""
    a, b = np.asarray(a), np.asarray(b)
    return a.shape == b.shape and a.dtype == b.dtype and a.tobytes() == b.tobytes()


def test_the_compiled_modules_are_built_where_ci_requires_them():
    status = hot_path()
    assert set(status) == set(NATIVE_MODULES)
    if os.environ.get("PIDE_REQUIRE_NATIVE") != "1":
        pytest.skip("PIDE_REQUIRE_NATIVE is not set (CI sets it: there a C compiler is installed)")
    assert status == dict.fromkeys(NATIVE_MODULES, "compiled"), status


def test_pide_native_0_runs_the_references_and_they_give_the_same_closed_loop():
    """A whole closed loop (upwind plant, exact law, every state through the codec) in two processes, compiled and
    reference: the same bits."""
    code = ("import hashlib, numpy as np; from pide import native; from pide.scenario import load_scenario; "
            "from plant_sim.upwind import UpwindPlant; from controller.backends.exact import ExactBackend; "
            "from services import schema; from pide_cli.bench import hot_path; "
            "sc = load_scenario('paper-d2', n=12, T=0.5); p = UpwindPlant(sc); "
            "b = ExactBackend(n=12); h = hashlib.sha256(); o = p.observe()\n"
            "for k in range(sc.steps):\n"
            "    pl = schema.encode_state('r', k, o.t, o.tau, o.x, o.u, send_mono_ns=1, send_wall_ns=2); h.update(pl)\n"
            "    U = b.control_decoded(schema.decode_state(pl, run_id='r', n=12)); p.step(U); o = p.observe()\n"
            "    h.update(schema.encode_control('r', k, U, 'exact', send_mono_ns=1, send_wall_ns=2))\n"
            "print(sorted(hot_path().values())[0].split()[0], h.hexdigest())")
    out = {}
    for flag in ("0", "1"):
        env = {**os.environ, native.NATIVE_ENV: flag}
        res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
        assert res.returncode == 0, res.stderr
        out[flag] = res.stdout.split()
    assert out["0"][0] == "reference"
    if all(m is not None for m in (wire, sums, step_c)):
        assert out["1"][0] == "compiled"
    assert out["0"][1] == out["1"][1]


# ----------------------------------------------------------------------------- the pairwise sums

@needs["sums"]
def test_weighted_sum_is_numpys_pairwise_sum_bit_for_bit(rng):
    for n in [*range(0, 300), 462, 1000, 1023, 1024, 4097]:
        w = rng.standard_normal(n) * 10.0 ** rng.uniform(-8, 8, n)
        v = rng.standard_normal(n)
        want = float(np.add.reduce(np.multiply(w, v)))
        assert _same(sums.weighted_sum(w, v), want), n
        assert _same(sums.weighted_sum_sq(w, v), float(np.add.reduce(np.multiply(v * v, w)))), n


@needs["sums"]
def test_weighted_sum_of_raw_bytes_reads_from_the_offset_aligned_or_not(rng):
    w = rng.standard_normal(30)
    values = rng.standard_normal(41)
    want = float(np.add.reduce(np.multiply(w, values[11:])))
    raw = values.tobytes()
    assert _same(sums.weighted_sum(w, raw, 11), want)
    unaligned = memoryview(b"\0" + raw)[1:]       # the values start at an odd address
    assert _same(sums.weighted_sum(w, unaligned, 11), want)
    assert _same(sums.weighted_sum(w, raw, 10), float(np.add.reduce(np.multiply(w, values[10:40]))))
    with pytest.raises(ValueError, match="30 weights for values 12.."):
        sums.weighted_sum(w, raw, 12)
    with pytest.raises(ValueError):
        sums.weighted_sum(w, raw + b"\0", 11)     # not whole float64 values
    with pytest.raises(TypeError):
        sums.weighted_sum(w.astype(np.float32), values[11:])


def test_l2_norm_and_the_per_step_norm_agree_bit_for_bit(rng):
    x = rng.standard_normal((50, 21)) * 10.0 ** rng.uniform(-3, 3, (50, 1))
    w = norms.trapezoid_weights(20)
    rows = norms.l2_norm(x)
    for i in range(50):
        assert _same(math.sqrt(pide_sums.weighted_square_sum(w, x[i])), rows[i])
        assert _same(norms.l2_norm(x[i]), rows[i])


# ----------------------------------------------------------------------------- the upwind step

@needs["step"]
@pytest.mark.parametrize("convention", list(UpwindConvention))
@pytest.mark.parametrize("name,n", [("paper-d1", 7), ("paper-d2", 20), ("paper-d1", 40), ("paper-d2", 50)])
def test_the_compiled_upwind_step_is_the_numpy_step_bit_for_bit(name, n, convention, rng, monkeypatch):
    sc = load_scenario(name, n=n)
    compiled, numpy_path, ref = (UpwindPlant(sc, convention) for _ in range(3))
    for k in range(300):
        U = float(rng.normal()) if k % 7 else -0.0
        compiled.step(U)
        ref.step_reference(U)
        with monkeypatch.context() as m:
            m.setattr(upwind, "_native_step", None)
            numpy_path.step(U)
        a, b, c = compiled.observe(), numpy_path.observe(), ref.observe()
        assert _same(a.x, b.x) and _same(a.u, b.u), k
        assert _same(a.x, c.x) and _same(a.u, c.u), k


char_c = native.load("plant_sim._characteristics_native")


@pytest.mark.skipif(char_c is None, reason="plant_sim._characteristics_native is not built")
@pytest.mark.parametrize("name,over", [("paper-d1", {"delay_state": "history"}), ("paper-d2", {}),
                                       ("paper-d2", {"delay_state": "history", "sensor": "average"})])
def test_the_compiled_characteristics_step_is_the_numpy_step_and_numbas_bit_for_bit(name, over, rng):
    """From t = 0 (lags reaching before the start, the jump at t = 0 read as 0) to past the run's end (the history
    buffer grows): the C step, the NumPy step and, where numba is installed, numba's loops."""
    from plant_sim import kernels

    sc = load_scenario(name, n=20, T=2.0, scheme="characteristics", **over)
    compiled, numpy_path = CharacteristicsPlant(sc), CharacteristicsPlant(sc)
    assert compiled.compiled and compiled._kernels is None          # the C step, not numba
    numpy_path.compiled = False
    numba_path = None
    if kernels.load() is not None:
        numba_path = CharacteristicsPlant(sc)
        numba_path._kernels = kernels.load()
    for k in range(sc.steps + 30):
        U = float(rng.normal())
        for p in (compiled, numpy_path) + ((numba_path,) if numba_path is not None else ()):
            p.step(U)
        a, b = compiled.observe(), numpy_path.observe()
        assert _same(a.x, b.x) and _same(compiled.y[:compiled.j + 1], numpy_path.y[:numpy_path.j + 1]), k
        if numba_path is not None:
            assert _same(compiled.xs, numba_path.xs), k


def test_observe_live_is_the_plants_own_state_and_observe_a_copy():
    p = UpwindPlant(load_scenario("paper-d2", n=8))
    p.step(0.5)
    live, copy = p.observe_live(), p.observe()
    assert live.x is p.x and live.u is p.u and copy.x is not p.x and copy.u is not p.u
    assert _same(live.x, copy.x) and _same(live.u, copy.u) and _same(live.tau, copy.tau)
    with pytest.raises(ValueError):
        live.tau[0] = 1.0                         # the tau a live observation shows is read-only
    p.step(0.25)
    assert not _same(live.x, copy.x)              # live: valid until the next step only


def test_the_characteristics_plants_live_observation_is_its_observation_without_copies():
    for over in ({"delay_state": "history"}, {"delay_state": "history", "sensor": "average"}, {}):
        p = CharacteristicsPlant(load_scenario("paper-d1", n=20, T=1.0, scheme="characteristics", **over))
        for k in range(30):
            p.step(0.1 * k)
        live, copy = p.observe_live(), p.observe()
        assert _same(live.x, copy.x) and _same(live.u, copy.u) and _same(live.tau, copy.tau), over
        if live.history is not None:
            assert np.shares_memory(live.history.y, p._ybuf) and not np.shares_memory(copy.history.y, p._ybuf)
            assert _same(live.history.y, copy.history.y) and live.history.t == copy.history.t


# ----------------------------------------------------------------------------- the State codec

m_sizes = st.integers(2, 30)
finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
i64 = st.integers(0, 2**63 - 1)
run_ids = st.text(st.characters(codec="utf-8", exclude_categories=("Cs",)), max_size=12)


@st.composite
def state_args(draw):
    m = draw(m_sizes)
    vec = st.lists(finite, min_size=m, max_size=m).map(np.array)
    tau, x = draw(vec), draw(vec)
    if draw(st.booleans()):
        H = draw(st.integers(2, 40))
        delay = OutletHistory(np.array(draw(st.lists(finite, min_size=H, max_size=H))),
                              draw(st.floats(1e-6, 1.0)))
    else:
        delay = np.array(draw(st.lists(finite, min_size=m * m, max_size=m * m))).reshape(m, m)
    return dict(run_id=draw(run_ids), seq=draw(st.integers(0, 2**64 - 1)), t=draw(finite), tau=tau, x=x, u=delay,
                send_mono_ns=draw(i64), send_wall_ns=draw(i64), u_applied=draw(finite),
                last_rtt_ns=draw(st.integers(-1, 2**63 - 1)), final=draw(st.booleans()),
                attempt=draw(st.integers(0, 2**32 - 1)))


def _state_fields(s: schema.StateData) -> dict:
    out = {}
    for name in ("run_id", "seq", "t", "n", "send_mono_ns", "send_wall_ns", "u_applied", "x_rms", "last_rtt_ns",
                 "final", "attempt", "schema_version"):
        v = getattr(s, name)
        out[name] = (type(v), struct.pack("<d", v) if isinstance(v, float) else v)
    for name in ("tau", "x", "u", "xu"):
        v = getattr(s, name)
        out[name] = None if v is None else (v.shape, v.tobytes(), v.flags.writeable)
    h = s.history
    out["history"] = None if h is None else (h.y.tobytes(), h.dt, h.t, h.y.flags.writeable)
    out["tau_bytes"], out["delay_kind"] = s.tau_bytes, s.delay_kind
    return out


@needs["wire"]
@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(state_args())
def test_a_state_is_written_and_read_as_the_reference_writes_and_reads_it(args):
    packed = schema.encode_state(**args)
    assert packed == schema.encode_state_reference(**args)
    fast = schema.decode_state(packed, run_id=args["run_id"])
    assert type(fast) is not schema.StateData                   # the compiled parser read it
    assert _state_fields(fast) == _state_fields(schema.decode_state_reference(packed, run_id=args["run_id"]))


@needs["wire"]
def test_the_state_writer_leaves_what_it_does_not_take_to_the_reference():
    m = 5
    tau, x, u = np.full(m, 0.3), np.linspace(0, 1, m), np.ones((m, m))
    kw = dict(send_mono_ns=1, send_wall_ns=2)
    head = schema._state_layout("r", m)[0]
    assert wire.pack_state(head, 0, 0.0, tau.astype(np.float32), x, u, None, 0.0, 1, 2, 0.0, -1, False, 0) is None
    assert wire.pack_state(head, 0, 0.0, tau, x, u.ravel(), None, 0.0, 1, 2, 0.0, -1, False, 0) is None
    assert wire.pack_state(head, -1, 0.0, tau, x, u, None, 0.0, 1, 2, 0.0, -1, False, 0) is None
    assert wire.pack_state(head, 2**64, 0.0, tau, x, u, None, 0.0, 1, 2, 0.0, -1, False, 0) is None
    # and encode_state still writes them (or refuses them) as the reference does
    assert schema.encode_state("r", 0, 0.0, list(tau), x.astype(np.float32), u, **kw) == \
        schema.encode_state_reference("r", 0, 0.0, list(tau), x.astype(np.float32), u, **kw)
    with pytest.raises(ValueError, match="state u must have shape"):
        schema.encode_state("r", 0, 0.0, tau, x, u.ravel(), **kw)
    with pytest.raises(ValueError, match="seq and send times must be >= 0"):
        schema.encode_state("r", -1, 0.0, tau, x, u, **kw)


def _valid_state(m: int = 4, history: bool = False) -> bytes:
    delay = OutletHistory(np.linspace(0, 1, 9), 0.01) if history else np.arange(m * m, dtype=float).reshape(m, m)
    return schema.encode_state("run-1", 7, 0.5, np.full(m, 0.4), np.linspace(-1, 1, m), delay, send_mono_ns=10**12,
                               send_wall_ns=10**18, u_applied=0.25, last_rtt_ns=1000)


def _field(number: int, wire_type: int, body: bytes) -> bytes:
    return schema._varint(number << 3 | wire_type) + body


@needs["wire"]
@pytest.mark.parametrize("extra,why", [
    (_field(40, 0, b"\x01"), "an unknown field"),
    (_field(3, 0, b"\x09"), "a second seq"),
    (_field(9, 0, b"\x04") + _field(9, 0, b"\x04"), "u_shape unpacked, after the packed one"),
    (_field(16, 0, b"\x80\x80\x80\x80\x10"), "an attempt beyond 32 bits"),
])
def test_the_state_parser_leaves_unusual_payloads_to_the_reference_which_decides(extra, why):
    payload = _valid_state() + extra
    assert wire.parse_state(payload, "run-1", 3, 0, 0, 0.0, VERSIONS) is None, why
    try:
        want = schema.decode_state_reference(payload, run_id="run-1")
    except schema.SchemaError as exc:
        with pytest.raises(schema.SchemaError) as got:
            schema.decode_state(payload, run_id="run-1")
        assert str(got.value) == str(exc) and got.value.reason is exc.reason
    else:
        assert _state_fields(schema.decode_state(payload, run_id="run-1")) == _state_fields(want)


@st.composite
def mutated_state(draw):
    payload = bytearray(_valid_state(draw(st.integers(2, 6)), draw(st.booleans())))
    for _ in range(draw(st.integers(1, 4))):
        op = draw(st.sampled_from(["flip", "set", "cut", "insert", "nan"]))
        i = draw(st.integers(0, len(payload) - 1))
        if op == "flip":
            payload[i] ^= 1 << draw(st.integers(0, 7))
        elif op == "set":
            payload[i] = draw(st.integers(0, 255))
        elif op == "cut":
            del payload[i:i + draw(st.integers(1, 12))]
        elif op == "insert":
            payload[i:i] = draw(st.binary(min_size=1, max_size=12))
        else:
            payload[i:i + 8] = struct.pack("<d", draw(st.sampled_from([math.nan, math.inf, -math.inf])))
        if not payload:
            break
    return bytes(payload)


@needs["wire"]
@settings(max_examples=1500, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(mutated_state(), st.sampled_from([None, "run-1", "run-2"]), st.sampled_from([None, 1, 3, 5]))
def test_a_damaged_state_is_refused_or_read_exactly_as_the_reference_does(payload, run_id, n):
    """Bytes flipped, cut, inserted, a value made NaN or inf: whatever the compiled parser accepts, the reference
    accepts with the same fields; whatever it refuses, decode_state refuses with the reference's reason and line."""
    got = wire.parse_state(payload, run_id, -1 if n is None else n, 0, 0, 0.0, VERSIONS)
    try:
        want = schema.decode_state_reference(payload, run_id=run_id, n=n)
    except schema.SchemaError as exc:
        assert got is None, "the compiled parser accepted a state the reference refuses"
        with pytest.raises(schema.SchemaError) as refused:
            schema.decode_state(payload, run_id=run_id, n=n)
        assert str(refused.value) == str(exc) and refused.value.reason is exc.reason
        return
    assert _state_fields(schema.decode_state(payload, run_id=run_id, n=n)) == _state_fields(want)


@needs["wire"]
def test_the_state_parser_checks_the_runs_form_of_delay_state():
    grid, hist = _valid_state(4), _valid_state(4, history=True)
    assert wire.parse_state(grid, None, 3, 1, 0, 0.0, VERSIONS) is not None
    assert wire.parse_state(grid, None, 3, 2, 9, 0.01, VERSIONS) is None          # the run publishes histories
    assert wire.parse_state(hist, None, 3, 2, 9, 0.01, VERSIONS) is not None
    assert wire.parse_state(hist, None, 3, 2, 10, 0.01, VERSIONS) is None         # another length
    assert wire.parse_state(hist, None, 3, 2, 9, 0.02, VERSIONS) is None          # another spacing
    assert wire.parse_state(hist, None, 3, 1, 0, 0.0, VERSIONS) is None           # the run publishes grids
    assert wire.parse_state(grid, None, 3, 0, 0, 0.0, 1 << 2) is None             # version 3 not readable


_SC = load_scenario("paper-d2")
_RUN_META = schema.decode_meta(schema.encode_meta("r", _SC.to_dict(), n=_SC.n, control_period=_SC.control_period,
                                                  steps=_SC.steps, mode="lockstep", start_wall_ns=1,
                                                  scheme=_SC.scheme, domain=_SC.domain))


@needs["wire"]
@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(state_args(), st.integers(0, 2**32 - 1))
def test_the_summed_parse_is_the_decoded_state_and_the_laws_sum_of_it_bit_for_bit(args, seed):
    """decode_state_summed: the state decode_state reads, and ``w1 . v[at1:] (+ w2 . v[at2:])`` of its values as
    pide.sums adds them (the law's own order); no sum for another tau or weights that reach past the values."""
    packed = schema.encode_state(**args)
    ref = schema.decode_state_reference(packed, run_id=args["run_id"])
    values = np.frombuffer(ref.tau.tobytes() + ref.x.tobytes() + (ref.u if ref.history is None else ref.history.y)
                           .tobytes(), dtype="<f8")
    hist = ref.history is not None
    # a real RunMeta, then the grid and the delay-state form of this state
    meta = dataclasses.replace(_RUN_META, n=ref.n, delay_state=DelayStateKind.HISTORY if hist else DelayStateKind.GRID,
                               history_len=ref.history.y.size if hist else 0,
                               history_dt=ref.history.dt if hist else 0.0)
    g = np.random.default_rng(seed)
    m = ref.n + 1
    at1 = int(g.integers(0, values.size))
    w1 = g.standard_normal(int(g.integers(0, values.size - at1 + 1)))
    two = bool(g.integers(0, 2))
    at2 = int(g.integers(0, values.size))
    w2 = g.standard_normal(int(g.integers(0, values.size - at2 + 1))) if two else None
    with np.errstate(all="ignore"):
        want = pide_sums.reference_sums[1](w1, values, at1)
        if w2 is not None:
            want = want + pide_sums.reference_sums[1](w2, values, at2)
    st_, U, ns = schema.decode_state_summed(packed, meta, args["run_id"], ref.tau.tobytes(), w1, at1, w2, at2)
    assert _state_fields(st_) == _state_fields(ref)
    assert U is not None and _same(U, want) and ns >= 1
    other = (ref.tau + 1.0).tobytes() if np.all(np.isfinite(ref.tau + 1.0)) else b"\0" * (8 * m)
    if other != ref.tau.tobytes():
        assert schema.decode_state_summed(packed, meta, args["run_id"], other, w1, at1, w2, at2)[1:] == (None, 0)
    too_long = np.ones(values.size - at1 + 1)
    assert schema.decode_state_summed(packed, meta, args["run_id"], ref.tau.tobytes(), too_long, at1)[1:] == (None, 0)
    # answer_state: the same sum, and the Control encode_control writes for it, or None where there is no finite sum
    reads = iter(range(7 * 10**12, 8 * 10**12, 10**6))
    got = schema.answer_state(packed, meta, args["run_id"], ref.tau.tobytes(), w1, at1, w2, at2, "exact",
                              5 * 10**12, reads.__next__, lambda: 6 * 10**18)
    if not math.isfinite(U):
        assert got is None
        return
    assert got is not None
    seq, attempt, t, send_mono, final, U2, ns2, control = got
    assert (seq, attempt, send_mono, final) == (ref.seq, ref.attempt, ref.send_mono_ns, ref.final)
    assert _same(t, ref.t) and _same(U2, U) and ns2 >= 1
    assert control == schema.encode_control_reference(
        args["run_id"], ref.seq, U, "exact", compute_ns=ns2, send_mono_ns=7 * 10**12, send_wall_ns=6 * 10**18,
        state_send_mono_ns=ref.send_mono_ns, state_recv_mono_ns=5 * 10**12, t=ref.t)
    if other != ref.tau.tobytes():
        assert schema.answer_state(packed, meta, args["run_id"], other, w1, at1, w2, at2, "exact", 1, reads.__next__,
                                   reads.__next__) is None
    assert schema.answer_state(packed, meta, args["run_id"] + "x", ref.tau.tobytes(), w1, at1, w2, at2, "exact", 1,
                               reads.__next__, reads.__next__) is None
    assert schema.answer_state(packed, meta, args["run_id"], ref.tau.tobytes(), too_long, at1, None, 0, "exact", 1,
                               reads.__next__, reads.__next__) is None


# ----------------------------------------------------------------------------- the Control codec

@st.composite
def control_args(draw):
    return dict(run_id=draw(run_ids), seq=draw(st.integers(0, 2**64 - 1)),
                u=draw(st.floats(width=64)), backend=draw(st.sampled_from(["exact", "deeponet", "a-b_c.9"])),
                send_mono_ns=draw(i64), send_wall_ns=draw(i64), compute_ns=draw(st.integers(-2**63, 2**63 - 1)),
                state_send_mono_ns=draw(i64), state_recv_mono_ns=draw(i64), t=draw(st.floats(width=64)),
                shadow=draw(st.booleans()), gain_solve_ns=draw(i64))


def _control_fields(c: schema.ControlData) -> dict:
    return {k: (type(v), struct.pack("<d", v) if isinstance(v, float) else v) for k, v in vars(c).items()}


@needs["wire"]
@settings(max_examples=300, deadline=None)
@given(control_args())
def test_a_control_is_written_and_read_as_the_reference_writes_and_reads_it(args):
    packed = schema.encode_control(**args)
    assert packed == schema.encode_control_reference(**args)
    for require_finite in (True, False):
        try:
            want = schema.decode_control_reference(packed, run_id=args["run_id"], require_finite=require_finite)
        except schema.SchemaError as exc:
            assert wire.parse_control(packed, args["run_id"], require_finite, VERSIONS) is None
            with pytest.raises(schema.SchemaError) as refused:
                schema.decode_control(packed, run_id=args["run_id"], require_finite=require_finite)
            assert str(refused.value) == str(exc)
            continue
        assert wire.parse_control(packed, args["run_id"], require_finite, VERSIONS) is not None
        got = schema.decode_control(packed, run_id=args["run_id"], require_finite=require_finite)
        assert _control_fields(got) == _control_fields(want)


@needs["wire"]
@settings(max_examples=1500, deadline=None)
@given(st.binary(max_size=120), st.sampled_from([None, "r"]), st.booleans())
def test_any_bytes_as_a_control_are_refused_or_read_exactly_as_the_reference_does(payload, run_id, finite):
    base = schema.encode_control("r", 3, 0.5, "exact", send_mono_ns=5, send_wall_ns=6, t=0.1)
    for candidate in (payload, base + payload, base[:len(payload) % max(1, len(base))] + payload):
        got = wire.parse_control(candidate, run_id, finite, VERSIONS)
        try:
            want = schema.decode_control_reference(candidate, run_id=run_id, require_finite=finite)
        except schema.SchemaError as exc:
            # refused by the compiled parser, or by the backend-name check decode_control adds to it
            assert got is None or not keys.CHUNK.fullmatch(got["backend"])
            with pytest.raises(schema.SchemaError) as refused:
                schema.decode_control(candidate, run_id=run_id, require_finite=finite)
            assert str(refused.value) == str(exc)
            continue
        if got is not None:
            assert {k: (type(v), struct.pack("<d", v) if isinstance(v, float) else v) for k, v in got.items()} \
                == _control_fields(want)

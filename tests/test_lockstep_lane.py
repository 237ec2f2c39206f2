"""The plant node's lockstep lane (plant_sim/lockstep_lane.py) against its full path: two real plant nodes on
loopback sessions, one with the lane and one without, fed the same Controls of the exact law in a closed loop.
Every State they publish must be the same bytes, the plants must end in the same bits, and what the lane must not
apply (a stale or future seq, another run, a non-finite U, an oversized or unplain payload, a new backend) must
come out as the full path's verdict: applied by it, or refused and counted the same way."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
from svc_util import peer

from controller.backends.exact import ExactBackend
from pide.scenario import load_scenario
from pide_testkit.clocks import Ticks
from plant_sim import lockstep_lane, make_plant
from plant_sim.node import PlantNode
from plant_sim.settings import PlantSettings
from services import keys, schema
from services.clock import Clock

RUN = "lane-p"

pytestmark = pytest.mark.skipif(lockstep_lane._compiled is None,
                                reason="plant_sim._lockstep_native is not built (the compiled path is optional)")


class Driven:
    """A plant node whose lockstep run is driven by hand: its published States in a list."""

    def __init__(self, sc, lane: bool):
        self.ticks = Ticks()
        clock = Clock(mono_ns=self.ticks, wall_ns=lambda: 17 * 10**17 + self.ticks.ns)   # the wall: the same ticks
        self.node = PlantNode(peer(), sc, RUN, PlantSettings(), clock=clock)
        self.states: list[bytes] = []
        self.node.put = self._put
        self.run = self.node.plant_run
        if not lane:
            self.run.subscribe_controls = False     # (then open_lane gives none; the callback is the same)
        with self.run._cond:
            self.ls = self.run._lockstep_begin(0.0)
        self.run.subscribe_controls = True

    def _put(self, key: str, payload: bytes) -> None:
        if key == keys.state(RUN):
            self.states.append(payload)

    def offer(self, payload: bytes) -> None:
        self.run._on_control(SimpleNamespace(payload=SimpleNamespace(to_bytes=lambda: payload)))

    def close(self):
        self.node.close()


def _both(lane: Driven, full: Driven, payload: bytes) -> None:
    """Offer one Control to both plants from the same clock reading; they must publish the same States."""
    lane.ticks.ns = full.ticks.ns = max(lane.ticks.ns, full.ticks.ns)
    before = len(lane.states), len(full.states)
    lane.offer(payload)
    full.offer(payload)
    assert lane.states[before[0]:] == full.states[before[1]:]


def _control(k: int, U: float, backend: str = "exact", run: str = RUN) -> bytes:
    return schema.encode_control(run, k, U, backend, send_mono_ns=5 * 10**11 + k, send_wall_ns=7 * 10**17 + k,
                                 compute_ns=1000, state_send_mono_ns=10**12 + k)


def _the_same(lane: Driven, full: Driven) -> None:
    a, b = lane.run, full.run
    assert a.plant.x.tobytes() == b.plant.x.tobytes() and a.plant.u.tobytes() == b.plant.u.tobytes()
    assert a.plant.k == b.plant.k == a.steps == b.steps
    assert np.array_equal(a.U_applied, b.U_applied)
    assert (a.last_norm, a.diverged_at, a.controls_received, a.rejected, a.stale, a.gain_solve_steps) == \
        (b.last_norm, b.diverged_at, b.controls_received, b.rejected, b.stale, b.gain_solve_steps)
    assert a.node.histogram_stats("rtt") == b.node.histogram_stats("rtt")
    assert (a._ls.k, a._ls.t_send, a._ls.u_prev, a._ls.rtt_ns, a._ls.status) == \
        (b._ls.k, b._ls.t_send, b._ls.u_prev, b._ls.rtt_ns, b._ls.status)


@pytest.fixture
def pair():
    made: list[Driven] = []

    def make(sc):
        lane, full = Driven(sc, lane=True), Driven(sc, lane=False)
        made.extend((lane, full))
        assert lane.run.lane is not None and full.run.lane is None
        return lane, full

    yield make
    for d in made:
        d.close()


def test_a_closed_loop_through_the_lane_publishes_the_full_paths_states_bit_for_bit(pair):
    sc = load_scenario("paper-d1", n=12, T=0.5)
    lane, full = pair(sc)
    law = ExactBackend(n=sc.n)
    for k in range(sc.steps):
        U = law.control_decoded(schema.decode_state(lane.states[-1], run_id=RUN, n=sc.n))
        _both(lane, full, _control(k, U))
    _the_same(lane, full)
    # the first control taught the lane its backend; every later one went the lane
    assert lane.run.lane.applied == sc.steps - 1
    assert lane.ls.status is not None and lane.ls.status.value == "ok"
    last = schema.decode_state(lane.states[-1], run_id=RUN, n=sc.n)
    assert last.final and last.seq == sc.steps and math.isclose(last.t, sc.steps * sc.control_period)
    assert max(abs(u) for u in lane.run.U_applied) > 1e-3     # a loop that moved
    # the plant's trajectory is the one it steps by itself under the same controls
    alone = make_plant(sc)
    for U in lane.run.U_applied:
        alone.step(U)
    assert alone.x.tobytes() == lane.run.plant.x.tobytes() and alone.u.tobytes() == lane.run.plant.u.tobytes()


def test_what_the_lane_must_not_apply_gets_the_full_paths_verdict(pair):
    sc = load_scenario("paper-d2", n=10, T=0.3)
    lane, full = pair(sc)
    _both(lane, full, _control(0, 0.25))                 # the full path applies it; the lane learns "exact"
    _both(lane, full, _control(1, 0.5))                  # the lane's
    assert lane.run.lane.applied == 1
    stale, future = _control(1, 9.0), _control(5, 9.0)
    other_run = _control(2, 9.0, run="other")
    not_finite = schema.encode_control_reference(RUN, 2, float("nan"), "exact", send_mono_ns=1, send_wall_ns=1)
    padded = _control(2, 9.0) + b"\x9a\x03\x00"           # an unknown field 51: not plain (read, not applied here)
    too_big = _control(2, 9.0) + b"\x9a\x03" + bytes([0x80, 0x20]) + b"\0" * 4096
    for bad in (stale, future, other_run, not_finite, too_big):
        _both(lane, full, bad)
    assert lane.run.steps == 2 and lane.run.lane.applied == 1   # none of them applied, by either path
    assert (lane.run.stale, lane.run.rejected) == (full.run.stale, full.run.rejected) == (1, 4)
    _both(lane, full, padded)                  # the reference reads it (an unknown field is skipped): applied there
    assert lane.run.steps == 3 and lane.run.lane.applied == 1
    _both(lane, full, _control(3, -0.5, backend="zero"))    # a new backend: the full path's, then the lane's
    _both(lane, full, _control(4, -0.25, backend="zero"))
    assert lane.run.lane.applied == 2 and lane.run.lane.backend == "zero"
    _the_same(lane, full)


def test_a_diverging_loop_ends_at_the_same_step_with_the_same_last_state(pair):
    sc = load_scenario("paper-d1", n=8, T=1.0)
    lane, full = pair(sc)
    k = 0
    while lane.ls.status is None and k < sc.steps:
        _both(lane, full, _control(k, 1e6 * (k + 1)))
        k += 1
    assert lane.run.diverged_at is not None and k < sc.steps     # stopped by the bound, not by T
    assert lane.run.lane.applied == k - 1
    _the_same(lane, full)
    assert schema.decode_state(lane.states[-1], run_id=RUN, n=sc.n).final

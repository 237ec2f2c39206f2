"""The controller's express lane (controller/express.py) against its full path: two real controller nodes on
loopback sessions, one with the lane and one without, fed the same states of a real plant in a closed loop. Every
Control must be the same (U bit for bit, seq, times echoed, gain solves), the lane must have answered the states
it can (and only those), and what it cannot answer (another delay, the history's start window, a non-finite sum,
a duplicate, no compiled codec) must come out as the full path's answer or refusal."""

from __future__ import annotations

import contextlib
from types import SimpleNamespace

import numpy as np
import pytest
from svc_util import peer

from controller.config import ControllerConfig
from controller.node import ControllerNode
from pide.scenario import load_scenario
from pide_testkit.clocks import Ticks
from plant_sim import make_plant
from services import keys, schema
from services.enums import Reason

import stamped  # noqa: E402  (tests/ is on sys.path)

RUN = "lane-a"


def _sample(payload: bytes):
    return SimpleNamespace(key_expr=keys.state(RUN), payload=SimpleNamespace(to_bytes=lambda: payload))


class Served:
    """A single-run controller node fed by hand: its Controls (decoded) and refusals in lists."""

    def __init__(self, sc, meta: bytes, lane: bool):
        self.ticks = Ticks()
        self.node = ControllerNode(peer(), ControllerConfig(runs=RUN, backend="exact"), clock=self.ticks)
        self.controls: list[schema.ControlData] = []
        self.refused: list[str] = []
        node = self.node
        node.put = self._put                      # the lane takes the node's put when it opens
        node.responder.publish = self._put
        reject = node._reject

        def refused(run, reason, text, seq=0, kind="rejected_state"):
            self.refused.append(str(reason))
            reject(run, reason, text, seq=seq, kind=kind)

        node.intake.reject = node.responder.reject = refused
        node.intake.accept_meta(RUN, meta)
        if not lane:
            node.lane = None

    def _put(self, key: str, payload: bytes) -> None:
        if key == keys.control(RUN):
            self.controls.append(schema.decode_control(payload, run_id=RUN))

    def offer(self, payload: bytes) -> schema.ControlData | None:
        before = len(self.controls)
        self.node._on_state(_sample(payload))
        return self.controls[-1] if len(self.controls) > before else None

    def close(self):
        self.node.close()


def _same(a: schema.ControlData, b: schema.ControlData) -> None:
    assert a.u.hex() == b.u.hex()
    for f in ("seq", "backend", "t", "state_send_mono_ns", "state_recv_mono_ns", "state_latency_ns", "shadow"):
        assert getattr(a, f) == getattr(b, f), f
    assert (a.gain_solve_ns > 0) == (b.gain_solve_ns > 0)


@contextlib.contextmanager
def _pair(sc, **meta_kw):
    """A node with the lane and one without, for the same run (closed on the way out)."""
    meta = stamped.encode_meta(RUN, sc.to_dict(), n=sc.n, control_period=sc.control_period, steps=sc.steps,
                               mode="lockstep", **meta_kw)
    lane, full = Served(sc, meta, lane=True), Served(sc, meta, lane=False)
    try:
        yield lane, full
    finally:
        lane.close()
        full.close()


def _both(lane: Served, full: Served, payload: bytes) -> schema.ControlData | None:
    """Offer one state to both nodes: both answer it (with the same Control) or neither does. Both clocks start the
    state at the same reading: the lane reads the clock once for a state it sums even when the gate then drops it,
    which the full path does not."""
    lane.ticks.ns = full.ticks.ns = max(lane.ticks.ns, full.ticks.ns)
    a, b = lane.offer(payload), full.offer(payload)
    assert (a is None) == (b is None)
    if a is not None:
        _same(a, b)
    return a


def _state(k, obs, plant_t, attempt=0, tau=None, x=None):
    hist = getattr(obs, "history", None)
    return stamped.encode_state(RUN, k, plant_t, obs.tau if tau is None else tau, obs.x if x is None else x,
                                hist if hist is not None else obs.u, u_applied=0.0, last_rtt_ns=-1,
                                attempt=attempt, send_mono_ns=10**9 + k, send_wall_ns=2 * 10**9 + k)


def _loop(lane: Served, full: Served, plant, steps: int) -> list[float]:
    """A closed loop of ``steps`` periods through both nodes; the U applied (the lane node's)."""
    U_seen = []
    for k in range(steps):
        obs = plant.observe()
        a = _both(lane, full, _state(k, obs, plant.t))
        assert a is not None
        U_seen.append(a.u)
        plant.step(a.u)
    return U_seen


def test_the_lane_answers_a_grid_loop_as_the_full_path_does_bit_for_bit():
    sc = load_scenario("paper-d2", T=0.3)
    with _pair(sc) as (lane, full):
        assert lane.node.lane is not None and full.node.lane is None
        U_seen = _loop(lane, full, make_plant(sc), sc.steps)
        assert lane.node.lane.answered == sc.steps        # every state went the lane (the gains were warm)
        ctx_a, ctx_b = lane.node.runs[RUN], full.node.runs[RUN]
        assert (ctx_a.received, ctx_a.answered) == (ctx_b.received, ctx_b.answered) == (sc.steps, sc.steps)
        assert max(abs(u) for u in U_seen) > 1e-3               # a loop that moved, not zeros
        assert "compute/exact" in lane.node.histograms


def test_a_new_delay_goes_the_full_path_once_and_the_lane_takes_its_weights():
    sc = load_scenario("paper-d2", T=0.2)
    plant = make_plant(sc)
    with _pair(sc) as (lane, full):
        obs = plant.observe()
        other = obs.tau * 0.9                     # still in D2: new gains are solved for it
        for k, tau in enumerate([None, other, other, other, None]):
            a = _both(lane, full, _state(k, obs, plant.t, tau=tau))
            assert a is not None
            if k == 1:
                assert a.gain_solve_ns > 0         # solved on the full path, reported as a solve
        # seq 0 and 2, 3 by the lane; 1 (new tau) and 4 (back to the first tau: the lane holds the newest) not
        assert lane.node.lane.answered == 3


def test_duplicates_stale_states_and_a_non_finite_sum_get_the_full_paths_verdicts():
    sc = load_scenario("paper-d2", T=0.2)
    obs = make_plant(sc).observe()
    with _pair(sc) as (lane, full):
        huge = np.full(sc.n + 1, 1e308)           # finite, but the law's sum overflows
        payloads = [_state(0, obs, 0.0), _state(0, obs, 0.0),                  # a duplicate
                    _state(0, obs, 0.0, attempt=1),                            # a republication: answered again
                    _state(2, obs, 0.01), _state(1, obs, 0.005),               # stale after 2
                    _state(3, obs, 0.015, x=huge)]
        for p in payloads:
            _both(lane, full, p)
        assert lane.refused == full.refused
        assert str(Reason.NON_FINITE_U) in lane.refused
        assert len(lane.controls) == len(full.controls) == 3
        assert lane.node.lane.answered == 3


@pytest.mark.slow
def test_the_lane_answers_a_history_loop_after_its_start_window_as_the_full_path_does():
    sc = load_scenario("paper-d1", T=4.0).with_overrides(delay_state="history", scheme="characteristics")
    plant = make_plant(sc)
    H, dt = plant.history_length, plant.dt
    # the states whose history reaches back across t = 0 are the law's (its start correction), the rest the lane's
    start_window = sum(1 for k in range(sc.steps) if round(k * sc.control_period / dt) < H - 1)
    assert 0 < start_window < sc.steps
    with _pair(sc, delay_state="history", history_len=H, history_dt=dt) as (lane, full):
        _loop(lane, full, plant, sc.steps)
        assert lane.node.lane.answered == sc.steps - start_window


def test_without_the_compiled_codec_the_lane_leaves_every_state_to_the_full_path(monkeypatch):
    monkeypatch.setattr(schema, "_native", None)
    sc = load_scenario("paper-d2", T=0.1)
    with _pair(sc) as (lane, full):
        _loop(lane, full, make_plant(sc), sc.steps)
        assert lane.node.lane.answered == 0 and len(lane.controls) == sc.steps


def test_a_state_that_comes_while_another_thread_computes_is_filed_and_computed_by_that_thread():
    sc = load_scenario("paper-d2", T=0.1)
    obs = make_plant(sc).observe()
    with _pair(sc) as (lane, _full):
        node = lane.node
        assert node.mailbox.claim()               # another thread computing
        assert lane.offer(_state(0, obs, 0.0)) is None
        assert node.lane.answered == 0
        items = node.mailbox.take()               # what that thread finds when it is done
        assert [it.state.seq for it in items] == [0]
        node.responder.compute(items)
        assert node.mailbox.take() == []          # the claim let go
        assert [c.seq for c in lane.controls] == [0]
        assert lane.offer(_state(1, obs, 0.005)) is not None and node.lane.answered == 1

"""A controller serving a run pattern answers a batch of history states exactly as it answers each alone."""

from __future__ import annotations

import time

from svc_util import peer

from controller.backends import make_backend
from controller.config import ControllerConfig
from controller.node import ControllerNode
from pide.scenario import load_scenario
from plant_sim import make_plant
from services import keys, schema

import stamped  # noqa: E402  (tests/ is on sys.path)


def test_a_batch_of_history_states_gets_the_start_of_run_correction_of_each_state():
    # paper-d1 with the history: at t = 2 (m = 400 samples of dt = 0.005 since the start, H = 701) the nodes
    # whose lag reaches just before t = 0 carry w_start[400] != 0, which the history law corrects only with t known
    sc = load_scenario("paper-d1", T=3.0).with_overrides(scheme="characteristics", delay_state="history")
    plant = make_plant(sc)
    for _ in range(80):
        plant.step(0.3)
    obs = plant.observe()
    h = obs.history
    runs = ["fleet/p000", "fleet/p001"]
    node = ControllerNode(peer(), ControllerConfig(runs="fleet/*", backend="exact"))
    got: dict[str, float] = {}
    node.responder.publish = lambda key, payload: got.__setitem__(  # no bus needed
        key, schema.decode_control(payload).u)
    try:
        items = []
        for run in runs:
            node.intake.accept_meta(run, stamped.encode_meta(run, sc.to_dict(), n=sc.n,
                                                             control_period=sc.control_period, steps=sc.steps,
                                                             mode="realtime", rate_hz=200.0,
                                                             delay_state="history", history_len=h.length,
                                                             history_dt=h.dt))
        for run in runs:   # admitted after both runs' backends are built: not past their 5 ms deadline when computed
            payload = stamped.encode_state(run, 80, obs.t, obs.tau, obs.x, h, u_applied=0.3, last_rtt_ns=-1)
            items.append(node.intake.admit(run, payload, time.monotonic_ns()))
        node.responder.compute(items)                   # one batch: both runs share the exact backend
        alone = make_backend("exact", n=sc.n).control(obs.tau, obs.x, h)
        without_t = make_backend("exact", n=sc.n).control(obs.tau, obs.x, type(h)(h.y, h.dt))
        assert abs(alone - without_t) > 1e-3             # the correction matters at this t
        assert [got[keys.control(r)] for r in runs] == [alone, alone]   # bit for bit the single-state U
    finally:
        node.close()

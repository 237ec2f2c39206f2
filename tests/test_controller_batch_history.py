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


def _history_batch(B: int = 3):
    """``B`` states of the exact-transport plant under different delays (paper-d2 shifted), with their histories."""
    import numpy as np

    from pide.delay_state import OutletHistory

    sc = load_scenario("paper-d2", T=1.0).with_overrides(scheme="characteristics", delay_state="history")
    plant = make_plant(sc)
    for _ in range(40):
        plant.step(0.3)
    o = plant.observe()
    taus = np.stack([o.tau * (1.0 - 0.02 * b) for b in range(B)])          # B distinct delays, all covered
    xs = np.stack([o.x * (1.0 + 0.1 * b) for b in range(B)])
    ys = np.stack([o.history.y * (1.0 - 0.1 * b) for b in range(B)])
    return taus, xs, OutletHistory(ys, o.history.dt, t=np.full(B, o.t)), o


def test_a_batch_of_histories_equals_each_state_alone_also_past_the_cache():
    """The exact law's batch of outlet histories, through a cache smaller than the batch's delays (each row's weights
    then built and dropped in turn): every row bit for bit the row alone, on a backend of its own."""
    import numpy as np

    from pide.delay_state import OutletHistory

    taus, xs, hist, o = _history_batch(3)
    alone = [make_backend("exact", n=20).control(taus[b], xs[b], OutletHistory(hist.y[b], hist.dt, t=o.t))
             for b in range(3)]
    for cache_size in (1, 64):
        b = make_backend("exact", n=20, cache_size=cache_size)
        for _ in range(2):
            np.testing.assert_array_equal(b.control_batch(taus, xs, hist), alone)


def test_a_batch_of_histories_is_checked_once_and_refused_naming_what():
    import numpy as np
    import pytest

    from pide.delay_state import OutletHistory

    taus, xs, hist, _ = _history_batch(3)
    b = make_backend("exact", n=20)
    with pytest.raises(ValueError, match=r"batch sizes differ: tau 3, x 3, history y 2"):
        b.control_batch(taus, xs, OutletHistory(hist.y[:2], hist.dt))
    bad = hist.y.copy()
    bad[1, 5] = np.nan
    with pytest.raises(ValueError, match=r"outlet history: y has 1 non-finite value"):
        b.control_batch(taus, xs, OutletHistory(bad, hist.dt))
    with pytest.raises(ValueError, match=r"history y: expected shape \(B, 101\) for n = 20, got \(101,\)"):
        b.control_batch(taus, xs, OutletHistory(hist.y[0], hist.dt))
    with pytest.raises(ValueError, match=r"outlet history: dt must be a positive number, got -1.0"):
        b.control_batch(taus, xs, OutletHistory(hist.y, -1.0))
    short = OutletHistory(hist.y[:, -5:], hist.dt)       # 5 samples cover 4 dt, shorter than the longest delay
    with pytest.raises(ValueError, match=r"shorter than the longest delay"):
        b.control_batch(taus, xs, short)

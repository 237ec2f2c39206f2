"""The exact law on a decoded State (the controller's hot path, no second check) gives the U of ``control``."""

import pytest

from controller.backends.exact import ExactBackend
from pide.scenario import load_scenario
from plant_sim import make_plant
from services import schema


@pytest.mark.parametrize("decode", [schema.decode_state, schema.decode_state_reference],
                         ids=["decoder", "reference decoder"])
@pytest.mark.parametrize("name,over", [("paper-d2", {}), ("paper-d1", {"scheme": "characteristics",
                                                                        "delay_state": "history"})])
def test_control_decoded_is_control_bit_for_bit(name, over, decode, rng):
    """On the state as the compiled parser gives it (read in place) and as the reference gives it (arrays), from
    t = 0 on (the history law's start-of-run correction)."""
    sc = load_scenario(name, n=20, **over)
    plant = make_plant(sc)
    fresh, warm = ExactBackend(n=sc.n), ExactBackend(n=sc.n)
    meta = None
    for k in range(40):
        obs = plant.observe()
        hist = obs.history
        payload = schema.encode_state("r1", obs.k, obs.t, obs.tau, obs.x, hist if hist is not None else obs.u,
                                      send_mono_ns=1, send_wall_ns=1)
        if meta is None:
            meta = schema.decode_meta(schema.encode_meta(
                "r1", sc.to_dict(), n=sc.n, control_period=sc.control_period, steps=sc.steps, mode="lockstep",
                start_wall_ns=1, scheme=sc.scheme, domain=sc.domain, delay_state=sc.delay_state_kind,
                history_len=hist.length if hist is not None else 0, history_dt=hist.dt if hist is not None else 0.0))
        st = decode(payload, run_id="r1", meta=meta)
        U = warm.control_decoded(st)                   # from its cache after the first state
        assert U == fresh.control(obs.tau, obs.x, obs.delay_state), k
        assert U == warm.control(st.tau, st.x, st.delay), k
        plant.step(U + float(rng.normal(scale=0.1)))
    assert warm.solves == 1

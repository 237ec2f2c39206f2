"""The controller's parts without a session: the intake (RunMeta, admission, seq gate, plant loss, replicas) and
the responder (grouping, one or a batch of states -> published controls, refusals to a sink), with real codecs,
real backends and an injected clock."""

from __future__ import annotations

import logging

import numpy as np

from controller.backend_pool import BackendPool
from controller.backends import make_backend
from controller.config import ControllerConfig
from controller.intake import Intake
from controller.replicas import owner
from controller.responder import Responder
from pide.scenario import load_scenario
from pide_testkit import stamped
from plant_sim import make_plant
from services import keys, schema
from services.enums import NodeStatus, Reason
from services.peer_watch import PEER_GRACE_S


class Clock:
    def __init__(self):
        self.ns = 10**9

    def __call__(self):
        return self.ns


class Parts:
    """An intake, a backend pool and a responder wired as the node wires them, with lists for sinks."""

    def __init__(self, config: ControllerConfig):
        self.clock = Clock()
        self.rejected: list[tuple[str, str, str]] = []
        self.notes: list[tuple[str, str]] = []
        self.published: list[tuple[str, schema.ControlData]] = []
        self.asked: list[str] = []
        self.submitted = []
        config = config.validate()
        self.intake = Intake(config, self.clock, reject=self.reject, note=self.note,
                             ask_meta=lambda ctx: self.asked.append(ctx.run), accepted=self.accepted,
                             submit=self.submitted.append)
        self.responder = Responder(config, publish=lambda k, p: self.published.append((k, schema.decode_control(p))),
                                   reject=self.reject, note=self.note, record=lambda *_: None, clock=self.clock,
                                   wall_ns=lambda: 1, lock=self.intake.lock)
        self.pool = BackendPool(config, self.clock, logging.getLogger("test"), note=self.note,
                                solved=self.responder.solved, compute_lock=self.responder.compute_lock)

    def reject(self, run, reason, text, seq=0, kind="rejected_state"):
        self.rejected.append((run, str(reason), kind))

    def note(self, run, level, kind, text, **_kw):
        self.notes.append((run, kind))
        return True

    def accepted(self, ctx, meta):
        self.pool.build(ctx, meta)


SC = load_scenario("paper-d2", T=0.2)


def _meta(run, instance="", **kw):
    return stamped.encode_meta(run, SC.to_dict(), n=SC.n, control_period=SC.control_period, steps=SC.steps,
                               mode="realtime", rate_hz=200.0, instance=instance, **kw)


def _state(run, seq, obs, attempt=0, tau=None):
    return stamped.encode_state(run, seq, seq * SC.control_period, obs.tau if tau is None else tau, obs.x, obs.u,
                                u_applied=0.0, last_rtt_ns=-1, attempt=attempt)


def test_the_first_valid_run_meta_wins_and_a_waiting_one_is_taken_with_its_token():
    p = Parts(ControllerConfig(runs="fleet/*", backend="exact"))
    p.intake.meta_from_bus("fleet/a", _meta("fleet/a", instance="p1"))    # its plant holds no token yet: waits
    p.intake.meta_from_bus("fleet/a", _meta("fleet/a", instance="p2"))
    assert p.intake.context("fleet/a").meta is None and not p.rejected
    p.intake.on_plant_instance("fleet/a", "p2", True)                    # p2's token: its RunMeta is taken
    ctx = p.intake.context("fleet/a")
    assert ctx.meta is not None and ctx.meta.instance == "p2" and "exact" in ctx.backends
    assert p.rejected == [("fleet/a", Reason.OTHER_INSTANCE.value, "rejected_meta")]   # p1's never will be
    p.intake.accept_meta("fleet/a", stamped.encode_meta("fleet/a", SC.to_dict(), n=SC.n,
                                                        control_period=SC.control_period, steps=SC.steps,
                                                        mode="realtime", rate_hz=100.0, instance="p2"))
    assert p.rejected[-1] == ("fleet/a", Reason.CONFLICTING.value, "rejected_meta") and ctx.meta.rate_hz == 200.0


def test_a_run_meta_without_an_instance_is_refused_while_a_plant_of_the_run_holds_its_token():
    """A version-2 RunMeta (no instance, no token to check) is the run's only where no plant of the run declares
    one; while plant p1 holds its token it is refused (issue 25 item 7), and p1's own RunMeta is then taken."""
    p = Parts(ControllerConfig(runs="fleet/*", backend="exact"))
    p.intake.meta_from_bus("fleet/v2", _meta("fleet/v2"))                 # no plant token on the run: taken
    assert p.intake.context("fleet/v2").meta is not None and not p.rejected
    p.intake.on_plant_instance("fleet/a", "p1", True)
    p.intake.meta_from_bus("fleet/a", _meta("fleet/a"))                   # p1 is alive: not the run's
    assert p.intake.context("fleet/a").meta is None
    assert p.rejected == [("fleet/a", Reason.OTHER_INSTANCE.value, "rejected_meta")]
    p.intake.meta_from_bus("fleet/a", _meta("fleet/a", instance="p1"))
    assert p.intake.context("fleet/a").meta.instance == "p1" and len(p.rejected) == 1


def test_admission_asks_for_the_meta_then_admits_each_seq_once():
    p = Parts(ControllerConfig(runs="fleet/*", backend="exact"))
    obs = make_plant(SC).observe()
    assert p.intake.admit("fleet/a", _state("fleet/a", 0, obs), p.clock.ns + 1) is None
    assert p.asked == ["fleet/a"] and p.rejected[-1] == ("fleet/a", Reason.NO_METADATA.value, "rejected_state")
    p.intake.accept_meta("fleet/a", _meta("fleet/a"))
    item = p.intake.admit("fleet/a", _state("fleet/a", 3, obs), p.clock.ns + 2)
    assert item is not None and item.state.seq == 3
    p.responder.compute([item])
    assert [(k, c.seq) for k, c in p.published] == [(keys.control("fleet/a"), 3)]
    assert p.intake.admit("fleet/a", _state("fleet/a", 3, obs), p.clock.ns + 3) is None   # answered already
    assert p.intake.admit("fleet/a", _state("fleet/a", 2, obs), p.clock.ns + 4) is None   # older than the answered
    assert [r[1] for r in p.rejected[-2:]] == [Reason.DUPLICATE_SEQ.value, Reason.STALE_SEQ.value]
    ctx = p.intake.context("fleet/a")
    assert (ctx.received, ctx.answered) == (4, 1)


def test_a_plant_gone_past_the_grace_period_ends_its_run_and_one_back_revives_it():
    p = Parts(ControllerConfig(runs="fleet/*", backend="exact"))
    ctx = p.intake.context("fleet/a")
    p.intake.on_plant("fleet/a", True)
    assert p.asked == ["fleet/a"]                       # a plant without a RunMeta yet is asked for it
    p.intake.on_plant("fleet/a", False)
    grace = int(PEER_GRACE_S * 1e9)
    assert p.intake.run_over(ctx, p.clock.ns + grace) is None
    assert p.intake.run_over(ctx, p.clock.ns + grace + 1) is NodeStatus.PEER_LOST
    assert ("fleet/a", "peer_lost") in p.notes
    p.intake.on_plant("fleet/a", True)
    assert p.intake.run_over(ctx, p.clock.ns + 10 * grace) is None and ("fleet/a", "peer_back") in p.notes
    p.intake.on_end("fleet/a", stamped.encode_summary("fleet/a", "controller", "ok", {}))   # not the plant's
    assert p.rejected[-1] == ("fleet/a", Reason.WRONG_NODE.value, "rejected_end") and not ctx.ended
    p.intake.on_end("fleet/a", stamped.encode_summary("fleet/a", "plant", "ok", {}))
    assert p.intake.run_over(ctx, p.clock.ns) is NodeStatus.OK


def test_a_replica_keeps_the_newest_state_of_a_run_it_does_not_own_and_answers_it_on_a_take_over():
    run = next(f"fleet/r{i}" for i in range(100) if owner({"a", "b"}, f"fleet/r{i}") == "b")
    p = Parts(ControllerConfig(runs="fleet/*", backend="exact", replica="a"))
    p.intake.accept_meta(run, _meta(run))
    obs = make_plant(SC).observe()
    members = p.intake.membership
    members.update("a", True)
    members.update("b", True)
    assert p.intake.admit(run, _state(run, 1, obs), p.clock.ns + 1) is None and not p.submitted    # b's run
    members.update("b", False)                                                     # b went: a takes it over
    assert [it.state.seq for it in p.submitted] == [1] and (run, "replica_takeover") in p.notes


def test_the_responder_batches_runs_that_share_a_backend_bit_for_bit_and_sinks_what_the_backend_refuses():
    p = Parts(ControllerConfig(runs="fleet/*", backend="exact"))
    plant = make_plant(SC)
    for _ in range(5):
        plant.step(0.2)
    obs = plant.observe()
    runs = ["fleet/a", "fleet/b", "fleet/c"]
    for run in runs:
        p.intake.accept_meta(run, _meta(run))
    assert len({id(p.intake.context(r).backends["exact"]) for r in runs}) == 1      # one shared backend
    s = np.linspace(0, 1, SC.n + 1)
    bad_tau = 0.5 + 0.4 * np.sin(40 * s)          # tau' > 1 where tau < s: not in D, the exact law refuses it
    items = [p.intake.admit(r, _state(r, 5, obs, tau=bad_tau if r == "fleet/b" else None), p.clock.ns + 1)
             for r in runs]
    p.responder.compute(items)
    alone = make_backend("exact", n=SC.n).control(obs.tau, obs.x, obs.u)
    assert [(k, c.u) for k, c in p.published] == [(keys.control("fleet/a"), alone), (keys.control("fleet/c"), alone)]
    assert p.rejected == [("fleet/b", Reason.BACKEND_REFUSED.value, "rejected_state")]
    assert [p.intake.context(r).answered for r in runs] == [1, 0, 1]

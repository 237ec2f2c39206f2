"""The multi-host deployment across real network boundaries: three Linux network namespaces joined by veth pairs,
a ``pide router`` in each (routers b and c reach router a through a relay that delays every byte 1 ms +- 0.2 ms
each way: deploy/netns/relay.py), the plant on a, controller replicas on b and c, the recorder on c, realtime at
100 Hz (a 200 Hz tick is about the round trip over these links on 2 vCPUs: deploy/netns/multihost.py measures
it). Plain: the replica that owns the run (on c) is SIGKILLed and the one on b takes over, then the link a-b is
cut for 2 s (the plant holds, falls back to U = 0, and recovers). Secure: the same hosts over mutual TLS with the
routers' and nodes' certificates, through the same relays. deploy/netns/multihost.py runs longer versions and
gives the figures of deploy/README.md. Root only (skipped elsewhere, with the reason)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "deploy" / "netns"))
import multihost  # noqa: E402
import topology  # noqa: E402

WHY = topology.available()
pytestmark = pytest.mark.skipif(WHY is not None, reason=f"{WHY}: the multi-host test needs 'ip netns'")

RATE, HOLD = 100.0, 0.25


def _namespaces() -> set[str]:
    return {line.split()[0] for line in topology._ip("netns", "list").stdout.splitlines() if line.strip()}


def _check_run(r: dict, K: int) -> None:
    # the run's data all arrives, faults or not (an event a node published before the recorder existed, or one
    # over a cut link, is counted apart and does not fail the recording: recorder/accounting.py)
    assert (r["plant_exit"], r["recorder_exit"], r["status"], r["steps"]) == (0, 0, "ok", K), r
    # every state reached the recorder on host c through routers a and c: nothing lost, the file complete
    assert r["recording_complete"] and r["states_seqs_complete"] and r["lost_states"] == 0, r


@pytest.mark.slow
@pytest.mark.realtime
def test_plain_three_hosts_survive_a_replica_kill_and_a_cut_link(tmp_path):
    seconds, kill_at, cut_at, cut_s = 7.0, 1.0, 2.0, 2.0
    with topology.Topology() as net:
        mesh = multihost.start_mesh(net, tmp_path, False, delay_ms=1.0, jitter_ms=0.2)
        r = multihost.run_once(mesh, "net/plain", seconds, RATE, HOLD, faults=True, kill_at=kill_at, cut_at=cut_at,
                               cut_s=cut_s)
        names = {h.name for h in net.hosts.values()}
    assert not names & _namespaces()   # nothing is left of the hosts
    _check_run(r, int(seconds * RATE))
    # the replica on host b answered the run within a second of the SIGKILL of its owner on host c
    assert r["failover_s"] is not None and r["failover_s"] < 1.0, r
    assert r["takeover_event_s"] is not None and r["takeover_event_s"] < 1.0, r
    # the cut: hold, then U = 0 once the hold since the last answer is over; answers again after the link is back
    # (TCP retransmits: the stalled link is not a closed one; the controller resynchronises on the run's states)
    assert r["cut_fallback_zero_s"] is not None and HOLD - 0.05 <= r["cut_fallback_zero_s"] < HOLD + 0.5, r
    assert r["recovered_after_up_s"] is not None and 0 < r["recovered_after_up_s"] < 3.5, r
    # outside the two fault windows the controller answers the states (in time or late: the deadline misses over
    # these links, 100 and 200 Hz, are measured by deploy/netns/multihost.py, deploy/README.md)
    assert r["steps_outside_faults"] > 0.2 * seconds * RATE
    assert r["answered_outside_faults"] >= 0.9 * r["steps_outside_faults"], r


@pytest.mark.slow
@pytest.mark.realtime
def test_secure_three_hosts_run_over_tls_through_the_relays(tmp_path):
    seconds = 2.5
    with topology.Topology() as net:
        mesh = multihost.start_mesh(net, tmp_path, True, delay_ms=1.0, jitter_ms=0.2)
        r = multihost.run_once(mesh, "net/secure", seconds, RATE, HOLD, faults=False)
        names = {h.name for h in net.hosts.values()}
    assert not names & _namespaces()
    assert "routing on tls/0.0.0.0:7447" in (tmp_path / "router-a.log").read_text()
    _check_run(r, int(seconds * RATE))
    assert r["answered"] >= 0.9 * seconds * RATE, r

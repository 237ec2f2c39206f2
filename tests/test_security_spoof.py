"""Spoofing a secure run: sessions holding the ``viewer`` and the ``recorder`` certificates answer every state
with a spoofed control for the right seq, a future-seq state and spoofed ``end/plant`` / ``end/controller``
summaries. The access-control policy drops all of it at the receiving nodes: the plant applies exactly the
in-process reference U, the controller is not stopped and sees only the plant's states, the recorder records
only the real run.

``python tests/test_security_spoof.py [T]`` runs the same probe with and without secure mode and prints the
counts (the figures quoted in docs/SECURITY.md).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

from pide_testkit.probes import spoof_probe
from services import security


@pytest.mark.slow
def test_spoofers_with_other_roles_certificates_change_nothing_in_a_secure_run(tmp_path):
    certs = tmp_path / "pki"
    security.generate(certs, ["viewer"])
    r = spoof_probe(tmp_path, certs, T=0.5)
    K = r["steps"]
    assert K == 100
    # the spoofers were live readers of the run and tried on every state
    assert r["states_seen_by_spoofers"] == [K + 1, K + 1] and r["spoofs_sent"] == 8 * (K + 1)
    # 0 spoofed controls applied: the plant's U is the in-process reference, bit for bit
    assert r["status"] == "ok" and r["U_equals_reference"] and r["spoofed_controls_applied"] == 0
    assert r["final_x_norm"] == r["reference_final_x_norm"]
    # nothing spoofed even reached the plant's or the controller's subscribers
    assert r["plant_rejected"] == 0 and r["plant_stale"] == 0
    assert (r["controller_received"], r["controller_answered"], r["controller_rejected"]) == (K + 1, K, 0)
    # a spoofed end/plant stopped nothing: both nodes served to the real end and exited cleanly on it
    assert r["codes"] == {"controller": 0, "recorder": 0}
    assert r["recorded_state_seqs"] == list(range(K + 1)) and r["recorded_controls"] == K
    assert r["recorded_end_plant"] == 1


if __name__ == "__main__":  # the figures of docs/SECURITY.md
    import tempfile

    T = float(sys.argv[1]) if len(sys.argv) > 1 else 4.0
    with tempfile.TemporaryDirectory() as d:
        certs = Path(d) / "pki"
        security.generate(certs, ["viewer"])
        for c in (None, certs):
            r = spoof_probe(Path(d), c, T=T)
            r.pop("recorded_state_seqs")
            print(json.dumps(r, sort_keys=True))

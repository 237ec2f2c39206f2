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
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

sys.path.insert(0, str(Path(__file__).resolve().parent))
from svc_util import finish, ports, spawn  # noqa: E402

from controller.backends import make_backend  # noqa: E402
from controller.options import backend_options  # noqa: E402
from pide.scenario import load_scenario  # noqa: E402
from plant_sim.closed_loop import simulate  # noqa: E402
from plant_sim.node import PlantNode, PlantSettings  # noqa: E402
from recorder.mcapfile import read_run  # noqa: E402
from services import keys, runtime, schema, security  # noqa: E402
from services.session import SessionOptions, open_session  # noqa: E402

import stamped  # noqa: E402  (tests/ is on sys.path)

SPOOF_U = 1.0e3  # a spoofed control that is applied shows at once in U and in ||x||
SPOOF_T0 = 1.0e6  # spoofed states carry t >= this


class Spoofer:
    """A session that answers each state of ``run`` with spoofed messages (counted)."""

    def __init__(self, opts: SessionOptions, run: str):
        self.session = open_session(opts)
        self.run = run
        self.states_seen = 0
        self.sent = 0
        self._lock = threading.Lock()
        # (remote states only: its own spoofed states would otherwise come back to it)
        self._sub = self.session.declare_subscriber(keys.state(run), zenoh.handlers.Callback(
            self._on_state, indirect=False), allowed_origin=zenoh.Locality.REMOTE)

    def _on_state(self, smp) -> None:
        try:
            st = schema.decode_state(smp.payload.to_bytes())
        except schema.SchemaError:
            return
        if st.t >= SPOOF_T0:
            return  # another spoofer's state (plain run): answering it would chain without end
        run, s = self.run, self.session
        s.put(keys.control(run), stamped.encode_control(run, st.seq, SPOOF_U, "exact"))
        s.put(keys.state(run), stamped.encode_state(run, st.seq + 1, SPOOF_T0 + st.t, st.tau, st.x + 1.0, st.u))
        s.put(keys.end(run, "plant"), stamped.encode_summary(run, "plant", "ok", {}))
        s.put(keys.end(run, "controller"), stamped.encode_summary(run, "controller", "ok", {}))
        with self._lock:
            self.states_seen += 1
            self.sent += 4

    def close(self) -> None:
        self._sub.undeclare()
        self.session.close()


def spoof_probe(tmp: Path, certs: Path | None, T: float = 0.5) -> dict:
    """One lockstep run (plant in this process, controller and recorder as processes) under two spoofers.

    ``certs``: secure mode with that certificate set (spoofers hold ``viewer`` and ``recorder``
    certificates); None: plain tcp and spoofers with no credentials at all.
    """
    run = "spoof-" + ("tls" if certs else "tcp")
    p_rec, p_ctl, p_plant = ports(3)
    proto = "tls" if certs else "tcp"
    ep = {n: f"{proto}/127.0.0.1:{p}" for n, p in (("rec", p_rec), ("ctl", p_ctl), ("plant", p_plant))}
    tls = ["--tls", str(certs)] if certs else []
    rec = spawn(["recorder", "--run", run, "--out", str(tmp / f"{run}.mcap"), "--exit-on-end",
                 "--listen", ep["rec"], *tls], tmp / f"{run}.rec.log")
    ctl = spawn(["controller", "--run", run, "--backend", "exact", "--exit-on-end", "--listen", ep["ctl"],
                 "--connect", ep["rec"], *tls], tmp / f"{run}.ctl.log")

    def opts(role, listen=(), connect=()):
        return SessionOptions(listen=list(listen), connect=list(connect), tls_dir=str(certs) if certs else None,
                              tls_role=role if certs else None)

    sc = load_scenario("paper-d2", T=T)
    node = PlantNode(open_session(opts("plant", [ep["plant"]], [ep["rec"], ep["ctl"]])), sc, run,
                     PlantSettings(timeout_s=10.0), log=runtime.setup_logging("plant", "WARNING"))
    spoofers = []
    try:
        node.start()
        spoofers = [Spoofer(opts(role, connect=[ep["plant"], ep["ctl"], ep["rec"]]), run)
                    for role in ("viewer", "recorder")]
        missing = node.wait_for(run, ["controller", "recorder"], 60)
        assert not missing, (missing, (tmp / f"{run}.ctl.log").read_text(), (tmp / f"{run}.rec.log").read_text())
        res = node.run_loop()
        out = {"status": res.status.value, **res.summary}
        time.sleep(0.3)
    finally:
        for s in spoofers:
            s.close()
        node.close()
    codes = {"controller": finish(ctl, 20), "recorder": finish(rec, 30)}
    ctl_log = (tmp / f"{run}.ctl.log").read_text()
    ctl_summary = json.loads(ctl_log.strip().splitlines()[-1]) if codes["controller"] == 0 else {}
    ref = simulate(sc, make_backend("exact", **backend_options("exact", sc)))
    U = np.array(node.U_applied)
    log = read_run(tmp / f"{run}.mcap")
    return {
        "secure": certs is not None, "steps": sc.steps, "status": out["status"], "codes": codes,
        "spoofs_sent": sum(s.sent for s in spoofers), "states_seen_by_spoofers": [s.states_seen for s in spoofers],
        "U_equals_reference": bool(U.shape == ref.U.shape and np.array_equal(U, ref.U)),
        "spoofed_controls_applied": int(np.sum(U == SPOOF_U)),
        "plant_rejected": out["rejected_controls"], "plant_stale": out["stale_controls"],
        "final_x_norm": out["final_x_norm"], "reference_final_x_norm": float(ref.x_norm()[-1]),
        "controller_received": ctl_summary.get("received"), "controller_answered": ctl_summary.get("answered"),
        "controller_rejected": ctl_summary.get("rejected"),
        "recorded_state_seqs": [s.seq for s in log.states()], "recorded_controls": len(log.controls()),
        "recorded_end_plant": log.topics().get(keys.end(run, "plant"), 0),
    }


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

"""Forged messages and the spoofing probe, shared by the fault tests and benchmarks/faults.py.

:func:`forgeries` are the one-message stops and poisoned metadata that a plain (unauthenticated) bus lets
anyone publish, :func:`fuzzed_forgeries` the ones the fuzzing found; :func:`spoof_probe` is one lockstep run
under two :class:`Spoofer` sessions, plain or secure (the figures of docs/SECURITY.md).
"""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

from controller.backends import make_backend
from controller.options import backend_options
from pide.scenario import load_scenario
from pide_testkit import stamped
from pide_testkit.bus import finish, ports, spawn, wait_until
from plant_sim.closed_loop import simulate
from plant_sim.node import PlantNode, PlantSettings
from recorder.mcapfile import read_run
from services import keys, runtime, schema
from services import pide_pb2 as pb
from services.session import SessionOptions, open_session


def forgeries(run: str) -> list[tuple[str, bytes]]:
    """One-message stops and poisoned metadata that a plain (unauthenticated) bus lets anyone publish."""
    bad_stats = pb.NodeSummary(schema_version=schema.SCHEMA_VERSION, run_id=run, node="plant", status="ok",
                               stats_json="{").SerializeToString()
    return [
        (keys.end(run, "plant"), b"\x00garbage"),                                     # not a NodeSummary
        (keys.end(run, "plant"), bad_stats),                                          # stats_json = "{"
        (keys.end(run, "plant"), stamped.encode_summary("other-run", "plant", "ok", {})),  # another run
        (keys.end(run, "plant"), stamped.encode_summary(run, "viewer", "ok", {})),     # not from the plant
        (keys.end(run, "controller"), bad_stats),
        (keys.meta(run), stamped.encode_meta(run, {"not": "a scenario"}, n=20, control_period=0.005, steps=10,
                                            mode="lockstep")),
        (keys.meta(run), pb.RunMeta(schema_version=schema.SCHEMA_VERSION, run_id=run, scenario_json="{",
                                    n=20).SerializeToString()),
        (keys.state(run), b"\xff" * 64),
    ]


def fuzzed_forgeries(run: str) -> list[tuple[str, bytes]]:
    """Forgeries the fuzzing found: a scenario section that is not a table and a plant step that is a list (each
    stopped the recorder with a TypeError), and a 5000-digit integer in a summary's statistics."""
    scenario = {"functions": {"c": "20*(1-s)", "f": "1", "tau": "0.5", "x0": "1"}, "plant": {"dt": []}}
    return [(keys.meta(run), stamped.encode_meta(run, {"functions": "cftaux0"}, n=20, control_period=0.005, steps=10,
                                                 mode="realtime", rate_hz=200.0)),
            (keys.meta(run), stamped.encode_meta(run, scenario, n=20, control_period=0.005, steps=10, mode="realtime",
                                                 rate_hz=200.0)),
            (keys.end(run, "plant"), pb.NodeSummary(schema_version=schema.SCHEMA_VERSION, run_id=run, node="plant",
                                                    status="ok", stats_json='{"a": ' + "7" * 5000 + "}"
                                                    ).SerializeToString())]


# ----------------------------------------------------------------------------- spoofing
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
        # the spoofers (their state subscribers declared at once) are linked to the plant's session before the
        # plant starts: the declarations a new link carries reach the plant ahead of its first state
        spoofers = [Spoofer(opts(role, connect=[ep["plant"], ep["ctl"], ep["rec"]]), run)
                    for role in ("viewer", "recorder")]
        plant_zid = str(node.session.info.zid())
        wait_until(lambda: all(plant_zid in {str(z) for z in sp.session.info.peers_zid()} for sp in spoofers), 30,
                   "the spoofers linked to the plant")
        node.start()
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

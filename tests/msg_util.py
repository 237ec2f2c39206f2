"""Valid pide messages of every type for the file, report and live-view tests (built with services.schema).

Each function returns the payload bytes a node would publish; the RunMeta carries a real, valid
scenario (the ``paper-d2`` preset), so it passes the one RunMeta decoder every consumer uses.
"""

from __future__ import annotations

import time

import numpy as np

from pide.scenario import load_scenario
from services import pide_pb2 as pb
from services import schema

#: the wall clock every message below carries unless told otherwise [ns]
WALL0 = 1_700_000_000_000_000_000


def scenario(T: float = 0.5, n: int = 20):
    """The paper-d2 scenario with horizon ``T`` (control period 0.005: ``T / 0.005`` steps) on grid ``n``."""
    return load_scenario("paper-d2", T=T, n=n)


def meta(run: str, T: float = 0.5, n: int = 20, mode: str = "realtime", rate_hz: float = 200.0,
         start_wall_ns: int = WALL0) -> bytes:
    """A RunMeta of the paper-d2 scenario that decodes (``steps = T / 0.005``)."""
    sc = scenario(T, n)
    return schema.encode_meta(run, sc.to_dict(), n=sc.n, control_period=sc.control_period, steps=sc.steps,
                              mode=mode, rate_hz=rate_hz if mode == "realtime" else 0.0, scheme=sc.scheme,
                              domain=sc.domain, start_wall_ns=start_wall_ns)


def state(run: str, seq: int, x, *, n: int | None = None, u_applied: float = 0.0, rtt: int = -1, t: float | None = None,
          wall: int | None = None) -> bytes:
    """A State of grid ``n`` (default: len(x) - 1) with profile ``x``, tau = 0.5, u = 0."""
    x = np.asarray(x, dtype=float)
    n = len(x) - 1 if n is None else n
    m = n + 1
    data = schema.encode_state(run, seq, seq * 0.005 if t is None else t, np.full(m, 0.5), x, np.zeros((m, m)),
                               send_mono_ns=time.monotonic_ns(), send_wall_ns=WALL0 + seq if wall is None else wall,
                               u_applied=u_applied, last_rtt_ns=rtt)
    msg = pb.State.FromString(data)
    if not np.isfinite(msg.x_rms):
        # encode_state's x_rms (sqrt of a plain dot product) overflows past |x| ~ 1e154: the RMS of the finite
        # samples, computed with scaling, is what the field holds for such a state
        scale = float(np.max(np.abs(x)))
        msg.x_rms = scale * float(np.sqrt(np.mean((x / scale) ** 2)))
        data = msg.SerializeToString()
    return data


def control(run: str, seq: int, u: float, backend: str = "exact", *, shadow: bool = False, compute_ns: int = 0,
            t: float | None = None, wall: int | None = None) -> bytes:
    """A Control answering ``seq`` with ``u``."""
    return schema.encode_control(run, seq, u, backend, send_mono_ns=time.monotonic_ns(),
                                 send_wall_ns=WALL0 + seq if wall is None else wall, compute_ns=compute_ns,
                                 t=seq * 0.005 if t is None else t, shadow=shadow)


def summary(run: str, node: str = "plant", *, deadline_misses: int = 0, published: dict | None = None,
            final_x_norm: float = 0.0, stats: dict | None = None, steps: int = 0) -> bytes:
    """A NodeSummary with status ok."""
    return schema.encode_summary(run, node, "ok", published or {}, send_mono_ns=time.monotonic_ns(),
                                 send_wall_ns=WALL0, deadline_misses=deadline_misses, final_x_norm=final_x_norm,
                                 stats=stats, steps=steps)


def event(run: str, node: str = "plant", kind: str = "fallback_hold", text: str = "holding", seq: int = 0) -> bytes:
    """An Event at level warning."""
    return schema.encode_event(run, node, "warning", kind, text, send_mono_ns=time.monotonic_ns(), send_wall_ns=WALL0,
                               seq=seq, reason="test")


def record_run(path, run: str = "r", steps: int = 100, *, chunk_size: int = 8 * 1024, n: int = 20, shadow: str = "",
               x_of=None, u_of=None, shadow_of=None, finish: bool = True):
    """Write a run as the recorder does (McapLog): meta, states 0..steps, controls (and a shadow), the plant's summary.

    ``x_of(k)``, ``u_of(k)``, ``shadow_of(k)`` give the state profile and the U values (default: a decaying
    cosine, ``U_k = 0.01 k``, ``U_k / 2``). Returns the McapLog (finished unless ``finish`` is False).
    """
    from recorder.mcapfile import McapLog
    from services import keys

    s = np.linspace(0.0, 1.0, n + 1)
    x_of = x_of or (lambda k: np.exp(-0.01 * k) * np.cos(3 * s))
    u_of = u_of or (lambda k: 0.01 * k)
    shadow_of = shadow_of or (lambda k: 0.005 * k)
    log = McapLog(path, chunk_size=chunk_size)
    t = WALL0 + 10**6

    def put(key, type_name, data, seq, send):
        log.write(key, type_name, data, log_time=send + 50_000, publish_time=send, sequence=seq)

    # every message has its own log time (t + 10 k + 0/5/6; the meta before, the summary after)
    put(keys.meta(run), "pide.v1.RunMeta", meta(run, T=steps * 0.005, n=n), 0, t - 100)
    for k in range(steps + 1):
        put(keys.state(run), "pide.v1.State", state(run, k, x_of(k), rtt=200_000 + k if k else -1, wall=t + 10 * k),
            k, t + 10 * k)
        if k < steps:
            put(keys.control(run), "pide.v1.Control", control(run, k, u_of(k), compute_ns=30_000, wall=t + 10 * k + 5),
                k, t + 10 * k + 5)
            if shadow:
                put(keys.shadow(run, shadow), "pide.v1.Control",
                    control(run, k, shadow_of(k), shadow, shadow=True, wall=t + 10 * k + 6), k, t + 10 * k + 6)
    put(keys.end(run, "plant"), "pide.v1.NodeSummary", summary(run, steps=steps, final_x_norm=0.5), 0,
        t + 10 * steps + 7)
    log.metadata("pide.recorder", {"reason": "end-of-run"})
    if finish:
        log.finish()
    return log

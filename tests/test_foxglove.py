"""Foxglove live view: derived channels, the SDK server seen by a protocol client, the shipped layout."""

from __future__ import annotations

import asyncio
import base64
import json
import logging
import re
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("foxglove")
websockets = pytest.importorskip("websockets")

import msg_util as msgs  # noqa: E402
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory  # noqa: E402

from pide.norms import l2_norm  # noqa: E402
from pide_cli.local import free_ports, single_threaded_env  # noqa: E402
from recorder.foxglove import layout as fx_layout  # noqa: E402
from recorder.foxglove import views  # noqa: E402
from recorder.foxglove.live import LiveView  # noqa: E402
from recorder.mcapfile import read_run  # noqa: E402
from services import keys, schema  # noqa: E402

RUN = "fx"
N = 20
SUBPROTOCOL = "foxglove.sdk.v1"
ROOT = Path(__file__).resolve().parents[1]


class FakeClock:
    """A monotonic clock the test advances by hand."""

    def __init__(self):
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def protobuf_class(fds: bytes, name: str):
    """The message class ``name`` built from a serialized FileDescriptorSet."""
    pool = descriptor_pool.DescriptorPool()
    for f in descriptor_pb2.FileDescriptorSet.FromString(fds).file:
        pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(name))


def _state(seq, x, *, u_applied=0.0, rtt=-1, n=None):
    return msgs.state(RUN, seq, x, u_applied=u_applied, rtt=rtt, n=n)


def _meta(steps, mode="realtime"):
    return msgs.meta(RUN, T=steps * 0.005, n=N, mode=mode)


def _control(seq, u, backend="exact", **kw):
    return msgs.control(RUN, seq, u, backend, **kw)


def _decode_json(messages, topic):
    return [json.loads(m.data) for m in messages if m.topic == topic]


# ----------------------------------------------------------------------------- derived channels

def test_views_follow_the_newest_state_and_control():
    clock = FakeClock()
    v = views.RunView(clock=clock)
    s = np.linspace(0, 1, N + 1)
    v.feed(keys.meta(RUN), _meta(100), 1)
    out = []
    for k in range(3):
        clock.now += 0.1
        x = np.cos(3 * s + k)
        v.feed(keys.state(RUN), _state(k, x, u_applied=0.25 * k, rtt=1000 * k if k else -1), 10 + k)
        v.feed(keys.control(RUN), _control(k, 0.25 * (k + 1), compute_ns=7000, t=k * 0.005),
               20 + k)
        v.feed(keys.shadow(RUN, "zero"), _control(k, 0.0, "zero", t=k * 0.005, shadow=True), 30 + k)
        out += v.due()
    prof = _decode_json(out, views.PROFILE)
    assert [p["seq"] for p in prof] == [0, 1, 2]
    assert prof[-1]["x"] == np.cos(3 * s + 2).tolist() and prof[-1]["s"] == (np.arange(N + 1) / N).tolist()
    norm = _decode_json(out, views.NORM)[-1]
    assert norm["x_norm"] == l2_norm(np.cos(3 * s + 2)) and norm["log10_x_norm"] == np.log10(norm["x_norm"])
    ctl = _decode_json(out, views.CONTROL)[-1]
    assert ctl == {"seq": 2, "t": 0.01, "U": 0.75, "backend": "exact", "U_shadow": 0.0, "shadow_backend": "zero",
                   "U_minus_shadow": 0.75, "shadows": {"zero": 0.0}}
    tim = _decode_json(out, views.TIMING)
    assert tim[0]["rtt_us"] is None and tim[-1]["rtt_us"] == 2.0 and tim[-1]["compute_us"] == 7.0
    assert tim[-1]["deadline_misses"] == 0 and tim[-1]["mode"] == "realtime"
    # log times are the recorder's receive times of the samples they derive from
    assert [m.log_time for m in out if m.topic == views.PROFILE] == [10, 11, 12]
    for m in out:  # every JSON message validates against the properties of its advertised schema
        if m.message_encoding == "json":
            assert set(json.loads(m.data)) <= set(json.loads(m.schema_data)["properties"])
    # the channels a live server creates before any data carry exactly the schema of the messages
    specs = {c.topic: c for c in views.view_channels()}
    assert list(specs) == list(views.VIEW_TOPICS) and {m.topic for m in out} == set(specs)
    for m in out:
        c = specs[m.topic]
        assert (m.schema_name, m.schema_encoding, m.schema_data, m.message_encoding) == \
            (c.schema_name, c.schema_encoding, c.schema_data, c.message_encoding)


def test_derived_channels_are_rate_limited_independently_of_the_loop_rate():
    clock = FakeClock()
    v = views.RunView(clock=clock)
    K = 1000
    v.feed(keys.meta(RUN), _meta(K), 0)
    out = []
    for k in range(K + 1):  # a 1 kHz loop for one second of the view's clock
        v.feed(keys.state(RUN), _state(k, np.full(N + 1, 1.0 + k)), k)
        out += v.due()
        clock.now += 0.001
    counts = {t: sum(m.topic == t for m in out) for t in views.VIEW_TOPICS}
    assert 49 <= counts[views.PROFILE] <= 51 and 49 <= counts[views.NORM] <= 51
    assert 5 <= counts[views.WATERFALL] <= 6
    tail = v.flush()  # the end of the run shows the last state, whatever the rate
    assert _decode_json(tail, views.PROFILE)[-1]["seq"] == K
    assert v.flush() == []


def test_deadline_misses_are_inferred_from_the_applied_U_and_taken_from_the_plant_summary():
    v = views.RunView(clock=FakeClock())
    v.feed(keys.meta(RUN), _meta(200), 0)
    U = {k: 0.1 * (k + 1) for k in range(200)}
    held = None
    for k in range(120):
        # state k holds U_{k-1} unless seq k-1 was missed (then the older U is held)
        missed = k - 1 in (10, 11, 40)
        applied = (held if missed else U.get(k - 1, 0.0)) if k else 0.0
        held = applied
        v.feed(keys.state(RUN), _state(k, np.zeros(N + 1), u_applied=applied), k)
        if k in (40, 60):
            v.feed(keys.state(RUN), _state(k, np.zeros(N + 1), u_applied=applied), k)  # a republication
        late = k == 70  # the answer to seq 70 reaches the recorder after state 71: not a miss
        if k == 90:  # never answered: a miss once 64 more states have gone by
            continue
        if not late:
            v.feed(keys.control(RUN), _control(k, U[k]), k)
        if k == 71:
            v.feed(keys.control(RUN), _control(70, U[70]), k)
    assert v.deadline_misses == 3
    for k in range(120, 160):  # 64 seqs after 91 the unanswered seq 90 counts
        v.feed(keys.state(RUN), _state(k, np.zeros(N + 1), u_applied=U[k - 1]), k)
        v.feed(keys.control(RUN), _control(k, U[k]), k)
    assert v.deadline_misses == 4
    v.feed(keys.end(RUN, "plant"), msgs.summary(RUN, deadline_misses=4), 0)
    tim = _decode_json(v.flush(), views.TIMING)[-1]
    assert tim["deadline_misses"] == 4 and tim["deadline_misses_final"] == 4


def test_waterfall_is_a_raw_image_of_x_over_s_and_t():
    v = views.RunView(clock=FakeClock(), columns=50, row_px=3)
    K = 99  # 100 states onto 50 columns: two seqs per column
    v.feed(keys.meta(RUN), _meta(K), 0)
    s = np.linspace(0, 1, N + 1)
    for k in range(60):
        v.feed(keys.state(RUN), _state(k, (k + 1) * (2 * s - 1)), 123_000_000_000 + k)
    (m,) = [x for x in v.flush() if x.topic == views.WATERFALL]
    assert (m.schema_name, m.schema_encoding, m.message_encoding) == ("foxglove.RawImage", "protobuf", "protobuf")
    img = protobuf_class(m.schema_data, "foxglove.RawImage").FromString(m.data)
    assert (img.width, img.height, img.encoding, img.step) == (50, 21 * 3, "rgb8", 150)
    assert (img.timestamp.seconds, img.timestamp.nanos) == (123, 59)
    px = np.frombuffer(img.data, np.uint8).reshape(img.height, img.width, 3)
    lim = 60.0  # the largest |x| so far: seq 59 at s = 0 and s = 1
    for col, seq in ((0, 1), (10, 21), (29, 59)):  # the newest seq of each column
        x = (seq + 1) * (2 * s - 1)
        expect = views.diverging_rgb(x / lim)[::-1]  # s = 1 in the top rows
        assert np.array_equal(px[::3, col], expect) and np.array_equal(px[1::3, col], expect)
    assert (px[:, 30:] == 64).all()  # columns not reached yet
    assert tuple(px[0, 29]) == (178, 24, 43) and tuple(px[-1, 29]) == (33, 102, 172)  # +60 red at s = 1, -60 blue


def test_bridge_drops_the_oldest_samples_when_it_falls_behind_and_never_blocks_the_recorder():
    entered, release = threading.Event(), threading.Event()

    class SlowView(views.RunView):
        def feed(self, key, data, log_time):
            if not entered.is_set():
                entered.set()
                release.wait(10)
            return super().feed(key, data, log_time)

    live = LiveView(0, view=SlowView(), queue_size=8)
    try:
        live.offer(keys.state(RUN), _state(0, np.zeros(N + 1)), 0)
        assert entered.wait(5)
        t0 = time.perf_counter()
        for k in range(1, 101):
            live.offer(keys.state(RUN), _state(k, np.full(N + 1, float(k))), k)
        offer_s = time.perf_counter() - t0
        assert live.dropped == 92 and live.offered == 101
        release.set()
        stats = live.close()
    finally:
        release.set()
        live.close()
    assert stats["forwarded"] == 9 and stats["newest_state_seq"] == 100  # the newest 8 won
    assert offer_s < 0.5


# ----------------------------------------------------------------------------- any message, any port

def _wait_taken(live, deadline_s=30.0):
    """Until the bridge thread has handled every offered sample (forwarded or skipped)."""
    deadline = time.monotonic() + deadline_s
    while True:
        st = live.stats()
        if st["forwarded"] + sum(st["skipped"].values()) + sum(st["errors"].values()) >= live.offered:
            return st
        assert time.monotonic() < deadline, st
        time.sleep(0.005)


def test_the_bridge_survives_any_message_and_says_what_it_skipped():
    """A State whose n differs from the RunMeta's stopped the bridge thread for good; now it is skipped and counted."""
    live = LiveView(0, run=RUN)
    try:
        live.offer(keys.meta(RUN), _meta(100), 1)
        live.offer(keys.state(RUN), _state(0, np.zeros(N + 1)), 2)
        bad = [
            (keys.state(RUN), _state(1, np.ones(6))),                              # n = 5 in a run of n = 20
            (keys.control(RUN), _control(0, float("nan"))),                        # the plant refuses it
            (keys.state(RUN), b"\x00\xff not protobuf"),
            (keys.state("another"), msgs.state("another", 1, np.zeros(N + 1))),    # another run's key
            (keys.meta(RUN), msgs.meta(RUN, T=1.0, n=N)),                          # a second, different RunMeta
            ("not/a/pide/key", b""),
        ]
        for key, data in bad:
            live.offer(key, data, 3)
        for k in range(1, 11):
            live.offer(keys.state(RUN), _state(k, np.full(N + 1, float(k))), 10 + k)
            live.offer(keys.control(RUN), _control(k, 0.5 * k), 10 + k)
        st = _wait_taken(live)
        assert live._thread.is_alive()
        assert st["skipped"] == {"grid size": 1, "non-finite": 1, "not protobuf": 1, "other run": 1, "conflicting": 1,
                                 "not a pide key": 1}
        assert st["errors"] == {} and st["newest_state_seq"] == 10
        assert st["forwarded"] == 2 + 20   # the meta, state 0 and the 20 valid samples: nothing refused went out
        summary = live.close()
    finally:
        live.close()
    text = str(summary)
    assert "\n" not in text and "skipped 6 invalid sample(s)" in text and "grid size x1" in text
    assert summary["skipped"]["grid size"] == 1     # still the dict of the counts


def test_an_error_in_the_bridge_thread_is_caught_counted_and_the_bridge_goes_on():
    class Faulty(views.RunView):
        def feed(self, key, data, log_time):
            if log_time == 5:
                raise RuntimeError("injected fault in the view")
            return super().feed(key, data, log_time)

    live = LiveView(0, view=Faulty(run=RUN))
    try:
        live.offer(keys.meta(RUN), _meta(100), 1)
        for k in range(10):
            live.offer(keys.state(RUN), _state(k, np.zeros(N + 1)), 5 if k == 3 else 10 + k)
        st = _wait_taken(live)
        assert live._thread.is_alive() and st["errors"] == {"RuntimeError": 1}
        assert st["newest_state_seq"] == 9 and st["forwarded"] == 10
    finally:
        summary = live.close()
    assert "1 error(s) caught (RuntimeError x1; first: RuntimeError: injected fault in the view)" in str(summary)


def test_a_busy_port_is_refused_in_one_line_naming_it_and_nothing_is_served():
    import socket

    from recorder.foxglove.live import LiveViewError, probe_port

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        for attempt in (lambda: LiveView(port), lambda: probe_port(port)):
            with pytest.raises(LiveViewError) as exc:
                attempt()
            text = str(exc.value)
            assert text.startswith(f"--foxglove {port}: port {port} on 127.0.0.1 is already in use")
            assert "\n" not in text
    probe_port(0)
    (free,) = free_ports(1)
    probe_port(free)
    with pytest.raises(LiveViewError, match="0..65535"):
        probe_port(70000)


# ----------------------------------------------------------------------------- the shipped layout

def test_shipped_layout_is_the_generated_one_and_reads_only_derived_fields():
    shipped = json.loads((ROOT / "docs/foxglove/pide-layout.json").read_text())
    lay = fx_layout.layout()
    assert shipped == lay
    assert set(lay) == {"configById", "globalVariables", "userNodes", "playbackConfig", "layout"}

    def leaves(node):
        return [node] if isinstance(node, str) else leaves(node["first"]) + leaves(node["second"])

    assert sorted(leaves(lay["layout"])) == sorted(lay["configById"])
    props = {t: set(views.VIEW_SCHEMAS[name]["properties"])
             for t, name in views.VIEW_TOPICS.items() if name in views.VIEW_SCHEMAS}
    for pid, cfg in lay["configById"].items():
        topic = fx_layout.PANEL_TOPICS[pid]
        assert topic in views.VIEW_TOPICS
        paths = [p["value"] for p in cfg.get("paths", [])] + [cfg[k]["value"] for k in ("xAxisPath",) if k in cfg]
        paths += [cfg["path"]] if "path" in cfg else []
        for path in paths:
            assert path.startswith(topic + ".")
            assert path[len(topic) + 1:].removesuffix("[:]") in props[topic]
    assert lay["configById"]["Image!waterfall"]["imageMode"]["imageTopic"] == views.WATERFALL


# ----------------------------------------------------------------------------- the live server of a pide up run

#: what the SDK answers to a subscription of a channel it has not registered for that viewer yet
REFUSED = re.compile(r"Unknown channel ID: (\d+)")


async def _watch(port: int, deadline: float) -> dict:
    """Connect (retrying until the server is up), subscribe to every advertised channel, collect until it closes.

    The SDK queues a new channel's advertisement before it registers the channel for the
    viewers already connected (recorder/foxglove/live.py): a subscription that reaches it in
    between is refused with an error status naming the channel. Such a channel has been
    advertised, so it is subscribed again (and noted in ``refused``) as the next frame arrives:
    retrying at once would compete for the CPU with the server thread that has yet to register
    it. Any other status is kept in ``status``.
    """
    url = f"ws://127.0.0.1:{port}"
    while True:
        try:
            ws = await websockets.connect(url, subprotocols=[SUBPROTOCOL], max_size=None, open_timeout=2)
            break
        except (OSError, websockets.exceptions.InvalidHandshake, TimeoutError):
            if time.monotonic() > deadline:
                raise
            await asyncio.sleep(0.05)
    got = {"subprotocol": ws.subprotocol, "server": None, "channels": {}, "messages": {}, "refused": [],
           "status": []}
    subs: dict[int, int] = {}
    retry: set[int] = set()

    async def subscribe(channel_ids) -> bool:
        new = []
        for cid in channel_ids:
            subs[len(subs) + 1] = cid
            new.append({"id": len(subs), "channelId": cid})
        try:
            await ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
        except websockets.exceptions.ConnectionClosed:
            return False  # the run ended (its last summaries are advertised as the server stops)
        return True

    try:
        while time.monotonic() < deadline:
            try:
                frame = await asyncio.wait_for(ws.recv(), timeout=max(0.1, deadline - time.monotonic()))
            except (websockets.exceptions.ConnectionClosed, TimeoutError):
                break
            if retry:
                if not await subscribe(sorted(retry)):
                    break
                retry.clear()
            if isinstance(frame, str):
                msg = json.loads(frame)
                if msg["op"] == "serverInfo":
                    got["server"] = msg
                elif msg["op"] == "advertise":
                    got["channels"].update({ch["id"]: ch for ch in msg["channels"]})
                    if not await subscribe([ch["id"] for ch in msg["channels"]]):
                        break
                elif msg["op"] == "status" and (m := REFUSED.fullmatch(msg["message"])) \
                        and int(m[1]) in got["channels"] and len(got["refused"]) < 1000:
                    got["refused"].append(int(m[1]))
                    retry.add(int(m[1]))
                else:
                    got["status"].append(msg)
                continue
            op, sub_id, log_time = struct.unpack_from("<BIQ", frame)
            assert op == 0x01  # message data
            got["messages"].setdefault(subs[sub_id], []).append((log_time, frame[13:]))
    finally:
        await ws.close()
    return got


@pytest.mark.slow
def test_live_view_of_a_pide_up_run_decodes_with_the_advertised_schemas(tmp_path):
    port = free_ports(1)[0]
    run = "live"
    proc = subprocess.Popen(
        [sys.executable, "-m", "pide_cli", "up", "--scenario", "paper-d2", "--T", "5", "--mode", "realtime",
         "--rate", "200", "--miss-budget", "100", "--shadow", "zero", "--out", str(tmp_path), "--run", run, "--json",
         "--foxglove", str(port)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=single_threaded_env())
    try:
        got = asyncio.run(_watch(port, time.monotonic() + 90))
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, out + err
    assert f"ws://127.0.0.1:{port}" in err
    assert "Callback failed" not in (tmp_path / f"{run}.recorder.log").read_text()  # every SDK callback exists
    assert got["subprotocol"] == SUBPROTOCOL and got["server"]["name"] == f"pide {run}"
    assert got["status"] == []
    by_topic = {ch["topic"]: ch for ch in got["channels"].values()}
    # the derived channels exist before the server accepts a viewer: never refused (only raw ones, created late)
    assert not {got["channels"][c]["topic"] for c in got["refused"]} & set(views.VIEW_TOPICS), got["refused"]
    raw = {keys.meta(run), keys.state(run), keys.control(run), keys.shadow(run, "zero")}
    assert raw | set(views.VIEW_TOPICS) <= set(by_topic)
    for topic, name in views.VIEW_TOPICS.items():
        assert by_topic[topic]["schemaName"] == name

    summary = json.loads(out)
    assert summary["lost"] == 0 and summary["published"] == summary["recorded"]
    log = read_run(summary["mcap"])
    mcap_states = {schema.decode_state(r.data).seq: r.data for r in log.of_kind("state")}
    assert log.topics()[keys.state(run)] == len(mcap_states) == summary["steps"] + 1

    decoded: dict[str, list] = {}
    for cid, frames in got["messages"].items():
        ch = got["channels"][cid]
        if ch["encoding"] == "protobuf":
            assert ch["schemaEncoding"] == "protobuf"
            cls = protobuf_class(base64.b64decode(ch["schema"]), ch["schemaName"])
            decoded[ch["topic"]] = [(t, cls.FromString(d), d) for t, d in frames]
        else:
            assert (ch["encoding"], ch["schemaEncoding"]) == ("json", "jsonschema")
            props = set(json.loads(ch["schema"])["properties"])
            decoded[ch["topic"]] = [(t, json.loads(d), d) for t, d in frames]
            assert all(set(m) <= props for _, m, _ in decoded[ch["topic"]])
    assert keys.state(run) in decoded, {got["channels"][c]["topic"]: len(m) for c, m in got["messages"].items()}
    states = decoded[keys.state(run)]
    assert len(states) > 50
    for _, st, data in states:  # live bytes = the MCAP's bytes, decoded with the advertised schema
        # schema 3: the arrays are packed float64 bytes
        assert data == mcap_states[st.seq] and len(st.x) == 21 * 8 and list(st.u_shape) == [21, 21]
    assert decoded[keys.meta(run)][0][1].n == 20  # sent again on subscription
    assert {c.backend for _, c, _ in decoded[keys.shadow(run, "zero")]} == {"zero"}

    xs = {seq: np.asarray(schema.decode_state(d).x) for seq, d in mcap_states.items()}
    assert views.PROFILE in decoded, ({got["channels"][c]["topic"]: len(m) for c, m in got["messages"].items()},
                                      sorted(ch["topic"] for ch in got["channels"].values()))
    profiles = decoded[views.PROFILE]
    assert profiles and all(np.array_equal(p["x"], xs[p["seq"]]) for _, p, _ in profiles)
    assert all(n["x_norm"] == l2_norm(xs[n["seq"]]) for _, n, _ in decoded[views.NORM])
    # display rate: at most 50 per second of the run's wall time (+ the final flush)
    span = (profiles[-1][0] - profiles[0][0]) / 1e9
    assert len(profiles) <= 50 * span + 2
    ctl = [c for _, c, _ in decoded[views.CONTROL]]
    # the applied U is there from the first control the view was fed, the shadow's from the first shadow sample (the
    # controller publishes it after the applied U, so a first message can lack it): each is missing only in a prefix
    applied, shadowed = [c["backend"] != "" for c in ctl], [c["shadows"] != {} for c in ctl]
    assert applied == sorted(applied) and shadowed == sorted(shadowed) and applied[-1] and shadowed[-1]
    assert all(c["backend"] == "exact" for c, a in zip(ctl, applied, strict=True) if a)
    assert all((c["shadow_backend"], c["U_shadow"], c["shadows"]) == ("zero", 0.0, {"zero": 0.0})
               for c, sh in zip(ctl, shadowed, strict=True) if sh)
    timing = [m for _, m, _ in decoded[views.TIMING]]
    assert timing[-1]["deadline_misses_final"] == summary["deadline_misses"]
    img = decoded[views.WATERFALL][-1][1]
    assert img.encoding == "rgb8" and img.step == 3 * img.width and len(img.data) == img.step * img.height
    assert img.width == 400 and img.height == 21 * views.WATERFALL_ROW_PX

    # the derived channels are in the MCAP too, on their own channels; the raw ones are untouched
    topics = log.topics()
    view_meta = log.metadata["pide.view"]
    n_view = sum(topics[t] for t in views.VIEW_TOPICS)
    assert n_view == int(view_meta["view_written"]) > 0 and view_meta["dropped"] == "0"
    assert summary["messages_in_file"] - summary["recorded"] - n_view == len(log.of_kind("end")) == 2


def test_a_viewer_gets_the_derived_channels_as_it_connects_the_metadata_again_and_the_final_flush(caplog):
    from foxglove.websocket import ServerListener

    from recorder.foxglove.listener import RunMetaListener

    # the SDK calls every callback it knows by name: each one must exist (no-op defaults of the SDK's protocol)
    callbacks = [n for n in vars(ServerListener) if n.startswith("on_")]
    assert {"on_subscribe", "on_unsubscribe"} <= set(callbacks)
    assert all(callable(getattr(RunMetaListener, n)) for n in callbacks)

    clock = FakeClock()  # derived messages are due only when the test advances it
    live = LiveView(0, view=views.RunView(clock=clock))
    specs = {c.topic: c for c in views.view_channels()}
    try:
        meta = _meta(1000)
        live.offer(keys.meta(RUN), meta, 7)
        deadline = time.monotonic() + 30
        while live.forwarded < 1:  # the meta channel exists (and its one message has gone to nobody)
            assert time.monotonic() < deadline
            time.sleep(0.001)

        async def _view():
            async with websockets.connect(live.url, subprotocols=[SUBPROTOCOL], max_size=None) as ws:
                assert json.loads(await ws.recv())["op"] == "serverInfo"
                channels = {}
                while not set(specs) | {keys.meta(RUN)} <= {c["topic"] for c in channels.values()}:
                    msg = json.loads(await asyncio.wait_for(ws.recv(), 5))
                    assert msg["op"] == "advertise", msg  # before any state: the channels existing at connection
                    channels.update({c["id"]: c for c in msg["channels"]})
                subs = dict(enumerate(channels, start=1))
                await ws.send(json.dumps({"op": "subscribe",
                                          "subscriptions": [{"id": i, "channelId": c} for i, c in subs.items()]}))
                got: dict[str, list] = {}
                k = 0
                while not set(specs) | {keys.meta(RUN)} <= set(got):
                    assert k < 2000, {t: len(v) for t, v in got.items()}
                    clock.now += 1.0
                    live.offer(keys.state(RUN), _state(k, np.full(N + 1, float(k))), 10 + k)
                    live.offer(keys.control(RUN), _control(k, 0.5), 10 + k)
                    k += 1
                    try:
                        frame = await asyncio.wait_for(ws.recv(), 0.01)
                    except TimeoutError:
                        continue
                    if isinstance(frame, str):  # the raw state and control channels, created late: not subscribed
                        assert json.loads(frame)["op"] == "advertise", frame  # no status: nothing was refused
                        continue
                    op, sub_id, log_time = struct.unpack_from("<BIQ", frame)
                    got.setdefault(channels[subs[sub_id]]["topic"], []).append((log_time, frame[13:]))
                # unsubscribe and subscribe again: the SDK handles one viewer's messages in order, so the
                # metadata arriving on the new subscription means both callbacks have run
                meta_sub = next(i for i, c in subs.items() if channels[c]["topic"] == keys.meta(RUN))
                again = len(subs) + 1
                await ws.send(json.dumps({"op": "unsubscribe", "subscriptionIds": [meta_sub]}))
                await ws.send(json.dumps({"op": "subscribe",
                                          "subscriptions": [{"id": again, "channelId": subs[meta_sub]}]}))
                while "meta again" not in got:
                    frame = await asyncio.wait_for(ws.recv(), 5)
                    if isinstance(frame, bytes) and struct.unpack_from("<BIQ", frame)[1] == again:
                        got["meta again"] = [(struct.unpack_from("<BIQ", frame)[2], frame[13:])]
                    assert isinstance(frame, bytes) or json.loads(frame)["op"] == "advertise", frame
                # the end of the run in a batch of its own, the clock standing still: the timing message with the
                # plant's count is then only in close()'s flush, right before the server stops; it still arrives
                while live.forwarded < live.offered:
                    assert time.monotonic() < deadline
                    time.sleep(0.001)
                live.offer(keys.end(RUN, "plant"), msgs.summary(RUN, deadline_misses=3), 99)
                closing = asyncio.get_running_loop().run_in_executor(None, live.close)
                try:
                    while True:
                        frame = await asyncio.wait_for(ws.recv(), 10)
                        if isinstance(frame, bytes) and channels[subs[struct.unpack_from("<BIQ", frame)[1]]]["topic"] \
                                == views.TIMING:
                            got[views.TIMING].append((struct.unpack_from("<BIQ", frame)[2], frame[13:]))
                except websockets.exceptions.ConnectionClosedOK:
                    pass
                await closing
                return channels, got

        channels, got = asyncio.run(_view())
    finally:
        stats = live.close()
    by_topic = {c["topic"]: c for c in channels.values()}
    for topic, c in specs.items():
        adv = by_topic[topic]
        assert (adv["schemaName"], adv["encoding"], adv["schemaEncoding"]) == \
            (c.schema_name, c.message_encoding, c.schema_encoding)
        assert (base64.b64decode(adv["schema"]) if adv["schemaEncoding"] == "protobuf"
                else adv["schema"].encode()) == c.schema_data
    (t, data), = got[keys.meta(RUN)]  # sent again on subscription, once, with its receive time
    assert (t, data) == (7, meta) and schema.decode_meta(data).n == N
    assert got["meta again"] == [(7, meta)]
    timing = [json.loads(d) for _, d in got[views.TIMING]]
    assert timing[-1]["deadline_misses_final"] == 3 and {t["deadline_misses_final"] for t in timing[:-1]} == {None}
    assert stats["forwarded"] >= 2 and stats["dropped"] == 0
    # the SDK logs a failed callback (e.g. a missing one) to the logger foxglove_py.websocket
    assert [r.getMessage() for r in caplog.records if r.name.startswith("foxglove") and r.levelno >= logging.WARNING] \
        == []


def test_the_old_subprotocol_name_is_refused_by_the_sdk_server():
    live = LiveView(0)
    try:
        async def _try():
            with pytest.raises(websockets.exceptions.InvalidStatus):
                await websockets.connect(live.url, subprotocols=["foxglove.websocket.v1"], open_timeout=5)
            async with websockets.connect(live.url, subprotocols=["foxglove.websocket.v1", SUBPROTOCOL]) as ws:
                return ws.subprotocol

        assert asyncio.run(_try()) == SUBPROTOCOL
    finally:
        live.close()


# ----------------------------------------------------------------------------- without the SDK

@pytest.mark.parametrize("argv", [["recorder", "--foxglove"], ["up", "--foxglove", "--T", "0.1"]])
def test_foxglove_without_the_sdk_exits_2_with_the_install_line(argv, tmp_path, monkeypatch, capsys):
    from pide_cli.main import main

    for mod in [m for m in sys.modules if m == "foxglove" or m.startswith("foxglove.")]:
        monkeypatch.delitem(sys.modules, mod)
    monkeypatch.setitem(sys.modules, "foxglove", None)  # what an installation without foxglove-sdk sees
    rc = main([*argv, "--out", str(tmp_path), "--run", "nosdk"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "pip install 'pide[foxglove]'" in err[0]
    assert not (tmp_path / "nosdk.mcap").exists() or (tmp_path / "nosdk.mcap").stat().st_size == 0

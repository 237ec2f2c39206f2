"""Issue 25 items 1 and 2: what a peer a node does not own can hold or send is bounded.

Real Zenoh sessions and real node processes on loopback (explicit endpoints, no multicast): the transport limits
pide writes into every session's config, a put larger than the largest valid message dropped by the transport, the
open-file limit raised before a session opens, and a secure run that completes while 1100 idle TCP connections
are held against its nodes at ``ulimit -n 1024``.
"""

from __future__ import annotations

import ctypes
import json
import os
import queue
import resource
import socket
import subprocess
import sys
import time

import pytest
import zenoh
from svc_util import ports, wait_until

from services import schema, security
from services.session import (
    MAX_MESSAGE_BYTES,
    SHM_MESSAGE_MIN_BYTES,
    TRANSPORT_LIMITS,
    SessionOptions,
    make_config,
    open_session,
)


def _may_raise_hard_limit() -> bool:
    """Whether a process may raise its own hard open-file limit (root with CAP_SYS_RESOURCE)."""
    code = ("import resource as r; r.setrlimit(r.RLIMIT_NOFILE, (1024, 1024)); "
            "r.setrlimit(r.RLIMIT_NOFILE, (4096, 4096))")
    return subprocess.run([sys.executable, "-c", code], capture_output=True, timeout=30).returncode == 0


PRIVILEGED = _may_raise_hard_limit()


def _stuck_at_1024() -> None:
    """``preexec_fn``: ``ulimit -n 1024`` that the process cannot lift, also when the tests run as root.

    Root keeps ``CAP_SYS_RESOURCE`` through ``exec`` only if it is in the bounding set: it is dropped there first
    (``prctl(PR_CAPBSET_DROP, CAP_SYS_RESOURCE)``), as a container or an unprivileged user would have it.
    """
    if os.geteuid() == 0:
        ctypes.CDLL(None, use_errno=True).prctl(24, 24, 0, 0, 0)   # PR_CAPBSET_DROP, CAP_SYS_RESOURCE
    resource.setrlimit(resource.RLIMIT_NOFILE, (1024, 1024))


def _pinned_at_1024() -> bool:
    """Whether :func:`_stuck_at_1024` holds here (a process started with it cannot raise its hard limit)."""
    code = "import resource as r; r.setrlimit(r.RLIMIT_NOFILE, (4096, 4096))"
    return subprocess.run([sys.executable, "-c", code], capture_output=True, timeout=30,
                          preexec_fn=_stuck_at_1024).returncode != 0


PINNED = _pinned_at_1024()


@pytest.mark.parametrize("opts", [
    SessionOptions(listen=["tcp/127.0.0.1:0"]),
    SessionOptions(mode="client", connect=["tcp/127.0.0.1:9"]),
    SessionOptions(mode="router", listen=["tcp/127.0.0.1:0"]),
], ids=["peer", "client", "router"])
def test_every_mode_gets_the_transport_limits(opts, tmp_path):
    for config_file in (None, tmp_path / "z.json5"):
        if config_file is not None:   # a user's config file does not lift them
            config_file.write_text('{ transport: { unicast: { accept_timeout: 600000, max_sessions: 100000 } } }')
            opts.config_file = str(config_file)
        cfg = json.loads(str(make_config(opts)))
        for key, value in TRANSPORT_LIMITS.items():
            node = cfg
            for part in key.split("/"):
                node = node[part]
            assert node == value, key


def test_the_message_limit_is_above_the_largest_valid_state():
    assert schema.MAX_PAYLOAD["State"] < MAX_MESSAGE_BYTES < 1 << 30


@pytest.mark.slow
def test_a_put_larger_than_any_valid_message_is_dropped_by_the_transport():
    """A 20 MB put (no valid message is above 8.9 MB), sent with blocking congestion control so that the sender's
    queue does not drop it first, never reaches the receiving node's callback (Zenoh's default limit of 1 GiB
    delivered it); the link stays usable for the puts before and after it."""
    (port,) = ports(1)
    rx = zenoh.open(make_config(SessionOptions(listen=[f"tcp/127.0.0.1:{port}"])))
    tx = zenoh.open(make_config(SessionOptions(connect=[f"tcp/127.0.0.1:{port}"])))
    got: list[int] = []
    try:
        rx.declare_subscriber("pide/**", lambda smp: got.append(len(smp.payload.to_bytes())))
        wait_until(lambda: list(tx.info.peers_zid()), 5, "the link")
        time.sleep(0.3)
        block = zenoh.CongestionControl.BLOCK
        tx.put("pide/r1/state", b"a" * 1_000_000, congestion_control=block)
        wait_until(lambda: got, 10, "the 1 MB put")
        tx.put("pide/r1/state", b"b" * 20_000_000, congestion_control=block)
        time.sleep(2.0)
        tx.put("pide/r1/state", b"c" * 1000, congestion_control=block)
        wait_until(lambda: 1000 in got or len(got) > 2, 10, "the put after the large one")
        time.sleep(0.3)
    finally:
        tx.close()
        rx.close()
    assert got == [1_000_000, 1000], got


def _limits_of(preexec_limits) -> tuple[int, int]:
    code = ("import resource; from services.rt_knobs import raise_open_file_limit as r; r(); "
            "print(*resource.getrlimit(resource.RLIMIT_NOFILE))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                         preexec_fn=lambda: resource.setrlimit(resource.RLIMIT_NOFILE, preexec_limits))
    assert out.returncode == 0, out.stderr
    soft, hard = map(int, out.stdout.split())
    return soft, hard


def test_the_soft_open_file_limit_is_raised_to_the_hard_limit():
    _soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if hard < 2048:
        pytest.skip(f"hard limit {hard}: nothing to raise to")
    soft, new_hard = _limits_of((1024, 2048))
    assert soft == new_hard >= 2048


@pytest.mark.skipif(not PRIVILEGED, reason="only a privileged process (CAP_SYS_RESOURCE) may raise its hard limit")
def test_a_privileged_node_raises_a_hard_limit_of_1024():
    assert _limits_of((1024, 1024)) == (65536, 65536)


@pytest.mark.skipif(not PINNED, reason="this process cannot start a child pinned at a hard limit of 1024")
@pytest.mark.slow
def test_a_listening_node_stuck_at_a_low_hard_limit_says_so_in_one_line(tmp_path):
    """Not silent: a node that cannot get past `ulimit -n 1024` says at start what idle connections can do to it."""
    r = subprocess.run([sys.executable, "-m", "pide_cli", "recorder", "--run", "w1", "--listen", "tcp/127.0.0.1:0",
                        "--out", str(tmp_path / "w1.mcap"), "--max-duration", "0.5"], capture_output=True, text=True,
                       timeout=60, preexec_fn=_stuck_at_1024)
    assert r.returncode == 0, r.stderr
    warned = [ln for ln in r.stderr.splitlines() if "may open only 1024 files" in ln]
    assert len(warned) == 1 and "docs/SECURITY.md" in warned[0]


# ----------------------------------------------------------------------------- 1100 idle connections, a secure run

def _node(args, limits):
    pin = _stuck_at_1024 if limits == "pinned" else (lambda: resource.setrlimit(resource.RLIMIT_NOFILE, limits))
    return subprocess.Popen([sys.executable, "-m", "pide_cli", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, preexec_fn=pin)


def _listening(port: int) -> bool:
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=0.5):
            return True
    except OSError:
        return False


@pytest.mark.parametrize("hard", ["inherited", "1024"])   # (8–25 s on the 2-vCPU VM)
@pytest.mark.slow
def test_a_secure_run_completes_while_1100_idle_connections_are_held_at_ulimit_1024(tmp_path, hard):
    """`ulimit -n 1024`: recorder and controller listen on TLS ports, an outsider without a certificate holds 1100
    idle TCP connections to each, then the plant connects; the run (lockstep, 200 steps) completes and is recorded.

    ``inherited``: soft limit 1024 under the system's hard limit (raised to it before the session opens).
    ``1024``: soft = hard = 1024 and no ``CAP_SYS_RESOURCE`` (`ulimit -n 1024` as an unprivileged user, the probe
    of issue 25): the limit stays, and the connections that never speak are kept out of Zenoh's accept loop by
    ``services.listen_guard``. (Without it the nodes' 1024 descriptors fill and the plant times out.)
    """
    if hard == "1024" and not PINNED:
        pytest.skip("this process cannot start a child pinned at a hard limit of 1024")
    own = resource.getrlimit(resource.RLIMIT_NOFILE)
    limits = "pinned" if hard == "1024" else (1024, own[1])

    def hold_idle(node_ports, procs):
        held = [socket.create_connection(("127.0.0.1", port), timeout=5) for port in node_ports for _ in range(1100)]
        time.sleep(1.0)
        return held

    held, errs, out = _secure_run_beside(tmp_path, "idle1", limits, hold_idle)
    for err in errs:
        assert (hard == "1024") == ("may open only 1024 files" in err), err[-2000:]
    from recorder.mcapfile import read_run

    log = read_run(out)
    assert held == 2200
    assert len(log.states()) == 201, len(log.states())


def _secure_run_beside(tmp_path, run: str, limits, outsider) -> tuple[int, list[str], object]:
    """A secure lockstep run (200 steps) with an outsider at the recorder's and the controller's TLS ports.

    The recorder and the controller start (``limits`` as for :func:`_node`); once both listen,
    ``outsider((rec port, ctl port), procs)`` opens its connections and returns them; then the plant connects.
    Asserts that every node exits 0; returns (connections the outsider held, the recorder's and the controller's
    stderr, the recording's path). The outsider's connections are closed and every node is reaped at the end.
    """
    certs = tmp_path / "pki"
    security.generate(certs, days=2)
    out = tmp_path / f"{run}.mcap"
    p_rec, p_ctl, p_plant = ports(3)
    tls = lambda p: f"tls/127.0.0.1:{p}"  # noqa: E731
    own = resource.getrlimit(resource.RLIMIT_NOFILE)
    resource.setrlimit(resource.RLIMIT_NOFILE, (max(own[0], min(own[1], 8192)), own[1]))
    if resource.getrlimit(resource.RLIMIT_NOFILE)[0] < 2400:
        pytest.skip("this test process cannot hold 2200 connections")
    procs: list[subprocess.Popen] = []
    held: list[socket.socket] = []
    errs: list[str] = []
    try:
        procs.append(_node(["recorder", "--run", run, "--tls", str(certs), "--listen", tls(p_rec), "--out", str(out),
                            "--exit-on-end"], limits))
        procs.append(_node(["controller", "--run", run, "--tls", str(certs), "--listen", tls(p_ctl),
                            "--connect", tls(p_rec), "--exit-on-end"], limits))
        wait_until(lambda: _listening(p_rec) and _listening(p_ctl), 60, "the recorder and controller listening")
        held += outsider((p_rec, p_ctl), procs)
        plant = _node(["plant", "--run", run, "--tls", str(certs), "--listen", tls(p_plant), "--connect",
                       tls(p_rec), "--connect", tls(p_ctl), "--T", "1.0", "--wait-timeout", "60"], limits)
        procs.append(plant)
        out_p, err_p = plant.communicate(timeout=150)
        assert plant.returncode == 0, err_p[-2000:]
        for p in procs[:2]:
            # the recorder runs niced (+10), so on a machine kept busy by other tests its end of run may get little
            # CPU: it overran a 60-s wait twice in busy runs of the whole suite, never alone; on a timeout, its
            # stderr says where it was
            try:
                p.wait(timeout=150)
            except subprocess.TimeoutExpired:
                p.kill()     # (then its output can be read: say where it was stuck)
                _, err = p.communicate(timeout=10)
                raise AssertionError(f"{p.args[3]} did not exit within 150 s of the plant's end; its stderr:\n"
                                     f"{err[-3000:]}") from None
            errs.append(p.stderr.read())
            assert p.returncode == 0, errs[-1][-2000:]
    finally:
        for s in held:
            s.close()
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    return len(held), errs, out


# ----------------------------------------------------------------------------- connections that never speak

def _socket_descriptors() -> int:
    """How many of this process's descriptors are sockets (read from /proc, independently of the guard)."""
    count = 0
    for name in os.listdir("/proc/self/fd"):
        try:
            count += os.readlink(f"/proc/self/fd/{name}").startswith("socket:")
        except OSError:
            pass
    return count


@pytest.mark.skipif(not os.path.isdir("/proc/self/fd"), reason="needs /proc")
def test_connections_that_never_speak_cost_a_node_no_descriptor():
    """40 TCP connections that send nothing, then a real peer: the peer's link is accepted (Zenoh accepts in
    arrival order, so without the guard the 40 would have been accepted before it), and the node holds no
    descriptor for any of the 40 (only this process's own 40 client ends are counted)."""
    (port,) = ports(1)
    node = open_session(SessionOptions(listen=[f"tcp/127.0.0.1:{port}"]))
    idle: list[socket.socket] = []
    peer = None
    try:
        base = _socket_descriptors()
        idle = [socket.create_connection(("127.0.0.1", port), timeout=5) for _ in range(40)]
        peer = open_session(SessionOptions(listen=["tcp/127.0.0.1:0"], connect=[f"tcp/127.0.0.1:{port}"]))
        wait_until(lambda: list(node.info.peers_zid()), 10, "the real peer's link")
        grown = _socket_descriptors() - base
    finally:
        for s in idle:
            s.close()
        if peer is not None:
            peer.close()
        node.close()
    # 40 client ends + the peer's own listener, its link and the node's end of it; without the guard also 40 more
    assert 40 <= grown <= 50, grown


# ----------------------------------------------------------------------------- connections that speak and stall

#: the first bytes of a TLS record that promises 512 more, which never come
_STALL = b"\x16\x03\x01\x02\x00"


def _stall_flood(port: int, count: int, seconds: float) -> list[socket.socket]:
    """Open up to ``count`` connections to ``port`` within ``seconds``, each sending :data:`_STALL` and stalling;
    connections the listener does not complete (a paused one drops the SYNs) are given up after 0.2 s."""
    held: list[socket.socket] = []
    end = time.monotonic() + seconds
    while len(held) < count and time.monotonic() < end:
        try:
            s = socket.create_connection(("127.0.0.1", port), timeout=0.2)
        except OSError:
            continue
        try:
            s.sendall(_STALL)
        except OSError:
            s.close()
            continue
        held.append(s)
    return held


def _descriptors_of(pid: int) -> int:
    try:
        return len(os.listdir(f"/proc/{pid}/fd"))
    except OSError:
        return 0


@pytest.mark.skipif(not PINNED, reason="this process cannot start a child pinned at a hard limit of 1024")
@pytest.mark.slow
def test_a_secure_run_completes_while_stalled_handshakes_are_opened_at_ulimit_1024(tmp_path):
    """`ulimit -n 1024` (no CAP_SYS_RESOURCE): an outsider opens 1100 connections to each of the recorder's and the
    controller's TLS ports, each sending the first bytes of a TLS record and stalling; then the plant connects.

    Without ``services.handshake_valve`` the nodes' descriptors fill to 1024 and never drain (Zenoh's accept loop
    is stuck on the limit's error) and the plant times out. With it, each node holds at most about
    ``PENDING_HIGH`` of them, says so in one line, and the run (lockstep, 200 steps) completes and is recorded.
    """
    from services.handshake_valve import PENDING_HIGH

    peak = {"rec": 0, "ctl": 0}

    def stall(node_ports, procs):
        held = []
        for port in node_ports:
            held += _stall_flood(port, 1100, 6.0)
            peak["rec"] = max(peak["rec"], _descriptors_of(procs[0].pid))
            peak["ctl"] = max(peak["ctl"], _descriptors_of(procs[1].pid))
        return held

    held, errs, out = _secure_run_beside(tmp_path, "stall1", "pinned", stall)
    from recorder.mcapfile import read_run

    assert len(read_run(out).states()) == 201
    # the outsider got some connections in, and no node came near its limit of 1024 descriptors
    assert held >= PENDING_HIGH, held
    assert max(peak.values()) < 4 * PENDING_HIGH, peak
    paused = [ln for e in errs for ln in e.splitlines() if "without a finished handshake" in ln]
    assert paused and all("new connections paused" in ln for ln in paused), errs


def test_a_paused_listener_completes_no_connection_and_an_open_one_does():
    """The valve's socket filter: while attached, a connect to the listening port does not complete (the SYNs are
    dropped); a connection made before stays usable; once detached, connects complete again."""
    from services.handshake_valve import close_listener, open_listener

    srv = socket.create_server(("127.0.0.1", 0))
    port = srv.getsockname()[1]
    try:
        before = socket.create_connection(("127.0.0.1", port), timeout=2)
        conn, _ = srv.accept()
        assert close_listener(srv.fileno(), port)
        with pytest.raises(OSError):
            socket.create_connection(("127.0.0.1", port), timeout=0.5)
        before.sendall(b"still up")
        assert conn.recv(16) == b"still up"
        assert open_listener(srv.fileno(), port)
        after = socket.create_connection(("127.0.0.1", port), timeout=2)
        after.close()
        assert not close_listener(srv.fileno(), port + 1)   # not the socket it was told: left alone
        before.close()
        conn.close()
    finally:
        srv.close()


def test_the_valve_counts_and_resets_what_is_queued_on_a_listener_and_nothing_else():
    """A burst the kernel has completed but nobody accepted is counted (``TCP_INFO`` of the listener) and shed:
    each queued peer gets a reset, the connection accepted before stays up, and the queue is empty after."""
    from services.handshake_valve import queued, shed_queued

    srv = socket.create_server(("127.0.0.1", 0), backlog=64)
    port = srv.getsockname()[1]
    try:
        kept = socket.create_connection(("127.0.0.1", port), timeout=2)
        conn, _ = srv.accept()
        burst = [socket.create_connection(("127.0.0.1", port), timeout=2) for _ in range(5)]
        for s in burst:
            s.sendall(_STALL)
        wait_until(lambda: queued(srv.fileno()) == 5, 5, "five queued connections")
        assert shed_queued(srv.fileno(), port + 1) == 0      # not the socket it was told: left alone
        assert shed_queued(srv.fileno(), port) == 5
        assert queued(srv.fileno()) == 0
        for s in burst:
            s.settimeout(2)
            with pytest.raises(ConnectionResetError):
                s.recv(1)
            s.close()
        kept.sendall(b"up")
        assert conn.recv(2) == b"up"
        kept.close()
        conn.close()
    finally:
        srv.close()


class _NoLinks:
    """What :class:`services.handshake_valve.HandshakeValve` asks of a session, for a listener with no peers."""

    class info:   # noqa: N801 - the attribute path of zenoh.Session
        @staticmethod
        def links():
            return []

    @staticmethod
    def is_closed():
        return False


def test_the_valve_takes_other_files_for_a_false_alarm_and_a_burst_for_a_pause():
    """Files opened beside the listener trip the quick count but not the exact one: the listener stays open and
    nothing queued is reset. A burst of stalled connections past ``high`` closes it, resets the queue, says so
    once, and the listener opens again only when the pending ones are down to ``low``."""
    from services.handshake_valve import HandshakeValve, ValveRule

    srv = socket.create_server(("127.0.0.1", 0), backlog=64)
    port = srv.getsockname()[1]
    lines: list[str] = []
    valve = HandshakeValve(_NoLinks(), {srv.fileno(): port}, rule=ValveRule(high=8, low=2), say=lines.append)
    files = [open(os.devnull) for _ in range(12)]
    burst: list[socket.socket] = []
    try:
        early = socket.create_connection(("127.0.0.1", port), timeout=2)
        valve.check()
        assert not valve.rule.closed and valve.shed == 0 and not lines
        early.sendall(b"up")   # queued, not reset
        conn, _ = srv.accept()
        assert conn.recv(2) == b"up"
        conn.close()
        early.close()
        valve.check()          # the files are part of the base now
        assert not valve.rule.closed
        burst = [socket.create_connection(("127.0.0.1", port), timeout=2) for _ in range(10)]
        for s in burst:
            s.sendall(_STALL)
        wait_until(lambda: _queued(srv) == 10, 5, "ten queued")
        valve.check()
        assert valve.rule.closed and valve.shed == 10 and valve.pauses == 1
        assert len(lines) == 1 and "10 connections without a finished handshake" in lines[0], lines
        with pytest.raises(OSError):
            socket.create_connection(("127.0.0.1", port), timeout=0.3)
        valve.check()          # nothing pending any more: open again
        assert not valve.rule.closed
        socket.create_connection(("127.0.0.1", port), timeout=2).close()
    finally:
        for f in files:
            f.close()
        for s in burst:
            s.close()
        srv.close()
        valve._watch.close()


def _queued(srv: socket.socket) -> int:
    from services.handshake_valve import queued

    return queued(srv.fileno())


def test_the_valve_rule_pauses_at_high_and_resumes_at_low_only():
    from services.handshake_valve import ValveRule

    rule = ValveRule(high=4, low=1)
    acts = [rule.step(n) for n in (0, 3, 4, 5, 3, 2, 1, 0, 4)]
    assert acts == [None, None, True, None, None, None, False, None, True]
    with pytest.raises(ValueError, match="low < high"):
        ValveRule(high=2, low=2)


def test_tls_listen_endpoints_get_the_handshake_timeout_and_others_do_not(tmp_path):
    from services.handshake_valve import TLS_HANDSHAKE_TIMEOUT_MS

    certs = tmp_path / "pki"
    security.generate(certs, days=2)
    cfg = json.loads(str(make_config(SessionOptions(listen=["tls/127.0.0.1:7448"], tls_dir=str(certs),
                                                    tls_role="recorder"))))
    assert cfg["listen"]["endpoints"] == [f"tls/127.0.0.1:7448#tls_handshake_timeout_ms={TLS_HANDSHAKE_TIMEOUT_MS}"]
    cfg = json.loads(str(make_config(SessionOptions(listen=["tcp/127.0.0.1:7447"]))))
    assert cfg["listen"]["endpoints"] == ["tcp/127.0.0.1:7447"]


def _shm_delivery(config_file, small=4000, large=100_000, limit_s=10.0) -> dict[int, bool] | None:
    """Whether a put of each size reached the other session (loopback tcp, one host) in shared memory, read in the
    first round after a large put came through it (Zenoh sets its shared memory up lazily: the first puts cross over
    the link); None when none had within ``limit_s`` (no shared memory here)."""
    p, = ports(1)
    rx = zenoh.open(make_config(SessionOptions(listen=[f"tcp/127.0.0.1:{p}"], config_file=config_file)))
    tx = zenoh.open(make_config(SessionOptions(connect=[f"tcp/127.0.0.1:{p}"], config_file=config_file)))
    try:
        got: queue.SimpleQueue = queue.SimpleQueue()
        rx.declare_subscriber("pide-test/shm", lambda smp: got.put((len(smp.payload.to_bytes()),
                                                                     smp.payload.as_shm() is not None)))
        pub = tx.declare_publisher("pide-test/shm")
        time.sleep(0.3)
        up = False
        end = time.monotonic() + limit_s
        while time.monotonic() < end:
            pub.put(bytes(large))
            pub.put(bytes(small))
            seen = dict(got.get(timeout=5) for _ in range(2))
            if up:
                return seen
            up = seen[large]
            time.sleep(0.02)
        return None
    finally:
        tx.close()
        rx.close()


def test_a_small_state_crosses_over_the_link_and_a_large_one_in_shared_memory(tmp_path):
    """pide's threshold (services.session.SHM_MESSAGE_MIN_BYTES): a 4 kB put (the n = 20 State) goes over the link,
    a 100 kB one in shared memory; with a --zenoh-config file the file decides (here Zenoh's default, 3 KiB)."""
    assert 4000 < SHM_MESSAGE_MIN_BYTES < 100_000
    default = tmp_path / "empty.json5"
    default.write_text("{}")
    zenohs = _shm_delivery(str(default))
    if zenohs is None:
        pytest.skip("no shared memory between the sessions of this host (e.g. no /dev/shm)")
    assert zenohs == {4000: True, 100_000: True}          # Zenoh's own threshold: the small one in it too
    assert _shm_delivery(None) == {4000: False, 100_000: True}

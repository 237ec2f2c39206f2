"""Nodes started by hand with no endpoint flags find each other on loopback, in any start order.

Each test points the local meeting point at a free port (``PIDE_LOCAL_PORT``), so it neither
needs nor disturbs a real 7447; nothing here uses multicast.
"""

from __future__ import annotations

import json
import socket
import time

import pytest
from svc_util import finish, ports, spawn, wait_until

from recorder.mcapfile import read_run
from services.session import Discovery, SessionOptions, local_port, open_node_session

T = "0.2"    # 40 lockstep steps: the test is about finding each other, not about the run


def _nodes(run: str, out):
    return {
        "recorder": ["recorder", "--run", run, "--out", str(out), "--exit-on-end"],
        "controller": ["controller", "--run", run, "--exit-on-end"],
        "plant": ["plant", "--run", run, "--scenario", "paper-d2", "--T", T, "--json",
                  "--wait-for", "controller,recorder"],
    }


@pytest.mark.parametrize("order", [("plant", "controller", "recorder"), ("recorder", "controller", "plant")])
@pytest.mark.slow
def test_three_nodes_with_no_endpoint_flags_complete_a_run_in_either_order(tmp_path, order):
    (port,) = ports(1)
    env = {"PIDE_LOCAL_PORT": str(port)}
    run = f"hand-{order[0]}"
    out = tmp_path / f"{run}.mcap"
    cmds = _nodes(run, out)
    procs = {}
    try:
        for name in order:
            procs[name] = spawn(cmds[name], tmp_path / f"{name}.log", env=env)
            time.sleep(0.3)      # started one after the other, as in three terminals
        codes = {name: finish(p, 90) for name, p in procs.items()}
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
    logs = {n: (tmp_path / f"{n}.log").read_text() for n in procs}
    assert codes == {n: 0 for n in order}, logs
    plant = json.loads(logs["plant"].strip().splitlines()[-1])
    assert plant["status"] == "ok" and plant["steps"] == 40
    log = read_run(out)
    assert len(log.states()) == 41 and len(log.controls()) == 40 and log.complete
    # every node joined the meeting point on loopback: the first to open its session listens there (which one
    # depends on start-up times, not only on the start order), the others connect to it
    hub = [n for n in order if f"at the local meeting point tcp/127.0.0.1:{port} (listening there)" in logs[n]]
    assert len(hub) == 1 and all(f"at the local meeting point tcp/127.0.0.1:{port}" in logs[n] for n in order)


@pytest.mark.slow
def test_a_node_that_finds_nobody_says_so_within_5_s_and_keeps_waiting(tmp_path):
    (port,) = ports(1)
    p = spawn(["controller", "--run", "lonely"], tmp_path / "ctl.log", env={"PIDE_LOCAL_PORT": str(port)})
    try:
        t0 = time.monotonic()
        wait_until(lambda: "waiting for plant" in (tmp_path / "ctl.log").read_text(), 10, "the controller's hint")
        took = time.monotonic() - t0
        text = (tmp_path / "ctl.log").read_text()
        line = next(ln for ln in text.splitlines() if "waiting for plant" in ln)
        assert took < 8.0            # 5 s after it started waiting (its start-up counts on a loaded machine)
        assert f"tcp/127.0.0.1:{port}" in line and "pide plant --run lonely" in line
        assert p.poll() is None      # it keeps waiting
    finally:
        p.terminate()
        assert finish(p, 20) == 0


def test_the_first_node_listens_on_the_meeting_point_and_the_next_one_joins_it(monkeypatch):
    (port,) = ports(1)
    monkeypatch.setenv("PIDE_LOCAL_PORT", str(port))
    assert local_port() == port and local_port(secure=True) == port + 1
    first, opts1 = open_node_session(SessionOptions())
    second, opts2 = open_node_session(SessionOptions())
    try:
        assert opts1.discovery is Discovery.HUB and opts1.listen == [f"tcp/127.0.0.1:{port}"]
        assert opts2.discovery is Discovery.MEMBER and opts2.connect == [f"tcp/127.0.0.1:{port}"]
        assert opts2.listen == ["tcp/127.0.0.1:0"]            # loopback only, an ephemeral port
        got = []
        sub = second.declare_subscriber("pide/t/**", lambda s: got.append(bytes(s.payload.to_bytes())))
        time.sleep(0.3)
        first.put("pide/t/x", b"hello")
        wait_until(lambda: got, 5, "the message through the meeting point")
        sub.undeclare()
    finally:
        second.close()
        first.close()
    # explicit endpoints are used as given: no meeting point
    s, o = open_node_session(SessionOptions(listen=[f"tcp/127.0.0.1:{ports(1)[0]}"]))
    s.close()
    assert o.discovery is Discovery.EXPLICIT


@pytest.mark.parametrize("node", ["plant", "controller", "recorder", "router"])
@pytest.mark.slow
def test_a_busy_port_is_one_line_and_exit_2(tmp_path, node):
    with socket.socket() as blocker:
        blocker.bind(("127.0.0.1", 0))
        blocker.listen()
        port = blocker.getsockname()[1]
        args = {"plant": ["plant", "--T", "0.1"], "controller": ["controller"],
                "recorder": ["recorder", "--out", str(tmp_path / "r.mcap")], "router": ["router"]}[node]
        p = spawn([*args, "--listen", f"tcp/127.0.0.1:{port}"], tmp_path / "out.log")
        code = finish(p, 30)
    text = (tmp_path / "out.log").read_text().strip()
    lines = [ln for ln in text.splitlines() if ln.strip()]
    assert code == 2, text
    assert len(lines) == 1 and "already in use" in lines[0] and f"127.0.0.1:{port}" in lines[0], text
    assert ".rs:" not in text and "Traceback" not in text
    assert not (tmp_path / "r.mcap").exists()          # a recorder that did not start leaves no file


def test_a_port_whose_listener_just_exited_is_free_again(tmp_path):
    """A router restarted on its port (connections of the old one in TIME_WAIT) listens there again: the busy-port
    check sees a listening socket, not the closed connections an exited listener leaves behind."""
    (port,) = ports(1)
    srv = socket.socket()
    srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    srv.bind(("127.0.0.1", port))
    srv.listen()
    cli = socket.create_connection(("127.0.0.1", port))
    conn, _ = srv.accept()
    conn.close()          # the listener's side closes first: its end of the connection stays in TIME_WAIT
    srv.close()
    time.sleep(0.05)
    cli.close()
    s, opts = open_node_session(SessionOptions(listen=[f"tcp/127.0.0.1:{port}"]))
    try:
        assert opts.listen == [f"tcp/127.0.0.1:{port}"]
    finally:
        s.close()

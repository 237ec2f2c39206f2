"""Hosts as Linux network namespaces joined by veth pairs, and processes started inside them.

Used by deploy/netns/multihost.py and tests/test_netns.py (root only). Everything made here is named
``pide<pid>...`` after the process that made it and removed by :meth:`Topology.close` (a context
manager), on failure too: the processes it started (SIGTERM, then SIGKILL), the namespaces (which
takes their veth ends with them). :func:`remove_stale` removes what a killed earlier process of this
module left behind (names whose pid no longer runs).

    with Topology() as net:
        a, b = net.host("a"), net.host("b")
        net.link(a, b, "10.201.1.1", "10.201.1.2")      # a /24 between the two
        p = net.spawn(b, ["ping", "-c", "1", "10.201.1.1"], log)
        net.set_link(b, a, up=False)                     # cut the link (from b's side), then up=True
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path

_PREFIX = "pide"
_NAME = re.compile(rf"^{_PREFIX}(\d+)[a-z]")


def _ip(*args: str, check: bool = True, timeout: float = 10) -> subprocess.CompletedProcess:
    r = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=timeout)
    if check and r.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)}: {r.stderr.strip()}")
    return r


def available() -> str | None:
    """None if namespaces can be made here, else why not (one line)."""
    if os.name != "posix" or not Path("/proc/self/ns/net").exists():
        return "no Linux network namespaces"
    if os.geteuid() != 0:
        return "network namespaces need root"
    if shutil.which("ip") is None:
        return "no 'ip' command (iproute2)"
    name = f"{_PREFIX}{os.getpid()}probe"
    r = _ip("netns", "add", name, check=False)
    if r.returncode != 0:
        return f"'ip netns add' fails here: {r.stderr.strip()}"
    _ip("netns", "del", name, check=False)
    return None


def remove_stale() -> list[str]:
    """Remove namespaces named by this module whose creating process is gone; return their names."""
    r = _ip("netns", "list", check=False)
    gone = []
    for line in r.stdout.splitlines():
        name = line.split()[0] if line.split() else ""
        m = _NAME.match(name)
        if m and not Path(f"/proc/{m.group(1)}").exists():
            _ip("netns", "del", name, check=False)
            gone.append(name)
    return gone


@dataclass
class Host:
    """One namespace: ``name`` (e.g. ``pide4711a``) and its interfaces to the other hosts (peer -> ifname)."""

    label: str
    name: str
    ifaces: dict[str, str] = field(default_factory=dict)
    addrs: dict[str, str] = field(default_factory=dict)   # peer label -> this host's address on that link

    def exec(self, cmd: list[str]) -> list[str]:
        """``cmd`` run inside this namespace."""
        return ["ip", "netns", "exec", self.name, *cmd]


class Topology:
    """Namespaces, veth links and the processes started in them; :meth:`close` undoes all of it."""

    def __init__(self):
        self.tag = f"{_PREFIX}{os.getpid()}"
        self.hosts: dict[str, Host] = {}
        self.procs: list[subprocess.Popen] = []
        self._links = 0

    def host(self, label: str) -> Host:
        """A new namespace with its loopback up (``label``: one lower-case letter or word)."""
        h = Host(label, f"{self.tag}{label}")
        _ip("netns", "add", h.name)
        self.hosts[label] = h
        _ip("-n", h.name, "link", "set", "lo", "up")
        return h

    def link(self, a: Host, b: Host, addr_a: str, addr_b: str, prefix: int = 24) -> None:
        """A veth pair between ``a`` and ``b`` with these IPv4 addresses, both ends up."""
        self._links += 1
        ia, ib = f"{self.tag[-8:]}l{self._links}{a.label[0]}", f"{self.tag[-8:]}l{self._links}{b.label[0]}"
        ia, ib = ia[-15:], ib[-15:]
        _ip("link", "add", ia, "netns", a.name, "type", "veth", "peer", "name", ib, "netns", b.name)
        for h, ifname, addr, peer in ((a, ia, addr_a, b), (b, ib, addr_b, a)):
            _ip("-n", h.name, "addr", "add", f"{addr}/{prefix}", "dev", ifname)
            _ip("-n", h.name, "link", "set", ifname, "up")
            h.ifaces[peer.label], h.addrs[peer.label] = ifname, addr

    def set_link(self, h: Host, peer: Host, up: bool) -> None:
        """Bring ``h``'s end of its link to ``peer`` up or down (down: a cut link; the other end loses carrier)."""
        _ip("-n", h.name, "link", "set", h.ifaces[peer.label], "up" if up else "down")

    def spawn(self, h: Host, cmd: list[str], log: Path, env: dict | None = None) -> subprocess.Popen:
        """Start ``cmd`` inside ``h`` (stdout and stderr to ``log``); it is stopped by :meth:`close`."""
        fh = open(log, "wb")
        try:
            p = subprocess.Popen(h.exec(cmd), stdout=fh, stderr=subprocess.STDOUT, env=env, start_new_session=True)
        finally:
            fh.close()
        self.procs.append(p)
        return p

    def stop(self, p: subprocess.Popen, grace: float = 5.0) -> int:
        """SIGTERM ``p``, SIGKILL after ``grace`` seconds; its exit code."""
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
            try:
                p.wait(timeout=grace)
            except subprocess.TimeoutExpired:
                p.kill()
        return p.wait()

    def close(self) -> None:
        """Stop every process started here, then delete every namespace (their veth ends go with them)."""
        for p in self.procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + 5
        for p in self.procs:
            try:
                p.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        for h in self.hosts.values():
            _ip("netns", "del", h.name, check=False)
        self.hosts.clear()

    def __enter__(self) -> "Topology":
        remove_stale()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

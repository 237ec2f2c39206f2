"""Zenoh session configuration shared by every pide node.

Every node takes the same options (added by :func:`pide_cli.session_args.add_session_args`, which
turns them into :class:`SessionOptions`):

With none of ``--listen``, ``--connect``, ``--zenoh-config`` or ``--multicast-scouting``, a peer
joins the **local meeting point** (:func:`open_node_session`): the first such node on the machine
listens on ``tcp/127.0.0.1:7447`` (``PIDE_LOCAL_PORT``; ``tls/127.0.0.1:7448`` in secure mode),
every later one listens on an ephemeral loopback port and connects to it, and Zenoh's gossip
links them all directly, so nodes started by hand in any order find each other, on loopback
only (no multicast, nothing reachable from the network). If the first node leaves, the others
stay linked, and the next node to start takes the port over (the others reconnect to it).

``--zenoh-mode peer|client``
    ``peer`` (default) talks directly to the other nodes; ``client`` goes through a router
    (``--connect tcp/router:7447``).
``--listen ENDPOINT`` (repeatable)
    e.g. ``tcp/127.0.0.1:7451``. Not allowed in client mode.
``--connect ENDPOINT`` (repeatable)
    e.g. ``tcp/127.0.0.1:7451``. Required in client mode.
``--zenoh-config FILE``
    a Zenoh JSON5 config file loaded first; the options above then override it.
``--multicast-scouting``
    turn UDP multicast scouting on (it is off by default: nodes find each other only through
    the endpoints given, which keeps tests and CI hermetic).
``--tls DIR``
    secure mode (docs/SECURITY.md): mutual TLS with ``DIR/ca.pem`` and this node's role
    certificate ``DIR/<role>.pem`` / ``DIR/<role>.key`` (made by ``pide certs DIR``), ``tls/``
    endpoints only, and the access-control policy ``services/acl/pide.json5`` (or
    ``--tls-acl FILE``) by certificate common name.
``--tls-role NAME``
    the role whose certificate is used (default: the node's name; ``pide replay`` is a ``plant``).

``--connect-timeout S``
    client mode: keep trying to reach the router for up to S seconds (a router that starts
    after its nodes); 0: fail at once.

Environment fallbacks (used by docker-compose): ``PIDE_ZENOH_MODE``, ``PIDE_CONNECT`` and
``PIDE_LISTEN`` (comma-separated endpoints), ``PIDE_ZENOH_CONFIG``, ``PIDE_TLS``,
``PIDE_TLS_ROLE``, ``PIDE_TLS_ACL``, ``PIDE_CONNECT_TIMEOUT``, ``PIDE_LOCAL_PORT``.
"""

from __future__ import annotations

import json
import os
import re
import socket
import sys
from dataclasses import dataclass, field, replace
from enum import StrEnum

from pide.errors import InputError
from pide.paths import read_input

__all__ = ["SessionOptions", "Discovery", "make_config", "open_session", "open_node_session", "local_port",
           "DEFAULT_LOCAL_PORT", "DEFAULT_CONNECT_TIMEOUT_S"]

#: the local meeting point of nodes started without endpoint flags (plain; secure mode uses the next port)
DEFAULT_LOCAL_PORT = 7447
#: client mode: how long a node keeps trying to reach its router [s]
DEFAULT_CONNECT_TIMEOUT_S = 10.0
#: below this many open files a listening node warns once at start [files]
LOW_OPEN_FILES = 4096
_warned: set[str] = set()
#: largest ``--zenoh-config`` file read [bytes]
MAX_CONFIG_BYTES = 1024 * 1024
#: largest message Zenoh reassembles for a node [bytes] (Zenoh's default is 1 GiB): above the largest State
#: (``services.schema.MAX_PAYLOAD["State"]``, 8.9 MB), so a bigger put is dropped by the transport, unread
MAX_MESSAGE_BYTES = 16 * 1024 * 1024
#: the transport limits pide sets in every mode (Zenoh 1.10 keys, values in ms / links / sessions / bytes):
#: an unauthenticated peer's handshake is closed after ``accept_timeout``, at most ``accept_pending`` are in
#: progress at once, a node keeps at most ``max_sessions`` sessions and ``max_links`` links per peer
TRANSPORT_LIMITS: dict[str, int] = {
    "transport/unicast/accept_timeout": 2000,
    "transport/unicast/accept_pending": 100,
    "transport/unicast/max_sessions": 256,
    "transport/unicast/max_links": 1,
    "transport/link/rx/max_message_size": MAX_MESSAGE_BYTES,
}

#: messages from this size on go through Zenoh's shared memory between the processes of one host [bytes]; smaller
#: ones over the link (Zenoh's default is 3 KiB). Measured on the project's 2-vCPU VM (docs/BENCHMARKS.md, "Zenoh
#: shared memory"): a fleet of 20 plants at 100 Hz with its 4 kB states in shared memory fell in most runs into a
#: mode with about twice the round trip (p99 2.4-2.9 ms in 4 runs of 6, 1.1-1.7 ms in the others; 0.8-1.4 ms in
#: each of 3 runs with shared memory off), while an 83 kB state (n = 100) crosses faster in shared memory.
#: A --zenoh-config file is taken as it is for this key.
SHM_MESSAGE_MIN_BYTES = 64 * 1024
SHM_THRESHOLD_KEY = "transport/shared_memory/transport_optimization/message_size_threshold"

#: ``proto/host:port`` (host a name, an IPv4 address or a bracketed IPv6 one), optional ``#metadata``
_ENDPOINT = re.compile(r"^(?P<proto>tcp|udp|tls|quic|ws)/(?P<host>\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9][A-Za-z0-9.\-]*)"
                       r":(?P<port>[0-9]{1,5})(?:#.*)?$")
_UNIXSOCK = re.compile(r"^unixsock-stream/.+$")


class Discovery(StrEnum):
    """How a session found its peers."""

    EXPLICIT = "explicit"   # the endpoints given (or a config file, or multicast)
    HUB = "hub"             # local meeting point: this node listens on the well-known port
    MEMBER = "member"       # local meeting point: this node connects to the node that listens there


def local_port(secure: bool = False) -> int:
    """The local meeting point's port: ``PIDE_LOCAL_PORT`` (default 7447), +1 in secure mode."""
    raw = os.environ.get("PIDE_LOCAL_PORT", "")
    try:
        port = int(raw) if raw else DEFAULT_LOCAL_PORT
    except ValueError:
        raise InputError(f"PIDE_LOCAL_PORT must be a port number, got {raw!r}") from None
    if not 1 <= port <= 65534:
        raise InputError(f"PIDE_LOCAL_PORT must be in 1..65534, got {port}")
    return port + (1 if secure else 0)


def check_endpoint(ep: str, *, listen: bool) -> str:
    """Return ``ep`` if it is a Zenoh endpoint ``PROTO/HOST:PORT``, else raise ``ValueError`` naming what is wrong."""
    if _UNIXSOCK.match(ep):
        return ep
    m = _ENDPOINT.match(ep)
    if m is None:
        raise ValueError(f"invalid Zenoh endpoint {ep!r}: expected PROTO/HOST:PORT such as tcp/127.0.0.1:7447 "
                         f"(PROTO one of tcp, udp, tls, quic, ws)")
    port = int(m["port"])
    if not (0 if listen else 1) <= port <= 65535:
        raise ValueError(f"invalid Zenoh endpoint {ep!r}: port {port} is not in {0 if listen else 1}..65535")
    return ep


@dataclass
class SessionOptions:
    """What a node needs to open its Zenoh session.

    Attributes
    ----------
    mode : str
        ``"peer"`` or ``"client"`` (``"router"``: only ``pide router`` opens one).
    listen, connect : list of str
        Zenoh endpoints (``proto/address``).
    config_file : str or None
        JSON5 config loaded before the options are applied.
    multicast_scouting : bool
        UDP multicast scouting (default off).
    tls_dir : str or None
        Secure mode: directory of ``ca.pem`` and the role's ``<role>.pem`` / ``<role>.key``.
    tls_role : str or None
        Role (certificate common name) of this session; required with ``tls_dir``.
    tls_acl : str or None
        Access-control policy file (default: the shipped ``services/acl/pide.json5``).
    connect_timeout_s : float
        Client mode: how long to keep trying to reach the router [s] (0: fail at once).
    tls_allow_loose_keys : bool
        Secure mode: accept key files that others can read (with a warning) instead of refusing them.
    tls_allow_other_owner : bool
        Secure mode: accept TLS files or their directory owned by another user (with a warning).
    tls_allow_ca_bundle : bool
        Secure mode: accept a ``ca.pem`` of more than one CA (with a warning).
    discovery : Discovery
        How the endpoints were chosen (set by :func:`open_node_session`).
    """

    mode: str = "peer"
    listen: list[str] = field(default_factory=list)
    connect: list[str] = field(default_factory=list)
    config_file: str | None = None
    multicast_scouting: bool = False
    tls_dir: str | None = None
    tls_role: str | None = None
    tls_acl: str | None = None
    connect_timeout_s: float = 0.0
    tls_allow_loose_keys: bool = False
    tls_allow_other_owner: bool = False
    tls_allow_ca_bundle: bool = False
    discovery: Discovery = Discovery.EXPLICIT

    def validate(self) -> "SessionOptions":
        """Raise ``ValueError`` naming the bad option; return self."""
        if self.mode not in ("peer", "client", "router"):   # router: only `pide router` opens one
            raise ValueError(f"--zenoh-mode must be 'peer' or 'client', got {self.mode!r}")
        for ep in self.listen:
            check_endpoint(ep, listen=True)
        for ep in self.connect:
            check_endpoint(ep, listen=False)
        if self.mode == "client" and self.listen:
            raise ValueError("--listen is not allowed in client mode (clients connect to a router)")
        if self.mode == "client" and not self.connect and not self.config_file and not self.multicast_scouting:
            raise ValueError("client mode needs --connect ENDPOINT of a Zenoh router (or --zenoh-config)")
        if self.config_file is not None:   # the one check of an input file: regular, bounded (never a FIFO)
            read_input(self.config_file, "Zenoh config file (--zenoh-config)", MAX_CONFIG_BYTES,
                       limit_name="MAX_CONFIG_BYTES")
        if not (self.connect_timeout_s >= 0 and self.connect_timeout_s < 1e6):
            raise ValueError(f"--connect-timeout must be a number of seconds >= 0, got {self.connect_timeout_s}")
        if self.tls_dir is not None:
            plain = [ep for ep in self.listen + self.connect if not ep.startswith("tls/")]
            if plain:
                raise ValueError(f"endpoint {plain[0]!r} is not allowed with --tls: use tls/ADDRESS:PORT endpoints")
            if not self.tls_role:
                raise ValueError("--tls needs the role of this node's certificate (--tls-role NAME)")
            from services import security

            # one clear line now rather than a TLS error later
            self.role_files()
            security.load_policy(self.tls_acl)
        elif (self.tls_role or self.tls_acl or self.tls_allow_loose_keys or self.tls_allow_other_owner
              or self.tls_allow_ca_bundle):
            raise ValueError("--tls-role, --tls-acl, --tls-allow-loose-keys, --tls-allow-other-owner and "
                             "--tls-allow-ca-bundle need --tls DIR")
        return self

    def role_files(self):
        """:func:`services.security.role_files` of this session's role, with its overrides (None: as the
        environment says)."""
        from services import security

        assert self.tls_dir is not None and self.tls_role, "secure mode needs --tls DIR and a role"
        return security.role_files(self.tls_dir, self.tls_role, allow_loose_keys=self.tls_allow_loose_keys or None,
                                   allow_other_owner=self.tls_allow_other_owner or None,
                                   allow_ca_bundle=self.tls_allow_ca_bundle or None)

    @property
    def local_discovery(self) -> bool:
        """A peer given no endpoints, no config and no multicast: it joins the local meeting point."""
        return (self.mode == "peer" and not self.listen and not self.connect and not self.config_file
                and not self.multicast_scouting)

    def describe(self) -> str:
        """Where this session is, in words (for hints and logs)."""
        if self.discovery is Discovery.HUB:
            return f"at the local meeting point {self.listen[0]} (listening there)"
        if self.discovery is Discovery.MEMBER:
            return f"at the local meeting point {self.connect[0]}"
        parts = []
        if self.listen:
            parts.append("listening on " + ", ".join(self.listen))
        if self.connect:
            parts.append("connected to " + ", ".join(self.connect))
        if self.config_file:
            parts.append(f"configured by {self.config_file}")
        if self.multicast_scouting:
            parts.append("multicast scouting")
        return " and ".join(parts) or f"{self.mode} mode with no endpoints"

    def join_hint(self) -> str:
        """How another node reaches this one (empty at the local meeting point: nodes find it by themselves)."""
        if self.discovery is not Discovery.EXPLICIT:
            return " (with no endpoint flags: they find this node by themselves)"
        reachable = [ep for ep in self.listen if not ep.endswith(":0")]
        if reachable:
            return f" with --connect {reachable[0]}"
        if self.connect:
            return f" with --connect {self.connect[0]} (where this node is connected)"
        return ""



def make_config(opts: SessionOptions):
    """Return a ``zenoh.Config`` for ``opts`` (validated first)."""
    import zenoh

    from services.handshake_valve import PENDING_HIGH
    from services.rt_knobs import raise_open_file_limit

    opts.validate()
    _, files = raise_open_file_limit()   # (before the session: room for the connections it accepts)
    if files < LOW_OPEN_FILES and (opts.listen or opts.local_discovery or opts.mode == "router") \
            and "open-files" not in _warned:
        _warned.add("open-files")
        print(f"pide: warning: this process may open only {files} files (hard limit, not raised: no "
              f"CAP_SYS_RESOURCE): little room for peers beside the up to {PENDING_HIGH} unfinished handshakes "
              f"a TLS port may hold (raise it: ulimit -Hn, LimitNOFILE=, docker --ulimit nofile=; docs/SECURITY.md)",
              file=sys.stderr)
    cfg = zenoh.Config.from_file(opts.config_file) if opts.config_file else zenoh.Config()
    if not opts.config_file:
        cfg.insert_json5(SHM_THRESHOLD_KEY, json.dumps(SHM_MESSAGE_MIN_BYTES))
    cfg.insert_json5("mode", json.dumps(opts.mode))
    for key, value in TRANSPORT_LIMITS.items():   # every mode, also over a --zenoh-config file
        cfg.insert_json5(key, json.dumps(value))
    if opts.listen or opts.tls_dir is not None:
        # (secure mode without --listen: listen nowhere, instead of Zenoh's default tcp/[::]:0)
        cfg.insert_json5("listen/endpoints", json.dumps([_with_handshake_timeout(ep) for ep in opts.listen]))
    if opts.connect:
        cfg.insert_json5("connect/endpoints", json.dumps(opts.connect))
    if opts.mode == "client" and opts.connect_timeout_s > 0:
        cfg.insert_json5("connect/timeout_ms", json.dumps(int(opts.connect_timeout_s * 1000)))
    cfg.insert_json5("scouting/multicast/enabled", json.dumps(bool(opts.multicast_scouting)))
    if opts.tls_dir is not None:
        from services import security

        assert opts.tls_role, "validate() refuses --tls without --tls-role"
        files = opts.role_files()
        security.apply(cfg, files, security.load_policy(opts.tls_acl))
    return cfg


def _with_handshake_timeout(endpoint: str) -> str:
    """A ``tls/`` listen endpoint with pide's TLS handshake timeout in its config part (unless it sets one)."""
    from services.handshake_valve import TLS_HANDSHAKE_TIMEOUT_MS

    if not endpoint.startswith("tls/") or "tls_handshake_timeout_ms" in endpoint:
        return endpoint
    sep = ";" if "#" in endpoint else "#"
    return f"{endpoint}{sep}tls_handshake_timeout_ms={TLS_HANDSHAKE_TIMEOUT_MS}"


def open_session(opts: SessionOptions):
    """Open and return a ``zenoh.Session`` configured by ``opts`` (as given: no local meeting point)."""
    return _open(make_config(opts))


def _open(config):
    """``zenoh.open(config)``, then keep idle connections to its new listening sockets out of Zenoh's accept loop."""
    import zenoh

    from services.listen_guard import ListenerGuard

    try:
        endpoints = json.loads(config.get_json("listen/endpoints"))
        if isinstance(endpoints, dict):   # Zenoh's default: per mode
            endpoints = endpoints.get(json.loads(config.get_json("mode")), [])
    except Exception:  # noqa: BLE001 - a config without the key (or in another shape): nothing to wait for
        endpoints = []
    streams = sum(isinstance(ep, str) and ep.startswith(("tcp/", "tls/")) for ep in endpoints or [])
    with ListenerGuard(expect=streams) as guard:
        session = zenoh.open(config)
    tls_ports = {_endpoint_port(ep) for ep in endpoints or [] if isinstance(ep, str) and ep.startswith("tls/")}
    tls_listeners = {fd: port for fd, port in guard.listeners.items() if port in tls_ports or 0 in tls_ports}
    if tls_listeners:
        from services.handshake_valve import HandshakeValve

        HandshakeValve(session, tls_listeners).start()
    return session


def _endpoint_port(endpoint: str) -> int:
    """The port of a ``proto/host:port[#config]`` endpoint (-1 if it has none)."""
    m = _ENDPOINT.match(endpoint)
    return int(m["port"]) if m is not None else -1


def _zenoh_reason(exc: Exception) -> str:
    """The first clause of a Zenoh error, without its Rust source locations."""
    text = re.sub(r"\s+at /\S+\.rs:\d+\.?", "", str(exc)).strip()
    text = re.sub(r"\s+", " ", text)
    return text[:300]


def _busy(ep: str) -> bool:
    """Whether a tcp/tls listen endpoint's address and port are taken (False when it cannot tell)."""
    m = _ENDPOINT.match(ep)
    if m is None or m["proto"] not in ("tcp", "tls") or m["port"] == "0":
        return False
    host = m["host"].strip("[]")
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    try:
        with socket.socket(family, socket.SOCK_STREAM) as s:
            # as Zenoh's listener does: connections of a listener that just exited (TIME_WAIT) do not make the
            # port busy, a listening socket does
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            s.bind((host, int(m["port"])))
    except OSError as exc:
        return exc.errno == 98   # EADDRINUSE (other errors, e.g. an address not on this host, are Zenoh's to say)
    return False


def open_node_session(opts: SessionOptions):
    """Open a node's session; return ``(session, options in effect)``.

    With :attr:`SessionOptions.local_discovery` the node joins the local meeting point (the
    module docstring): it listens on the well-known loopback port if that is free, else connects
    to whoever does. Otherwise the options are used as given.

    Raises
    ------
    pide.errors.InputError
        One line naming the endpoint and the reason (an address in use, a router that cannot be
        reached, certificates Zenoh refuses).
    """
    import zenoh

    if opts.local_discovery:
        proto = "tls" if opts.tls_dir is not None else "tcp"
        hub = f"{proto}/127.0.0.1:{local_port(opts.tls_dir is not None)}"
        if not _busy(hub):
            first = replace(opts, listen=[hub], discovery=Discovery.HUB)
            try:
                return _open(make_config(first)), first
            except zenoh.ZError:
                pass    # taken between the check and the bind: join the one who took it
        member = replace(opts, listen=[f"{proto}/127.0.0.1:0"], connect=[hub], discovery=Discovery.MEMBER)
        try:
            return _open(make_config(member)), member
        except zenoh.ZError as exc:
            raise InputError(f"cannot join the local meeting point {hub}: {_zenoh_reason(exc)}") from None
    for ep in opts.listen:
        if _busy(ep):
            raise InputError(f"cannot listen on {ep}: the address is already in use (another node or program "
                             f"listens there; pick another --listen port)")
    try:
        return _open(make_config(opts)), opts
    except zenoh.ZError as exc:
        eps = ", ".join(opts.listen + opts.connect) or "no endpoints"
        raise InputError(f"cannot open the Zenoh session ({eps}): {_zenoh_reason(exc)}") from None

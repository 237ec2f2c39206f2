"""Zenoh session configuration shared by every pide node.

Every node takes the same options (added by :func:`add_session_args`):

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

Environment fallbacks (used by docker-compose): ``PIDE_ZENOH_MODE``, ``PIDE_CONNECT`` and
``PIDE_LISTEN`` (comma-separated endpoints), ``PIDE_ZENOH_CONFIG``, ``PIDE_TLS``,
``PIDE_TLS_ROLE``, ``PIDE_TLS_ACL``.
"""

from __future__ import annotations

import argparse
import json
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

_ENDPOINT = re.compile(r"^(tcp|udp|tls|quic|ws|unixsock-stream)/.+$")


@dataclass
class SessionOptions:
    """What a node needs to open its Zenoh session.

    Attributes
    ----------
    mode : str
        ``"peer"`` or ``"client"``.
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
    """

    mode: str = "peer"
    listen: list[str] = field(default_factory=list)
    connect: list[str] = field(default_factory=list)
    config_file: str | None = None
    multicast_scouting: bool = False
    tls_dir: str | None = None
    tls_role: str | None = None
    tls_acl: str | None = None

    def validate(self) -> "SessionOptions":
        """Raise ``ValueError`` naming the bad option; return self."""
        if self.mode not in ("peer", "client", "router"):   # router: only `pide router` opens one
            raise ValueError(f"--zenoh-mode must be 'peer' or 'client', got {self.mode!r}")
        for ep in self.listen + self.connect:
            if not _ENDPOINT.match(ep):
                raise ValueError(
                    f"invalid Zenoh endpoint {ep!r}: expected PROTO/ADDRESS such as tcp/127.0.0.1:7447"
                )
        if self.mode == "client" and self.listen:
            raise ValueError("--listen is not allowed in client mode (clients connect to a router)")
        if self.mode == "client" and not self.connect and not self.config_file and not self.multicast_scouting:
            raise ValueError("client mode needs --connect ENDPOINT of a Zenoh router (or --zenoh-config)")
        if self.config_file is not None and not Path(self.config_file).is_file():
            raise ValueError(f"--zenoh-config {self.config_file!r}: no such file")
        if self.tls_dir is not None:
            plain = [ep for ep in self.listen + self.connect if not ep.startswith("tls/")]
            if plain:
                raise ValueError(f"endpoint {plain[0]!r} is not allowed with --tls: use tls/ADDRESS:PORT endpoints")
            if not self.tls_role:
                raise ValueError("--tls needs the role of this node's certificate (--tls-role NAME)")
            from services import security

            security.role_files(self.tls_dir, self.tls_role)  # one clear line now rather than a TLS error later
            security.load_policy(self.tls_acl)
        elif self.tls_role or self.tls_acl:
            raise ValueError("--tls-role and --tls-acl need --tls DIR")
        return self

    def to_args(self) -> list[str]:
        """Command-line options that reproduce these settings (for spawning nodes)."""
        out = ["--zenoh-mode", self.mode]
        for ep in self.listen:
            out += ["--listen", ep]
        for ep in self.connect:
            out += ["--connect", ep]
        if self.config_file:
            out += ["--zenoh-config", self.config_file]
        if self.multicast_scouting:
            out.append("--multicast-scouting")
        if self.tls_dir:
            out += ["--tls", self.tls_dir, "--tls-role", str(self.tls_role)]
        if self.tls_acl:
            out += ["--tls-acl", self.tls_acl]
        return out


def _env_list(name: str) -> list[str]:
    return [p.strip() for p in os.environ.get(name, "").split(",") if p.strip()]


def add_session_args(parser: argparse.ArgumentParser) -> None:
    """Add the Zenoh session options to a node's parser."""
    g = parser.add_argument_group("Zenoh session")
    g.add_argument("--zenoh-mode", choices=("peer", "client"), default=os.environ.get("PIDE_ZENOH_MODE", "peer"),
                   help="peer: talk to the other nodes directly; client: through a router "
                        "(env PIDE_ZENOH_MODE; default: %(default)s)")
    g.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                   help="endpoint to listen on, e.g. tcp/127.0.0.1:7451; repeatable (env PIDE_LISTEN, "
                        "comma-separated; default: none, so other nodes connect only to what they are told)")
    g.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                   help="endpoint to connect to, e.g. tcp/127.0.0.1:7451; repeatable (env PIDE_CONNECT, "
                        "comma-separated; default: none)")
    g.add_argument("--zenoh-config", default=os.environ.get("PIDE_ZENOH_CONFIG") or None, metavar="FILE",
                   help="Zenoh JSON5 config file, applied before the options above (env PIDE_ZENOH_CONFIG; "
                        "default: none)")
    g.add_argument("--multicast-scouting", action="store_true",
                   help="enable UDP multicast scouting (default: off: nodes find each other only through the "
                        "endpoints given)")
    g.add_argument("--tls", default=os.environ.get("PIDE_TLS") or None, metavar="DIR",
                   help="secure mode: mutual TLS with the certificates in DIR (pide certs DIR) and the "
                        "access-control policy; tls/ endpoints only (env PIDE_TLS; default: off, plain tcp)")
    g.add_argument("--tls-role", default=os.environ.get("PIDE_TLS_ROLE") or None, metavar="NAME",
                   help="role whose certificate DIR/NAME.pem this node uses (env PIDE_TLS_ROLE; default: the "
                        "node's name)")
    g.add_argument("--tls-acl", default=os.environ.get("PIDE_TLS_ACL") or None, metavar="FILE",
                   help="access-control policy (env PIDE_TLS_ACL; default: the shipped services/acl/pide.json5)")


#: default certificate role of each command that opens a session (``pide replay`` acts as the plant)
COMMAND_ROLES = {"plant": "plant", "controller": "controller", "recorder": "recorder", "replay": "plant"}


def options_from_args(args: argparse.Namespace) -> SessionOptions:
    """Build validated :class:`SessionOptions` from parsed arguments (env fallbacks applied)."""
    tls_dir, role = getattr(args, "tls", None), getattr(args, "tls_role", None)
    if tls_dir and not role:
        role = COMMAND_ROLES.get(getattr(args, "command", None) or "")
    return SessionOptions(
        mode=args.zenoh_mode,
        listen=list(args.listen) if args.listen else _env_list("PIDE_LISTEN"),
        connect=list(args.connect) if args.connect else _env_list("PIDE_CONNECT"),
        config_file=args.zenoh_config,
        multicast_scouting=bool(args.multicast_scouting),
        tls_dir=tls_dir,
        tls_role=role,
        tls_acl=getattr(args, "tls_acl", None),
    ).validate()


def make_config(opts: SessionOptions):
    """Return a ``zenoh.Config`` for ``opts`` (validated first)."""
    import zenoh

    opts.validate()
    cfg = zenoh.Config.from_file(opts.config_file) if opts.config_file else zenoh.Config()
    cfg.insert_json5("mode", json.dumps(opts.mode))
    if opts.listen or opts.tls_dir is not None:
        # (secure mode without --listen: listen nowhere, instead of Zenoh's default tcp/[::]:0)
        cfg.insert_json5("listen/endpoints", json.dumps(opts.listen))
    if opts.connect:
        cfg.insert_json5("connect/endpoints", json.dumps(opts.connect))
    cfg.insert_json5("scouting/multicast/enabled", json.dumps(bool(opts.multicast_scouting)))
    if opts.tls_dir is not None:
        from services import security

        security.apply(cfg, security.role_files(opts.tls_dir, opts.tls_role), security.load_policy(opts.tls_acl))
    return cfg


def open_session(opts: SessionOptions):
    """Open and return a ``zenoh.Session`` configured by ``opts``."""
    import zenoh

    return zenoh.open(make_config(opts))

"""The Zenoh session options of every node command, and their translation into :class:`services.session.SessionOptions`.

The options and their environment fallbacks are described in :mod:`services.session`; an option
not given falls back to its ``PIDE_*`` variable when it is parsed (``--zenoh-mode``, ``--zenoh-config``,
``--tls*``) or translated (``--listen``, ``--connect``, ``--connect-timeout``).
"""

from __future__ import annotations

import argparse
import os

from pide.errors import InputError
from services.session import DEFAULT_CONNECT_TIMEOUT_S, SessionOptions

__all__ = ["add_session_args", "options_from_args", "session_argv"]


def _env_list(name: str) -> list[str]:
    return [p.strip() for p in os.environ.get(name, "").split(",") if p.strip()]


def _env_float(name: str, default: float) -> float:
    raw = os.environ.get(name, "")
    try:
        return float(raw) if raw else default
    except ValueError:
        raise InputError(f"{name} must be a number of seconds, got {raw!r}") from None


def add_session_args(parser: argparse.ArgumentParser) -> None:
    """Add the Zenoh session options to a node's parser."""
    g = parser.add_argument_group("Zenoh session")
    g.add_argument("--zenoh-mode", choices=("peer", "client"), default=os.environ.get("PIDE_ZENOH_MODE", "peer"),
                   help="peer: talk to the other nodes directly; client: through a router "
                        "(env PIDE_ZENOH_MODE; default: %(default)s)")
    g.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                   help="endpoint to listen on, e.g. tcp/127.0.0.1:7451; repeatable (env PIDE_LISTEN, "
                        "comma-separated; default: none, and with no endpoint at all the node joins the local "
                        "meeting point tcp/127.0.0.1:7447, loopback only)")
    g.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                   help="endpoint to connect to, e.g. tcp/127.0.0.1:7451; repeatable (env PIDE_CONNECT, "
                        "comma-separated; default: none, see --listen)")
    g.add_argument("--zenoh-config", default=os.environ.get("PIDE_ZENOH_CONFIG") or None, metavar="FILE",
                   help="Zenoh JSON5 config file, applied before the options above (env PIDE_ZENOH_CONFIG; "
                        "default: none)")
    g.add_argument("--multicast-scouting", action="store_true",
                   help="enable UDP multicast scouting (default: off: nodes find each other through the "
                        "endpoints given or the local meeting point, never over the LAN)")
    g.add_argument("--connect-timeout", type=float, default=None, metavar="S",
                   help="client mode: keep trying to reach the router for S seconds (env PIDE_CONNECT_TIMEOUT; "
                        f"default: {DEFAULT_CONNECT_TIMEOUT_S:g})")
    g.add_argument("--tls", default=os.environ.get("PIDE_TLS") or None, metavar="DIR",
                   help="secure mode: mutual TLS with the certificates in DIR (pide certs DIR) and the "
                        "access-control policy; tls/ endpoints only (env PIDE_TLS; default: off, plain tcp)")
    g.add_argument("--tls-role", default=os.environ.get("PIDE_TLS_ROLE") or None, metavar="NAME",
                   help="role whose certificate DIR/NAME.pem this node uses (env PIDE_TLS_ROLE; default: the "
                        "node's name)")
    g.add_argument("--tls-acl", default=os.environ.get("PIDE_TLS_ACL") or None, metavar="FILE",
                   help="access-control policy (env PIDE_TLS_ACL; default: the shipped services/acl/pide.json5)")
    g.add_argument("--tls-allow-loose-keys", action="store_true",
                   help="accept key files that group or others can read, with a warning (env "
                        "PIDE_TLS_ALLOW_LOOSE_KEYS=1; default: refuse them)")
    g.add_argument("--tls-allow-other-owner", action="store_true",
                   help="accept TLS files or their directory owned by another user than this one and root, with a "
                        "warning (env PIDE_TLS_ALLOW_OTHER_OWNER=1; default: refuse them)")
    g.add_argument("--tls-allow-ca-bundle", action="store_true",
                   help="accept a ca.pem holding more than one CA (Zenoh trusts each of them), with a warning (env "
                        "PIDE_TLS_ALLOW_CA_BUNDLE=1; default: refuse it)")


def options_from_args(args: argparse.Namespace, default_role: str | None = None) -> SessionOptions:
    """Build validated :class:`SessionOptions` from parsed arguments (env fallbacks applied).

    ``default_role``: the certificate role when ``--tls`` is given without ``--tls-role`` (the node's own).
    """
    tls_dir, role = getattr(args, "tls", None), getattr(args, "tls_role", None)
    if tls_dir and not role:
        role = default_role
    timeout = getattr(args, "connect_timeout", None)
    if timeout is None:
        timeout = _env_float("PIDE_CONNECT_TIMEOUT", DEFAULT_CONNECT_TIMEOUT_S)
    return SessionOptions(
        mode=args.zenoh_mode,
        listen=list(args.listen) if args.listen else _env_list("PIDE_LISTEN"),
        connect=list(args.connect) if args.connect else _env_list("PIDE_CONNECT"),
        config_file=args.zenoh_config,
        multicast_scouting=bool(args.multicast_scouting),
        tls_dir=tls_dir,
        tls_role=role,
        tls_acl=getattr(args, "tls_acl", None),
        tls_allow_loose_keys=bool(getattr(args, "tls_allow_loose_keys", False)),
        tls_allow_other_owner=bool(getattr(args, "tls_allow_other_owner", False)),
        tls_allow_ca_bundle=bool(getattr(args, "tls_allow_ca_bundle", False)),
        connect_timeout_s=float(timeout) if args.zenoh_mode == "client" else 0.0,
    ).validate()


def session_argv(opts: SessionOptions) -> list[str]:
    """The command-line options that reproduce ``opts`` (for spawning nodes): :func:`options_from_args` of
    them gives ``opts`` back."""
    out = ["--zenoh-mode", opts.mode]
    for ep in opts.listen:
        out += ["--listen", ep]
    for ep in opts.connect:
        out += ["--connect", ep]
    if opts.config_file:
        out += ["--zenoh-config", opts.config_file]
    if opts.multicast_scouting:
        out.append("--multicast-scouting")
    if opts.tls_dir:
        out += ["--tls", opts.tls_dir, "--tls-role", str(opts.tls_role)]
    if opts.tls_acl:
        out += ["--tls-acl", opts.tls_acl]
    if opts.tls_allow_loose_keys:
        out.append("--tls-allow-loose-keys")
    if opts.tls_allow_other_owner:
        out.append("--tls-allow-other-owner")
    if opts.tls_allow_ca_bundle:
        out.append("--tls-allow-ca-bundle")
    if opts.connect_timeout_s:
        out += ["--connect-timeout", repr(opts.connect_timeout_s)]
    return out

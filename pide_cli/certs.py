"""``pide certs DIR``: a certificate authority and one certificate + key per role for secure mode.

Writes ``DIR/ca.pem`` and, for ``plant``, ``controller``, ``recorder`` and every ``--role``,
``DIR/<role>.pem`` (common name = role) and ``DIR/<role>.key`` (mode 0600). The CA's private
key is not kept: to add a role later, make a new set with ``--force`` (the old certificates
then stop being trusted). Nodes use the set with ``--tls DIR`` (docs/SECURITY.md). A directory
that others can write into is said in one line: the nodes refuse such a set
(:func:`services.security.key_exposure`).
"""

from __future__ import annotations

import argparse
import json
import sys


def configure(parser: argparse.ArgumentParser) -> None:
    """Add the options of ``pide certs``."""
    parser.add_argument("dir", metavar="DIR", help="directory to write ca.pem, <role>.pem and <role>.key into")
    parser.add_argument("--role", action="append", default=[], metavar="NAME",
                        help="extra role besides plant, controller and recorder, e.g. viewer or router; repeatable "
                             "(default: none)")
    parser.add_argument("--days", type=int, default=365, help="validity of the certificates [days] (default 365)")
    parser.add_argument("--san", action="append", default=[], metavar="NAME",
                        help="extra subject alternative name on every role certificate: DNS:host or IP:address "
                             "(repeatable; default: none besides IP:127.0.0.1, DNS:localhost, DNS:router and "
                             "DNS:<role>, "
                             "which are always there)")
    parser.add_argument("--force", action="store_true", help="replace an existing CA and certificates")
    parser.add_argument("--json", action="store_true", help="print the files written as one JSON object")


def run(args: argparse.Namespace) -> int:
    """Entry point of ``pide certs``."""
    from services import security

    try:
        files = security.generate(args.dir, args.role, days=args.days, sans=args.san, force=args.force)
    except security.SecurityError as exc:
        print(f"pide certs: {exc}", file=sys.stderr)
        return 2
    roles = [p.stem for p in files if p.suffix == ".key"]
    exposed = security.key_exposure(security.RoleFiles(roles[0], *(p.resolve() for p in (
        files[0], files[0].parent / f"{roles[0]}.pem", files[0].parent / f"{roles[0]}.key"))))
    if exposed:   # e.g. an existing directory of mode 0777: the nodes would refuse the set
        print(f"pide certs: warning: {exposed}; nodes refuse such a set unless --tls-allow-loose-keys",
              file=sys.stderr)
    if args.json:
        print(json.dumps({"dir": args.dir, "roles": roles, "files": [str(p) for p in files], "days": args.days}))
    else:
        print(f"CA and certificates for {', '.join(roles)} in {args.dir} (valid {args.days} days; keys mode 0600)")
    return 0

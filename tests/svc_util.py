"""The tests' name for :mod:`pide_testkit.bus` (``from svc_util import ports, spawn, ...``; tests/ is on sys.path)."""

from pide_testkit.bus import compose_services, ep, finish, interpolate, peer, ports, spawn, wait_until

__all__ = ["compose_services", "ep", "finish", "interpolate", "peer", "ports", "spawn", "wait_until"]

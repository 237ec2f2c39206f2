"""Closed sets of values carried on the wire (their ``.value`` is what a payload holds)."""

from __future__ import annotations

from enum import StrEnum


class LogLevel(StrEnum):
    """``Event.level``: how serious an event is."""

    INFO = "info"
    WARNING = "warning"
    ERROR = "error"


class RunMode(StrEnum):
    """``RunMeta.mode``: how the plant paces the run."""

    LOCKSTEP = "lockstep"   # state k+1 only after the control answering state k
    REALTIME = "realtime"   # a fixed-rate clock; late controls are deadline misses
    REPLAY = "replay"       # ``pide replay`` publishing recorded states


class NodeStatus(StrEnum):
    """``NodeSummary.status``: how a node ended (the ``reason`` field says why)."""

    OK = "ok"                # finished its work
    STOPPED = "stopped"      # a signal (Ctrl-C, SIGTERM) or the caller stopped it
    TIMEOUT = "timeout"      # waited longer than allowed (a control, the metadata, a peer)
    PEER_LOST = "peer_lost"  # a node it depends on disappeared (its liveliness token went)
    ERROR = "error"          # failed (bad options, a backend that cannot serve, an exception)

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
    DIVERGED = "diverged"    # the loop diverged: x non-finite or its norm past the stated bound
    LATE = "late"            # a realtime run that missed more deadlines than its budget (--miss-budget)
    OVERLOADED = "overloaded"  # late because it shed more than its budget of old states/controls (services.deadline)
    ERROR = "error"          # failed (bad options, a backend that cannot serve, an exception)


class NodeName(StrEnum):
    """The node names of the service: the ``<node>`` chunk of ``event/``, ``end/`` and ``alive/`` keys."""

    PLANT = "plant"
    CONTROLLER = "controller"
    RECORDER = "recorder"


class Role(StrEnum):
    """Certificate roles of secure mode (the certificate's common name, the subject of the access policy)."""

    PLANT = "plant"
    CONTROLLER = "controller"
    RECORDER = "recorder"
    VIEWER = "viewer"
    ROUTER = "router"


class Reason(StrEnum):
    """Why a message was refused: the stable category counted per reason (``Event.reason``, summaries).

    Raised with the error where the check fails (:class:`services.schema.SchemaError`), never
    parsed from the error's text.
    """

    NOT_PROTOBUF = "not protobuf"
    SCHEMA_VERSION = "schema version"
    OTHER_RUN = "other run"
    NON_FINITE = "non-finite"
    GRID_SIZE = "grid size"
    ARRAY_SIZE = "array size"
    DELAY_STATE = "delay state"
    OUT_OF_RANGE = "out of range"
    INVALID_NAME = "invalid name"
    INVALID_JSON = "invalid json"
    INVALID_STATUS = "invalid status"
    INVALID_LEVEL = "invalid level"
    INVALID_MODE = "invalid mode"
    INVALID_KIND = "invalid kind"
    INVALID_PUBLISHED_KEY = "invalid published key"
    INVALID_SCENARIO = "invalid scenario"
    INVALID_FIELD = "invalid field"
    WRONG_NODE = "wrong node"
    OTHER_INSTANCE = "other instance"
    CONFLICTING = "conflicting"
    UNKNOWN_TYPE = "unknown type"
    NOT_A_PIDE_KEY = "not a pide key"
    # refusals of the nodes themselves (a valid message that cannot be used now)
    NO_METADATA = "no metadata"
    BACKEND_ERROR = "backend error"
    BACKEND_REFUSED = "backend refused"
    NON_FINITE_U = "non-finite U"
    STALE_SEQ = "stale seq"
    DUPLICATE_SEQ = "duplicate seq"
    FUTURE_SEQ = "future seq"
    OLDER_SEQ = "older seq"

from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional

DESCRIPTOR: _descriptor.FileDescriptor

class State(_message.Message):
    __slots__ = ("schema_version", "run_id", "seq", "t", "n", "tau", "x", "u", "u_shape", "send_mono_ns", "send_wall_ns", "u_applied", "x_rms", "last_rtt_ns", "final", "attempt", "history", "history_dt", "history_t0")
    SCHEMA_VERSION_FIELD_NUMBER: _ClassVar[int]
    RUN_ID_FIELD_NUMBER: _ClassVar[int]
    SEQ_FIELD_NUMBER: _ClassVar[int]
    T_FIELD_NUMBER: _ClassVar[int]
    N_FIELD_NUMBER: _ClassVar[int]
    TAU_FIELD_NUMBER: _ClassVar[int]
    X_FIELD_NUMBER: _ClassVar[int]
    U_FIELD_NUMBER: _ClassVar[int]
    U_SHAPE_FIELD_NUMBER: _ClassVar[int]
    SEND_MONO_NS_FIELD_NUMBER: _ClassVar[int]
    SEND_WALL_NS_FIELD_NUMBER: _ClassVar[int]
    U_APPLIED_FIELD_NUMBER: _ClassVar[int]
    X_RMS_FIELD_NUMBER: _ClassVar[int]
    LAST_RTT_NS_FIELD_NUMBER: _ClassVar[int]
    FINAL_FIELD_NUMBER: _ClassVar[int]
    ATTEMPT_FIELD_NUMBER: _ClassVar[int]
    HISTORY_FIELD_NUMBER: _ClassVar[int]
    HISTORY_DT_FIELD_NUMBER: _ClassVar[int]
    HISTORY_T0_FIELD_NUMBER: _ClassVar[int]
    schema_version: int
    run_id: str
    seq: int
    t: float
    n: int
    tau: bytes
    x: bytes
    u: bytes
    u_shape: _containers.RepeatedScalarFieldContainer[int]
    send_mono_ns: int
    send_wall_ns: int
    u_applied: float
    x_rms: float
    last_rtt_ns: int
    final: bool
    attempt: int
    history: bytes
    history_dt: float
    history_t0: float
    def __init__(self, schema_version: _Optional[int] = ..., run_id: _Optional[str] = ..., seq: _Optional[int] = ..., t: _Optional[float] = ..., n: _Optional[int] = ..., tau: _Optional[bytes] = ..., x: _Optional[bytes] = ..., u: _Optional[bytes] = ..., u_shape: _Optional[_Iterable[int]] = ..., send_mono_ns: _Optional[int] = ..., send_wall_ns: _Optional[int] = ..., u_applied: _Optional[float] = ..., x_rms: _Optional[float] = ..., last_rtt_ns: _Optional[int] = ..., final: _Optional[bool] = ..., attempt: _Optional[int] = ..., history: _Optional[bytes] = ..., history_dt: _Optional[float] = ..., history_t0: _Optional[float] = ...) -> None: ...

class Control(_message.Message):
    __slots__ = ("schema_version", "run_id", "seq", "u", "backend", "compute_ns", "send_mono_ns", "send_wall_ns", "state_send_mono_ns", "t", "shadow", "gain_solve_ns", "state_recv_mono_ns", "state_latency_ns")
    SCHEMA_VERSION_FIELD_NUMBER: _ClassVar[int]
    RUN_ID_FIELD_NUMBER: _ClassVar[int]
    SEQ_FIELD_NUMBER: _ClassVar[int]
    U_FIELD_NUMBER: _ClassVar[int]
    BACKEND_FIELD_NUMBER: _ClassVar[int]
    COMPUTE_NS_FIELD_NUMBER: _ClassVar[int]
    SEND_MONO_NS_FIELD_NUMBER: _ClassVar[int]
    SEND_WALL_NS_FIELD_NUMBER: _ClassVar[int]
    STATE_SEND_MONO_NS_FIELD_NUMBER: _ClassVar[int]
    T_FIELD_NUMBER: _ClassVar[int]
    SHADOW_FIELD_NUMBER: _ClassVar[int]
    GAIN_SOLVE_NS_FIELD_NUMBER: _ClassVar[int]
    STATE_RECV_MONO_NS_FIELD_NUMBER: _ClassVar[int]
    STATE_LATENCY_NS_FIELD_NUMBER: _ClassVar[int]
    schema_version: int
    run_id: str
    seq: int
    u: float
    backend: str
    compute_ns: int
    send_mono_ns: int
    send_wall_ns: int
    state_send_mono_ns: int
    t: float
    shadow: bool
    gain_solve_ns: int
    state_recv_mono_ns: int
    state_latency_ns: int
    def __init__(self, schema_version: _Optional[int] = ..., run_id: _Optional[str] = ..., seq: _Optional[int] = ..., u: _Optional[float] = ..., backend: _Optional[str] = ..., compute_ns: _Optional[int] = ..., send_mono_ns: _Optional[int] = ..., send_wall_ns: _Optional[int] = ..., state_send_mono_ns: _Optional[int] = ..., t: _Optional[float] = ..., shadow: _Optional[bool] = ..., gain_solve_ns: _Optional[int] = ..., state_recv_mono_ns: _Optional[int] = ..., state_latency_ns: _Optional[int] = ...) -> None: ...

class RunMeta(_message.Message):
    __slots__ = ("schema_version", "run_id", "scenario_json", "n", "s", "r", "control_period", "steps", "mode", "rate_hz", "versions", "scheme", "domain", "start_wall_ns", "delay_state", "history_len", "history_dt", "instance")
    class VersionsEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: str
        def __init__(self, key: _Optional[str] = ..., value: _Optional[str] = ...) -> None: ...
    SCHEMA_VERSION_FIELD_NUMBER: _ClassVar[int]
    RUN_ID_FIELD_NUMBER: _ClassVar[int]
    SCENARIO_JSON_FIELD_NUMBER: _ClassVar[int]
    N_FIELD_NUMBER: _ClassVar[int]
    S_FIELD_NUMBER: _ClassVar[int]
    R_FIELD_NUMBER: _ClassVar[int]
    CONTROL_PERIOD_FIELD_NUMBER: _ClassVar[int]
    STEPS_FIELD_NUMBER: _ClassVar[int]
    MODE_FIELD_NUMBER: _ClassVar[int]
    RATE_HZ_FIELD_NUMBER: _ClassVar[int]
    VERSIONS_FIELD_NUMBER: _ClassVar[int]
    SCHEME_FIELD_NUMBER: _ClassVar[int]
    DOMAIN_FIELD_NUMBER: _ClassVar[int]
    START_WALL_NS_FIELD_NUMBER: _ClassVar[int]
    DELAY_STATE_FIELD_NUMBER: _ClassVar[int]
    HISTORY_LEN_FIELD_NUMBER: _ClassVar[int]
    HISTORY_DT_FIELD_NUMBER: _ClassVar[int]
    INSTANCE_FIELD_NUMBER: _ClassVar[int]
    schema_version: int
    run_id: str
    scenario_json: str
    n: int
    s: _containers.RepeatedScalarFieldContainer[float]
    r: _containers.RepeatedScalarFieldContainer[float]
    control_period: float
    steps: int
    mode: str
    rate_hz: float
    versions: _containers.ScalarMap[str, str]
    scheme: str
    domain: str
    start_wall_ns: int
    delay_state: str
    history_len: int
    history_dt: float
    instance: str
    def __init__(self, schema_version: _Optional[int] = ..., run_id: _Optional[str] = ..., scenario_json: _Optional[str] = ..., n: _Optional[int] = ..., s: _Optional[_Iterable[float]] = ..., r: _Optional[_Iterable[float]] = ..., control_period: _Optional[float] = ..., steps: _Optional[int] = ..., mode: _Optional[str] = ..., rate_hz: _Optional[float] = ..., versions: _Optional[_Mapping[str, str]] = ..., scheme: _Optional[str] = ..., domain: _Optional[str] = ..., start_wall_ns: _Optional[int] = ..., delay_state: _Optional[str] = ..., history_len: _Optional[int] = ..., history_dt: _Optional[float] = ..., instance: _Optional[str] = ...) -> None: ...

class Event(_message.Message):
    __slots__ = ("schema_version", "run_id", "node", "level", "kind", "text", "seq", "send_mono_ns", "send_wall_ns", "value", "reason")
    SCHEMA_VERSION_FIELD_NUMBER: _ClassVar[int]
    RUN_ID_FIELD_NUMBER: _ClassVar[int]
    NODE_FIELD_NUMBER: _ClassVar[int]
    LEVEL_FIELD_NUMBER: _ClassVar[int]
    KIND_FIELD_NUMBER: _ClassVar[int]
    TEXT_FIELD_NUMBER: _ClassVar[int]
    SEQ_FIELD_NUMBER: _ClassVar[int]
    SEND_MONO_NS_FIELD_NUMBER: _ClassVar[int]
    SEND_WALL_NS_FIELD_NUMBER: _ClassVar[int]
    VALUE_FIELD_NUMBER: _ClassVar[int]
    REASON_FIELD_NUMBER: _ClassVar[int]
    schema_version: int
    run_id: str
    node: str
    level: str
    kind: str
    text: str
    seq: int
    send_mono_ns: int
    send_wall_ns: int
    value: float
    reason: str
    def __init__(self, schema_version: _Optional[int] = ..., run_id: _Optional[str] = ..., node: _Optional[str] = ..., level: _Optional[str] = ..., kind: _Optional[str] = ..., text: _Optional[str] = ..., seq: _Optional[int] = ..., send_mono_ns: _Optional[int] = ..., send_wall_ns: _Optional[int] = ..., value: _Optional[float] = ..., reason: _Optional[str] = ...) -> None: ...

class NodeSummary(_message.Message):
    __slots__ = ("schema_version", "run_id", "node", "status", "published", "steps", "deadline_misses", "fallbacks", "final_x_norm", "send_mono_ns", "send_wall_ns", "stats_json", "reason", "instance")
    class PublishedEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: int
        def __init__(self, key: _Optional[str] = ..., value: _Optional[int] = ...) -> None: ...
    SCHEMA_VERSION_FIELD_NUMBER: _ClassVar[int]
    RUN_ID_FIELD_NUMBER: _ClassVar[int]
    NODE_FIELD_NUMBER: _ClassVar[int]
    STATUS_FIELD_NUMBER: _ClassVar[int]
    PUBLISHED_FIELD_NUMBER: _ClassVar[int]
    STEPS_FIELD_NUMBER: _ClassVar[int]
    DEADLINE_MISSES_FIELD_NUMBER: _ClassVar[int]
    FALLBACKS_FIELD_NUMBER: _ClassVar[int]
    FINAL_X_NORM_FIELD_NUMBER: _ClassVar[int]
    SEND_MONO_NS_FIELD_NUMBER: _ClassVar[int]
    SEND_WALL_NS_FIELD_NUMBER: _ClassVar[int]
    STATS_JSON_FIELD_NUMBER: _ClassVar[int]
    REASON_FIELD_NUMBER: _ClassVar[int]
    INSTANCE_FIELD_NUMBER: _ClassVar[int]
    schema_version: int
    run_id: str
    node: str
    status: str
    published: _containers.ScalarMap[str, int]
    steps: int
    deadline_misses: int
    fallbacks: int
    final_x_norm: float
    send_mono_ns: int
    send_wall_ns: int
    stats_json: str
    reason: str
    instance: str
    def __init__(self, schema_version: _Optional[int] = ..., run_id: _Optional[str] = ..., node: _Optional[str] = ..., status: _Optional[str] = ..., published: _Optional[_Mapping[str, int]] = ..., steps: _Optional[int] = ..., deadline_misses: _Optional[int] = ..., fallbacks: _Optional[int] = ..., final_x_norm: _Optional[float] = ..., send_mono_ns: _Optional[int] = ..., send_wall_ns: _Optional[int] = ..., stats_json: _Optional[str] = ..., reason: _Optional[str] = ..., instance: _Optional[str] = ...) -> None: ...

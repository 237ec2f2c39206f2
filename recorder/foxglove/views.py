"""Derived channels of a run, computed in the recorder from the raw samples it receives.

:class:`RunView` is fed every raw sample (key, payload, receive time) and, at most
``display_hz`` times per second of its clock (``image_hz`` for the waterfall), emits the
messages below. They are for display: the raw channels carry every sample.

===========================  =====================  ==========================================================
topic                        schema                 content
===========================  =====================  ==========================================================
``/pide/view/profile``       ``pide.view.Profile``  x(s) at the newest state: ``s`` and ``x`` arrays (n+1 each)
``/pide/view/waterfall``     ``foxglove.RawImage``  x(s, t) over [0, T]: t to the right, s = 1 at the top
``/pide/view/control``       ``pide.view.Control``  U(t) applied and of each shadow backend, plant time ``t``
``/pide/view/norm``          ``pide.view.Norm``     ``||x||`` (L2 on [0, 1], :func:`pide.norms.l2_norm`)
``/pide/view/timing``        ``pide.view.Timing``   round trip, controller compute time, deadline misses
===========================  =====================  ==========================================================

The four ``pide.view.*`` channels are JSON with a JSON Schema (:data:`VIEW_SCHEMAS`); the
waterfall is protobuf ``foxglove.RawImage`` (``rgb8``), with the schema that the Foxglove SDK
ships. Topics start with ``/`` and carry no run id, so that one Foxglove layout fits every
run; they are not Zenoh keys (nothing is published on the bus).

Deadline misses are inferred live: state k reports the U held over the previous period
(``u_applied``); it is a miss when that differs from the control answering seq k-1, or when
that control has not reached the recorder 64 seqs later. The plant's end-of-run summary has
the exact count; ``deadline_misses_final`` carries it once it has arrived.

Any sample may arrive: each is validated by the decoders the run's consumers use
(:mod:`services.schema`, with the run id and the run's RunMeta: a State of another grid size is
refused as the controller refuses it; a Control must have a finite U, as the plant requires) and
:meth:`RunView.feed` says whether it was taken. What is refused is counted per reason
(:attr:`RunView.skipped`), and an unexpected error while handling a sample is counted by type
(:attr:`RunView.errors`) instead of raised, so no message can stop the view; nothing non-finite
is shown (JSON numbers are ``null`` then).
"""

from __future__ import annotations

import json
import math
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from pide.norms import l2_norm
from services import keys, schema
from services.enums import NodeName, Reason

if TYPE_CHECKING:
    from foxglove import Schema

PROFILE = "/pide/view/profile"
WATERFALL = "/pide/view/waterfall"
CONTROL = "/pide/view/control"
NORM = "/pide/view/norm"
TIMING = "/pide/view/timing"

#: display rates (per second of the view's clock)
DISPLAY_HZ = 50.0
IMAGE_HZ = 5.0
#: waterfall: columns over [0, T] (at most), pixel rows per published grid point
WATERFALL_COLUMNS = 400
WATERFALL_ROW_PX = 6
#: a control not seen this many seqs after its state counts as a deadline miss
MISS_HORIZON = 64

_NUM = {"type": ["number", "null"]}
_ARR = {"type": "array", "items": {"type": ["number", "null"]}}

#: JSON Schemas of the pide.view.* channels (name -> schema)
VIEW_SCHEMAS: dict[str, dict] = {
    "pide.view.Profile": {
        "title": "pide.view.Profile", "type": "object",
        "description": "x(s) on the published grid at the newest state",
        "properties": {"seq": {"type": "integer"}, "t": _NUM, "s": _ARR, "x": _ARR},
    },
    "pide.view.Control": {
        "title": "pide.view.Control", "type": "object",
        "description": "U of the applied backend and of the shadow backends at plant time t",
        "properties": {
            "seq": {"type": "integer"}, "t": _NUM, "U": _NUM, "backend": {"type": "string"},
            "U_shadow": _NUM, "shadow_backend": {"type": "string"},
            "U_minus_shadow": _NUM,
            "shadows": {"type": "object", "additionalProperties": _NUM},
        },
    },
    "pide.view.Norm": {
        "title": "pide.view.Norm", "type": "object",
        "description": "L2 norm of x on [0, 1] (trapezoid) at plant time t",
        "properties": {"seq": {"type": "integer"}, "t": _NUM, "x_norm": _NUM, "log10_x_norm": _NUM},
    },
    "pide.view.Timing": {
        "title": "pide.view.Timing", "type": "object",
        "description": "loop timing: round trip of the previous step, controller compute time, deadline misses",
        "properties": {
            "seq": {"type": "integer"}, "t": _NUM, "rtt_us": _NUM, "compute_us": _NUM,
            "deadline_misses": {"type": "integer"}, "deadline_misses_final": {"type": ["integer", "null"]},
            "mode": {"type": "string"},
        },
    },
}

#: topic -> schema name of each derived channel
VIEW_TOPICS: dict[str, str] = {PROFILE: "pide.view.Profile", WATERFALL: "foxglove.RawImage",
                               CONTROL: "pide.view.Control", NORM: "pide.view.Norm", TIMING: "pide.view.Timing"}
#: serialized JSON Schema of each pide.view.* schema name (the bytes every message and channel carries)
_SCHEMA_JSON: dict[str, bytes] = {name: json.dumps(sch).encode() for name, sch in VIEW_SCHEMAS.items()}


@dataclass(frozen=True)
class ViewChannel:
    """One derived channel as a server advertises it (the same for every run).

    Attributes
    ----------
    topic : str
    schema_name : str
    schema_encoding : str
        ``"jsonschema"`` or ``"protobuf"``.
    schema_data : bytes
    message_encoding : str
        ``"json"`` or ``"protobuf"``.
    """

    topic: str
    schema_name: str
    schema_encoding: str
    schema_data: bytes
    message_encoding: str


def view_channels() -> list[ViewChannel]:
    """Every derived channel, in :data:`VIEW_TOPICS` order, with the schema its messages carry.

    Known before any sample arrives, so that a live server can create them all before it
    accepts a viewer (see :class:`recorder.foxglove.live.LiveView`). Needs the Foxglove SDK
    (the waterfall's ``foxglove.RawImage`` schema is the one it ships).
    """
    from foxglove.messages import RawImage

    image = RawImage.get_schema()
    return [ViewChannel(topic, image.name, image.encoding, bytes(image.data), "protobuf") if topic == WATERFALL
            else ViewChannel(topic, name, "jsonschema", _SCHEMA_JSON[name], "json")
            for topic, name in VIEW_TOPICS.items()]


@dataclass(frozen=True)
class ViewMessage:
    """One derived message, ready for a Foxglove channel or an MCAP file.

    Attributes
    ----------
    topic : str
    schema_name : str
    schema_encoding : str
        ``"jsonschema"`` or ``"protobuf"``.
    schema_data : bytes
    message_encoding : str
        ``"json"`` or ``"protobuf"``.
    data : bytes
    log_time : int
        Recorder receive time of the newest raw sample it derives from [ns, Unix].
    """

    topic: str
    schema_name: str
    schema_encoding: str
    schema_data: bytes
    message_encoding: str
    data: bytes
    log_time: int


def _num(v) -> float | None:
    """A JSON-safe number: None for non-finite values."""
    v = float(v)
    return v if math.isfinite(v) else None


def _json(topic: str, obj: dict, log_time: int) -> ViewMessage:
    name = VIEW_TOPICS[topic]
    return ViewMessage(topic, name, "jsonschema", _SCHEMA_JSON[name], "json",
                       json.dumps(obj, allow_nan=False, separators=(",", ":")).encode(), int(log_time))


def diverging_rgb(v: np.ndarray) -> np.ndarray:
    """Blue (-1) - white (0) - red (+1) colours of ``v`` clipped to [-1, 1]; NaN is black.

    Parameters
    ----------
    v : ndarray, any shape

    Returns
    -------
    ndarray, shape v.shape + (3,), uint8
    """
    a = np.clip(np.nan_to_num(v, nan=0.0), -1.0, 1.0)
    blue = np.array([33.0, 102.0, 172.0])
    red = np.array([178.0, 24.0, 43.0])
    white = np.array([247.0, 247.0, 247.0])
    w = np.abs(a)[..., None]
    end = np.where((a < 0)[..., None], blue, red)
    rgb = np.rint((1.0 - w) * white + w * end).astype(np.uint8)
    rgb[np.isnan(v)] = 0
    return rgb


@dataclass
class _Waterfall:
    """Columns of x over [0, T]: column c holds the newest state whose seq maps to it."""

    n: int
    steps: int
    columns: int
    x: np.ndarray = field(init=False)
    filled: np.ndarray = field(init=False)

    def __post_init__(self):
        self.columns = max(1, min(self.columns, self.steps + 1))
        self.x = np.full((self.columns, self.n + 1), np.nan)
        self.filled = np.zeros(self.columns, dtype=bool)

    def column(self, seq: int) -> int:
        """Column of state ``seq`` (0 .. steps)."""
        return min(self.columns - 1, seq * self.columns // (self.steps + 1))

    def put(self, seq: int, x: np.ndarray) -> None:
        c = self.column(seq)
        self.x[c] = x
        self.filled[c] = True

    def image(self, row_px: int) -> tuple[np.ndarray, float]:
        """RGB image, shape ((n+1) row_px, columns, 3), s = 1 in the top row; and the colour scale max |x|."""
        vals = self.x[self.filled]
        lim = float(np.max(np.abs(vals[np.isfinite(vals)]))) if np.isfinite(vals).any() else 1.0
        lim = lim if lim > 0 else 1.0
        rgb = diverging_rgb(self.x / lim)  # (columns, n+1, 3)
        rgb[~self.filled] = 64  # not reached yet: dark grey
        img = np.repeat(rgb.transpose(1, 0, 2)[::-1], row_px, axis=0)
        return np.ascontiguousarray(img), lim


class RunView:
    """Derived channels of one run (see the module docstring).

    Parameters
    ----------
    clock : callable
        Seconds, monotonic (injected in tests); rate limits are measured on it.
    display_hz, image_hz : float
        Rates of the scalar/profile channels and of the waterfall image.
    columns, row_px : int
        Waterfall size: time columns over [0, T] and pixel rows per grid point.
    """

    def __init__(self, *, clock=time.monotonic, display_hz: float = DISPLAY_HZ, image_hz: float = IMAGE_HZ,
                 columns: int = WATERFALL_COLUMNS, row_px: int = WATERFALL_ROW_PX, run: str | None = None):
        if not (display_hz > 0 and image_hz > 0):
            raise ValueError(f"display rates must be > 0 Hz, got {display_hz} and {image_hz}")
        self.run = run
        self.clock = clock
        self.display_period = 1.0 / display_hz
        self.image_period = 1.0 / image_hz
        self.columns = int(columns)
        self.row_px = int(row_px)
        self.meta: schema.MetaData | None = None
        self.state: schema.StateData | None = None
        self.state_time = 0
        self.control: schema.ControlData | None = None
        self.control_time = 0
        self.shadows: dict[str, schema.ControlData] = {}
        self.waterfall: _Waterfall | None = None
        self.deadline_misses = 0
        self.deadline_misses_final: int | None = None
        self.undecodable = 0                      # samples refused by a decoder (also counted in skipped)
        self.skipped: dict[str, int] = {}         # reason -> samples refused (not shown, not forwarded)
        self.errors: dict[str, int] = {}          # exception type -> samples whose handling failed unexpectedly
        self.first_error = ""
        self._meta_payload: bytes | None = None
        self._applied_by_seq: OrderedDict[int, float] = OrderedDict()
        self._awaiting: OrderedDict[int, float] = OrderedDict()  # state seq -> its u_applied, control not seen yet
        self._seen_seqs: set[int] = set()
        self._dirty = {PROFILE: False, CONTROL: False, NORM: False, TIMING: False, WATERFALL: False}
        self._last = {PROFILE: -math.inf, CONTROL: -math.inf, NORM: -math.inf, TIMING: -math.inf,
                      WATERFALL: -math.inf}
        self._image_schema: Schema | None = None

    # ------------------------------------------------------------------ input
    def feed(self, key: str, data: bytes, log_time: int) -> bool:
        """Take one raw sample (payload as on the bus, receive time in ns); True if it was valid and taken.

        Never raises: a refused sample is counted in :attr:`skipped` (per reason), an unexpected
        error in :attr:`errors` (per type).
        """
        try:
            return self._feed(key, data, log_time)
        except schema.SchemaError as exc:
            self.undecodable += 1
            self._skip(getattr(exc, "reason", Reason.INVALID_FIELD))
        except Exception as exc:  # noqa: BLE001 - whatever a sample does, the view goes on (counted, reported)
            self.note_error(exc)
        return False

    def note_error(self, exc: BaseException) -> None:
        """Count an unexpected error (by type; the first one's text is kept)."""
        name = type(exc).__name__
        self.errors[name] = self.errors.get(name, 0) + 1
        if not self.first_error:
            self.first_error = f"{name}: {' '.join(str(exc).split())[:200]}"

    def _skip(self, reason) -> bool:
        reason = str(getattr(reason, "value", reason))
        self.skipped[reason] = self.skipped.get(reason, 0) + 1
        return False

    def _feed(self, key: str, data: bytes, log_time: int) -> bool:
        try:
            run, kind, detail = keys.parse(key)
            keys.message_type(key)
        except ValueError:
            return self._skip(Reason.NOT_A_PIDE_KEY)
        if self.run is not None and run != self.run:
            return self._skip(Reason.OTHER_RUN)
        if not isinstance(log_time, (int, np.integer)) or not 0 <= log_time < 1 << 64:
            return self._skip(Reason.OUT_OF_RANGE)
        run = self.run if self.run is not None else run
        if kind == "state":
            self._on_state(schema.decode_state(data, run_id=run, meta=self.meta), log_time)
        elif kind == "control":
            self._on_control(schema.decode_control(data, run_id=run, require_finite=True), log_time)
        elif kind == "shadow":
            assert detail is not None   # keys.parse: a shadow key names its backend
            self.shadows[detail] = schema.decode_control(data, run_id=run, require_finite=True)
            self._dirty[CONTROL] = True
        elif kind == "meta":
            meta = schema.decode_meta(data, run_id=run)
            if self.meta is not None and bytes(data) != self._meta_payload:
                return self._skip(Reason.CONFLICTING)   # the run's metadata does not change; the first one holds
            self._on_meta(meta, bytes(data))
        elif kind == "end":
            summary = schema.decode_summary(data, run_id=run)
            if summary.node != detail:
                return self._skip(Reason.WRONG_NODE)
            if detail == NodeName.PLANT:
                self.deadline_misses_final = int(summary.deadline_misses)
                self._dirty[TIMING] = True
        elif kind == "event":
            if schema.decode_event(data, run_id=run).node != detail:
                return self._skip(Reason.WRONG_NODE)
        else:
            schema.decode_any(keys.message_type(key), data)
        return True

    def _on_meta(self, meta: schema.MetaData, payload: bytes = b"") -> None:
        if self.meta is None:
            self.meta = meta
            self._meta_payload = payload
            self.waterfall = _Waterfall(meta.n, int(meta.steps), self.columns)
            if self.state is not None:
                if self.state.n == meta.n:
                    self.waterfall.put(self.state.seq, self.state.x)
                else:   # taken before the run's metadata said n: not this run's grid, no longer shown
                    self.state = None
                    self._skip(Reason.GRID_SIZE)

    def _on_state(self, st: schema.StateData, log_time: int) -> None:
        if st.seq in self._seen_seqs:  # a lockstep republication of the same state
            return
        self._seen_seqs.add(st.seq)
        if len(self._seen_seqs) > 4 * MISS_HORIZON:
            self._seen_seqs = {s for s in self._seen_seqs if s > st.seq - 2 * MISS_HORIZON}
        if self.state is None or st.seq >= self.state.seq:
            self.state, self.state_time = st, log_time
        if self.waterfall is not None:
            self.waterfall.put(st.seq, st.x)
        if st.seq >= 1:
            applied = self._applied_by_seq.get(st.seq - 1)
            if applied is None:
                self._awaiting[st.seq] = st.u_applied
            elif applied != st.u_applied:
                self.deadline_misses += 1
        for seq in [s for s in self._awaiting if s < st.seq - MISS_HORIZON]:
            del self._awaiting[seq]
            self.deadline_misses += 1
        for d in (PROFILE, NORM, TIMING, WATERFALL):
            self._dirty[d] = True

    def _on_control(self, c: schema.ControlData, log_time: int) -> None:
        self._applied_by_seq[c.seq] = c.u
        while len(self._applied_by_seq) > 2 * MISS_HORIZON:
            self._applied_by_seq.popitem(last=False)
        u_applied = self._awaiting.pop(c.seq + 1, None)
        if u_applied is not None and u_applied != c.u:
            self.deadline_misses += 1
        if self.control is None or c.seq >= self.control.seq:
            self.control, self.control_time = c, log_time
        self._dirty[CONTROL] = True
        self._dirty[TIMING] = True

    # ------------------------------------------------------------------ output
    def due(self) -> list[ViewMessage]:
        """Messages of the channels with new data whose display period has elapsed."""
        now = self.clock()
        out = []
        for topic in (PROFILE, NORM, CONTROL, TIMING, WATERFALL):
            period = self.image_period if topic == WATERFALL else self.display_period
            if self._dirty[topic] and now - self._last[topic] >= period:
                msg = self._message(topic)
                if msg is not None:
                    out.append(msg)
                    self._last[topic] = now
                self._dirty[topic] = False
        return out

    def flush(self) -> list[ViewMessage]:
        """Every channel with data not yet shown, regardless of the rate (end of the run)."""
        out = []
        for topic in (PROFILE, NORM, CONTROL, TIMING, WATERFALL):
            if self._dirty[topic]:
                msg = self._message(topic)
                if msg is not None:
                    out.append(msg)
                self._dirty[topic] = False
        return out

    def _message(self, topic: str) -> ViewMessage | None:
        st = self.state
        if topic == CONTROL:
            return self._control_message()
        if st is None:
            return None
        if topic == PROFILE:
            s = self.meta.s if self.meta is not None else np.arange(st.n + 1) / st.n
            return _json(PROFILE, {"seq": st.seq, "t": _num(st.t), "s": [_num(v) for v in s],
                                   "x": [_num(v) for v in st.x]}, self.state_time)
        if topic == NORM:
            xn = l2_norm(st.x)
            return _json(NORM, {"seq": st.seq, "t": _num(st.t), "x_norm": _num(xn),
                                "log10_x_norm": _num(math.log10(xn)) if xn > 0 else None}, self.state_time)
        if topic == TIMING:
            c = self.control
            return _json(TIMING, {
                "seq": st.seq, "t": _num(st.t),
                "rtt_us": st.last_rtt_ns / 1e3 if st.last_rtt_ns >= 0 else None,
                "compute_us": c.compute_ns / 1e3 if c is not None else None,
                "deadline_misses": self.deadline_misses, "deadline_misses_final": self.deadline_misses_final,
                "mode": self.meta.mode if self.meta is not None else "",
            }, max(self.state_time, self.control_time))
        if topic == WATERFALL:
            return self._waterfall_message()
        raise AssertionError(topic)  # pragma: no cover

    def _control_message(self) -> ViewMessage | None:
        c = self.control
        if c is None and not self.shadows:
            return None
        ref = c if c is not None else max(self.shadows.values(), key=lambda d: d.seq)
        shadows = {name: _num(d.u) for name, d in sorted(self.shadows.items())}
        first = next(iter(sorted(self.shadows)), None)
        U = _num(c.u) if c is not None else None
        U_sh = shadows[first] if first is not None else None
        # the difference only when both answer the same state
        diff = None
        if first is not None and c is not None and self.shadows[first].seq == c.seq:
            diff = _num(c.u - self.shadows[first].u)
        return _json(CONTROL, {"seq": ref.seq, "t": _num(ref.t), "U": U, "backend": c.backend if c else "",
                               "U_shadow": U_sh, "shadow_backend": first or "", "U_minus_shadow": diff,
                               "shadows": shadows}, self.control_time)

    def _waterfall_message(self) -> ViewMessage | None:
        if self.waterfall is None:
            return None
        from foxglove.messages import RawImage, Timestamp

        img, _ = self.waterfall.image(self.row_px)
        h, w, _ = img.shape
        sec, nsec = divmod(int(self.state_time), 1_000_000_000)
        sec = min(sec, 0xFFFFFFFF)   # foxglove.Timestamp's seconds are u32
        msg = RawImage(timestamp=Timestamp(sec=sec, nsec=nsec), frame_id="pide", width=w, height=h,
                       encoding="rgb8", step=3 * w, data=img.tobytes())
        if self._image_schema is None:
            self._image_schema = RawImage.get_schema()
        sch = self._image_schema
        return ViewMessage(WATERFALL, sch.name, sch.encoding, bytes(sch.data), "protobuf", msg.encode(),
                           int(self.state_time))

    def stats(self) -> dict:
        """Counts for the recorder's summary."""
        return {"deadline_misses_inferred": self.deadline_misses, "deadline_misses_final": self.deadline_misses_final,
                "undecodable": self.undecodable, "newest_state_seq": self.state.seq if self.state else None,
                "skipped": dict(sorted(self.skipped.items())), "errors": dict(sorted(self.errors.items())),
                "first_error": self.first_error}

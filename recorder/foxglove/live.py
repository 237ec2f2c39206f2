"""The live view: every channel of the run and the derived ones, served by the Foxglove SDK.

The recorder's thread only *offers* each sample it has written (:meth:`LiveView.offer`:
an append to a bounded buffer, O(1), never blocking). A bridge thread forwards the raw
samples to a Foxglove WebSocket server (``foxglove.start_server``, protocol subprotocol
``foxglove.sdk.v1``) on channels with exactly the MCAP file's topic, encoding and schema
(protobuf ``pide.v1.*`` with the FileDescriptorSet of ``pide.proto``), feeds them to a
:class:`~recorder.foxglove.views.RunView` and publishes the derived channels at display
rate. When the bridge falls behind, the buffer drops its *oldest* samples (the newest win)
and counts them; the recorder's writing never waits for it.

Channels and the SDK's advertisement race: the SDK (foxglove-sdk 0.30.3) queues a channel's
``advertise`` to each connected viewer *before* it registers the channel for that viewer's
subscriptions, so a viewer's ``subscribe`` that arrives in between is refused (status
``Unknown channel ID``) and that viewer never gets the channel's messages. Channels that
exist when a viewer connects are advertised before the SDK reads anything from it, so they
cannot race. The derived channels are therefore all created before the server starts; the
raw channels can only be created when their first sample arrives (their topics carry the
run id and node or backend names), so a viewer connected before that can be refused one of
them, rarely (docs/FOXGLOVE.md).

Whatever is offered, the view goes on: the bridge thread validates each sample with the decoders
the run's consumers use (:meth:`recorder.foxglove.views.RunView.feed`, with the run id and the
run's RunMeta) and forwards only what they accept; a refused sample is counted per reason, and an
error raised while handling one (by the SDK, say) is caught and counted by type. :meth:`LiveView.close`
returns a summary that says what was skipped.

The server is bound before anything is announced: :class:`LiveView` raises :class:`LiveViewError`
naming the port when it cannot bind it (:func:`probe_port` checks a port beforehand, for a command
that must say where the view will be before it starts the recorder).

The derived messages are also handed back (:meth:`LiveView.write_pending`, called from the
recorder's thread) to be written into the MCAP file on their own channels, so that the
shipped layout shows a recorded run as it showed the live one; the raw channels and their
counts are untouched.
"""

from __future__ import annotations

import json
import socket
import threading
import time
from collections import deque
from typing import TYPE_CHECKING

from pide.errors import PideError
from recorder.foxglove.views import RunView, ViewMessage, view_channels
from services import keys, schema
from services.enums import NodeName

if TYPE_CHECKING:
    from foxglove import Channel

#: raw samples buffered for the bridge thread (at 1 kHz x 3 keys: over a second)
QUEUE_SIZE = 4096
#: derived messages buffered for the MCAP file
OUTBOX_SIZE = 1024
#: how often the bridge thread looks for new samples [s]
POLL_S = 0.005
#: messages the SDK buffers per viewer before it drops the oldest (its default, 1024, is 0.3 s of a 1 kHz run
#: with a shadow; a viewer on a busy machine then loses whole channels of the small derived messages)
MESSAGE_BACKLOG = 16384
#: how long :meth:`LiveView.close` keeps serving after the last messages when a viewer is subscribed [s]: the
#: SDK's ``stop()`` drops what its per-viewer send queues still hold and has no call that waits for them
DRAIN_S = 0.2
DEFAULT_PORT = 8765
DEFAULT_HOST = "127.0.0.1"
INSTALL_HINT = "pip install 'pide[foxglove]'"


class LiveViewError(PideError, ValueError):
    """The live view cannot start (SDK missing, port taken, bad host); the message says which."""


class LiveViewSummary(dict):
    """The counts of :meth:`LiveView.stats` (a dict), printed as one line by ``str()``."""

    def __str__(self) -> str:
        parts = [f"{self.get('url', '')}: offered {self.get('offered', 0)}, forwarded {self.get('forwarded', 0)}, "
                 f"derived {self.get('derived', 0)} ({self.get('view_written', 0)} written to the file)"]
        if self.get("dropped"):
            parts.append(f"dropped {self['dropped']} (the bridge fell behind)")
        skipped = self.get("skipped") or {}
        if skipped:
            parts.append(f"skipped {sum(skipped.values())} invalid sample(s) ("
                         + ", ".join(f"{r} x{c}" for r, c in sorted(skipped.items())) + ")")
        errors = self.get("errors") or {}
        if errors:
            parts.append(f"{sum(errors.values())} error(s) caught (" + ", ".join(f"{e} x{c}" for e, c in
                                                                                sorted(errors.items()))
                         + f"; first: {self.get('first_error', '')})")
        if not skipped and not errors:
            parts.append("nothing skipped")
        return "; ".join(parts)


def _bind_error(host: str, port: int, exc: BaseException) -> LiveViewError:
    text = " ".join(str(exc).split())
    if "in use" in text.lower():
        return LiveViewError(f"--foxglove {port}: port {port} on {host} is already in use; choose another port "
                             f"(or 0 for any free one)")
    return LiveViewError(f"--foxglove {port}: cannot serve the live view on {host}:{port}: {text[:200]}")


def probe_port(port: int, host: str = DEFAULT_HOST) -> None:
    """Raise :class:`LiveViewError` naming the port if ``host:port`` cannot be bound now (port 0 always can).

    Binds and closes a socket with ``SO_REUSEADDR``, as the SDK's server does. Another program
    can still take the port before the server binds it: :class:`LiveView` then raises the same error.
    """
    if not (isinstance(port, int) and 0 <= port <= 65535):
        raise LiveViewError(f"--foxglove PORT must be an integer in 0..65535, got {port!r}")
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except (OSError, UnicodeError) as exc:
        raise LiveViewError(f"--foxglove-host {host!r}: not an address to bind ({exc})") from None
    family, _, _, _, addr = infos[0]
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(addr)
        except OSError as exc:
            raise _bind_error(host, port, exc) from None


def check_sdk() -> None:
    """Raise :class:`LiveViewError` with the install line if the Foxglove SDK is not importable."""
    try:
        import foxglove.messages  # noqa: F401  (the waterfall needs it; imports foxglove too)
    except ImportError:
        raise LiveViewError(f"--foxglove needs the Foxglove SDK (package foxglove-sdk): {INSTALL_HINT}") from None


def is_loopback(host: str) -> bool:
    """Whether ``host`` names only this machine (``localhost``, ``127.0.0.0/8``, ``::1``)."""
    import ipaddress

    if host.strip().lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def check_secure_view(secure: bool, host: str, insecure_view: bool) -> str | None:
    """The rule of ``--foxglove`` in secure mode; returns the one warning line to print, or None.

    The Foxglove SDK's WebSocket server (foxglove-sdk 0.30.3) authenticates no client: it takes no
    token and no client certificate (``tls_cert`` / ``tls_key`` only encrypt, ``wss://``), so whoever
    reaches the port reads the whole run. With ``--tls`` the view is therefore refused unless the
    user says how it is protected: bound to loopback *and* ``--foxglove-insecure-view``.

    Parameters
    ----------
    secure : bool
        The recorder runs in secure mode (``--tls``).
    host : str
        The address the view binds (``--foxglove-host``).
    insecure_view : bool
        ``--foxglove-insecure-view`` was given.

    Raises
    ------
    LiveViewError
        One line: the view would show a secure run to clients without a certificate.
    """
    if not secure:
        return None
    if not insecure_view:
        raise LiveViewError("--foxglove with --tls/--secure: the live view is an unauthenticated WebSocket (the "
                            "Foxglove SDK takes no token or client certificate), so anyone who reaches its port "
                            "reads the secure run; refused (bind it to loopback and add --foxglove-insecure-view "
                            "to accept that, docs/SECURITY.md)")
    if not is_loopback(host):
        raise LiveViewError(f"--foxglove-insecure-view: the live view of a secure run must bind to loopback, not "
                            f"{host!r} (--foxglove-host 127.0.0.1)")
    return (f"warning: --foxglove-insecure-view: the live view on {host} shows this secure run to any local "
            f"process that connects, without a certificate (as told)")


class LiveView:
    """A Foxglove WebSocket server fed from the recorder.

    Parameters
    ----------
    port : int
        TCP port (0: any free port; :attr:`port` is the one bound).
    host : str
        Address to bind (default loopback only).
    name : str
        Server name shown by Foxglove.
    view : RunView, optional
        The derived-channel computer (default: a new one on the monotonic clock).
    queue_size : int
        Raw samples buffered for the bridge thread before the oldest are dropped.

    Raises
    ------
    LiveViewError
        SDK missing, or the address cannot be bound.
    """

    def __init__(self, port: int = DEFAULT_PORT, host: str = DEFAULT_HOST, *, name: str = "pide",
                 view: RunView | None = None, queue_size: int = QUEUE_SIZE, run: str | None = None):
        check_sdk()
        import foxglove

        from recorder.foxglove.listener import RunMetaListener

        if not (isinstance(port, int) and 0 <= port <= 65535):
            raise LiveViewError(f"--foxglove PORT must be an integer in 0..65535, got {port!r}")
        self._fg = foxglove
        self._ctx = foxglove.Context()
        self._meta_wanted = threading.Event()
        self.view = view or RunView(run=run)
        self._fds = schema.file_descriptor_set()
        # before the server starts: a viewer is then advertised them as it connects, which cannot race (module doc)
        self._view_channels = {c.topic: self._new_channel(c.topic, c.schema_name, c.schema_encoding, c.schema_data,
                                                          c.message_encoding) for c in view_channels()}
        self._raw_channels: dict[str, Channel] = {}   # created by the bridge thread only (and below)
        if run is not None:
            # the run's main keys are known now: created before the server starts, a viewer that connects
            # early is never refused them (module docstring: the SDK's advertise/subscribe race)
            for key in (keys.meta(run), keys.state(run), keys.control(run), keys.end(run, NodeName.PLANT),
                        keys.event(run, NodeName.PLANT), keys.event(run, NodeName.CONTROLLER)):
                self._raw_channels[key] = self._new_channel(key, keys.message_type(key), "protobuf", self._fds,
                                                            "protobuf", {"zenoh_key": key})
        try:
            self.server = foxglove.start_server(name=name, host=host, port=port, context=self._ctx,
                                                server_listener=RunMetaListener(self._meta_wanted),
                                                message_backlog_size=MESSAGE_BACKLOG)
        except Exception as exc:  # noqa: BLE001 - the SDK's RuntimeError (port in use), or a bad host
            raise _bind_error(host, port, exc) from None
        self.host = host
        self.port = int(self.server.port)
        self._lock = threading.Lock()
        self._inbox: deque = deque()
        self._queue_size = int(queue_size)
        self._outbox: deque[ViewMessage] = deque()
        self._meta: tuple[str, bytes, int] | None = None
        self.offered = 0
        self.dropped = 0            # raw samples dropped before the bridge thread saw them
        self.forwarded = 0          # raw samples logged to the server
        self.derived = 0            # derived messages logged to the server
        self.outbox_dropped = 0     # derived messages not written to the MCAP (outbox full)
        self.view_written = 0       # derived messages written to the MCAP
        self.thread_errors: dict[str, int] = {}   # exceptions caught in the bridge thread, by type
        self._first_error = ""
        self._stop = threading.Event()
        self._closed = False
        self._thread = threading.Thread(target=self._run, name="foxglove-bridge", daemon=True)
        self._thread.start()

    @property
    def url(self) -> str:
        """``ws://HOST:PORT`` to open in Foxglove (Open connection, Foxglove WebSocket)."""
        return f"ws://{self.host}:{self.port}"

    # ------------------------------------------------------------------ recorder thread
    def offer(self, key: str, data: bytes, log_time: int) -> None:
        """Hand one written sample to the bridge (O(1); drops the oldest buffered one when full)."""
        with self._lock:
            if len(self._inbox) >= self._queue_size:
                self._inbox.popleft()
                self.dropped += 1
            self._inbox.append((key, data, log_time))
            self.offered += 1

    def write_pending(self, mcap) -> int:
        """Write the derived messages produced so far into ``mcap`` (a :class:`~recorder.mcapfile.McapLog`)."""
        k = 0
        while True:
            try:
                m = self._outbox.popleft()
            except IndexError:
                break
            mcap.write_view(m.topic, m.schema_name, m.schema_encoding, m.schema_data, m.message_encoding, m.data,
                            log_time=m.log_time)
            k += 1
        self.view_written += k
        return k

    def close(self, mcap=None) -> LiveViewSummary:
        """Stop the bridge (after it has taken every offered sample), flush the derived channels, stop the server.

        With ``mcap``, the last derived messages and a ``pide.view`` metadata record (these counts) are written.
        While a viewer is subscribed the server goes on for :data:`DRAIN_S` after the flush, so that it gets the
        end of the run (the final state, the plant's deadline-miss count). Idempotent; returns :meth:`stats`
        (a dict whose ``str()`` is a one-line summary, with what was skipped and the errors caught).
        """
        if not self._closed:
            self._closed = True
            self._stop.set()
            self._thread.join(timeout=10)
            try:
                for m in self.view.flush():
                    self._publish(m)
            except Exception as exc:  # noqa: BLE001 - the summary says so; the recording goes on
                self._caught(exc)
            if mcap is not None:
                self.write_pending(mcap)
                mcap.metadata("pide.view", {k: v if isinstance(v, str) else json.dumps(v, sort_keys=True)
                                            for k, v in self.stats().items()})
            if any(ch.has_sinks() for ch in (*self._view_channels.values(), *self._raw_channels.values())):
                time.sleep(DRAIN_S)
            self.server.stop()
        return self.stats()

    def stats(self) -> LiveViewSummary:
        """Counts of the bridge and of the derived view; ``skipped`` (per reason) and ``errors`` (per type)."""
        view = self.view.stats()
        errors = dict(view.get("errors") or {})
        for name, k in self.thread_errors.items():
            errors[name] = errors.get(name, 0) + k
        return LiveViewSummary({
            "url": self.url, "offered": self.offered, "dropped": self.dropped, "forwarded": self.forwarded,
            "derived": self.derived, "view_written": self.view_written, "outbox_dropped": self.outbox_dropped,
            **view, "errors": dict(sorted(errors.items())),
            "first_error": view.get("first_error") or self._first_error})

    def _caught(self, exc: BaseException) -> None:
        name = type(exc).__name__
        self.thread_errors[name] = self.thread_errors.get(name, 0) + 1
        if not self._first_error:
            self._first_error = f"{name}: {' '.join(str(exc).split())[:200]}"

    # ------------------------------------------------------------------ bridge thread
    def _run(self) -> None:
        while True:
            with self._lock:
                batch, self._inbox = self._inbox, deque()
            for key, data, t in batch:
                try:
                    if self.view.feed(key, data, t):   # validated as the consumers do; refused ones are counted
                        self._forward(key, data, t)
                except Exception as exc:  # noqa: BLE001 - no sample stops the bridge (counted, in the summary)
                    self._caught(exc)
            try:
                for m in self.view.due():
                    self._publish(m)
                if self._meta_wanted.is_set() and self._meta is not None:
                    # a client subscribed to the run metadata, published once at the start: send it again
                    self._meta_wanted.clear()
                    self._forward(*self._meta, remember=False)
            except Exception as exc:  # noqa: BLE001
                self._caught(exc)
            if not batch:
                if self._stop.is_set():
                    with self._lock:
                        if not self._inbox:
                            return
                    continue
                self._stop.wait(POLL_S)

    def _new_channel(self, topic: str, schema_name: str, schema_encoding: str, schema_data: bytes,
                     message_encoding: str, metadata: dict | None = None) -> Channel:
        fg = self._fg
        return fg.Channel(topic, schema=fg.Schema(name=schema_name, encoding=schema_encoding, data=schema_data),
                          message_encoding=message_encoding, context=self._ctx, metadata=metadata)

    def _forward(self, key: str, data: bytes, t: int, remember: bool = True) -> None:
        try:
            type_name = keys.message_type(key)
        except ValueError:
            return
        ch = self._raw_channels.get(key)
        if ch is None:  # its first sample: topics carry the run id and node names, unknown before (module doc)
            ch = self._raw_channels[key] = self._new_channel(key, type_name, "protobuf", self._fds, "protobuf",
                                                             {"zenoh_key": key})
        ch.log(data, log_time=int(t))
        self.forwarded += 1
        if remember and keys.parse(key)[1] == "meta":
            self._meta = (key, data, t)

    def _publish(self, m: ViewMessage) -> None:
        self._view_channels[m.topic].log(m.data, log_time=m.log_time)
        self.derived += 1
        if len(self._outbox) >= OUTBOX_SIZE:
            self.outbox_dropped += 1
        else:
            self._outbox.append(m)


def start_live_view(port: int, host: str = DEFAULT_HOST, **kwargs) -> LiveView:
    """A started :class:`LiveView` (raises :class:`LiveViewError` with a one-line reason)."""
    return LiveView(port, host, **kwargs)


__all__ = ["DEFAULT_HOST", "DEFAULT_PORT", "LiveView", "LiveViewError", "LiveViewSummary", "check_sdk", "probe_port",
           "start_live_view"]

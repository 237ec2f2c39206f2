"""Callbacks of the live view's WebSocket server.

The SDK calls a server listener's callbacks by name, on its own threads; one that the
listener lacks is reported on stderr (``Callback failed: AttributeError: ...``) and
skipped. :class:`RunMetaListener` therefore derives from the SDK's
:class:`foxglove.websocket.ServerListener`, whose no-op defaults cover every callback of
the installed SDK, and overrides the two subscription callbacks. Imported only once the
SDK is known to be importable (:func:`recorder.foxglove.live.check_sdk`).
"""

from __future__ import annotations

import threading

from foxglove.websocket import ChannelView, Client, ServerListener

from services import keys


def is_meta_topic(topic: str) -> bool:
    """True for a run's ``pide/<run>/meta`` topic (the derived ``/pide/view/*`` topics are not keys)."""
    try:
        return keys.parse(topic)[1] == "meta"
    except ValueError:
        return False


class RunMetaListener(ServerListener):
    """Asks for the run metadata again whenever a viewer subscribes to a ``meta`` channel.

    The metadata is published once, at the start of the run; a viewer that subscribes later
    would never see it. ``on_subscribe`` only sets ``meta_wanted``: the bridge thread sends it
    (the SDK has registered the subscription by the time it calls ``on_subscribe``).

    Parameters
    ----------
    meta_wanted : threading.Event
        Set on a subscription to a meta channel; the bridge thread clears it when it resends.
    """

    def __init__(self, meta_wanted: threading.Event):
        self.meta_wanted = meta_wanted

    def on_subscribe(self, client: Client, channel: ChannelView) -> None:
        if is_meta_topic(channel.topic):
            self.meta_wanted.set()

    def on_unsubscribe(self, client: Client, channel: ChannelView) -> None:
        """Nothing to release: a viewer that unsubscribes (or disconnects) and subscribes again gets it again."""
        return None

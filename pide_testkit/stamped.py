"""The encoders of services.schema with the send times filled in (now) when a test does not care about them.

Nodes pass their own clock's times to every encoder; a test that only builds a message to send it
uses these, so that what it asserts stays about the message, not the clock.
"""

from __future__ import annotations

import time

from services import schema


def _times(kw: dict) -> dict:
    kw.setdefault("send_mono_ns", time.monotonic_ns())
    kw.setdefault("send_wall_ns", time.time_ns())
    return kw


def encode_state(*args, **kw) -> bytes:
    """:func:`services.schema.encode_state` with ``send_mono_ns`` / ``send_wall_ns`` defaulting to now."""
    return schema.encode_state(*args, **_times(kw))


def encode_control(*args, **kw) -> bytes:
    """:func:`services.schema.encode_control` with the send times defaulting to now."""
    return schema.encode_control(*args, **_times(kw))


def encode_event(*args, **kw) -> bytes:
    """:func:`services.schema.encode_event` with the send times defaulting to now."""
    return schema.encode_event(*args, **_times(kw))


def encode_summary(*args, **kw) -> bytes:
    """:func:`services.schema.encode_summary` with the send times defaulting to now."""
    return schema.encode_summary(*args, **_times(kw))


def encode_meta(run: str, scenario: dict, **kw) -> bytes:
    """:func:`services.schema.encode_meta` with ``start_wall_ns`` defaulting to now and ``scheme`` / ``domain``
    to those of the scenario dict (when it has them)."""
    kw.setdefault("start_wall_ns", time.time_ns())
    if isinstance(scenario, dict):
        plant = scenario.get("plant")
        if isinstance(plant, dict) and "scheme" in plant:
            kw.setdefault("scheme", plant["scheme"])
        if "domain" in scenario:
            kw.setdefault("domain", scenario["domain"])
    return schema.encode_meta(run, scenario, **kw)

"""The tests' name for :mod:`pide_testkit.stamped` (``import stamped``; tests/ is on sys.path)."""

from pide_testkit.stamped import encode_control, encode_event, encode_meta, encode_state, encode_summary

__all__ = ["encode_control", "encode_event", "encode_meta", "encode_state", "encode_summary"]

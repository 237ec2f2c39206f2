"""The ``pide`` command: one module a verb (top layer; see docs/ARCHITECTURE.md)."""

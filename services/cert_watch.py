"""Secure mode: what a node says about its certificates' lifetimes (a mixin of :class:`services.node.Node`).

:class:`CertificateWatch` warns, as an event, when a certificate of the node's role expires within a run, and
names an expired one as the likely cause of a dropped link. It uses the node's ``bus`` (the session options,
with the certificate directory and role) and ``note``.
"""

from __future__ import annotations

from collections.abc import Callable

from services.enums import LogLevel
from services.session import SessionOptions

__all__ = ["CertificateWatch"]


class CertificateWatch:
    """Certificate lifetimes of a node in secure mode (nothing without ``--tls``)."""

    bus: SessionOptions | None
    note: Callable[..., bool]

    def _role_files(self):
        bus = self.bus
        if bus is None or bus.tls_dir is None:
            return None
        from services import security

        try:
            return security.role_files(bus.tls_dir, bus.tls_role, allow_loose_keys=True, allow_other_owner=True,
                                       allow_ca_bundle=True, warn=lambda _m: None)   # (checked at start already)
        except (ValueError, OSError):
            return None

    def warn_if_certificates_expire(self, run: str | None, seconds_ahead: float) -> str | None:
        """Secure mode: say (an event, and the returned line) when a certificate expires within ``seconds_ahead``."""
        files = self._role_files()
        if files is None:
            return None
        import datetime as _dt

        from services import security

        until = _dt.datetime.now(_dt.timezone.utc) + _dt.timedelta(seconds=max(0.0, seconds_ahead))
        line = security.expiry_warning(files, until)
        if line:
            self.note(run, LogLevel.WARNING, "certificate_expiry", line, always=True)
        return line

    def expiry_cause(self) -> str:
        """Secure mode: ``"; <why>"`` when an expired certificate explains a dropped link, else ""."""
        files = self._role_files()
        if files is None:
            return ""
        from services import security

        line = security.expired_now(files)
        return f"; {line}" if line else ""

"""Secure mode: certificates for the pide roles and the TLS / access-control parts of a Zenoh config.

Zenoh does the security itself; this module only prepares its inputs:

- :func:`generate` writes a certificate authority and one certificate + private key per role
  (common name = role) with the ``cryptography`` library: ``DIR/ca.pem``, ``DIR/<role>.pem``,
  ``DIR/<role>.key`` (keys mode 0600). The CA's private key is used once and never written,
  so no file in ``DIR`` can mint a certificate for another role.
- :func:`role_files` checks a role's files before a session uses them (readable, parseable,
  common name = role, signed by the CA, in their validity period, key matching the
  certificate), so that a wrong path or role is one clear line instead of a TLS failure later.
- :func:`key_exposure` finds key files readable by group or others, files writable by them and a
  directory others can write into (anyone could then replace a certificate or a key):
  :func:`role_files` refuses such a set in one line unless told to accept it
  (``allow_loose_keys=True`` or :data:`ALLOW_LOOSE_KEYS_ENV` ``=1``), and then warns in one line;
- :func:`expiry_warning` says at start when a certificate of the set expires before the run's
  expected end, and :func:`expired_now` names certificate expiry as the cause of a link that drops
  after it (the links are closed at expiry: ``close_link_on_expiration``);
- :func:`zenoh_settings` returns the config values a node's session needs: TLS links with
  mutual authentication (``transport/link/tls/...``), the ``tls`` protocol only, and the
  ``access_control`` policy of :data:`POLICY_FILE` (rules per certificate common name,
  default deny; see docs/SECURITY.md).
"""

from __future__ import annotations

import datetime as _dt
import ipaddress
import json
import os
import re
import stat
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from pide.errors import PideError
from services.enums import Role

if TYPE_CHECKING:
    from cryptography import x509

#: roles that always get a certificate (the three nodes of a run)
NODE_ROLES: tuple[str, ...] = (Role.PLANT.value, Role.CONTROLLER.value, Role.RECORDER.value)

#: roles the shipped policy knows: the nodes, a read-only ``viewer`` and the compose ``router``
POLICY_ROLES: tuple[str, ...] = (*NODE_ROLES, Role.VIEWER.value, Role.ROUTER.value)

#: the access-control policy shipped with the package (a Zenoh config fragment, JSON5)
POLICY_FILE = Path(__file__).resolve().parent / "acl" / "pide.json5"

#: SANs every role certificate carries, so that name verification on connect works on
#: loopback (``tls/127.0.0.1:PORT``, ``tls/localhost:PORT``) and in docker-compose
#: (``tls/router:7447``, or a service named after the role)
DEFAULT_SANS: tuple[str, ...] = ("IP:127.0.0.1", "DNS:localhost", "DNS:router")

CA_CERT = "ca.pem"

_ROLE = re.compile(r"[a-z][a-z0-9_-]{0,62}")   # fullmatch: "$" would let a trailing newline through
_CLOCK_SKEW = _dt.timedelta(minutes=5)  # certificates are valid from a little before their creation


#: set to 1 to accept key files readable by others (a warning instead of a refusal); the ``--tls-allow-loose-keys``
#: option of the node commands sets the same thing
ALLOW_LOOSE_KEYS_ENV = "PIDE_TLS_ALLOW_LOOSE_KEYS"
#: set to 1 to accept TLS files (or their directory) owned by another user than this process's and root's, with a
#: warning; the ``--tls-allow-other-owner`` option sets the same thing
ALLOW_OTHER_OWNER_ENV = "PIDE_TLS_ALLOW_OTHER_OWNER"
#: set to 1 to accept a ``ca.pem`` holding more than one CA certificate; ``--tls-allow-ca-bundle`` sets the same
ALLOW_CA_BUNDLE_ENV = "PIDE_TLS_ALLOW_CA_BUNDLE"
#: largest TLS file read (a CA, a certificate, a key) [bytes]; each is read as a regular file of at most this size
MAX_TLS_FILE_BYTES = 64 * 1024

_warned: set[str] = set()   # each loose-key warning once per process (a session's options are checked twice)


class SecurityError(PideError, ValueError):
    """Bad secure-mode input (missing or wrong certificate, bad role, bad SAN); the message names it."""


@dataclass(frozen=True)
class RoleFiles:
    """The three files a role's session uses.

    Attributes
    ----------
    role : str
        The role, also the certificate's common name.
    ca, cert, key : pathlib.Path
        ``DIR/ca.pem``, ``DIR/<role>.pem``, ``DIR/<role>.key`` (absolute).
    """

    role: str
    ca: Path
    cert: Path
    key: Path


def check_role(role: str) -> str:
    """Return ``role`` if it is a valid role name (lower-case letters, digits, ``_``, ``-``), else raise."""
    if not isinstance(role, str) or not _ROLE.fullmatch(role):
        raise SecurityError(f"invalid role {role!r}: use lower-case letters, digits, '_' or '-', starting with a "
                            f"letter")
    return role


def parse_san(text: str):
    """A ``cryptography`` general name for ``DNS:name``, ``IP:address`` or a bare name/address."""
    from cryptography import x509

    kind, sep, value = text.partition(":")
    if not sep or kind.upper() not in ("DNS", "IP"):
        kind, value = "", text  # bare: an IP address if it parses as one, else a DNS name
    value = value.strip()
    if kind.upper() in ("IP", ""):
        try:
            return x509.IPAddress(ipaddress.ip_address(value))
        except ValueError:
            if kind.upper() == "IP":
                raise SecurityError(f"--san {text!r}: not an IP address") from None
    if not re.fullmatch(r"(\*\.)?[A-Za-z0-9]([A-Za-z0-9.-]{0,251}[A-Za-z0-9])?", value):
        raise SecurityError(f"--san {text!r}: expected DNS:name, IP:address or a host name")
    return x509.DNSName(value)


def _write(path: Path, data: bytes, mode: int) -> None:
    # a new file, never through a link: a symbolic link planted where a key goes would otherwise get the key
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0), mode)
    except FileExistsError:
        raise SecurityError(f"{path} appeared while the set was written: refusing to overwrite it") from None
    try:
        os.fchmod(fd, mode)  # O_CREAT's mode is masked by the umask and ignored for an existing file
        os.write(fd, data)
    finally:
        os.close(fd)


def generate(directory: str | os.PathLike, roles=(), *, days: int = 365, sans=(), force: bool = False,
             now: _dt.datetime | None = None) -> list[Path]:
    """Write a new CA and one certificate + key per role into ``directory``; return the files written.

    Parameters
    ----------
    directory : path
        Created (mode 0700) if missing.
    roles : iterable of str
        Extra roles; :data:`NODE_ROLES` are always included.
    days : int
        Validity of every certificate [days], 1 to 3650.
    sans : iterable of str
        Extra subject alternative names (``DNS:name`` / ``IP:address``) on every role certificate,
        besides :data:`DEFAULT_SANS` and ``DNS:<role>``.
    force : bool
        Replace an existing CA and role files (every old certificate then stops being trusted).
    now : datetime, optional
        Issue time (UTC); tests inject it.

    Raises
    ------
    SecurityError
        On a bad role, SAN or ``days``, or existing files without ``force``.
    """
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    all_roles = list(dict.fromkeys([*NODE_ROLES, *(check_role(r) for r in roles)]))
    if not (isinstance(days, int) and 1 <= days <= 3650):
        raise SecurityError(f"--days must be an integer from 1 to 3650, got {days!r}")
    extra = [parse_san(s) for s in sans]
    out = Path(directory)
    if out.exists() and not out.is_dir():
        raise SecurityError(f"{out} exists and is not a directory")
    targets = [out / CA_CERT] + [out / f"{r}.{ext}" for r in all_roles for ext in ("pem", "key")]
    if not force:
        if (out / CA_CERT).exists():
            raise SecurityError(f"{out / CA_CERT} exists: refusing to replace the CA (use --force to make a new one)")
        existing = [str(p) for p in targets if p.exists()]
        if existing:
            raise SecurityError(f"{existing[0]} exists: refusing to overwrite (use --force)")
    try:
        out.mkdir(parents=True, exist_ok=True, mode=0o700)
        for p in targets:   # --force: the old set goes first (a node still holding it keeps its open files)
            if os.path.lexists(p):
                p.unlink()
    except OSError as exc:
        raise SecurityError(f"cannot create {out}: {exc.strerror or exc}") from None

    now = (now or _dt.datetime.now(_dt.timezone.utc)).astimezone(_dt.timezone.utc)
    start, end = now - _CLOCK_SKEW, now + _dt.timedelta(days=days)
    curve = ec.SECP256R1()  # ECDSA P-256 with SHA-256: supported by rustls on both link ends
    ca_key = ec.generate_private_key(curve)
    ca_name = x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "pide"),
                         x509.NameAttribute(NameOID.COMMON_NAME, "pide CA")])
    ca_ski = x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key())
    ca_cert = (
        x509.CertificateBuilder().subject_name(ca_name).issuer_name(ca_name)
        .public_key(ca_key.public_key()).serial_number(x509.random_serial_number())
        .not_valid_before(start).not_valid_after(end)
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(x509.KeyUsage(digital_signature=False, content_commitment=False, key_encipherment=False,
                                     data_encipherment=False, key_agreement=False, key_cert_sign=True,
                                     crl_sign=True, encipher_only=False, decipher_only=False), critical=True)
        .add_extension(ca_ski, critical=False)
        .sign(ca_key, hashes.SHA256())
    )
    pem = serialization.Encoding.PEM
    written = []
    _write(out / CA_CERT, ca_cert.public_bytes(pem), 0o644)
    written.append(out / CA_CERT)
    default_sans = [parse_san(s) for s in DEFAULT_SANS]
    for role in all_roles:
        key = ec.generate_private_key(curve)
        names = list(dict.fromkeys([*default_sans, x509.DNSName(role), *extra]))
        cert = (
            x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "pide"),
                                     x509.NameAttribute(NameOID.COMMON_NAME, role)]))
            .issuer_name(ca_name).public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(start).not_valid_after(end)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, content_commitment=False, key_encipherment=False,
                                         data_encipherment=False, key_agreement=False, key_cert_sign=False,
                                         crl_sign=False, encipher_only=False, decipher_only=False), critical=True)
            # every node both listens (server) and connects (client)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                           critical=False)
            .add_extension(x509.SubjectAlternativeName(names), critical=False)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_subject_key_identifier(ca_ski), critical=False)
            .sign(ca_key, hashes.SHA256())
        )
        _write(out / f"{role}.key", key.private_bytes(pem, serialization.PrivateFormat.PKCS8,
                                                       serialization.NoEncryption()), 0o600)
        _write(out / f"{role}.pem", cert.public_bytes(pem), 0o644)
        written += [out / f"{role}.pem", out / f"{role}.key"]
    return written


def _read(path: Path, what: str) -> bytes:
    """A TLS file's bytes, read as a regular file of at most :data:`MAX_TLS_FILE_BYTES` (never a FIFO or device)."""
    from pide.errors import InputError
    from pide.paths import read_input

    if not os.path.exists(path):
        raise SecurityError(f"--tls: cannot read the {what} {path}: No such file or directory")
    try:
        return read_input(path, what, MAX_TLS_FILE_BYTES, limit_name="MAX_TLS_FILE_BYTES")
    except InputError as exc:
        raise SecurityError(f"--tls: {exc}") from None


def common_name(cert) -> str | None:
    """The common name of a ``cryptography`` certificate (None if it has none)."""
    from cryptography.x509.oid import NameOID

    attrs = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    return str(attrs[0].value) if attrs else None


def _directories(files: RoleFiles, directory: Path | None) -> list[Path]:
    """The directories a role's set depends on: ``--tls DIR`` as given (its links can be replaced there) and the
    directories of the files the links lead to, each once."""
    out = [] if directory is None else [Path(directory)]
    for p in (files.ca.parent, files.cert.parent, files.key.parent):
        if p not in out:
            out.append(p)
    return out


def key_exposure(files: RoleFiles, directory: Path | None = None) -> str | None:
    """One line naming what in a role's set others can read or change, or None if nothing.

    Checked: the private key readable or writable by group or others; the CA and the certificate
    writable by them; ``directory`` (the ``--tls DIR`` given) and the directories of the files writable by
    them (without the sticky bit: anyone could replace a file in it). The permission bits are those of the
    files themselves (links followed).
    """
    problems = []
    try:
        kmode = stat.S_IMODE(os.stat(files.key).st_mode)
        if kmode & 0o077:
            problems.append(f"the private key {files.key} has mode {kmode:04o} (group/others can "
                            f"{'read' if kmode & 0o044 else 'write'} it; chmod 600 it)")
        for path in (files.ca, files.cert):
            mode = stat.S_IMODE(os.stat(path).st_mode)
            if mode & 0o022:
                problems.append(f"{path} has mode {mode:04o} (group/others can replace it)")
        for folder in _directories(files, directory):
            dmode = os.stat(folder).st_mode
            if stat.S_IMODE(dmode) & 0o022 and not dmode & stat.S_ISVTX:
                problems.append(f"its directory {folder} has mode {stat.S_IMODE(dmode):04o} "
                                f"(group/others can replace the files; chmod 700 it)")
    except OSError as exc:   # unreadable: role_files says so with the file's name
        return f"cannot check the permissions of {exc.filename}: {exc.strerror}"
    return "; ".join(problems) or None


def foreign_owner(files: RoleFiles, directory: Path | None = None) -> str | None:
    """One line naming the files of a role's set (and their directories) owned by another user, or None.

    As ssh's StrictModes: a file or directory owned by neither this process's user nor root can be
    changed by its owner, whatever its mode (links followed: the files used are checked).
    """
    me = os.geteuid()
    problems = []
    seen: set[Path] = set()
    for path in (files.ca, files.cert, files.key, *_directories(files, directory)):
        if path in seen:
            continue
        seen.add(path)
        try:
            uid = os.stat(path).st_uid
        except OSError as exc:
            return f"cannot check the owner of {exc.filename}: {exc.strerror}"
        if uid not in (me, 0):
            problems.append(f"{path} is owned by uid {uid}, not by this user (uid {me}) or root: its owner can "
                            f"replace it")
    return "; ".join(problems) or None


def _allowed(allow: bool | None, env: str) -> bool:
    if allow is not None:
        return bool(allow)
    return os.environ.get(env, "").strip().lower() in ("1", "true", "yes")


def _warn_once(line: str, warn) -> None:
    if warn is not None:
        warn(line)
    elif line not in _warned:
        _warned.add(line)
        print(line, file=sys.stderr)


def load_ca_bundle(path: Path, data: bytes) -> list[x509.Certificate]:
    """Every certificate of a CA file (PEM), each checked to be a CA; raise :class:`SecurityError` naming the file."""
    from cryptography import x509

    try:
        cas = x509.load_pem_x509_certificates(data)
    except ValueError:
        raise SecurityError(f"--tls: {path} is not a PEM certificate") from None
    for i, ca in enumerate(cas):
        try:
            bc = ca.extensions.get_extension_for_class(x509.BasicConstraints).value
        except x509.ExtensionNotFound:
            bc = None
        if bc is None or not bc.ca:
            raise SecurityError(f"--tls: certificate {i + 1} of {len(cas)} in {path} ({common_name(ca)!r}) is not "
                                f"a CA certificate")
    return cas


def role_files(directory: str | os.PathLike, role: str, *, now: _dt.datetime | None = None,
               allow_loose_keys: bool | None = None, allow_other_owner: bool | None = None,
               allow_ca_bundle: bool | None = None, warn=None) -> RoleFiles:
    """Check and return the CA, certificate and key of ``role`` in ``directory``.

    Parameters
    ----------
    directory : path
    role : str
    now : datetime, optional
        The time the validity periods are checked at (UTC; tests inject it).
    allow_loose_keys : bool, optional
        Accept files others can read or change (:func:`key_exposure`) with a warning instead of refusing
        them; None: as the environment variable :data:`ALLOW_LOOSE_KEYS_ENV` says (default: refuse).
    allow_other_owner : bool, optional
        Accept files or directories owned by another user (:func:`foreign_owner`) with a warning; None: as
        :data:`ALLOW_OTHER_OWNER_ENV` says (default: refuse).
    allow_ca_bundle : bool, optional
        Accept a ``ca.pem`` of more than one CA (Zenoh trusts every one of them); None: as
        :data:`ALLOW_CA_BUNDLE_ENV` says (default: refuse). The certificate must be signed by one of them.
    warn : callable, optional
        Gets the one-line warning (default: printed on stderr once per process).

    Raises
    ------
    SecurityError
        Naming the file and what is wrong with it.
    """
    from cryptography import x509
    from cryptography.hazmat.primitives import serialization

    check_role(role)
    d = Path(directory)
    if not d.is_dir():
        raise SecurityError(f"--tls {directory}: no such directory (create one with: pide certs {directory})")
    files = RoleFiles(role, (d / CA_CERT).resolve(), (d / f"{role}.pem").resolve(), (d / f"{role}.key").resolve())
    name = str(role)
    # (read through the names given, so that a refusal names ca.pem, not what a link points to)
    ca_pem = _read(d / CA_CERT, "CA certificate")
    cert_pem = _read(d / f"{name}.pem", f"certificate of role {name!r}")
    key_pem = _read(d / f"{name}.key", f"private key of role {name!r}")
    cas = load_ca_bundle(files.ca, ca_pem)
    if len(cas) > 1:
        names = ", ".join(repr(common_name(c)) for c in cas[:4]) + (", ..." if len(cas) > 4 else "")
        line = (f"{files.ca} holds {len(cas)} CA certificates ({names}); Zenoh trusts every one of them, so a "
                f"certificate of any of them joins the run")
        if not _allowed(allow_ca_bundle, ALLOW_CA_BUNDLE_ENV):
            raise SecurityError(f"--tls: {line}; refused (keep one CA in the file, or accept the bundle with "
                                f"--tls-allow-ca-bundle or {ALLOW_CA_BUNDLE_ENV}=1)")
        _warn_once(f"--tls: warning: {line}; accepted as told (--tls-allow-ca-bundle / {ALLOW_CA_BUNDLE_ENV})",
                   warn)
    try:
        cert = x509.load_pem_x509_certificate(cert_pem)
    except ValueError:
        raise SecurityError(f"--tls: {files.cert} is not a PEM certificate") from None
    try:
        key = serialization.load_pem_private_key(key_pem, password=None)
    except (ValueError, TypeError):
        raise SecurityError(f"--tls: {files.key} is not an unencrypted PEM private key") from None
    cn = common_name(cert)
    if cn != role:
        raise SecurityError(f"--tls: {files.cert} has common name {cn!r}, expected the role {role!r}")
    issuers = []
    for ca in cas:   # every CA of the file, not only the first: Zenoh trusts each one
        try:
            cert.verify_directly_issued_by(ca)
            issuers.append(ca)
        except Exception:  # noqa: BLE001, S112 - not this CA
            continue
    if not issuers:
        raise SecurityError(f"--tls: {files.cert} is not signed by "
                            f"{'the CA' if len(cas) == 1 else f'any of the {len(cas)} CAs'} in {files.ca}")
    now = (now or _dt.datetime.now(_dt.timezone.utc)).astimezone(_dt.timezone.utc)
    for path, c in [*((files.ca, ca) for ca in cas), (files.cert, cert)]:
        if not c.not_valid_before_utc <= now <= c.not_valid_after_utc:
            raise SecurityError(f"--tls: {path} is valid from {c.not_valid_before_utc:%Y-%m-%d %H:%M} to "
                                f"{c.not_valid_after_utc:%Y-%m-%d %H:%M} UTC, not now")
    pub = serialization.PublicFormat.SubjectPublicKeyInfo
    if key.public_key().public_bytes(serialization.Encoding.DER, pub) != \
            cert.public_key().public_bytes(serialization.Encoding.DER, pub):
        raise SecurityError(f"--tls: {files.key} is not the private key of {files.cert}")
    exposed = key_exposure(files, d)
    if exposed:
        if not _allowed(allow_loose_keys, ALLOW_LOOSE_KEYS_ENV):
            raise SecurityError(f"--tls: {exposed}; refused (accept them anyway with --tls-allow-loose-keys or "
                                f"{ALLOW_LOOSE_KEYS_ENV}=1)")
        _warn_once(f"--tls: warning: {exposed}; accepted as told ({ALLOW_LOOSE_KEYS_ENV} / --tls-allow-loose-keys)",
                   warn)
    owned = foreign_owner(files, d)
    if owned:
        if not _allowed(allow_other_owner, ALLOW_OTHER_OWNER_ENV):
            raise SecurityError(f"--tls: {owned}; refused (chown them, or accept them anyway with "
                                f"--tls-allow-other-owner or {ALLOW_OTHER_OWNER_ENV}=1)")
        _warn_once(f"--tls: warning: {owned}; accepted as told ({ALLOW_OTHER_OWNER_ENV} / --tls-allow-other-owner)",
                   warn)
    return files


def _certificates(files: RoleFiles) -> list[tuple[Path, x509.Certificate]]:
    """The CA, the role's certificate and the other role certificates of the set (same directory, same CA)."""
    from cryptography import x509

    out = []
    try:
        cas = x509.load_pem_x509_certificates(_read(files.ca, "CA certificate"))
        out += [(files.ca, ca) for ca in cas]
        out.append((files.cert, x509.load_pem_x509_certificate(_read(files.cert, "certificate"))))
    except (SecurityError, ValueError):
        return out
    for path in sorted(files.cert.parent.glob("*.pem")):
        if path.resolve() in (files.ca, files.cert):
            continue
        try:
            cert = x509.load_pem_x509_certificate(_read(path, "certificate"))
            if not any(_issued_by(cert, ca) for ca in cas):
                continue
        except (SecurityError, ValueError):  # not a certificate of this set (or not a regular file)
            continue
        out.append((path.resolve(), cert))
    return out


def _issued_by(cert, ca) -> bool:
    try:
        cert.verify_directly_issued_by(ca)
    except Exception:  # noqa: BLE001 - any failure: not issued by it
        return False
    return True


def _utc(t: _dt.datetime) -> _dt.datetime:
    return t.replace(tzinfo=_dt.timezone.utc) if t.tzinfo is None else t.astimezone(_dt.timezone.utc)


def expiry_warning(files: RoleFiles, until: _dt.datetime) -> str | None:
    """One line when a certificate of the set expires before ``until`` (the run's expected end), else None.

    The set is the CA, the role's certificate and the other role certificates signed by the same CA in
    the same directory (the peers' ones, when the set was made by ``pide certs``): the link to a peer
    closes when either end's certificate expires. A naive ``until`` is taken as UTC.
    """
    until = _utc(until)
    soon = [(c.not_valid_after_utc, path) for path, c in _certificates(files) if c.not_valid_after_utc < until]
    if not soon:
        return None
    end, path = min(soon)
    others = f" (and {len(soon) - 1} more of the set)" if len(soon) > 1 else ""
    return (f"--tls: {path} expires at {end:%Y-%m-%d %H:%M:%S} UTC{others}, before the run's expected end at "
            f"{until:%Y-%m-%d %H:%M:%S} UTC: its links will close then (make a new set with: pide certs DIR --force)")


def expired_now(files: RoleFiles, now: _dt.datetime | None = None) -> str | None:
    """One line naming certificate expiry as the cause of a dropped link, if a certificate of the set has expired.

    For a node that lost a peer: the links close when a certificate expires, which looks like a peer
    gone. None when every certificate of the set is still valid at ``now`` (default: now).
    """
    now = _utc(now or _dt.datetime.now(_dt.timezone.utc))
    gone = [(c.not_valid_after_utc, path) for path, c in _certificates(files) if c.not_valid_after_utc <= now]
    if not gone:
        return None
    end, path = min(gone)
    return (f"certificate {path} expired at {end:%Y-%m-%d %H:%M:%S} UTC: the TLS links closed at its expiry "
            f"(not a failure of the peer); make a new set with: pide certs DIR --force")


def load_policy(path: str | os.PathLike | None = None) -> dict:
    """The ``access_control`` object of a policy file (default :data:`POLICY_FILE`), parsed by Zenoh's JSON5 reader.

    The file is a Zenoh config fragment ``{ access_control: {...} }``, so the same file also
    configures a ``zenohd`` router (``--config``).
    """
    import zenoh

    from pide.errors import InputError
    from pide.paths import read_input

    p = Path(path) if path is not None else POLICY_FILE
    try:
        read_input(p, "access-control policy", MAX_TLS_FILE_BYTES, limit_name="MAX_TLS_FILE_BYTES")
    except InputError as exc:
        raise SecurityError(str(exc)) from None
    try:
        acl = json.loads(str(zenoh.Config.from_file(str(p))))["access_control"]
    except Exception as exc:
        first = str(exc).splitlines()[0]
        raise SecurityError(f"access-control policy {p}: not a valid Zenoh config: {first}") from None
    if not acl.get("enabled") or acl.get("default_permission") != "deny":
        raise SecurityError(f"access-control policy {p}: must be enabled with default_permission 'deny'")
    return acl


def tls_settings(files: RoleFiles) -> dict[str, object]:
    """``transport/link/tls/*`` values for mutual TLS with ``files`` (both when listening and connecting)."""
    return {
        "root_ca_certificate": str(files.ca),
        "listen_certificate": str(files.cert),
        "listen_private_key": str(files.key),
        "connect_certificate": str(files.cert),
        "connect_private_key": str(files.key),
        "enable_mtls": True,              # a peer must present a certificate signed by the CA
        "verify_name_on_connect": True,   # the listener's certificate must name the host connected to
        "close_link_on_expiration": True,  # drop a link when the other end's certificate expires
    }


def zenoh_settings(files: RoleFiles, policy: dict) -> dict[str, object]:
    """Config path -> value (JSON-able) for a secure session of ``files.role`` under ``policy``."""
    out: dict[str, object] = {f"transport/link/tls/{k}": v for k, v in tls_settings(files).items()}
    out["transport/link/protocols"] = ["tls"]  # no other link is opened or accepted
    out["access_control"] = policy
    return out


def apply(cfg, files: RoleFiles, policy: dict) -> None:
    """Insert :func:`zenoh_settings` into a ``zenoh.Config``."""
    for path, value in zenoh_settings(files, policy).items():
        cfg.insert_json5(path, json.dumps(value))

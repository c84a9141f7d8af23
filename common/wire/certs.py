"""A private certificate authority and one certificate per bus identity, for mutual TLS on the Zenoh bus.

Every process on a secure bus proves who it is with a certificate whose common name (CN) is its identity:
``router``, ``replay``, ``learner``, ``operator`` (``mac status``/``down``/``chaos``) and ``actor-<id>``.
The router's access control (:func:`common.wire.bus.acl_config`) grants each CN its keys; a certificate that
was not signed by the run's CA is refused at the TLS handshake.

Layout of the folder :func:`make_certs` writes (mode 0700)::

    ca.pem                          the CA's certificate (its key: <folder>-ca/ca.key, or none; see make_certs)
    router.pem  router.key          serverAuth; SAN IP 127.0.0.1, DNS localhost, DNS router (+ --host)
    replay.pem  replay.key   ...    one pair per identity; keys 0600, certificates 0644
    acl.json  revoked.json          the router's access rules for one run; revoked actor identities

Keys are EC P-256 (PKCS#8 PEM), which Zenoh's rustls accepts. Only the router's certificate is a TLS
server's (extended key usage serverAuth, and the host names clients connect to as SANs); every other
identity's is a client's only (clientAuth, no SANs), so an actor's key cannot pose as the router: a client
refuses it in the handshake. Made with ``cryptography``, no ``openssl`` binary involved.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import json
import logging
import os
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from common.wire import bus
from common.wire.bus import TlsFiles

log = logging.getLogger(__name__)

SERVICE_IDENTITIES = ("router", "replay", "learner", "evaluator", "operator")
ROUTER = "router"  # the one identity that listens: the only server certificate
CA_NAME = "ca"
ACL_FILE = "acl.json"  # the router's access control for one run, next to the certificates
REVOKED_FILE = "revoked.json"  # identities revoked (mac certs --revoke): no certificate, no access rules
CA_COMMON_NAME = "MAC bus CA"
VALID_DAYS = 365
CA_VALID_DAYS = 3650
RENEW_BEFORE_DAYS = 30  # a certificate closer than this to its end is remade, not kept
_IDENTITY_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_-]{0,63}")
_LOOPBACK_SANS: tuple[x509.GeneralName, ...] = (
    x509.IPAddress(ipaddress.ip_address("127.0.0.1")),
    x509.DNSName("localhost"),
)


class CertError(RuntimeError):
    """A certificate or key that is missing, unreadable or does not belong to the CA."""


@dataclass(frozen=True)
class Identity:
    """One identity's files: its certificate and key, and the CA certificate that vouches for it."""

    name: str
    cert: Path
    key: Path
    ca: Path

    @property
    def tls(self) -> TlsFiles:
        """The files as :func:`common.wire.bus.open_session` takes them (``tls=identity.tls``)."""
        return TlsFiles(ca=str(self.ca), cert=str(self.cert), key=str(self.key))


def _actor_ids(actors: int | Iterable[str | int]) -> list[str]:
    """The actor ids ``0..N-1`` of a count, or the given ids, as text."""
    return [str(i) for i in (range(actors) if isinstance(actors, int) else actors)]


def identity_names(actors: int | Iterable[str | int]) -> list[str]:
    """Every identity of a run: the services, then ``actor-0..N-1`` (or the given actor ids)."""
    return [*SERVICE_IDENTITIES, *(bus.identity("actor", i) for i in _actor_ids(actors))]


def _check_identity(name: str) -> str:
    if not isinstance(name, str) or not _IDENTITY_RE.fullmatch(name) or name == CA_NAME:
        raise ValueError(f"identity must match [A-Za-z0-9][A-Za-z0-9_-]* (not 'ca'), got {name!r}")
    return name


def _now() -> dt.datetime:
    return dt.datetime.now(dt.UTC)


# ------------------------------------------------------------------------------------------ files


def _write_new(path: Path, data: bytes, mode: int) -> None:
    """Write ``path`` atomically; the file is created with ``mode`` (O_EXCL), never widened later."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        tmp.unlink()
    except FileNotFoundError:
        pass
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, mode)
    try:
        if mode & 0o044:  # a certificate: the umask must not make it unreadable to the services
            os.fchmod(fd, mode)
        with os.fdopen(fd, "wb") as f:
            fd = -1
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
    finally:
        if fd >= 0:
            os.close(fd)
    os.replace(tmp, path)


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _key_pem(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def _read_cert(path: Path) -> x509.Certificate:
    try:
        return x509.load_pem_x509_certificate(path.read_bytes())
    except FileNotFoundError:
        raise CertError(f"{path}: certificate missing (make it with `mac certs --out {path.parent}`)") from None
    except (OSError, ValueError) as exc:
        raise CertError(f"{path}: not a PEM certificate: {exc}") from exc


def _read_key(path: Path) -> ec.EllipticCurvePrivateKey:
    try:
        key = serialization.load_pem_private_key(path.read_bytes(), password=None)
    except FileNotFoundError:
        raise CertError(f"{path}: private key missing (make it with `mac certs --out {path.parent}`)") from None
    except (OSError, ValueError, TypeError) as exc:
        raise CertError(f"{path}: not an unencrypted PEM private key: {exc}") from exc
    if not isinstance(key, ec.EllipticCurvePrivateKey):
        raise CertError(f"{path}: expected an EC private key, got {type(key).__name__}")
    return key


def common_name(cert: x509.Certificate) -> str:
    names = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    return str(names[0].value) if names else ""


# ------------------------------------------------------------------------------------ verification


def verify_cert(cert: x509.Certificate, ca_cert: x509.Certificate, name: str | None = None,
                at: dt.datetime | None = None) -> None:
    """Raise :class:`CertError` unless ``cert`` is signed by ``ca_cert``, valid at ``at`` and has CN ``name``."""
    at = at or _now()
    if cert.issuer != ca_cert.subject:
        raise CertError(f"issued by {cert.issuer.rfc4514_string()}, not by {ca_cert.subject.rfc4514_string()}")
    try:
        cert.verify_directly_issued_by(ca_cert)
    except (InvalidSignature, ValueError, TypeError) as exc:
        raise CertError(f"signature does not verify against the CA: {exc or type(exc).__name__}") from exc
    if not cert.not_valid_before_utc <= at <= cert.not_valid_after_utc:
        raise CertError(f"not valid at {at:%Y-%m-%d %H:%M} UTC (valid {cert.not_valid_before_utc:%Y-%m-%d} to "
                        f"{cert.not_valid_after_utc:%Y-%m-%d})")
    if name is not None and common_name(cert) != name:
        raise CertError(f"common name is {common_name(cert)!r}, expected {name!r}")


def _same_key(cert: x509.Certificate, key: ec.EllipticCurvePrivateKey) -> bool:
    fmt = (serialization.Encoding.DER, serialization.PublicFormat.SubjectPublicKeyInfo)
    return cert.public_key().public_bytes(*fmt) == key.public_key().public_bytes(*fmt)


def _host_sans(hosts: Sequence[str]) -> list[x509.GeneralName]:
    out: list[x509.GeneralName] = []
    for h in hosts:
        try:
            out.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            out.append(x509.DNSName(h))
    return out


def _reusable(cert_path: Path, key_path: Path, ca_cert: x509.Certificate | None, name: str | None,
              hosts: Sequence[str] = ()) -> str | None:
    """None when the pair can be kept, else why it must be (re)made."""
    if not cert_path.exists() and not key_path.exists():
        return "new"
    try:
        cert = _read_cert(cert_path)
        key = _read_key(key_path)
        verify_cert(cert, ca_cert or cert, name, at=_now() + dt.timedelta(days=RENEW_BEFORE_DAYS))
    except CertError as exc:
        return str(exc)
    if not _same_key(cert, key):
        return f"{key_path} does not match {cert_path}"
    if key_path.stat().st_mode & 0o077:
        return f"{key_path} is readable by group or others"
    if name is not None and name != CA_COMMON_NAME:
        why = usage_problem(cert, name)
        if why:
            return f"{cert_path}: {why}"
    if hosts and name == ROUTER and not set(_host_sans(hosts)) <= set(_sans(cert)):
        return f"{cert_path} does not name every host of {list(hosts)}"
    return None


def _sans(cert: x509.Certificate) -> list[x509.GeneralName]:
    try:
        return list(cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value)
    except x509.ExtensionNotFound:
        return []


def _usages(cert: x509.Certificate) -> set:
    try:
        return set(cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value)
    except x509.ExtensionNotFound:
        return set()  # no EKU at all: TLS libraries take it for any usage


def usage_problem(cert: x509.Certificate, name: str) -> str | None:
    """Why ``cert`` is not what identity ``name`` must carry, or None: the router serverAuth only and its host
    names; every other identity clientAuth only and no host names (it must never pass for a server)."""
    want = {ExtendedKeyUsageOID.SERVER_AUTH} if name == ROUTER else {ExtendedKeyUsageOID.CLIENT_AUTH}
    have = _usages(cert)
    if have != want:
        names = sorted(getattr(u, '_name', u.dotted_string) for u in have) or ["none (any usage)"]
        return (f"extended key usage {', '.join(names)}; {name!r} needs "
                f"{'serverAuth' if name == ROUTER else 'clientAuth'} only (made by an older mac certs?)")
    if name != ROUTER and _sans(cert):
        return f"names hosts (SANs) though {name!r} is no server (made by an older mac certs?)"
    return None


# --------------------------------------------------------------------------------------- issuance


def _make_ca(valid_days: int) -> tuple[x509.Certificate, ec.EllipticCurvePrivateKey]:
    key = ec.generate_private_key(ec.SECP256R1())
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, CA_COMMON_NAME)])
    now = _now()
    cert = (
        x509.CertificateBuilder()
        .subject_name(subject)
        .issuer_name(subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))
        .not_valid_after(now + dt.timedelta(days=valid_days))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                     content_commitment=False, key_encipherment=False, data_encipherment=False,
                                     key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .sign(key, hashes.SHA256())
    )
    return cert, key


def _issue(name: str, ca_cert: x509.Certificate, ca_key: ec.EllipticCurvePrivateKey,
           valid_days: int, hosts: Sequence[str] = ()) -> tuple[x509.Certificate, ec.EllipticCurvePrivateKey]:
    key = ec.generate_private_key(ec.SECP256R1())
    now = _now()
    # Only the router is a TLS server: serverAuth and the names clients connect to (rustls checks both).
    # Every other identity is a client only, so its key cannot pose as the router.
    server = name == ROUTER
    usage = ExtendedKeyUsageOID.SERVER_AUTH if server else ExtendedKeyUsageOID.CLIENT_AUTH
    builder = (
        x509.CertificateBuilder()
        .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)]))
        .issuer_name(ca_cert.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))
        .not_valid_after(min(now + dt.timedelta(days=valid_days), ca_cert.not_valid_after_utc))
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=False, crl_sign=False,
                                     content_commitment=False, key_encipherment=False, data_encipherment=False,
                                     key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
        .add_extension(x509.ExtendedKeyUsage([usage]), critical=False)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False)
    )
    if server:
        sans = [*_LOOPBACK_SANS, x509.DNSName(name), *_host_sans(hosts)]
        builder = builder.add_extension(x509.SubjectAlternativeName(sans), critical=False)
    return builder.sign(ca_key, hashes.SHA256()), key


def _write_pair(out: Path, name: str, cert: x509.Certificate, key: ec.EllipticCurvePrivateKey) -> None:
    _write_new(out / f"{name}.key", _key_pem(key), 0o600)
    _write_new(out / f"{name}.pem", cert.public_bytes(serialization.Encoding.PEM), 0o644)


def _prepare_dir(out: Path) -> None:
    if not out.exists():
        out.mkdir(mode=0o700, parents=True)
        return
    if not out.is_dir():
        raise CertError(f"{out}: exists and is not a folder")
    mode = out.stat().st_mode & 0o777
    if mode & 0o077:
        log.warning("%s had mode %03o; tightening it to 0700 (it holds private keys)", out, mode)
        out.chmod(0o700)


def ca_key_dir(out_dir: str | os.PathLike[str]) -> Path:
    """Where `mac certs` keeps the CA's key for identities folder ``out_dir``: the sibling folder
    ``<out_dir>-ca/`` (0700), never inside what services are given (compose mounts ``out_dir`` whole)."""
    out = Path(out_dir)
    return out.parent / f"{out.name}-ca"


def revoked(cert_dir: str | os.PathLike[str]) -> list[str]:
    """The identities revoked in ``cert_dir`` (``revoked.json``; `mac certs --revoke`), sorted."""
    path = Path(cert_dir) / REVOKED_FILE
    try:
        names = json.loads(path.read_text())
    except FileNotFoundError:
        return []
    except (OSError, ValueError) as exc:
        raise CertError(f"{path}: not a JSON list of identity names: {exc}") from exc
    if not isinstance(names, list) or not all(isinstance(n, str) and _IDENTITY_RE.fullmatch(n) for n in names):
        raise CertError(f"{path}: expected a JSON list of identity names, got {names!r:.200}")
    return sorted(set(names))


def existing_actor_ids(cert_dir: str | os.PathLike[str]) -> list[str]:
    """Numeric ids of the actors ``cert_dir`` has certificates for or has revoked, sorted by number."""
    out = Path(cert_dir)
    names = [p.stem for p in out.glob("actor-*.pem")] + revoked(out) if out.is_dir() else []
    ids = {n.removeprefix("actor-") for n in names if re.fullmatch(r"actor-[0-9]+", n)}
    return sorted(ids, key=int)


def _check_revocable(name: str) -> str:
    _check_identity(name)
    if not re.fullmatch(r"actor-[A-Za-z0-9_-]+", name):
        raise ValueError(f"only actor identities can be revoked (a new actor takes a new id), got {name!r}; "
                         "for a service's identity make a new CA (mac certs --force)")
    return name


def _load_ca_key(ca_cert: x509.Certificate, paths: Sequence[Path]) -> ec.EllipticCurvePrivateKey | None:
    """The CA's key from the first of ``paths`` that holds it (and matches ``ca_cert``), else None."""
    for path in paths:
        if not path.exists():
            continue
        try:
            key = _read_key(path)
        except CertError as exc:
            log.warning("ignoring %s: %s", path, exc)
            continue
        if _same_key(ca_cert, key):
            return key
        log.warning("ignoring %s: it is not the key of the CA certificate", path)
    return None


def make_certs(
    out_dir: str | os.PathLike[str],
    actors: int | Sequence[str | int],
    run: str | None = None,
    *,
    force: bool = False,
    valid_days: int = VALID_DAYS,
    hosts: Sequence[str] = (),
    ca_dir: str | os.PathLike[str] | None = None,
    revoke: Sequence[str] = (),
    skip_revoked: bool = False,
) -> dict[str, Identity]:
    """Make (or keep) the CA and every identity's certificate in ``out_dir``; returns them by name.

    ``actors`` is a count (``actor-0..N-1``) or the actor ids. Valid existing files are kept, so a
    second call with more actors adds only theirs; a pair that is missing, broken, not signed by the
    CA or within :data:`RENEW_BEFORE_DAYS` of its end is remade. A CA that must be remade takes every
    identity with it. ``force`` remakes everything. With ``run``, ``acl.json`` (the router's
    ``access_control`` for that run, :func:`common.wire.bus.acl_config`) is written too. ``hosts``: more
    addresses or DNS names the router's certificate names (a router reached at 10.0.0.5, say); no other
    identity is a server, so no other certificate names a host.

    The CA's key never lies in ``out_dir`` (what services are given). ``ca_dir``: the folder that keeps it
    (`mac certs` passes :func:`ca_key_dir`, ``<out_dir>-ca/``); None keeps none (`mac up --secure`, whose
    services all read the run folder): valid certificates are then kept, and an identity that must be made
    means a new CA and every identity remade. A ``ca.key`` left in ``out_dir`` by an older version is moved
    to ``ca_dir`` (or, without one, deleted once used).

    ``revoke``: actor identities to revoke (added to ``revoked.json``; their files are deleted and they get
    no access rules, so a router on the new ``acl.json`` passes nothing of a kept copy of their pair).
    Revoked actors are never made again: ``skip_revoked`` leaves them out of ``actors``, else asking for
    one is a :class:`CertError`.
    """
    if isinstance(actors, int) and actors < 0:
        raise ValueError(f"actors must be >= 0, got {actors}")
    if valid_days < 1:
        raise ValueError(f"valid_days must be >= 1, got {valid_days}")
    revoke = [_check_revocable(n) for n in revoke]
    out = Path(out_dir)
    _prepare_dir(out)
    gone = sorted(set(revoked(out)) | set(revoke))
    actor_ids = _actor_ids(actors)
    asked = [a for a in actor_ids if bus.identity("actor", a) in gone]
    if asked and not skip_revoked and not revoke:
        raise CertError(f"{', '.join(bus.identity('actor', a) for a in asked)} is revoked in {out / REVOKED_FILE}: "
                        "give the actors other ids")
    actor_ids = [a for a in actor_ids if bus.identity("actor", a) not in gone]
    names = [_check_identity(n) for n in identity_names(actor_ids)]
    if revoke:
        _write_new(out / REVOKED_FILE, json.dumps(gone, indent=2).encode() + b"\n", 0o644)
        for name in revoke:
            for stale in (out / f"{name}.pem", out / f"{name}.key"):
                stale.unlink(missing_ok=True)
            log.warning("revoked %s: its files are deleted and it gets no access rules (restart the router)", name)

    ca_pem, legacy_key = out / f"{CA_NAME}.pem", out / f"{CA_NAME}.key"
    key_home = Path(ca_dir) if ca_dir is not None else None
    ca_key_path = key_home / f"{CA_NAME}.key" if key_home is not None else None
    ca_cert = None if force else _valid_ca(ca_pem)
    ca_key = None
    if ca_cert is not None:
        ca_key = _load_ca_key(ca_cert, [p for p in (ca_key_path, legacy_key) if p is not None])
    todo = {}
    for name in names:
        cert_path, key_path = out / f"{name}.pem", out / f"{name}.key"
        todo[name] = "new CA" if ca_cert is None else _reusable(cert_path, key_path, ca_cert, name, hosts)
    if ca_cert is None or (ca_key is None and any(why is not None for why in todo.values())):
        why = "--force" if force else ("no valid CA" if ca_cert is None else "an identity to make and no CA key kept")
        ca_cert, ca_key = _make_ca(max(CA_VALID_DAYS, valid_days))
        ca_pem.unlink(missing_ok=True)
        _write_new(ca_pem, ca_cert.public_bytes(serialization.Encoding.PEM), 0o644)
        log.info("wrote CA %s (%s); every identity is remade", ca_pem, why)
        todo = dict.fromkeys(names, "new CA")
    else:
        log.info("kept CA %s", ca_pem)
    if ca_key is not None and ca_key_path is not None and not _holds_key(ca_key_path, ca_key):
        _prepare_dir(key_home)
        ca_key_path.unlink(missing_ok=True)
        _write_new(ca_key_path, _key_pem(ca_key), 0o600)
        _fsync_dir(key_home)
        log.info("wrote the CA key %s (apart from %s, which services are given)", ca_key_path, out)
    if legacy_key.exists():
        legacy_key.unlink()
        log.warning("removed %s: the CA key no longer lies beside the identities%s", legacy_key,
                    f" (it is in {ca_key_path})" if ca_key_path is not None else "")

    identities: dict[str, Identity] = {}
    for name in names:
        cert_path, key_path = out / f"{name}.pem", out / f"{name}.key"
        why = todo[name]
        if why is None:
            log.info("kept %s", cert_path)
        else:
            for stale in (cert_path, key_path):  # files are created exclusively: clear the old pair first
                stale.unlink(missing_ok=True)
            _write_pair(out, name, *_issue(name, ca_cert, ca_key, valid_days, hosts))
            log.info("wrote %s and %s (%s)", cert_path, key_path, why)
        identities[name] = Identity(name, cert_path, key_path, ca_pem)

    if run is not None:
        acl = json.dumps(bus.acl_config(run, actor_ids), indent=2).encode() + b"\n"
        _write_new(out / ACL_FILE, acl, 0o644)
        log.info("wrote %s (access control for run %s)", out / ACL_FILE, run)
    _fsync_dir(out)
    return identities


def _holds_key(path: Path, key: ec.EllipticCurvePrivateKey) -> bool:
    try:
        return _key_pem(_read_key(path)) == _key_pem(key)
    except CertError:
        return False


def _valid_ca(ca_pem: Path) -> x509.Certificate | None:
    """The CA certificate when it can be kept (self-signed, CN, valid beyond the renewal margin), else None."""
    if not ca_pem.exists():
        return None
    try:
        cert = _read_cert(ca_pem)
        verify_cert(cert, cert, CA_COMMON_NAME, at=_now() + dt.timedelta(days=RENEW_BEFORE_DAYS))
    except CertError as exc:
        log.info("CA %s cannot be kept: %s", ca_pem, exc)
        return None
    return cert


def load_identity(cert_dir: str | os.PathLike[str], name: str, check: bool = True) -> Identity:
    """The files of identity ``name`` in ``cert_dir``; :class:`CertError` says what is missing or wrong.

    With ``check`` the certificate must be signed by ``ca.pem``, valid now, carry CN ``name`` and match
    its key, so a misconfigured service fails at start with the file to blame, not in a TLS handshake.
    """
    out = Path(cert_dir)
    _check_identity(name)
    ident = Identity(name, out / f"{name}.pem", out / f"{name}.key", out / f"{CA_NAME}.pem")
    missing = [str(p) for p in (ident.ca, ident.cert, ident.key) if not p.is_file()]
    if missing:
        raise CertError(f"identity {name!r}: missing {', '.join(missing)} (make them with `mac certs --out {out}`)")
    if check:
        cert, key = _read_cert(ident.cert), _read_key(ident.key)
        try:
            verify_cert(cert, _read_cert(ident.ca), name)
        except CertError as exc:
            raise CertError(f"{ident.cert}: {exc}") from exc
        if not _same_key(cert, key):
            raise CertError(f"{ident.key} does not match {ident.cert}")
        why = usage_problem(cert, name)
        if why:
            log.warning("%s: %s; remake it with `mac certs --out %s`", ident.cert, why, out)
    if ident.key.stat().st_mode & 0o077:
        log.warning("%s is readable by group or others; it should be 0600", ident.key)
    return ident

"""The lab's certificates, read as the TLS handshakes and the access control will use them, before
``negdamp deploy`` writes configurations around them (deploy/README.md). A mistake here is
otherwise found at the first connection, as a TLS error from Zenoh that names neither the file
nor the cause, or not at all: the router's access control denies silently.

As Zenoh's TLS (rustls) reads them: every certificate in ``ca.pem`` is a trust anchor (a bundle
of an old and a new CA, while a lab changes CAs, is fine), and a leaf's file may carry its
intermediate CAs after it. An anchor's own dates and CA bit are not checked by rustls, so here
they are warnings; a leaf's and an intermediate's are errors.

Needs ``cryptography`` (the ground extras); a device never runs this."""

from __future__ import annotations

import datetime as dt
import ipaddress
from pathlib import Path

from cryptography import x509
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import serialization
from cryptography.x509.oid import NameOID

from shared.errors import NegdampError

EXPIRY_WARNING_DAYS = 30
"""A certificate that ends within this many days is written around, with a warning."""
MAX_CHAIN = 8
"""Intermediate CAs followed from a leaf towards ``ca.pem``, at most."""
_DER = serialization.Encoding.DER
_SPKI = serialization.PublicFormat.SubjectPublicKeyInfo
_RENEW = "deploy/certs/make_certs.sh makes a new one once the old one is moved aside"


def check_certificates(
    certs: Path,
    router_host: str,
    names: list[str],
    *,
    router_links: bool = False,
    link_hosts: tuple[str, ...] = (),
    now: dt.datetime | None = None,
) -> list[str]:
    """Check ``certs/ca.pem`` and, for the router and each of ``names``, ``<name>.pem`` and
    ``<name>.key``. Raises :class:`NegdampError` naming the file for one the handshakes would
    refuse or the rules not match: unreadable, not PEM, a key that is not the certificate's (or is
    encrypted: Zenoh reads keys unencrypted), a certificate no anchor of ``ca.pem`` signed (through
    the intermediates in its file), one out of date, a common name other than its file's (the
    access control keys on it; the router's only where routers link: ``router_links``), or a
    router certificate whose subjectAltName does not name ``router_host``, what the clients dial.
    Returns warnings: certificates that end within :data:`EXPIRY_WARNING_DAYS`, anchors out of
    date or without the CA bit, and ``link_hosts`` (other sites' routers, dialled with this
    router's certificate folder's CA) that this router's certificate does not name."""
    now = now or dt.datetime.now(dt.UTC)
    warnings: list[str] = []
    anchors = _read_certificates(certs / "ca.pem")
    for k, anchor in enumerate(anchors):
        where = f"{certs / 'ca.pem'}" + (f" (certificate {k + 1})" if len(anchors) > 1 else "")
        try:
            _in_date(where, anchor, now, warnings)
        except NegdampError as exc:
            warnings.append(f"{exc} (a trust anchor: TLS does not check its dates)")
        if not _is_ca(anchor):
            warnings.append(f"{where}: no basicConstraints CA:TRUE (a trust anchor all the same)")
    for name in ["router", *names]:
        path = certs / f"{name}.pem"
        chain = _read_certificates(path)
        leaf = chain[0]
        _in_date(str(path), leaf, now, warnings)
        _check_issuer(path, leaf, chain[1:], anchors, certs / "ca.pem", now, warnings)
        if name != "router" or router_links:
            _check_common_name(path, leaf, name)
        _check_key(certs / f"{name}.key", path, leaf)
        if name == "router":
            san = _san(leaf)
            _check_router_names(path, san, router_host)
            for host in link_hosts:
                if not host_matches(host, san):
                    warnings.append(
                        f"{path} does not name {host!r} (--link-to): if that router presents "
                        "this certificate, the link will be refused"
                    )
    return warnings


def _read(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except OSError as exc:
        raise NegdampError(f"{path}: cannot be read: {exc.strerror}") from None


def _read_certificates(path: Path) -> list[x509.Certificate]:
    """Every certificate of a PEM file, in order (at least one)."""
    try:
        found = x509.load_pem_x509_certificates(_read(path))
    except ValueError as exc:
        raise NegdampError(f"{path}: not a PEM certificate ({exc})") from None
    if not found:  # pragma: no cover - cryptography raises for a file without one
        raise NegdampError(f"{path}: no certificate in it")
    return found


def _in_date(where: str, cert: x509.Certificate, now: dt.datetime, warnings: list[str]) -> None:
    start, end = cert.not_valid_before_utc, cert.not_valid_after_utc
    if now < start:
        raise NegdampError(f"{where}: not valid before {start:%Y-%m-%d %H:%M} UTC")
    if now > end:
        raise NegdampError(f"{where}: expired on {end:%Y-%m-%d}; {_RENEW}")
    if end - now < dt.timedelta(days=EXPIRY_WARNING_DAYS):
        warnings.append(f"{where} expires in {(end - now).days} days, on {end:%Y-%m-%d}")


def _is_ca(cert: x509.Certificate) -> bool:
    try:
        return bool(cert.extensions.get_extension_for_class(x509.BasicConstraints).value.ca)
    except x509.ExtensionNotFound:
        return False


def _issued_by(cert: x509.Certificate, issuer: x509.Certificate) -> bool:
    try:
        cert.verify_directly_issued_by(issuer)
    except (ValueError, TypeError, InvalidSignature):
        return False
    return True


def _check_issuer(
    path: Path,
    leaf: x509.Certificate,
    intermediates: list[x509.Certificate],
    anchors: list[x509.Certificate],
    ca_path: Path,
    now: dt.datetime,
    warnings: list[str],
) -> None:
    """The leaf reaches an anchor of ``ca.pem``, directly or through the CAs after it in its
    file (each in date and a CA)."""
    current, unused = leaf, list(intermediates)
    for _ in range(MAX_CHAIN + 1):
        if any(_issued_by(current, a) for a in anchors):
            return
        parent = next((c for c in unused if _issued_by(current, c)), None)
        if parent is None:
            break
        unused.remove(parent)
        _in_date(f"{path} (its CA {parent.subject.rfc4514_string()})", parent, now, warnings)
        if not _is_ca(parent):
            raise NegdampError(
                f"{path}: {parent.subject.rfc4514_string()}, which signed it, is not a CA "
                "(no basicConstraints CA:TRUE)"
            )
        current = parent
    same_name = any(current.issuer == a.subject for a in anchors)
    raise NegdampError(
        f"{path}: not signed by this lab's CA ({ca_path}): issued by "
        f"{current.issuer.rfc4514_string()}"
        + (" (a CA of the same name but another key)" if same_name else "")
        + "; the other end of every connection would refuse it"
    )


def _check_common_name(path: Path, cert: x509.Certificate, name: str) -> None:
    cns = [str(a.value) for a in cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)]
    if cns != [name]:
        raise NegdampError(
            f"{path}: common name {', '.join(map(repr, cns)) or 'none'}, not {name!r}: the "
            f"access control grants the rights of {name!r} only to a certificate of that name"
        )


def _check_key(key_path: Path, cert_path: Path, cert: x509.Certificate) -> None:
    data = _read(key_path)
    try:
        key = serialization.load_pem_private_key(data, password=None)
    except TypeError:
        raise NegdampError(f"{key_path}: encrypted; Zenoh reads the key unencrypted") from None
    except ValueError as exc:
        raise NegdampError(f"{key_path}: not a PEM private key ({exc})") from None
    if key.public_key().public_bytes(_DER, _SPKI) != cert.public_key().public_bytes(_DER, _SPKI):
        raise NegdampError(f"{key_path}: not the key of {cert_path}")


def _san(cert: x509.Certificate) -> x509.SubjectAlternativeName:
    try:
        return cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    except x509.ExtensionNotFound:
        return x509.SubjectAlternativeName([])


def _check_router_names(path: Path, san: x509.SubjectAlternativeName, host: str) -> None:
    if host_matches(host, san):
        return
    dns = [str(d) for d in san.get_values_for_type(x509.DNSName)]
    named = [f"DNS:{d}" for d in dns]
    named += [f"IP:{ip}" for ip in san.get_values_for_type(x509.IPAddress)]
    as_dns = " (as a DNS name: an address must be an IP: entry)" if host in dns else ""
    raise NegdampError(
        f"{path}: its subjectAltName names {', '.join(named) or 'nothing'}{as_dns}, not "
        f"{host!r}, the host --router has the clients connect to: TLS would refuse the router. "
        "Move router.pem aside and run deploy/certs/make_certs.sh again with a -r for every name "
        "and address the clients use (it keeps router.key and the CA)"
    )


def host_matches(host: str, san: x509.SubjectAlternativeName) -> bool:
    """Whether verifying ``host`` against ``san`` passes, as rustls checks it: an IP address
    against the IP entries, a name against the DNS entries, case-insensitively, a wildcard
    covering one leftmost label."""
    try:
        ip = ipaddress.ip_address(host.strip("[]"))
    except ValueError:
        ip = None
    if ip is not None:
        return ip in san.get_values_for_type(x509.IPAddress)
    name = host.lower().rstrip(".")
    for entry in san.get_values_for_type(x509.DNSName):
        pattern = entry.lower().rstrip(".")
        if pattern == name or (
            pattern.startswith("*.") and "." in name and name.split(".", 1)[1] == pattern[2:]
        ):
            return True
    return False

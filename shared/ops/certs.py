"""The lab's certificates, read as the TLS handshakes and the access control will use them, before
``negdamp deploy`` writes configurations around them (deploy/README.md). A mistake here is
otherwise found at the first connection, as a TLS error from Zenoh that names neither the file
nor the cause, or not at all: the router's access control denies silently.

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
_DER = serialization.Encoding.DER
_SPKI = serialization.PublicFormat.SubjectPublicKeyInfo


def check_certificates(
    certs: Path, router_host: str, names: list[str], now: dt.datetime | None = None
) -> list[str]:
    """Check ``certs/ca.pem`` and, for the router and each of ``names``, ``<name>.pem`` and
    ``<name>.key``. Raises :class:`NegdampError` naming the file for one the handshakes would
    refuse or the rules not match: not a PEM certificate or key, a key that is not the
    certificate's (or is encrypted: Zenoh reads keys unencrypted), a certificate the lab's CA did
    not sign, out of date, with a common name other than its file's (the access control keys on
    it), or a router certificate whose subjectAltName does not name ``router_host`` (what the
    clients dial). Returns warnings: certificates that end within :data:`EXPIRY_WARNING_DAYS`."""
    now = now or dt.datetime.now(dt.UTC)
    warnings: list[str] = []
    ca = _certificate(certs / "ca.pem", now, warnings)
    try:
        is_ca = ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    except x509.ExtensionNotFound:
        is_ca = False
    if not is_ca:
        raise NegdampError(
            f"{certs / 'ca.pem'}: not a CA certificate (no basicConstraints CA:TRUE)"
        )
    for name in ["router", *names]:
        path = certs / f"{name}.pem"
        cert = _certificate(path, now, warnings)
        _check_issuer(path, cert, ca, certs / "ca.pem")
        _check_common_name(path, cert, name)
        _check_key(certs / f"{name}.key", path, cert)
        if name == "router":
            _check_router_names(path, cert, router_host)
    return warnings


def _certificate(path: Path, now: dt.datetime, warnings: list[str]) -> x509.Certificate:
    """A PEM certificate, in date (a warning when it ends soon)."""
    try:
        cert = x509.load_pem_x509_certificate(path.read_bytes())
    except ValueError as exc:
        raise NegdampError(f"{path}: not a PEM certificate ({exc})") from None
    start, end = cert.not_valid_before_utc, cert.not_valid_after_utc
    if now < start:
        raise NegdampError(f"{path}: not valid before {start:%Y-%m-%d %H:%M} UTC")
    if now > end:
        raise NegdampError(
            f"{path}: expired on {end:%Y-%m-%d}; deploy/certs/make_certs.sh makes a new one once "
            "the old one is moved aside"
        )
    if end - now < dt.timedelta(days=EXPIRY_WARNING_DAYS):
        warnings.append(f"{path} expires in {(end - now).days} days, on {end:%Y-%m-%d}")
    return cert


def _check_issuer(path: Path, cert: x509.Certificate, ca: x509.Certificate, ca_path: Path) -> None:
    try:
        cert.verify_directly_issued_by(ca)
    except (ValueError, TypeError, InvalidSignature):
        same_name = " (a CA of the same name but another key)" if cert.issuer == ca.subject else ""
        raise NegdampError(
            f"{path}: not signed by this lab's CA ({ca_path}): issued by "
            f"{cert.issuer.rfc4514_string()}{same_name}; the other end of every connection "
            "would refuse it"
        ) from None


def _check_common_name(path: Path, cert: x509.Certificate, name: str) -> None:
    cns = [str(a.value) for a in cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)]
    if cns != [name]:
        raise NegdampError(
            f"{path}: common name {', '.join(map(repr, cns)) or 'none'}, not {name!r}: the "
            f"access control grants the rights of {name!r} only to a certificate of that name"
        )


def _check_key(key_path: Path, cert_path: Path, cert: x509.Certificate) -> None:
    try:
        key = serialization.load_pem_private_key(key_path.read_bytes(), password=None)
    except TypeError:
        raise NegdampError(f"{key_path}: encrypted; Zenoh reads the key unencrypted") from None
    except ValueError as exc:
        raise NegdampError(f"{key_path}: not a PEM private key ({exc})") from None
    if key.public_key().public_bytes(_DER, _SPKI) != cert.public_key().public_bytes(_DER, _SPKI):
        raise NegdampError(f"{key_path}: not the key of {cert_path}")


def _check_router_names(path: Path, cert: x509.Certificate, host: str) -> None:
    try:
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    except x509.ExtensionNotFound:
        san = x509.SubjectAlternativeName([])
    if host_matches(host, san):
        return
    named = [*san.get_values_for_type(x509.DNSName)]
    named += [str(ip) for ip in san.get_values_for_type(x509.IPAddress)]
    raise NegdampError(
        f"{path}: its subjectAltName names {', '.join(named) or 'nothing'}, not {host!r}, "
        "the host --router has the clients connect to: TLS would refuse the router "
        "(deploy/certs/make_certs.sh -r HOST, once for each name or address)"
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

"""TLS for ``softtwin serve``: a self-signed certificate for localhost and the LAN addresses.

WebXR needs a secure context: off localhost the headset must load the page over HTTPS, so the
server serves HTTPS/WSS. ``--tls-self-signed`` makes (once, then reuses from the cache folder)
an ECDSA P-256 certificate valid for ``localhost``, the machine's host name, 127.0.0.1, ::1 and
the machine's own addresses as the resolver knows them (``socket.getaddrinfo`` of its host
name; no packet is sent anywhere). The headset's browser asks once to accept it; the printed
SHA-256 fingerprint lets the user check it is this one.
"""

from __future__ import annotations

import datetime
import ipaddress
import logging
import os
import socket
import ssl
from pathlib import Path

__all__ = ["local_addresses", "self_signed", "server_context", "cache_dir", "fingerprint"]

log = logging.getLogger("softtwin.server")


def cache_dir() -> Path:
    """``$XDG_CACHE_HOME/softtwin/tls`` (default ``~/.cache/softtwin/tls``)."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "softtwin" / "tls"


def local_addresses() -> list[str]:
    """IP addresses of this machine: loopback plus what its host name resolves to."""
    out = ["127.0.0.1", "::1"]
    names = {socket.gethostname(), socket.getfqdn()}
    for name in names:
        try:
            infos = socket.getaddrinfo(name, None)
        except OSError:
            continue
        for family, *_rest, addr in infos:
            if family in (socket.AF_INET, socket.AF_INET6):
                ip = str(addr[0]).split("%")[0]
                if ip not in out:
                    out.append(ip)
    return out


def fingerprint(cert_pem: bytes) -> str:
    """SHA-256 fingerprint ``AB:CD:...`` of a PEM certificate.

    Parameters
    ----------
    cert_pem : bytes
        the certificate, PEM.
    """
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes

    cert = x509.load_pem_x509_certificate(cert_pem)
    return ":".join(f"{b:02X}" for b in cert.fingerprint(hashes.SHA256()))


def _covers(cert_pem: bytes, names: list[str], ips: list[str]) -> bool:
    from cryptography import x509

    try:
        cert = x509.load_pem_x509_certificate(cert_pem)
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    except Exception:
        return False
    have_dns = set(san.get_values_for_type(x509.DNSName))
    have_ip = {str(a) for a in san.get_values_for_type(x509.IPAddress)}
    now = datetime.datetime.now(datetime.UTC)
    valid = cert.not_valid_after_utc > now + datetime.timedelta(days=7)
    return valid and set(names) <= have_dns and set(ips) <= have_ip


def self_signed(directory: str | Path | None = None, days: int = 825) -> tuple[Path, Path]:
    """The cached self-signed certificate and key, made (again) when missing or outdated.

    Outdated: it expires within 7 days, or does not name this machine's host names and
    addresses.

    Parameters
    ----------
    directory : str or Path, optional
        where they are kept (default :func:`cache_dir`).
    days : int [days]
        validity of a new certificate.

    Returns
    -------
    (cert_path, key_path)
    """
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    d = Path(directory) if directory is not None else cache_dir()
    d.mkdir(parents=True, exist_ok=True)
    cert_path, key_path = d / "cert.pem", d / "key.pem"
    names = sorted({"localhost", socket.gethostname()})
    ips = local_addresses()
    if cert_path.exists() and key_path.exists() and _covers(cert_path.read_bytes(), names, ips):
        return cert_path, key_path
    key = ec.generate_private_key(ec.SECP256R1())
    subject = x509.Name(
        [
            x509.NameAttribute(NameOID.COMMON_NAME, "softtwin serve"),
            x509.NameAttribute(NameOID.ORGANIZATION_NAME, "softtwin (self-signed)"),
        ]
    )
    now = datetime.datetime.now(datetime.UTC)
    san = [x509.DNSName(n) for n in names] + [x509.IPAddress(ipaddress.ip_address(i)) for i in ips]
    cert = (
        x509.CertificateBuilder()
        .subject_name(subject)
        .issuer_name(subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=days))
        .add_extension(x509.SubjectAlternativeName(san), critical=False)
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(x509.ExtendedKeyUsage([x509.oid.ExtendedKeyUsageOID.SERVER_AUTH]), critical=False)
        .sign(key, hashes.SHA256())
    )
    key_bytes = key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    )
    fd = os.open(key_path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(key_bytes)
    cert_path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    log.info("made a self-signed certificate for %s in %s", ", ".join(names + ips), d)
    return cert_path, key_path


def server_context(cert: str | Path, key: str | Path) -> ssl.SSLContext:
    """A TLS server context (TLS 1.2+).

    Parameters
    ----------
    cert, key : str or Path
        the certificate and its private key, PEM files.
    """
    ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
    ctx.minimum_version = ssl.TLSVersion.TLSv1_2
    ctx.load_cert_chain(str(cert), str(key))
    return ctx

"""`swarm keys`: a test CA and a private key and certificate per process of the secure profile.

Made with `cryptography` (the `secure` extra), never by hand: ECDSA P-256 keys, certificates
signed by the CA with SHA-256. Each process's certificate names it in its common name, which
the router's access control knows it by (`launch/access.py`), and localhost and 127.0.0.1 as
its host. Only the router's may serve TLS (server authentication): a robot's certificate
cannot pose as the router. Private keys are written owner-only (0600).
"""

from __future__ import annotations

import datetime
import ipaddress
import os
import re
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from swarm.config import ConfigError
from swarm.transport import CA_FILE, ROLES, robot_identity

CA_KEY_FILE = "ca.key"
"""The CA's private key: it signs new credentials; keep it off the hosts that run processes."""
MADE = re.compile(rf"(ca|{'|'.join(ROLES)}|robot-\d+)\.(pem|key)")
"""The files a `swarm keys` directory holds (what `--force` replaces)."""
HOSTS = (x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1")))
MAX_DAYS = 36_500
"""The longest validity `--days` takes (beyond some 2.9 million days no date is left to write)."""
BACKDATE = datetime.timedelta(minutes=5)
"""Certificates are valid from a little before now, for clocks that differ a little."""


def make_keys(directory: Path, n_robots: int, days: int, force: bool) -> None:
    """Write the CA and every identity's credentials to `directory`."""
    if days > MAX_DAYS:
        raise ConfigError(f"--days {days}: at most {MAX_DAYS} (100 years)")
    if directory.exists() and not directory.is_dir():
        raise ConfigError(f"{directory}: not a directory")
    if directory.is_dir() and any(directory.iterdir()):
        if not force:
            raise ConfigError(
                f"{directory}: not empty; give --force to replace the credentials in it"
            )
        strangers = sorted(p.name for p in directory.iterdir() if not MADE.fullmatch(p.name))
        if strangers:
            raise ConfigError(
                f"{directory}: holds {strangers[0]}, which `swarm keys` did not make; "
                "--force replaces only its own files"
            )
        for p in directory.iterdir():
            p.unlink()
    directory.mkdir(mode=0o700, parents=True, exist_ok=True)
    now = datetime.datetime.now(datetime.UTC)
    start, end = now - BACKDATE, now + datetime.timedelta(days=days)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "zenoh-swarm test CA")])
    ca = (
        _builder(ca_name, ca_name, ca_key.public_key(), start, end)
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(_usage(sign=True), critical=True)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key()), False)
        .sign(ca_key, hashes.SHA256())
    )
    _write_key(directory / CA_KEY_FILE, ca_key)
    (directory / CA_FILE).write_bytes(ca.public_bytes(serialization.Encoding.PEM))
    for identity in [*ROLES, *(robot_identity(i) for i in range(n_robots))]:
        key = ec.generate_private_key(ec.SECP256R1())
        name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, identity)])
        purposes = [ExtendedKeyUsageOID.CLIENT_AUTH]
        if identity == "router":
            purposes.append(ExtendedKeyUsageOID.SERVER_AUTH)
        cert = (
            _builder(name, ca_name, key.public_key(), start, end)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(_usage(sign=False), critical=True)
            .add_extension(x509.ExtendedKeyUsage(purposes), critical=False)
            .add_extension(x509.SubjectAlternativeName(HOSTS), critical=False)
            .add_extension(
                x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), False
            )
            .sign(ca_key, hashes.SHA256())
        )
        _write_key(directory / f"{identity}.key", key)
        (directory / f"{identity}.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))


def _builder(
    subject: x509.Name,
    issuer: x509.Name,
    public_key: ec.EllipticCurvePublicKey,
    start: datetime.datetime,
    end: datetime.datetime,
) -> x509.CertificateBuilder:
    return (
        x509.CertificateBuilder()
        .subject_name(subject)
        .issuer_name(issuer)
        .public_key(public_key)
        .serial_number(x509.random_serial_number())
        .not_valid_before(start)
        .not_valid_after(end)
    )


def _usage(sign: bool) -> x509.KeyUsage:
    """A CA signs certificates; a process's key signs its TLS handshakes."""
    return x509.KeyUsage(
        digital_signature=not sign,
        content_commitment=False,
        key_encipherment=False,
        data_encipherment=False,
        key_agreement=False,
        key_cert_sign=sign,
        crl_sign=sign,
        encipher_only=False,
        decipher_only=False,
    )


def _write_key(path: Path, key: ec.EllipticCurvePrivateKey) -> None:
    """Owner-only from the start (O_EXCL: never through a file or link that is there)."""
    pem = key.private_bytes(
        serialization.Encoding.PEM,
        serialization.PrivateFormat.PKCS8,
        serialization.NoEncryption(),
    )
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(pem)

"""Certificates for the secure (mTLS) profile: one private CA and one certificate per identity.

``python -m filter.sidecar.tls configs/secure/certs sidecar policy robot monitor`` writes ``ca.pem``,
``ca.key`` and ``<name>.pem``, ``<name>.key`` for each name (ECDSA P-256, PKCS#8 PEM, keys mode 0600). The
certificate's common name is the identity the sidecar's access-control list matches
(``cert_common_names``). Every certificate carries the SANs ``IP:127.0.0.1``, ``IP:::1`` and
``DNS:localhost`` and both TLS usages, so any identity can listen or connect on loopback. An existing CA in
the directory is reused, so identities can be added later; private keys never belong in git. Needs the
``secure`` extra (cryptography); the rest of the sidecar does not.
"""

from __future__ import annotations

import argparse
import datetime as dt
import ipaddress
import logging
import os
from collections.abc import Sequence
from pathlib import Path

try:
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID
except ImportError as e:  # the core install has no cryptography: only issuing certificates needs it
    raise ImportError(
        "issuing certificates for the secure profile needs the 'secure' extra: "
        "pip install 'lqr-safety-filter[secure]'"
    ) from e

from .config import CA_NAME, TlsFiles

log = logging.getLogger(__name__)


def _name(common_name: str) -> x509.Name:
    return x509.Name(
        [
            x509.NameAttribute(NameOID.ORGANIZATION_NAME, "lqr-safety-filter"),
            x509.NameAttribute(NameOID.COMMON_NAME, common_name),
        ]
    )


def _write_key(path: Path, key: ec.EllipticCurvePrivateKey) -> None:
    pem = key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    )
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(pem)


def _load_or_create_ca(out_dir: Path, days: int) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    cert_path, key_path = out_dir / f"{CA_NAME}.pem", out_dir / f"{CA_NAME}.key"
    if cert_path.is_file() and key_path.is_file():
        key = serialization.load_pem_private_key(key_path.read_bytes(), password=None)
        return key, x509.load_pem_x509_certificate(cert_path.read_bytes())
    key = ec.generate_private_key(ec.SECP256R1())
    now = dt.datetime.now(dt.UTC)
    cert = (
        x509.CertificateBuilder()
        .subject_name(_name("lqr-safety-filter CA"))
        .issuer_name(_name("lqr-safety-filter CA"))
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))
        .not_valid_after(now + dt.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(False, False, False, False, False, True, True, False, False), critical=True
        )  # key_cert_sign, crl_sign
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .sign(key, hashes.SHA256())
    )
    _write_key(key_path, key)
    cert_path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    log.info("created CA %s", cert_path)
    return key, cert


def issue(out_dir: str | Path, common_name: str, *, days: int = 365) -> TlsFiles:
    """Write ``<common_name>.pem``/``.key`` signed by the CA in ``out_dir`` (created if absent)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    ca_key, ca_cert = _load_or_create_ca(out_dir, days)
    key = ec.generate_private_key(ec.SECP256R1())
    now = dt.datetime.now(dt.UTC)
    san = x509.SubjectAlternativeName(
        [
            x509.IPAddress(ipaddress.ip_address("127.0.0.1")),
            x509.IPAddress(ipaddress.ip_address("::1")),
            x509.DNSName("localhost"),
        ]
    )
    cert = (
        x509.CertificateBuilder()
        .subject_name(_name(common_name))
        .issuer_name(ca_cert.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))
        .not_valid_after(now + dt.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(san, critical=False)
        .add_extension(
            x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
            critical=False,
        )
        .add_extension(
            x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False
        )
        .sign(ca_key, hashes.SHA256())
    )
    files = TlsFiles(
        ca=out_dir / f"{CA_NAME}.pem", cert=out_dir / f"{common_name}.pem", key=out_dir / f"{common_name}.key"
    )
    _write_key(files.key, key)
    files.cert.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    log.info("issued %s (CN=%s)", files.cert, common_name)
    return files


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m filter.sidecar.tls", description=__doc__.splitlines()[0])
    parser.add_argument("out_dir", type=Path, help="directory for ca.pem/ca.key and <name>.pem/<name>.key")
    parser.add_argument(
        "names", nargs="+", help="certificate common names (identities), e.g. sidecar policy robot"
    )
    parser.add_argument("--days", type=int, default=365, help="validity in days (default 365)")
    args = parser.parse_args(argv)
    for name in args.names:
        if name == CA_NAME:
            parser.error(f"{CA_NAME!r} is reserved for the CA")
        files = issue(args.out_dir, name, days=args.days)
        print(f"CN={name}: {files.cert} {files.key}")
    print(f"CA: {args.out_dir / (CA_NAME + '.pem')} (keep {args.out_dir / (CA_NAME + '.key')} private)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

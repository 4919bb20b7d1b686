"""`zenform certs DIR`: a certificate authority and a certificate per identity of a run.

The world's certificate names the world's host (DNS names and IP addresses: robots
check it when they connect); every certificate's common name is its user name
(``world``, ``robot-<id>``, ``observer``), which the hub's access control matches
besides the password. Private keys are written 0600.
"""

from __future__ import annotations

import datetime
import ipaddress
from collections.abc import Sequence
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from zenform.experiments.errors import ExperimentError
from zenform.experiments.run.fleet import CA_KEY_NAME, CA_NAME, certificate_names
from zenform.transport.security import OBSERVER_USER, WORLD_USER, robot_user, write_private
from zenform.transport.session import LOOPBACK

VALID_DAYS = 365
CA_NAME_TEXT = "zenform run CA"


def _key() -> ec.EllipticCurvePrivateKey:
    return ec.generate_private_key(ec.SECP256R1())


def _pem_key(key: ec.EllipticCurvePrivateKey) -> str:
    return key.private_bytes(
        serialization.Encoding.PEM,
        serialization.PrivateFormat.PKCS8,
        serialization.NoEncryption(),
    ).decode()


def _pem(cert: x509.Certificate) -> str:
    return cert.public_bytes(serialization.Encoding.PEM).decode()


def _name(common: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common)])


def _alt_names(hosts: Sequence[str]) -> list[x509.GeneralName]:
    names: list[x509.GeneralName] = []
    for host in hosts:
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(host)))
        except ValueError:
            names.append(x509.DNSName(host))
    return names


def _builder(
    subject: x509.Name, issuer: x509.Name, public: ec.EllipticCurvePublicKey
) -> x509.CertificateBuilder:
    now = datetime.datetime.now(datetime.UTC)
    return (
        x509.CertificateBuilder()
        .subject_name(subject)
        .issuer_name(issuer)
        .public_key(public)
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=VALID_DAYS))
    )


def make_certificates(out: Path, n: int, hosts: Sequence[str]) -> list[Path]:
    """Write a CA and certificates for the world (naming `hosts`), n robots, the observer.

    Returns:
        The files written.
    """
    if n < 1:
        raise ExperimentError(f"--n {n}: expected >= 1 robots")
    if not hosts:
        raise ExperimentError("--host: expected at least one name of the world's host")
    ca_key = _key()
    ca_name = _name(CA_NAME_TEXT)
    ca = (
        _builder(ca_name, ca_name, ca_key.public_key())
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(False, False, False, False, False, True, True, False, False),
            critical=True,
        )
        .sign(ca_key, hashes.SHA256())
    )
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ExperimentError(f"{out}: cannot make it ({exc.strerror})") from None
    written = [out / CA_NAME, out / CA_KEY_NAME]
    (out / CA_NAME).write_text(_pem(ca), encoding="utf-8")
    write_private(out / CA_KEY_NAME, _pem_key(ca_key))
    users = [WORLD_USER, *(robot_user(i) for i in range(n)), OBSERVER_USER]
    for user in users:
        key = _key()
        builder = _builder(_name(user), ca_name, key.public_key()).add_extension(
            x509.BasicConstraints(ca=False, path_length=None), critical=True
        )
        if user == WORLD_USER:
            usage = [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]
            builder = builder.add_extension(
                x509.SubjectAlternativeName(_alt_names(hosts)), critical=False
            )
        else:
            usage = [ExtendedKeyUsageOID.CLIENT_AUTH]
        cert = builder.add_extension(x509.ExtendedKeyUsage(usage), critical=False).sign(
            ca_key, hashes.SHA256()
        )
        cert_name, key_name = certificate_names(user)
        (out / cert_name).write_text(_pem(cert), encoding="utf-8")
        write_private(out / key_name, _pem_key(key))
        written += [out / cert_name, out / key_name]
    return written


def check_launch_certificates(directory: Path, n: int) -> None:
    """Refuse, in one line, a `zenform certs` directory a launch of `n` robots can't use.

    A launch's world listens on ``tls/127.0.0.1:<port>`` and every client checks the
    world's certificate against that address, so the certificate must name it (the
    default hosts of `zenform certs` do); each robot and the observer need their pair.

    Raises:
        ExperimentError: naming the missing file or the address the certificate lacks.
    """
    if not directory.is_dir():
        raise ExperimentError(f"--tls {directory}: no such directory (make it with zenform certs)")
    users = [WORLD_USER, *(robot_user(i) for i in range(n)), OBSERVER_USER]
    needed = [CA_NAME, *(name for user in users for name in certificate_names(user))]
    for name in needed:
        if not (directory / name).is_file():
            raise ExperimentError(
                f"--tls {directory}: no {name} (zenform certs {directory} --n {n} makes it)"
            )
    world_pem = directory / certificate_names(WORLD_USER)[0]
    try:
        cert = x509.load_pem_x509_certificate(world_pem.read_bytes())
        names = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    except (ValueError, x509.ExtensionNotFound):
        raise ExperimentError(f"--tls {directory}: {world_pem.name} is not a world's certificate "
                              "from zenform certs") from None  # fmt: skip
    if ipaddress.ip_address(LOOPBACK) not in names.get_values_for_type(x509.IPAddress):
        raise ExperimentError(
            f"--tls {directory}: {world_pem.name} does not name {LOOPBACK}, where a launch's "
            f"world listens (zenform certs {directory} --n {n} names it by default)"
        )

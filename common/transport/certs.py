"""Development certificates and passwords for zenoh's TLS and user/password authentication.

`tandem certs --out DIR --host HOSTNAME_OR_IP ...` writes, with the `cryptography` package:

| file | what | who needs it |
| --- | --- | --- |
| `ca.pem` | a self-signed certificate authority (ECDSA P-256) | every machine (`transport.tls_ca`) |
| `ca-key.pem` | the CA's private key; keep it off the other machines | whoever makes more certificates |
| `router.pem`, `router-key.pem` | the router's certificate, valid for localhost, 127.0.0.1 and every `--host` | the router's machine |
| `client.pem`, `client-key.pem` | a client certificate (for `transport.tls_mutual`) | every machine |
| `users.txt` | zenoh's user/password dictionary, one `user:password` a line | the router (`transport.users_file`) |
| `credentials/<role>.txt` | the one `user:password` line of each role | the machines that run that role (`transport.credentials_file`) |
| `credentials/all.txt` | every role's line | the machine that runs all services (`tandem train`) |

These are for development and for closed clusters: a real deployment may bring certificates
from its own CA instead; the TOML only names files. Private keys and password files are written
readable by their owner only. Existing files are never overwritten unless `force=True`, and the
CA is always reused when present (delete ca.pem and ca-key.pem for a new one), so that
`--force --host NEW` re-issues the router's certificate for more hosts under the same CA.
"""

from __future__ import annotations

import datetime
import ipaddress
import os
import secrets
from collections.abc import Iterable
from pathlib import Path

# The roles, each also the zenoh user it logs in as: access control
# (common.transport.security.access_control) grants rights by these user names.
from common.topology import TOPOLOGY

DEFAULT_DAYS = 365


def _crypto():
    try:
        from cryptography import x509
        from cryptography.hazmat.primitives import hashes, serialization
        from cryptography.hazmat.primitives.asymmetric import ec
        from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID
    except ImportError as error:  # pragma: no cover - a declared dependency
        raise RuntimeError("tandem certs needs the 'cryptography' package (pip install cryptography)") from error
    return x509, hashes, serialization, ec, ExtendedKeyUsageOID, NameOID


def _write(path: Path, data: bytes, *, private: bool, force: bool) -> None:
    if path.exists() and not force:
        raise FileExistsError(f"{path} exists; pass --force to replace it")
    path.parent.mkdir(parents=True, exist_ok=True)
    flags = os.O_WRONLY | os.O_CREAT | os.O_TRUNC
    fd = os.open(path, flags, 0o600 if private else 0o644)
    with os.fdopen(fd, "wb") as handle:
        handle.write(data)
    os.chmod(path, 0o600 if private else 0o644)


def _key_pem(key) -> bytes:
    _, _, serialization, _, _, _ = _crypto()
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def _cert_pem(cert) -> bytes:
    _, _, serialization, _, _, _ = _crypto()
    return cert.public_bytes(serialization.Encoding.PEM)


def _names(hosts: Iterable[str]):
    x509 = _crypto()[0]
    names, seen = [], set()
    for host in ["localhost", "127.0.0.1", *hosts]:
        host = host.strip()
        if not host or host in seen:
            continue
        seen.add(host)
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(host)))
        except ValueError:
            names.append(x509.DNSName(host))
    return names


def make_ca(common_name: str = "tandem development CA", days: int = DEFAULT_DAYS):
    """(certificate, private key) of a new self-signed CA."""
    x509, hashes, _, ec, _, NameOID = _crypto()
    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)])
    now = datetime.datetime.now(datetime.timezone.utc)
    cert = (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                     content_commitment=False, key_encipherment=False, data_encipherment=False,
                                     key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .sign(key, hashes.SHA256())
    )
    return cert, key


def make_leaf(ca_cert, ca_key, common_name: str, hosts: Iterable[str] = (), *, server: bool = True,
              client: bool = True, days: int = DEFAULT_DAYS):
    """(certificate, private key) signed by the CA, valid for localhost, 127.0.0.1 and `hosts`."""
    x509, hashes, _, ec, ExtendedKeyUsageOID, NameOID = _crypto()
    key = ec.generate_private_key(ec.SECP256R1())
    now = datetime.datetime.now(datetime.timezone.utc)
    usages = ([ExtendedKeyUsageOID.SERVER_AUTH] if server else []) + ([ExtendedKeyUsageOID.CLIENT_AUTH] if client else [])
    cert = (
        x509.CertificateBuilder()
        .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)]))
        .issuer_name(ca_cert.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=False, crl_sign=False,
                                     content_commitment=False, key_encipherment=False, data_encipherment=False,
                                     key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
        .add_extension(x509.ExtendedKeyUsage(usages), critical=False)
        .add_extension(x509.SubjectAlternativeName(_names(hosts)), critical=False)
        .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False)
        .sign(ca_key, hashes.SHA256())
    )
    return cert, key


def _load_ca(out: Path):
    x509, _, serialization, _, _, _ = _crypto()
    cert = x509.load_pem_x509_certificate((out / "ca.pem").read_bytes())
    key = serialization.load_pem_private_key((out / "ca-key.pem").read_bytes(), password=None)
    return cert, key


def make_passwords(roles: Iterable[str] = TOPOLOGY.roles()) -> dict[str, str]:
    """A fresh random password for each role (URL-safe, no ':' so zenoh's dictionary parses it)."""
    return {role: secrets.token_urlsafe(24) for role in roles}


def write_dev_pki(out: str | Path, hosts: Iterable[str] = (), *, days: int = DEFAULT_DAYS,
                  force: bool = False) -> dict[str, Path]:
    """Write the files listed in the module docstring under `out`; returns them by name."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    hosts = [h for h in hosts if h]
    written: dict[str, Path] = {}
    if (out / "ca.pem").exists() and (out / "ca-key.pem").exists():
        ca_cert, ca_key = _load_ca(out)
    else:
        ca_cert, ca_key = make_ca(days=days)
        _write(out / "ca.pem", _cert_pem(ca_cert), private=False, force=True)
        _write(out / "ca-key.pem", _key_pem(ca_key), private=True, force=True)
    written["ca"], written["ca_key"] = out / "ca.pem", out / "ca-key.pem"
    for name in ("router", "client"):
        cert, key = make_leaf(ca_cert, ca_key, f"tandem-{name}", hosts, days=days)
        _write(out / f"{name}.pem", _cert_pem(cert), private=False, force=force)
        _write(out / f"{name}-key.pem", _key_pem(key), private=True, force=force)
        written[name], written[f"{name}_key"] = out / f"{name}.pem", out / f"{name}-key.pem"
    passwords = make_passwords()
    lines = {role: f"{role}:{password}\n" for role, password in passwords.items()}
    _write(out / "users.txt", "".join(lines.values()).encode(), private=True, force=force)
    written["users"] = out / "users.txt"
    for role, line in lines.items():
        _write(out / "credentials" / f"{role}.txt", line.encode(), private=True, force=force)
        written[f"credentials:{role}"] = out / "credentials" / f"{role}.txt"
    _write(out / "credentials" / "all.txt", "".join(lines.values()).encode(), private=True, force=force)
    written["credentials:all"] = out / "credentials" / "all.txt"
    return written


def config_snippet(out: str | Path, role_file: str = "all") -> str:
    """The [transport] lines that switch all three on with the files under `out`."""
    out = Path(out).resolve()
    return "\n".join([
        "[transport]",
        'listen = "tls/0.0.0.0:7447"          # the router',
        'router = "tls/ROUTER_HOST:7447"      # every service',
        f'tls_ca = "{out / "ca.pem"}"',
        f'tls_certificate = "{out / "router.pem"}"',
        f'tls_private_key = "{out / "router-key.pem"}"',
        f'users_file = "{out / "users.txt"}"',
        f'credentials_file = "{out / "credentials" / f"{role_file}.txt"}"',
        "access_control = true",
    ])


def main_certs(args) -> int:
    """`tandem certs`: write the development files and say how to use them."""
    try:
        written = write_dev_pki(args.out, args.host, days=args.days, force=args.force)
    except FileExistsError as error:
        print(f"tandem certs: {error}", flush=True)
        return 1
    width = max(len(name) for name in written)
    for name, path in written.items():
        print(f"{name:<{width}}  {path}")
    print("\nOn the router's machine (and for `tandem train`), add to the config:\n")
    print(config_snippet(args.out))
    print("\nOn an actor machine copy ca.pem and credentials/actor.txt, and point credentials_file at it; "
          "ca-key.pem and users.txt stay on the router's machine. deploy/README.md has the details.")
    return 0

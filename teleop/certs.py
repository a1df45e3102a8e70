"""`teleop certs --out DIR`: the secure profile's files (a CA, per-station certificates, credentials).

Layout (`common.zenoh_net.SecureFiles`; one folder per identity, so compose mounts each service only its own):

    DIR/<name>/ca.pem        the run's CA certificate (trust anchor for mutual TLS)
    DIR/<name>/cert.pem      the identity's certificate, CN = <name> (master, copilot, slave, router)
    DIR/<name>/key.pem       its private key (mode 0600)
    DIR/<role>/credentials   `user:password` of a station for Zenoh's usrpwd authentication (mode 0600)
    DIR/router/usrpwd.txt    the router's dictionary of every station's `user:password` (mode 0600)
    DIR/console/…            the live console's TLS certificate and key, and `pilots`: each pilot's
                             `pilot:password`, the credential its browser gives (`--console-pilot`,
                             `--console-host`)

The CA's private key is never written: nothing can mint a further certificate of this CA, and re-running the
command makes a new CA (every identity must then take the new files). Certificates come from `cryptography`.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import logging
import os
import secrets
import sys
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from common.zenoh_net import STATION_ROLES, SecureFiles

log = logging.getLogger(__name__)

ROUTER = "router"
ROUTER_HOSTS = ("router", "localhost", "127.0.0.1")
"""Names the router's certificate is valid for: the compose service name and this machine."""
VALIDITY_DAYS = 825
CONSOLE = "console"
CONSOLE_PILOTS = ("master_1", "master_2", "copilot_1")
"""Pilots given a console credential unless `--console-pilot` names others."""


def _key() -> ec.EllipticCurvePrivateKey:
    return ec.generate_private_key(ec.SECP256R1())


def _name(cn: str) -> x509.Name:
    return x509.Name(
        [
            x509.NameAttribute(NameOID.ORGANIZATION_NAME, "multi-pilot-teleop"),
            x509.NameAttribute(NameOID.COMMON_NAME, cn),
        ]
    )


def _san(hosts: tuple[str, ...]) -> x509.SubjectAlternativeName:
    names: list[x509.GeneralName] = []
    for h in hosts:
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            names.append(x509.DNSName(h))
    return x509.SubjectAlternativeName(names)


def make_ca(
    cn: str = "teleop-ca", days: int = VALIDITY_DAYS
) -> tuple[x509.Certificate, ec.EllipticCurvePrivateKey]:
    """A self-signed CA certificate and its key (kept in memory only)."""
    key = _key()
    now = dt.datetime.now(dt.UTC)
    cert = (
        x509.CertificateBuilder()
        .subject_name(_name(cn))
        .issuer_name(_name(cn))
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))
        .not_valid_after(now + dt.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                key_cert_sign=True,
                crl_sign=True,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .sign(key, hashes.SHA256())
    )
    return cert, key


def make_leaf(
    cn: str,
    hosts: tuple[str, ...],
    ca_cert: x509.Certificate,
    ca_key: ec.EllipticCurvePrivateKey,
    days: int = VALIDITY_DAYS,
) -> tuple[x509.Certificate, ec.EllipticCurvePrivateKey]:
    """An end-entity certificate with CN = `cn`, SANs `hosts`, usable as TLS server and client."""
    key = _key()
    now = dt.datetime.now(dt.UTC)
    cert = (
        x509.CertificateBuilder()
        .subject_name(_name(cn))
        .issuer_name(ca_cert.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))
        .not_valid_after(now + dt.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(_san(hosts), critical=False)
        .add_extension(
            x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
            critical=False,
        )
        .add_extension(
            x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False
        )
        .sign(ca_key, hashes.SHA256())
    )
    return cert, key


def _write(path: Path, data: bytes, private: bool) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    if private:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.chmod(path, 0o600)
    else:
        path.write_bytes(data)


def _pem(cert: x509.Certificate) -> bytes:
    return cert.public_bytes(serialization.Encoding.PEM)


def _key_pem(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    )


def write_identity(
    root: Path,
    name: str,
    hosts: tuple[str, ...],
    ca_cert: x509.Certificate,
    ca_key: ec.EllipticCurvePrivateKey,
) -> SecureFiles:
    """Write one identity's CA copy, certificate and key under `root/name/`."""
    ident = SecureFiles(root, name)
    cert, key = make_leaf(name, hosts, ca_cert, ca_key)
    _write(ident.ca, _pem(ca_cert), private=False)
    _write(ident.cert, _pem(cert), private=False)
    _write(ident.key, _key_pem(key), private=True)
    return ident


def is_complete(out: Path) -> bool:
    """Whether `out` already holds every file of a secure profile."""
    files = [SecureFiles(out, n) for n in (*STATION_ROLES, ROUTER)]
    need = [f for i in files for f in (i.ca, i.cert, i.key)]
    need += [SecureFiles(out, r).credentials for r in STATION_ROLES] + [SecureFiles(out, ROUTER).dictionary]
    return all(p.is_file() for p in need)


def generate(
    out: Path,
    router_hosts: tuple[str, ...] = ROUTER_HOSTS,
    console_hosts: tuple[str, ...] = ("localhost", "127.0.0.1"),
    console_pilots: tuple[str, ...] = CONSOLE_PILOTS,
) -> dict[str, SecureFiles]:
    """A fresh CA, the router's and each station's certificate and key, the usrpwd credentials, and the
    live console's certificate and per-pilot credentials (`console_files`)."""
    if not router_hosts:
        raise ValueError("the router certificate needs at least one host name")
    ca_cert, ca_key = make_ca()
    ids = {ROUTER: write_identity(out, ROUTER, tuple(router_hosts), ca_cert, ca_key)}
    write_console(out, tuple(console_hosts), tuple(console_pilots), ca_cert, ca_key)
    dictionary = []
    for role in STATION_ROLES:
        ids[role] = write_identity(out, role, (role,), ca_cert, ca_key)
        password = secrets.token_urlsafe(24)  # url-safe: no ':' or newline, which the file formats use
        _write(ids[role].credentials, f"{role}:{password}\n".encode(), private=True)
        dictionary.append(f"{role}:{password}\n")
    _write(ids[ROUTER].dictionary, "".join(dictionary).encode(), private=True)
    return ids


def console_files(root: Path) -> dict[str, Path]:
    """The live console's secure files: its TLS identity (`DIR/console/{ca,cert,key}.pem`) and `pilots`,
    one `pilot:password` line per pilot (mode 0600), the credential a pilot's browser gives (HTTP Basic)."""
    ident = SecureFiles(root, CONSOLE)
    return {"ca": ident.ca, "cert": ident.cert, "key": ident.key, "pilots": ident.cert.parent / "pilots"}


def read_console_pilots(path: Path) -> dict[str, str]:
    pilots = {}
    for line in path.read_text().splitlines():
        if line.strip():
            name, _, password = line.partition(":")
            pilots[name] = password
    return pilots


def write_console(
    root: Path,
    hosts: tuple[str, ...],
    pilots: tuple[str, ...],
    ca_cert: x509.Certificate,
    ca_key: ec.EllipticCurvePrivateKey,
) -> dict[str, Path]:
    """The console's certificate (valid for `hosts`) and one credential per pilot."""
    write_identity(root, CONSOLE, hosts, ca_cert, ca_key)
    files = console_files(root)
    lines = "".join(f"{p}:{secrets.token_urlsafe(18)}\n" for p in pilots)
    _write(files["pilots"], lines.encode(), private=True)
    return files


def cmd_certs(args) -> int:
    out = Path(args.out)
    if is_complete(out):
        if args.if_missing:
            print(f"teleop certs: {out} already holds a secure profile; kept")
            return 0
        if not args.force:
            print(
                f"teleop certs: {out} already holds a secure profile (--force replaces it)", file=sys.stderr
            )
            return 2
    hosts = tuple(dict.fromkeys([*ROUTER_HOSTS, *(args.router_host or [])]))
    console_hosts = tuple(dict.fromkeys(["localhost", "127.0.0.1", *(args.console_host or [])]))
    try:
        ids = generate(out, hosts, console_hosts, tuple(args.console_pilot or CONSOLE_PILOTS))
    except (OSError, ValueError) as exc:
        print(f"teleop certs: cannot write {out}: {exc}", file=sys.stderr)
        return 1
    print(
        f"teleop certs: CA and certificates for {', '.join(ids)} in {out} (router hosts: {', '.join(hosts)})"
    )
    print("  private keys and credentials are mode 0600; the CA key was not kept. Never commit this folder.")
    return 0


def register(subparsers) -> None:
    """Add `teleop certs` to the `teleop` command."""
    p = subparsers.add_parser(
        "certs", help="generate a CA, station certificates and credentials (secure profile)"
    )
    p.add_argument("--out", default="certs", help="output folder (default ./certs, ignored by git)")
    p.add_argument(
        "--router-host",
        action="append",
        help="another name or IP the router's certificate must be valid for (repeatable)",
    )
    p.add_argument(
        "--console-host",
        action="append",
        help="a name or IP the live console is served on beyond this machine (repeatable)",
    )
    p.add_argument(
        "--console-pilot",
        action="append",
        help=f"a live pilot to give a console credential (repeatable; default {', '.join(CONSOLE_PILOTS)})",
    )
    p.add_argument("--if-missing", action="store_true", help="keep an existing complete profile, exit 0")
    p.add_argument("--force", action="store_true", help="replace an existing profile")
    p.set_defaults(func=cmd_certs)

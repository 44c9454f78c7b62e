"""`wayfast certs`: a small certificate authority and credentials for the field network.

Writes, into one folder: ca.pem / ca.key (keep the key off the robot), <host>.pem / <host>.key
for each host (with its IP addresses and names as subject alternative names, so TLS checks
the name on connect), and credentials.txt, the user:password dictionary the robot checks
sessions against (Zenoh usrpwd authentication). Private keys are written mode 0600.
"""
from __future__ import annotations

import datetime as dt
import ipaddress
import os
import secrets
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import NameOID


def _write_key(path: Path, key) -> None:
    path.write_bytes(key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                       serialization.NoEncryption()))
    os.chmod(path, 0o600)


def _name(cn: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "WayFAST"), x509.NameAttribute(NameOID.COMMON_NAME, cn)])


def make_ca(out: Path, days: int = 3650):
    key = ec.generate_private_key(ec.SECP256R1())
    now = dt.datetime.now(dt.timezone.utc)
    cert = (x509.CertificateBuilder().subject_name(_name("WayFAST field CA")).issuer_name(_name("WayFAST field CA"))
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True, content_commitment=False,
                                         key_encipherment=False, data_encipherment=False, key_agreement=False,
                                         encipher_only=False, decipher_only=False), critical=True)
            .sign(key, hashes.SHA256()))
    (out / "ca.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    _write_key(out / "ca.key", key)
    return cert, key


def make_host_cert(out: Path, name: str, addresses: list[str], ca_cert, ca_key, days: int = 825) -> None:
    key = ec.generate_private_key(ec.SECP256R1())
    now = dt.datetime.now(dt.timezone.utc)
    sans: list[x509.GeneralName] = [x509.DNSName(name), x509.DNSName("localhost")]
    for a in addresses:
        try:
            sans.append(x509.IPAddress(ipaddress.ip_address(a)))
        except ValueError:
            sans.append(x509.DNSName(a))
    cert = (x509.CertificateBuilder().subject_name(_name(name)).issuer_name(ca_cert.subject)
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=days))
            .add_extension(x509.SubjectAlternativeName(sans), critical=False)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.ExtendedKeyUsage([x509.oid.ExtendedKeyUsageOID.SERVER_AUTH,
                                                  x509.oid.ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
            .sign(ca_key, hashes.SHA256()))
    (out / f"{name}.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    _write_key(out / f"{name}.key", key)


def make_credentials(out: Path, users: list[str]) -> dict[str, str]:
    creds = {u: secrets.token_urlsafe(18) for u in users}
    path = out / "credentials.txt"
    path.write_text("".join(f"{u}:{p}\n" for u, p in creds.items()))
    os.chmod(path, 0o600)
    return creds


def generate(out: str | Path, hosts: dict[str, list[str]], users: list[str]) -> dict[str, str]:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    ca_cert, ca_key = make_ca(out)
    for name, addresses in hosts.items():
        make_host_cert(out, name, addresses, ca_cert, ca_key)
    return make_credentials(out, users)


def register(commands) -> None:
    p = commands.add_parser("certs", help="make a CA, host certificates and session credentials for the field network")
    p.add_argument("-o", "--out", default="deploy/secrets")
    p.add_argument("--host", action="append", default=[], metavar="NAME=ADDR[,ADDR]",
                   help="a host and its addresses, e.g. robot=10.0.0.2 (repeatable; default robot and laptop on loopback)")
    p.add_argument("--user", action="append", default=[], help="session users (default: operator, robot)")
    p.add_argument("--profiles", metavar="ROBOT_ADDR",
                   help="also write robot-field.yaml and laptop-field.yaml for a robot at this address")
    p.set_defaults(func=_cmd)


def _cmd(args) -> int:
    hosts = {}
    for item in args.host or ["robot=127.0.0.1", "laptop=127.0.0.1"]:
        name, _, addrs = item.partition("=")
        hosts[name] = [a for a in addrs.split(",") if a]
    creds = generate(args.out, hosts, args.user or ["operator", "robot"])
    print(f"wrote CA, {', '.join(hosts)} certificates and credentials for {', '.join(creds)} to {args.out}")
    if args.profiles:
        from deploy.field import write_profiles

        for path in write_profiles(args.out, args.profiles):
            print(f"wrote {path}")
    print("copy ca.pem + robot.pem/key + credentials.txt to the robot; ca.pem + laptop.pem/key to the laptop; keep ca.key offline")
    return 0

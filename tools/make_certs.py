"""Throwaway secrets for a secure fleetloc deployment: a CA, the router's TLS certificate, optional
client certificates (mTLS) and an optional Zenoh user/password dictionary.

    python -m fleetloc.tools.make_certs --out /etc/fleetloc/secrets \\
        [--hosts localhost,127.0.0.1] [--clients A,B] [--users server,A,B] [--days 30]

Uses the `openssl` command-line tool (OpenSSL 3; no Python dependency). Writes into OUT (created
with mode 0700; private keys and users.txt get mode 0600):
  ca.pem, ca.key            self-signed CA (basicConstraints CA:TRUE), EC P-256
  router.pem, router.key    server certificate signed by the CA, subjectAltName = the --hosts
                            (DNS names and IP addresses), extendedKeyUsage serverAuth
  <name>.pem, <name>.key    for each --clients name: client certificate, CN = name, clientAuth
  users.txt                 for --users: Zenoh's `dictionary_file` format, one `user:password` a
                            line, random 24-byte url-safe passwords (`secrets.token_urlsafe`)
Nothing here belongs in git: generate per deployment (the tests generate into a tmp dir).
"""

from __future__ import annotations

import argparse
import ipaddress
import os
import secrets
import shutil
import subprocess
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from fleetloc.factors.base import check_id
from fleetloc.factors.errors import FleetlocError, ValidationError
from fleetloc.tools.commands import Parser, add_command, positive_int


@dataclass(frozen=True)
class DeploymentSecrets:
    """Paths of what `make_certs` wrote; `passwords` maps each --users name to its password."""

    out_dir: Path
    ca_cert: Path
    ca_key: Path
    router_cert: Path
    router_key: Path
    client_certs: dict[str, tuple[Path, Path]] = field(default_factory=dict)  # name -> (cert, key)
    users_file: Path | None = None
    passwords: dict[str, str] = field(default_factory=dict)


def _openssl(*args: str) -> None:
    exe = shutil.which("openssl")
    if exe is None:
        raise FleetlocError("the `openssl` command is not on PATH (make_certs needs OpenSSL 3)")
    done = subprocess.run([exe, *args], capture_output=True, text=True, timeout=60)
    if done.returncode != 0:
        raise FleetlocError(f"openssl {args[0]} failed: {done.stderr.strip()}")


def _san(host: str) -> str:
    try:
        ipaddress.ip_address(host)
        return f"IP:{host}"
    except ValueError:
        if not host or any(c in host for c in ",\n"):
            raise ValidationError("hosts", host, "must be a DNS name or an IP address") from None
        return f"DNS:{host}"


def _key_and_csr(key: Path, csr: Path, common_name: str) -> None:
    _openssl("req", "-new", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes",
             "-keyout", str(key), "-out", str(csr), "-subj", f"/CN={common_name}")
    key.chmod(0o600)


def _sign(out: Path, csr: Path, cert: Path, ca: tuple[Path, Path], days: int, extensions: str) -> None:
    ext = out / f"{cert.stem}.ext"
    ext.write_text(extensions)
    try:
        _openssl("x509", "-req", "-in", str(csr), "-CA", str(ca[0]), "-CAkey", str(ca[1]), "-set_serial",
                 str(secrets.randbits(63)), "-days", str(days), "-out", str(cert), "-extfile", str(ext))
    finally:
        ext.unlink(missing_ok=True)
        csr.unlink(missing_ok=True)


def make_certs(out_dir: str | Path, hosts: Sequence[str] = ("localhost", "127.0.0.1"),
               clients: Sequence[str] = (), users: Sequence[str] = (), days: int = 30) -> DeploymentSecrets:
    """Write a CA, a router certificate for `hosts`, client certificates and users.txt into `out_dir`."""
    if isinstance(days, bool) or not isinstance(days, int) or days < 1:
        raise ValidationError("days", days, "must be a positive integer")
    if not hosts:
        raise ValidationError("hosts", hosts, "the router certificate needs at least one host")
    sans = ",".join(_san(h) for h in hosts)
    for name in [*clients, *users]:
        check_id("name", name)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    out.chmod(0o700)
    ca = (out / "ca.pem", out / "ca.key")
    _openssl("req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes",
             "-keyout", str(ca[1]), "-out", str(ca[0]), "-days", str(days), "-subj", "/CN=fleetloc deployment CA",
             "-addext", "basicConstraints=critical,CA:TRUE", "-addext", "keyUsage=critical,keyCertSign,cRLSign")
    ca[1].chmod(0o600)
    router = (out / "router.pem", out / "router.key")
    _key_and_csr(router[1], out / "router.csr", hosts[0])
    _sign(out, out / "router.csr", router[0], ca, days,
          f"subjectAltName={sans}\nbasicConstraints=critical,CA:FALSE\n"
          "keyUsage=critical,digitalSignature\nextendedKeyUsage=serverAuth\n")
    client_certs = {}
    for name in clients:
        pair = (out / f"{name}.pem", out / f"{name}.key")
        _key_and_csr(pair[1], out / f"{name}.csr", name)
        _sign(out, out / f"{name}.csr", pair[0], ca, days,
              "basicConstraints=critical,CA:FALSE\nkeyUsage=critical,digitalSignature\nextendedKeyUsage=clientAuth\n")
        client_certs[name] = pair
    users_file, passwords = None, {}
    if users:
        passwords = {u: secrets.token_urlsafe(24) for u in users}
        users_file = out / "users.txt"
        fd = os.open(users_file, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as f:
            f.writelines(f"{u}:{p}\n" for u, p in passwords.items())
    return DeploymentSecrets(out, ca[0], ca[1], router[0], router[1], client_certs, users_file, passwords)


def read_users(path: str | Path) -> dict[str, str]:
    """A Zenoh usrpwd dictionary file (`user:password` per line) as `{user: password}`."""
    users = {}
    for n, line in enumerate(Path(path).read_text().splitlines(), 1):
        if line.strip():
            user, sep, password = line.partition(":")
            if not sep:
                raise ValidationError(f"{path}:{n}", line, "expected user:password")
            users[user] = password
    return users


def _names(text: str) -> list[str]:
    return [x for x in text.split(",") if x]


def run(args: argparse.Namespace) -> int:
    try:
        made = make_certs(args.out, _names(args.hosts), _names(args.clients), _names(args.users), args.days)
    except FleetlocError as exc:
        print(f"make_certs: {exc}", file=sys.stderr)
        return 2
    written = [made.ca_cert, made.ca_key, made.router_cert, made.router_key,
               *[p for pair in made.client_certs.values() for p in pair]]
    if made.users_file:
        written.append(made.users_file)
    print("\n".join(str(p) for p in written))
    return 0


def build_parser(p: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    p = p or Parser(prog="python -m fleetloc.tools.make_certs", description=__doc__,
                    formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True, help="output folder (created, mode 0700)")
    p.add_argument("--hosts", default="localhost,127.0.0.1",
                   help="router certificate names, comma-separated DNS names / IPs (default: localhost,127.0.0.1)")
    p.add_argument("--clients", default="", help="comma-separated client certificate names (mTLS), CN = name")
    p.add_argument("--users", default="", help="comma-separated Zenoh user names: writes users.txt with random passwords")
    p.add_argument("--days", type=positive_int, default=30, help="validity in days (default 30)")
    return p


def register(subparsers) -> None:
    add_command(subparsers, "make-certs", "generate a throwaway CA, router/client certificates and Zenoh "
                "passwords (openssl)", __doc__, build_parser, run)


def main(argv: list[str] | None = None) -> int:
    return run(build_parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())

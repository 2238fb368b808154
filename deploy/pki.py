"""The cluster's certificates, made with the `openssl` command: a self-signed CA and the
ECDSA P-256 keys and certificates it signs for the learner (a TLS server) and each client.
"""

from __future__ import annotations

import ipaddress
import secrets
import shutil
import subprocess
import tempfile
from collections.abc import Sequence
from pathlib import Path

CA_DAYS = 3650
LEAF_DAYS = 825


class PkiError(Exception):
    """openssl is missing or one of its steps failed: one line."""


def _openssl(*argv: str, cwd: Path) -> str:
    try:
        done = subprocess.run(["openssl", *argv], cwd=cwd, capture_output=True, text=True,
                              timeout=120)
    except FileNotFoundError:
        raise PkiError("the openssl command is not installed (Debian: apt-get install "
                          "openssl)") from None
    if done.returncode != 0:
        last = (done.stderr.strip().splitlines() or ["(no message)"])[-1]
        raise PkiError(f"openssl {argv[0]} failed: {last}")
    return done.stdout


_KEY = ("-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes")
"""ECDSA P-256 keys: quick to make, and what TLS 1.3 (rustls, Zenoh's TLS) does best."""


def make_ca(ca_dir: Path) -> None:
    """A self-signed CA, `ca_dir/ca.pem` and `ca_dir/ca.key`."""
    ca_dir.mkdir(parents=True, exist_ok=True)
    _openssl("req", "-x509", *_KEY, "-days", str(CA_DAYS), "-subj", "/CN=quadnav cluster CA",
             "-keyout", "ca.key", "-out", "ca.pem",
             "-addext", "basicConstraints=critical,CA:TRUE",
             "-addext", "keyUsage=critical,keyCertSign,cRLSign", cwd=ca_dir)
    (ca_dir / "ca.key").chmod(0o600)


def subject_alt_names(hosts: Sequence[str]) -> str:
    """openssl's subjectAltName value for `hosts` (IP addresses as IP, the rest as DNS)."""
    names = []
    for host in hosts:
        try:
            names.append(f"IP:{ipaddress.ip_address(host)}")
        except ValueError:
            names.append(f"DNS:{host}")
    return ",".join(names)


def issue(ca_dir: Path, directory: Path, name: str, alt_names: Sequence[str], *,
          server: bool, days: int = LEAF_DAYS) -> None:
    """`directory/key.pem` and `directory/cert.pem`: a key, and its certificate signed by the
    CA with CN `name`, subjectAltNames `alt_names`, for a TLS server (the learner) or client."""
    directory.mkdir(parents=True, exist_ok=True)
    usage = "serverAuth" if server else "clientAuth"
    with tempfile.TemporaryDirectory(prefix="quadnav-secure-") as tmp:
        work = Path(tmp)
        (work / "ext").write_text(
            f"subjectAltName={subject_alt_names(alt_names)}\nbasicConstraints=CA:FALSE\n"
            f"keyUsage=critical,digitalSignature\nextendedKeyUsage={usage}\n")
        _openssl("req", "-new", *_KEY, "-subj", f"/CN={name}", "-keyout", "key.pem",
                 "-out", "csr.pem", cwd=work)
        _openssl("x509", "-req", "-in", "csr.pem", "-CA", str(ca_dir / "ca.pem"),
                 "-CAkey", str(ca_dir / "ca.key"), "-set_serial",
                 f"0x{secrets.token_hex(16)}", "-days", str(days), "-extfile", "ext",
                 "-out", "cert.pem", cwd=work)
        for file, mode in (("key.pem", 0o600), ("cert.pem", 0o644)):
            target = directory / file
            shutil.copyfile(work / file, target)
            target.chmod(mode)


def issued_by(ca_dir: Path, directory: Path, name: str) -> bool:
    """Whether `directory` holds a key and a certificate for CN `name` that the CA signed."""
    cert, key = directory / "cert.pem", directory / "key.pem"
    if not (cert.is_file() and key.is_file()):
        return False
    try:
        _openssl("verify", "-CAfile", str(ca_dir / "ca.pem"), str(cert), cwd=directory)
        subject = _openssl("x509", "-in", str(cert), "-noout", "-subject", "-nameopt",
                           "RFC2253", cwd=directory)
    except PkiError:
        return False
    return subject.strip() == f"subject=CN={name}"

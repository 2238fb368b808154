"""Certificates for the secured deployment, made the way docs/deployment.md tells users to."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest


def make_certificates(directory: Path, names: list[str], ca_name: str = "ca") -> Path:
    """A CA (`<ca_name>.pem`/`.key`) and, for each name, `<name>.pem`/`.key` signed by it with
    CN = name and subjectAltNames localhost, 127.0.0.1 and the name (what docs/deployment.md
    tells users to run). Returns `directory`."""
    if not shutil.which("openssl"):
        pytest.skip("openssl is not installed")
    directory.mkdir(parents=True, exist_ok=True)

    def ssl(*argv: str) -> None:
        subprocess.run(["openssl", *argv], check=True, capture_output=True, timeout=60,
                       cwd=directory)

    ssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "30", "-subj",
        f"/CN=quadnav-{ca_name}", "-keyout", f"{ca_name}.key", "-out", f"{ca_name}.pem",
        "-addext", "basicConstraints=critical,CA:TRUE",
        "-addext", "keyUsage=critical,keyCertSign,cRLSign")
    for name in names:
        (directory / f"{name}.ext").write_text(
            f"subjectAltName=DNS:localhost,DNS:{name},IP:127.0.0.1\n"
            "basicConstraints=CA:FALSE\nkeyUsage=digitalSignature,keyEncipherment\n"
            "extendedKeyUsage=serverAuth,clientAuth\n")
        ssl("req", "-newkey", "rsa:2048", "-nodes", "-subj", f"/CN={name}",
            "-keyout", f"{name}.key", "-out", f"{name}.csr")
        ssl("x509", "-req", "-in", f"{name}.csr", "-CA", f"{ca_name}.pem", "-CAkey",
            f"{ca_name}.key", "-CAcreateserial", "-days", "30", "-out", f"{name}.pem",
            "-extfile", f"{name}.ext")
    return directory

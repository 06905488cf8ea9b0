"""Credentials of a secured run: one Zenoh user (and random password) per role instance, and its TLS.

``RUN_DIR/secrets/`` (mode 0700) holds ``users.txt``, the router's ``user:password``
dictionary, and one ``<role>.<id>.json`` per member, the file that member passes
as ``--credentials``. Files are created once and reused on ``--resume``, so remote
peers keep working across restarts; copy a member's file to the machine that runs
it (and nothing else from ``secrets/``).

A router listening on ``tls/`` (any run reachable beyond loopback) also gets
``secrets/tls/``: the certificate of the run's own authority (``ca.pem``) and the
router's certificate signed by it (``router.pem``, ``router.key``), made with the
``openssl`` command unless the user put their own there. The authority's key is
deleted once it has signed, so no second certificate can ever carry its name. Every member's file
then carries ``tls_root_ca`` (the authority's certificate, not secret): a remote
peer trusts the router that presents a certificate this authority signed, and
nothing else.
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import subprocess
import tempfile
from collections.abc import Iterable
from pathlib import Path

from protocol.access import username
from runtime.config import ConfigError
from runtime.files import atomic_write_text


def credentials_path(run_dir: Path, role: str, node_id: str) -> Path:
    return run_dir / "secrets" / f"{username(role, node_id)}.json"


def provision(run_dir: Path, members: Iterable[tuple[str, str]], root_ca: str = "") -> Path:
    """Create the missing credentials of ``members`` ((role, id) pairs), each carrying ``root_ca`` (PEM) when
    given; returns the router's dictionary file."""
    folder = run_dir / "secrets"
    folder.mkdir(parents=True, exist_ok=True)
    os.chmod(folder, 0o700)
    users = {}
    for role, node_id in dict.fromkeys(members):
        path = credentials_path(run_dir, role, node_id)
        data = json.loads(path.read_text()) if path.exists() else {
            "user": username(role, node_id), "password": secrets.token_urlsafe(24)}
        if data.get("tls_root_ca", "") != root_ca or not path.exists():
            data["tls_root_ca"] = root_ca
            atomic_write_text(path, json.dumps(data), mode=0o600)
        users[data["user"]] = data["password"]
    dictionary = folder / "users.txt"
    atomic_write_text(dictionary, "".join(f"{u}:{p}\n" for u, p in users.items()), mode=0o600)
    return dictionary


TLS_FILES = ("ca.pem", "router.pem", "router.key")


def router_certificates(run_dir: Path, days: int = 825) -> tuple[Path, Path, str]:
    """The run's TLS: ``(router certificate, router key, the authority's PEM text)`` from ``secrets/tls/``,
    made there first with ``openssl`` (a new authority and the router certificate it signs) when missing."""
    folder = run_dir / "secrets" / "tls"
    ca, cert, key = (folder / name for name in TLS_FILES)
    if not all(p.is_file() for p in (ca, cert, key)):
        if any(p.exists() for p in (ca, cert, key)):
            raise ConfigError(f"{folder}: holds only some of {', '.join(TLS_FILES)}; give all three (a router "
                              "certificate and key signed by ca.pem) or remove them to have new ones made")
        _make_certificates(folder, days)
    return cert, key, ca.read_text()


def _make_certificates(folder: Path, days: int) -> None:
    if shutil.which("openssl") is None:
        raise ConfigError("TLS: making the run's certificates needs the `openssl` command, which is not installed; "
                          f"install it, or put {', '.join(TLS_FILES)} (a router certificate and key signed by "
                          f"ca.pem) into {folder}")
    folder.mkdir(parents=True, exist_ok=True)
    os.chmod(folder, 0o700)
    work = Path(tempfile.mkdtemp(dir=folder, prefix=".making-"))
    ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]
    try:
        (work / "ext.cnf").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\n")
        for argv in (
            ["req", "-x509", *ec, "-keyout", "ca.key", "-out", "ca.pem", "-days", str(days),
             "-subj", "/CN=navistar run authority"],
            ["req", *ec, "-keyout", "router.key", "-out", "router.csr", "-subj", "/CN=navistar router"],
            ["x509", "-req", "-in", "router.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial",
             "-out", "router.pem", "-days", str(days), "-extfile", "ext.cnf"],
        ):
            done = subprocess.run(["openssl", *argv], cwd=work, capture_output=True, text=True)
            if done.returncode != 0:
                raise ConfigError(f"TLS: `openssl {argv[0]}` failed making the run's certificates: "
                                  f"{done.stderr.strip()[-300:]}")
        os.chmod(work / "router.key", 0o600)
        for name in TLS_FILES:
            os.replace(work / name, folder / name)
    finally:
        shutil.rmtree(work, ignore_errors=True)  # with ca.key: it has signed the one certificate it ever will


def web_certificate(folder: Path, host: str, days: int = 825) -> tuple[Path, Path]:
    """A self-signed HTTPS certificate and key for the web labeller at ``host`` in ``folder`` (made once with
    ``openssl``, reused after)."""
    cert, key = folder / "web.pem", folder / "web.key"
    if cert.is_file() and key.is_file():
        return cert, key
    if shutil.which("openssl") is None:
        raise ConfigError("--web beyond loopback serves HTTPS only; making its certificate needs the `openssl` "
                          "command: install it, or give --tls-cert and --tls-key")
    folder.mkdir(parents=True, exist_ok=True)
    os.chmod(folder, 0o700)
    san = f"IP:{host}" if host.replace(".", "").isdigit() or ":" in host else f"DNS:{host}"
    done = subprocess.run(["openssl", "req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1",
                           "-nodes", "-keyout", str(key), "-out", str(cert), "-days", str(days),
                           "-subj", "/CN=navistar labeller", "-addext", f"subjectAltName={san}"],
                          capture_output=True, text=True)
    if done.returncode != 0:
        raise ConfigError(f"--web: `openssl req` failed making the page's certificate: {done.stderr.strip()[-300:]}")
    os.chmod(key, 0o600)
    return cert, key

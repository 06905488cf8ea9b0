"""Credentials of a secured run: one Zenoh user (and random password) per role instance.

``RUN_DIR/secrets/`` (mode 0700) holds ``users.txt``, the router's ``user:password``
dictionary, and one ``<role>.<id>.json`` per member, the file that member passes
as ``--credentials``. Files are created once and reused on ``--resume``, so remote
peers keep working across restarts; copy a member's file to the machine that runs
it (and nothing else from ``secrets/``).
"""

from __future__ import annotations

import json
import os
import secrets
from collections.abc import Iterable
from pathlib import Path

from protocol.access import username
from runtime.files import atomic_write_text


def credentials_path(run_dir: Path, role: str, node_id: str) -> Path:
    return run_dir / "secrets" / f"{username(role, node_id)}.json"


def provision(run_dir: Path, members: Iterable[tuple[str, str]]) -> Path:
    """Create the missing credentials of ``members`` ((role, id) pairs); returns the router's dictionary file."""
    folder = run_dir / "secrets"
    folder.mkdir(parents=True, exist_ok=True)
    os.chmod(folder, 0o700)
    users = {}
    for role, node_id in dict.fromkeys(members):
        path = credentials_path(run_dir, role, node_id)
        if path.exists():
            data = json.loads(path.read_text())
        else:
            data = {"user": username(role, node_id), "password": secrets.token_urlsafe(24)}
            atomic_write_text(path, json.dumps(data), mode=0o600)
        users[data["user"]] = data["password"]
    dictionary = folder / "users.txt"
    atomic_write_text(dictionary, "".join(f"{u}:{p}\n" for u, p in users.items()), mode=0o600)
    return dictionary

"""Kubernetes objects made from a prepared run folder (``navistar prepare --kubernetes FILE``) or a planned
benchmark sweep (``navistar benchmark --plan --kubernetes FILE``: :func:`sweep_objects`).

deploy/k8s/navistar.yaml mounts three objects that hold the run's own files, so they are made per run:
the ConfigMap ``navistar-config`` (config.json), the Secret ``navistar-head`` (every file of ``secrets/``
and ``secrets/tls/``, flat: the head's container puts them back in place) and the Secret
``navistar-actors`` (only the remote actors' credentials: an actor's pod never holds the learner's or the
router's). Written as one JSON ``List`` that ``kubectl apply -f`` takes as it is.
"""

from __future__ import annotations

import base64
import json
from pathlib import Path
from typing import Any

from runtime.config import ConfigError
from runtime.files import atomic_write_text

LABELS = {"app.kubernetes.io/name": "navistar"}


def _secret(name: str, files: list[Path]) -> dict[str, Any]:
    return {"apiVersion": "v1", "kind": "Secret", "type": "Opaque", "metadata": {"name": name, "labels": LABELS},
            "data": {p.name: base64.b64encode(p.read_bytes()).decode("ascii") for p in files}}


def run_objects(run_dir: Path) -> dict[str, Any]:
    """The ConfigMap and the two Secrets of the run prepared in ``run_dir``, as a ``v1/List``."""
    config = run_dir / "config.json"
    secrets = run_dir / "secrets"
    if not config.is_file() or not (secrets / "users.txt").is_file():
        raise ConfigError(f"{run_dir}: not a prepared secured run (needs config.json and secrets/users.txt; "
                          "make it with `navistar prepare`)")
    head = sorted(p for p in secrets.iterdir() if p.is_file())
    tls = sorted(p for p in (secrets / "tls").glob("*") if p.is_file())
    if not tls:
        raise ConfigError(f"{run_dir}: has no TLS certificates (secrets/tls/): a router reachable from other "
                          "pods needs cluster.listen=tls/0.0.0.0:PORT when the run is prepared")
    actors = [p for p in head if p.name.startswith("actor.actor-remote-")]
    if not actors:
        raise ConfigError(f"{run_dir}: has no remote actors' credentials (cluster.remote_actors=0)")
    config_map = {"apiVersion": "v1", "kind": "ConfigMap", "metadata": {"name": "navistar-config", "labels": LABELS},
                  "data": {"config.json": config.read_text()}}
    items = [config_map, _secret("navistar-head", head + tls), _secret("navistar-actors", actors)]
    return {"apiVersion": "v1", "kind": "List", "items": items}


def write_run_objects(run_dir: Path, path: Path) -> Path:
    """Write :func:`run_objects` to ``path`` (mode 0600: it holds every password of the run)."""
    atomic_write_text(path, json.dumps(run_objects(run_dir), indent=1), mode=0o600)
    return path


def sweep_objects(sweep_json: str) -> dict[str, Any]:
    """The ConfigMap ``navistar-sweep`` holding a benchmark sweep's spec (``sweep.json``) for the Indexed Job
    of deploy/k8s/benchmark.yaml, as a ``v1/List``."""
    try:
        json.loads(sweep_json)
    except ValueError as err:
        raise ConfigError(f"sweep.json: not valid JSON ({err})") from None
    config_map = {"apiVersion": "v1", "kind": "ConfigMap", "metadata": {"name": "navistar-sweep", "labels": LABELS},
                  "data": {"sweep.json": sweep_json}}
    return {"apiVersion": "v1", "kind": "List", "items": [config_map]}


def write_sweep_objects(sweep_json: str, path: Path) -> Path:
    """Write :func:`sweep_objects` to ``path``."""
    atomic_write_text(path, json.dumps(sweep_objects(sweep_json), indent=1))
    return path

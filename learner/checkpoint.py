"""Checkpoint files: atomic writes, weights-only loads, an integrity digest.

A checkpoint is a plain nested dict of tensors and JSON-like values (configs
as dicts, counters as ints), so it loads with ``torch.load(weights_only=True)``
and never unpickles arbitrary objects. Writes go to a temporary file in the
same directory and are moved into place with ``os.replace``: a crash mid-write
leaves the previous checkpoint intact.

Integrity: the file carries ``sha256``, a digest of every value in it (tensor
bytes, dtypes and shapes, and the plain values, in key order). A flipped bit
inside a tensor still unpickles fine; the digest is what catches it, so it is
required. Any file that is not a whole, unaltered checkpoint is a
:class:`CheckpointError` naming the file and what is wrong. A checkpoint from
before digests, that its owner trusts, gets one with
``navistar add-digest FILE``.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import torch

from runtime.config import ConfigError
from runtime.files import atomic_write

FORMAT = "navistar.sac/1"
DIGEST_KEY = "sha256"


class CheckpointError(ConfigError):
    """A file given as a checkpoint is not a readable, unaltered navistar checkpoint (bad input: exit 2)."""


def digest(payload: dict[str, Any]) -> str:
    """sha256 over every value of ``payload`` (except the digest itself), in sorted key order."""
    h = hashlib.sha256()

    def visit(path: str, value: Any) -> None:
        if isinstance(value, dict):
            for key in sorted(value, key=str):
                if not (path == "" and key == DIGEST_KEY):
                    visit(f"{path}/{key}", value[key])
        elif isinstance(value, (list, tuple)):
            h.update(f"{path}:[{len(value)}]".encode())
            for i, item in enumerate(value):
                visit(f"{path}[{i}]", item)
        elif isinstance(value, torch.Tensor):
            t = value.detach().cpu().contiguous()
            h.update(f"{path}:{t.dtype}:{tuple(t.shape)}".encode())
            if t.numel():  # the raw bytes (a 0-d tensor is viewed as 1-d first)
                h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
        else:
            h.update(f"{path}={json.dumps(value, sort_keys=True, default=str)}".encode())

    visit("", payload)
    return h.hexdigest()


def save_checkpoint(payload: dict[str, Any], path: str | Path) -> Path:
    """Write ``payload`` (plus format and digest) to ``path`` atomically (tmp file + fsync + os.replace).

    A failed write (disk full, read-only) raises :class:`runtime.files.WriteError` naming the file and
    leaves the previous checkpoint as it was.
    """
    full = {"format": FORMAT, **payload}
    full[DIGEST_KEY] = digest(full)
    return atomic_write(path, lambda fh: torch.save(full, fh))


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """Read and verify a checkpoint written by :func:`save_checkpoint` (weights only, CPU tensors)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint: no such file {str(path)!r}")
    if path.stat().st_size == 0:
        raise CheckpointError(f"checkpoint {str(path)!r}: the file is empty")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # truncated zip, garbage, a pickle with objects: never a traceback, never unpickled
        reason = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        if "weights_only" in str(err) or "Unpickl" in type(err).__name__:
            reason = "it holds objects other than tensors and plain values (refused: never unpickled)"
        raise CheckpointError(f"checkpoint {str(path)!r}: not a readable checkpoint ({reason[:200]})") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        found = payload.get("format") if isinstance(payload, dict) else type(payload).__name__
        raise CheckpointError(f"checkpoint {str(path)!r}: not a {FORMAT} checkpoint (format {found!r})")
    stored = payload.get(DIGEST_KEY)
    if stored is None:  # without it a damaged tensor would load silently
        raise CheckpointError(f"checkpoint {str(path)!r}: it has no sha256 digest, so its integrity cannot be checked "
                              "(written before checkpoints carried one, or the entry was removed); if you trust it, "
                              f"add one with `navistar add-digest {path}`")
    if stored != digest(payload):
        raise CheckpointError(f"checkpoint {str(path)!r}: its contents do not match its sha256 digest "
                              "(the file was altered or damaged after it was written)")
    return payload


def add_digest(path: str | Path) -> Path:
    """Give a trusted checkpoint without a digest (written before checkpoints carried one) its digest, in place."""
    path = Path(path)
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:
        raise CheckpointError(f"checkpoint {str(path)!r}: not a readable checkpoint ({type(err).__name__})") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"checkpoint {str(path)!r}: not a {FORMAT} checkpoint")
    if DIGEST_KEY in payload:
        raise CheckpointError(f"checkpoint {str(path)!r}: already has a digest (it is checked, not replaced)")
    payload[DIGEST_KEY] = digest(payload)
    return atomic_write(path, lambda fh: torch.save(payload, fh))


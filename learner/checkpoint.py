"""Checkpoint files: atomic writes, weights-only loads.

A checkpoint is a plain nested dict of tensors and JSON-like values (configs
as dicts, counters as ints), so it loads with ``torch.load(weights_only=True)``
and never unpickles arbitrary objects. Writes go to a temporary file in the
same directory and are moved into place with ``os.replace``: a crash mid-write
leaves the previous checkpoint intact.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from navistar.files import atomic_write

FORMAT = "navistar.sac/1"


def save_checkpoint(payload: dict[str, Any], path: str | Path) -> Path:
    """Write ``payload`` to ``path`` atomically (tmp file + fsync + os.replace).

    A failed write (disk full, read-only) raises :class:`navistar.files.WriteError` naming the file and
    leaves the previous checkpoint as it was.
    """
    return atomic_write(path, lambda fh: torch.save({"format": FORMAT, **payload}, fh))


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """Read a checkpoint written by :func:`save_checkpoint` (weights only, CPU tensors)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint: no such file {str(path)!r}")
    payload = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        found = payload.get("format") if isinstance(payload, dict) else type(payload).__name__
        raise ValueError(f"checkpoint {str(path)!r}: not a {FORMAT} checkpoint (format {found!r})")
    return payload
